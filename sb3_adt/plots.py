"""
Pictures of what a trained model does (matplotlib, the ``plots`` extra):

- :func:`plot_subgoals`: a G-ADT (or HIQL) rollout drawn on its maze, with the subgoals its high-level policy
  proposed along the way (the paper's appendix figure);
- :func:`plot_value_prompt`: V-ADT's prompt, the critic's V(s), along an episode, beside the discounted return
  that the episode actually obtained from each step;
- :func:`plot_learning_curves`: the benchmark's learning curves, one panel per dataset.

Each returns the matplotlib ``Figure`` and, given ``path``, also writes it as a PNG.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_adt.common.datasets import discounted_returns, observation_to_state


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as error:
        raise ImportError("sb3_adt.plots needs matplotlib: pip install 'sb3_adt[plots]'.") from error
    if not os.environ.get("MPLBACKEND"):
        matplotlib.use("Agg")  # files, not windows: the pictures are written, and servers have no display
    import matplotlib.pyplot as plt

    return plt


def _finish(fig: Any, path: str | os.PathLike | None, dpi: int) -> Any:
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    return fig


def draw_maze(ax: Any, maze: Any) -> None:
    """Draw the walls of a gymnasium-robotics maze (PointMaze, AntMaze) in its x, y coordinates."""
    from matplotlib.patches import Rectangle

    size = maze.maze_size_scaling
    for i, row in enumerate(maze.maze_map):
        for j, cell in enumerate(row):
            if cell == 1:
                x, y = maze.cell_rowcol_to_xy(np.array([i, j]))
                ax.add_patch(Rectangle((x - size / 2, y - size / 2), size, size, color="0.35", lw=0))
    ax.set_xlim(-maze.x_map_center, maze.x_map_center)
    ax.set_ylim(-maze.y_map_center, maze.y_map_center)
    ax.set_aspect("equal")


def rollout_subgoals(model: Any, env: Any, seed: int = 0, max_steps: int | None = None) -> dict[str, np.ndarray]:
    """
    One deterministic episode of a G-ADT or HIQL model on a goal env: the achieved positions, the desired goal and,
    at every step, the goal-space point of the subgoal that the high-level policy proposed.

    :param model: a ``GADT`` or ``HIQL`` (prompt space ``observation`` or ``goal``)
    :param env: the goal env (not a VecEnv), e.g. ``gym.make("PointMaze_Medium_Diverse_GR-v3")``
    :param seed: seed of the env reset
    :param max_steps: cut the episode after this many steps (default: the env's time limit)
    :return: ``positions`` (T + 1, goal_dim), ``subgoals`` (T, goal_dim), ``goal`` (goal_dim,), ``success`` (bool)
    """
    policy = model.policy
    observation, _ = env.reset(seed=seed)
    positions, subgoals = [np.asarray(observation["achieved_goal"], dtype=np.float64)], []
    state, start, success, steps = None, np.ones(1, dtype=bool), False, 0
    while True:
        action, state = model.predict(observation, state=state, episode_start=start, deterministic=True)
        start = np.zeros(1, dtype=bool)
        # The context's newest timestep holds the prompt that this action followed.
        prompt = th.as_tensor(state.prompts[0, int(state.lengths[0]) - 1], device=policy.device)
        with th.no_grad():
            point = policy.prompt_goal_point(prompt) * policy.goal_std + policy.goal_mean
        subgoals.append(point.cpu().numpy().astype(np.float64))
        observation, _, terminated, truncated, info = env.step(action)
        positions.append(np.asarray(observation["achieved_goal"], dtype=np.float64))
        success = success or bool(info.get("success", info.get("is_success", False)))
        steps += 1
        if terminated or truncated or (max_steps is not None and steps >= max_steps):
            break
    goal = np.asarray(observation["desired_goal"], dtype=np.float64)
    return {"positions": np.asarray(positions), "subgoals": np.asarray(subgoals), "goal": goal,
            "success": np.asarray(success)}  # fmt: skip


def plot_subgoals(
    model: Any,
    env: Any,
    path: str | os.PathLike | None = None,
    seed: int = 0,
    max_steps: int | None = None,
    every: int = 10,
    ax: Any = None,
    dpi: int = 110,
) -> Any:
    """
    A G-ADT (or HIQL) rollout on a maze: walls, start, goal, the path taken, and the subgoal proposed every
    ``every`` steps, each linked to the position it was proposed from.

    :param model: a trained ``GADT`` or ``HIQL``
    :param env: a PointMaze or AntMaze env of gymnasium-robotics (``env.unwrapped.maze`` draws the walls)
    :param path: write the figure here as a PNG (None: only return it)
    :param seed: seed of the env reset
    :param max_steps: cut the episode after this many steps
    :param every: draw one subgoal in ``every`` steps
    :param ax: draw into these axes instead of a new figure
    :param dpi: resolution of the PNG
    :return: the figure
    """
    plt = _pyplot()
    rollout = rollout_subgoals(model, env, seed=seed, max_steps=max_steps)
    if ax is None:
        fig, ax = plt.subplots(figsize=(5.5, 5.5))
    else:
        fig = ax.figure
    maze = getattr(env.unwrapped, "maze", None)
    if maze is not None:
        draw_maze(ax, maze)
    xy, sub = rollout["positions"], rollout["subgoals"]
    ax.plot(xy[:, 0], xy[:, 1], color="tab:blue", lw=1.5, label="path")
    shown = np.arange(0, len(sub), max(1, every))
    for t in shown:
        ax.plot([xy[t, 0], sub[t, 0]], [xy[t, 1], sub[t, 1]], color="tab:orange", lw=0.6, alpha=0.6)
    ax.scatter(sub[shown, 0], sub[shown, 1], s=18, color="tab:orange", zorder=3, label=f"subgoal (every {every})")
    ax.scatter(*xy[0, :2], s=70, marker="o", color="tab:green", zorder=4, label="start")
    ax.scatter(*rollout["goal"][:2], s=120, marker="*", color="tab:red", zorder=4, label="goal")
    outcome = "reached" if bool(rollout["success"]) else "not reached"
    ax.set_title(f"{type(model).__name__}: {len(sub)} steps, goal {outcome}")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    return _finish(fig, path, dpi)


def value_prompt_along(
    model: Any, episode: Any = None, env: Any = None, seed: int = 0, max_steps: int | None = None
) -> dict[str, np.ndarray]:
    """
    V-ADT's value prompt along one episode and the discounted return actually obtained from each step, both in the
    critic's reward units (``reward * reward_scale + reward_shift``, discounted by ``gamma``).

    :param model: a trained ``VADT`` (or ``IQL``: the same critic)
    :param episode: a dataset episode (``minari.EpisodeData``); or None with ``env``
    :param env: roll out the model on this env (not a VecEnv) instead
    :param seed: seed of the env reset
    :param max_steps: cut the rollout after this many steps
    :return: ``value`` V(s_t), ``prompt`` (V times the prompt scale), ``returns`` (discounted return-to-go), ``rewards``
    """
    policy = model.policy
    if (episode is None) == (env is None):
        raise ValueError("Pass either a dataset episode (episode=...) or an env to roll out (env=...), not both.")
    if episode is not None:
        observations = episode.observations
        if isinstance(observations, dict):
            observations = {k: np.asarray(v)[:-1] for k, v in observations.items()}
        else:
            observations = np.asarray(observations)[:-1]  # the T + 1-th observation follows the last action
        states = observation_to_state(observations, 1, policy.state_keys)
        rewards = np.asarray(episode.rewards, dtype=np.float64)
    else:
        observation, _ = env.reset(seed=seed)
        rows, rewards_list, state, start = [], [], None, np.ones(1, dtype=bool)
        while True:
            rows.append(observation_to_state(observation, 0, policy.state_keys))
            action, state = model.predict(observation, state=state, episode_start=start, deterministic=True)
            start = np.zeros(1, dtype=bool)
            observation, reward, terminated, truncated, _ = env.step(action)
            rewards_list.append(float(reward))
            if terminated or truncated or (max_steps is not None and len(rows) >= max_steps):
                break
        states, rewards = np.asarray(rows, dtype=np.float32), np.asarray(rewards_list)
    with th.no_grad():
        normalized = policy.normalize(th.as_tensor(states, dtype=th.float32, device=policy.device))
        value = policy.critic.value(normalized).cpu().numpy().astype(np.float64)
    scaled = rewards * model.reward_scale + model.reward_shift
    returns = discounted_returns(scaled, np.zeros(1, dtype=np.int64), np.array([len(scaled)]), model.gamma)
    scale = float(getattr(model, "value_prompt_scale", 1.0))
    return {"value": value, "prompt": value * scale, "returns": returns, "rewards": rewards}


def plot_value_prompt(
    model: Any,
    episode: Any = None,
    env: Any = None,
    path: str | os.PathLike | None = None,
    seed: int = 0,
    max_steps: int | None = None,
    ax: Any = None,
    dpi: int = 110,
) -> Any:
    """
    V-ADT's prompt along an episode: the critic's V(s_t) (the prompt before its scale) and the discounted return
    obtained from each step. On a dataset episode V should lie at or above the behavior's return (IQL's V is the
    best value among the dataset's actions); the gap near a time-limit end is the return the cut removed.

    :param model: a trained ``VADT``
    :param episode: a dataset episode (``minari.EpisodeData``), e.g. ``next(dataset.iterate_episodes())``
    :param env: roll the model out on this env instead (not a VecEnv)
    :param path: write the figure here as a PNG (None: only return it)
    :param seed: seed of the env reset
    :param max_steps: cut the rollout after this many steps
    :param ax: draw into these axes instead of a new figure
    :param dpi: resolution of the PNG
    :return: the figure
    """
    plt = _pyplot()
    along = value_prompt_along(model, episode=episode, env=env, seed=seed, max_steps=max_steps)
    if ax is None:
        fig, ax = plt.subplots(figsize=(7.0, 3.8))
    else:
        fig = ax.figure
    t = np.arange(len(along["value"]))
    ax.plot(t, along["value"], color="tab:blue", label="V(s_t), the value prompt / scale")
    ax.plot(t, along["returns"], color="tab:gray", ls="--", label="discounted return obtained from t")
    ax.set_xlabel("step t")
    ax.set_ylabel(f"critic reward units (gamma {model.gamma})")
    where = "dataset episode" if episode is not None else "evaluation episode"
    ax.set_title(f"{type(model).__name__}: value prompt along a {where} (return {along['rewards'].sum():.1f})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _finish(fig, path, dpi)


_ORDER = ["vadt", "gadt", "dt", "iql", "hiql", "d3rlpy-dt", "d3rlpy-iql", "vadt-noprompt", "vadt-regression",
          "vadt-3tokens"]  # fmt: skip


def algorithm_order(name: str) -> tuple[int, str]:
    """The order of algorithms in tables and legends: ADT first, then the baselines, the peers, the ablations."""
    return (_ORDER.index(name) if name in _ORDER else len(_ORDER), name)


def _as_dict(result: Any) -> dict[str, Any]:
    return result if isinstance(result, dict) else vars(result)


def plot_learning_curves(
    results: str | os.PathLike | Sequence[Any], path: str | os.PathLike | None = None, title: str = "", dpi: int = 110
) -> Any:
    """
    The benchmark's learning curves: one panel per dataset, one curve per algorithm (mean over seeds, shaded
    ± std), normalized scores where the dataset has reference scores, raw returns otherwise.

    :param results: a benchmark output folder (its ``results.json``), or the run results (objects or dicts)
    :param path: write the figure here as a PNG (None: only return it)
    :param title: the figure's title
    :param dpi: resolution of the PNG
    :return: the figure
    """
    plt = _pyplot()
    if isinstance(results, (str, os.PathLike)):
        results = json.loads((Path(results) / "results.json").read_text())
    runs = [_as_dict(r) for r in results]
    datasets = sorted({r["dataset"] for r in runs})
    cols = min(3, max(1, len(datasets)))
    rows = math.ceil(max(1, len(datasets)) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
    # One color per algorithm across the panels, so that a curve is found by its color in every panel.
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    names = sorted({r["algorithm"] for r in runs}, key=algorithm_order)
    colors = {name: palette[i % len(palette)] for i, name in enumerate(names)}
    for ax, dataset in zip(axes.flat, datasets, strict=False):
        done = [r for r in runs if r["dataset"] == dataset and not r.get("error") and r.get("steps")]
        use_norm = all(r.get("normalized") for r in done)
        for algorithm in sorted({r["algorithm"] for r in done}, key=algorithm_order):
            curves = [(r["steps"], r["normalized"] if use_norm else r["mean_returns"]) for r in done
                      if r["algorithm"] == algorithm]  # fmt: skip
            length = min(len(c[0]) for c in curves)
            steps = np.asarray(curves[0][0][:length])
            values = np.asarray([c[1][:length] for c in curves], dtype=np.float64)
            mean, std = values.mean(0), values.std(0)
            (line,) = ax.plot(steps, mean, marker="o", markersize=3, color=colors[algorithm],
                              label=f"{algorithm} ({len(curves)})")  # fmt: skip
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_title(dataset)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalized score" if use_norm else "return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(datasets) :]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _finish(fig, path, dpi)


def plot_cpu_curves(
    results: Sequence[Any], dataset: str, path: str | os.PathLike | None = None, title: str = "", dpi: int = 110
) -> Any:
    """
    Score against CPU-minutes for one dataset of a grid run under a CPU budget (the ``cpu-time`` suite): one line per
    algorithm at the budget's evaluation points, the mean over seeds with its min-max band.

    :param results: the run results (objects or dicts) of runs with a CPU budget
    :param dataset: the dataset's name in the suite
    :param path: write the figure here as a PNG (None: only return it)
    :param title: the figure's title (default: the dataset's name)
    :param dpi: resolution of the PNG
    :return: the figure
    """
    from sb3_adt.benchmark.budget import scores_at_points

    plt = _pyplot()
    runs = [_as_dict(r) for r in results]
    runs = [r for r in runs if r["dataset"] == dataset and not r.get("error") and r.get("cpu_budget_s")]
    fig, ax = plt.subplots(figsize=(6, 4))
    use_norm = bool(runs) and all(r.get("normalized") for r in runs)
    for algorithm in sorted({r["algorithm"] for r in runs}, key=algorithm_order):
        mine = [r for r in runs if r["algorithm"] == algorithm]
        n_points = max(r["eval_points"][-1] for r in mine)
        minutes = np.asarray([mine[0]["cpu_budget_s"] / 60 * (k + 1) / n_points for k in range(n_points)])
        if n_points == 4:  # the suite's 1/8, 1/4, 1/2, 1
            minutes = mine[0]["cpu_budget_s"] / 60 * np.asarray([0.125, 0.25, 0.5, 1.0])
        curves = [scores_at_points(r["normalized"] if use_norm else r["mean_returns"], r["eval_points"], n_points)
                  for r in mine]  # fmt: skip
        values = np.asarray([[np.nan if v is None else v for v in c] for c in curves], dtype=np.float64)
        mean = np.nanmean(values, 0)
        (line,) = ax.plot(minutes, mean, marker="o", markersize=3, label=f"{algorithm} ({len(mine)})")
        ax.fill_between(minutes, np.nanmin(values, 0), np.nanmax(values, 0), color=line.get_color(), alpha=0.2)
    ax.set_title(title or dataset)
    ax.set_xlabel("CPU-minutes (the critic's included, the evaluations not)")
    ax.set_ylabel("normalized score" if use_norm else "return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _finish(fig, path, dpi)
