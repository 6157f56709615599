"""
AntMaze datasets with the structure of Minari's D4RL/antmaze datasets (umaze, medium-diverse, large-diverse).

The data env is gymnasium-robotics' ``AntMaze_<Maze>-v5`` (the ``_Diverse_GR`` maps for medium and large, as
D4RL/antmaze/<maze>-diverse-v1), made with ``include_cfrc_ext_in_observation=False`` so that the observation is
the 27-dim one of Minari's datasets (v5 adds 78 contact forces by default), and with D4RL's conventions:
``continuing_task=True, reset_target=False`` (the goal stays put; the ant collects reward 1 on every step it is
within 0.45 of it), sparse reward, no terminations, fixed-length episodes ended by truncation, each one
starting from its own reset.

The actions are temporally correlated Gaussian noise (an AR(1) process), not a goal-reaching policy: the ant
wanders near its start and rarely reaches a goal. The recipe gives Minari's exact layout, spaces and specs;
the data are not a substitute for the expert-driven D4RL data.
"""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import minari
import numpy as np

from sb3_adt.datasets._writer import check_can_write, evaluate_returns, recipe, truncated_episode, write_dataset
from sb3_adt.datasets.pointmaze import _register_maze_envs

#: maze name -> (gymnasium-robotics id of the data env, default episode length = the env's time limit)
MAZES: dict[str, tuple[str, int]] = {
    "umaze": ("AntMaze_UMaze-v5", 700),
    "medium": ("AntMaze_Medium_Diverse_GR-v5", 1000),
    "large": ("AntMaze_Large_Diverse_GR-v5", 1000),
}
#: maze name -> (reset cell, goal cell) of the evaluation env, D4RL's fixed start and goal. For umaze these
#: are the two ends of the U of gymnasium-robotics' map (Minari draws the same U mirrored).
EVAL_CELLS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    "umaze": ((1, 1), (3, 1)),
    "medium": ((1, 1), (6, 6)),
    "large": ((1, 1), (7, 9)),
}
#: Keyword arguments of every AntMaze env of the recipe (data and evaluation).
ENV_KWARGS: dict[str, object] = {
    "continuing_task": True,
    "reset_target": False,
    "reward_type": "sparse",
    "include_cfrc_ext_in_observation": False,
}
DEFAULT_N_STEPS = 1_000_000
#: Radius within which AntMaze counts the goal as reached (sparse reward and success).
GOAL_RADIUS = 0.45
#: Correlation from one action to the next of the AR(1) action noise (about 10 steps of memory).
ACTION_CORRELATION = 0.9


def eval_maze_map(maze: str) -> list[list[int | str]]:
    """
    The evaluation map: the data env's walls with one fixed reset cell and one fixed goal cell.

    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :return: maze map for the ``maze_map`` keyword of gymnasium-robotics' maze envs
    """
    from gymnasium_robotics.envs.maze.maps import GOAL, RESET

    data_map = gym.spec(MAZES[maze][0]).kwargs["maze_map"]
    # Free cells of the data map may carry reset/goal marks ("c"); only the two fixed cells keep one.
    maze_map: list[list[int | str]] = [[1 if cell == 1 else 0 for cell in row] for row in data_map]
    (reset_row, reset_col), (goal_row, goal_col) = EVAL_CELLS[maze]
    if maze_map[reset_row][reset_col] == 1 or maze_map[goal_row][goal_col] == 1:  # pragma: no cover - constants
        raise ValueError(f"Evaluation cells of {maze} are walls")
    maze_map[reset_row][reset_col] = RESET
    maze_map[goal_row][goal_col] = GOAL
    return maze_map


def make_antmaze_env(maze: str, eval_env: bool = False, max_episode_steps: int | None = None) -> gym.Env:
    """
    The AntMaze env of a recipe's dataset.

    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :param eval_env: the evaluation env (fixed reset and goal cells) instead of the data env
    :param max_episode_steps: time limit; default the registered one (700 for umaze, 1000 otherwise)
    :return: the env, with its spec carrying the recipe's keyword arguments
    """
    if maze not in MAZES:
        raise ValueError(f"Unknown maze {maze!r}, choose one of {sorted(MAZES)}")
    _register_maze_envs()
    env_id, default_length = MAZES[maze]
    kwargs: dict[str, Any] = dict(ENV_KWARGS)
    if eval_env:
        kwargs["maze_map"] = eval_maze_map(maze)
    return gym.make(env_id, max_episode_steps=max_episode_steps or default_length, **kwargs)


class CorrelatedNoisePolicy:
    """
    Temporally correlated Gaussian actions: ``a_t = rho a_{t-1} + sqrt(1 - rho^2) sigma eps_t``, clipped.

    The stationary std of each action is ``sigma`` whatever ``rho``; the correlation makes the ant's legs
    move in strokes of several steps instead of jittering in place.

    :param action_space: Box action space
    :param sigma: stationary std of the actions before clipping
    :param rho: correlation from one action to the next
    :param seed: seed of the noise
    """

    def __init__(self, action_space: gym.spaces.Box, sigma: float, rho: float = ACTION_CORRELATION, seed: int = 0):
        self.low, self.high = action_space.low, action_space.high
        self.dtype = action_space.dtype
        self.sigma, self.rho = float(sigma), float(rho)
        self.rng = np.random.default_rng(seed)
        self.state = np.zeros(action_space.shape)

    def reset(self) -> None:
        """Start a new episode from a fresh draw of the stationary distribution."""
        self.state = self.sigma * self.rng.standard_normal(self.state.shape)

    def __call__(self, obs: object = None) -> np.ndarray:
        """
        Next action (the observation is not used).

        :param obs: observation, ignored
        :return: action inside the action space
        """
        noise = self.rng.standard_normal(self.state.shape)
        self.state = self.rho * self.state + np.sqrt(1.0 - self.rho**2) * self.sigma * noise
        return np.clip(self.state, self.low, self.high).astype(self.dtype)


def _collect_episodes(env: gym.Env, policy: CorrelatedNoisePolicy, n_steps: int, seed: int, progress: bool) -> list:
    """Run episodes (each from its own reset, seeded ``seed + index``) until ``n_steps`` transitions."""
    from tqdm.auto import tqdm

    keys = ("observation", "achieved_goal", "desired_goal")
    episodes: list = []
    steps_done = 0
    with tqdm(total=n_steps, desc="antmaze", disable=not progress, unit="step", mininterval=1.0) as bar:
        while steps_done < n_steps:
            episode_seed = seed + len(episodes)
            obs, _ = env.reset(seed=episode_seed)
            policy.reset()
            ep_obs: dict[str, list[np.ndarray]] = {key: [np.array(obs[key])] for key in keys}
            actions, rewards = [], []
            truncated = False
            while not truncated and steps_done < n_steps:
                action = policy(obs)
                obs, reward, terminated, truncated, _ = env.step(action)
                if terminated:  # pragma: no cover - a continuing AntMaze never terminates
                    raise RuntimeError("AntMaze terminated although continuing_task=True")
                for key in keys:
                    ep_obs[key].append(np.array(obs[key]))
                actions.append(action)
                rewards.append(float(reward))
                steps_done += 1
                bar.update(1)
            # The last episode may be cut by n_steps before the time limit: it is truncated all the same.
            observations = {key: np.stack(value) for key, value in ep_obs.items()}
            episodes.append(
                truncated_episode(len(episodes), observations, np.stack(actions), np.array(rewards), episode_seed)
            )
    return episodes


@recipe
def make_antmaze_dataset(
    maze: str = "umaze",
    n_steps: int = DEFAULT_N_STEPS,
    seed: int = 0,
    dataset_id: str | None = None,
    overwrite: bool = False,
    episode_length: int | None = None,
    action_noise: float = 0.5,
    n_ref_episodes: int = 2,
    progress: bool = False,
) -> minari.MinariDataset:
    """
    Make an AntMaze dataset with the structure of Minari's D4RL/antmaze/<maze>(-diverse)-v1 in Minari's storage.

    Data env: ``AntMaze_UMaze-v5`` / ``AntMaze_Medium_Diverse_GR-v5`` / ``AntMaze_Large_Diverse_GR-v5`` with
    ``continuing_task=True, reset_target=False, reward_type="sparse", include_cfrc_ext_in_observation=False``
    and ``max_episode_steps=episode_length``, all recorded in its spec. Observations: ``observation`` (27,),
    ``achieved_goal`` and ``desired_goal`` (2,), float64; actions (8,) float32. Every episode starts from a
    reset (random start and goal cells of the map), has ``episode_length`` steps and ends by truncation; there
    are no terminations. The evaluation env is the same env on D4RL's fixed reset and goal cells
    (:data:`EVAL_CELLS`) with the registered time limit.

    Reference scores, cheap on purpose: min = mean return of uniform random actions over ``n_ref_episodes``
    episodes of the evaluation env (measured); max = the evaluation time limit, the return of an agent within
    0.45 of the goal on every step (an upper bound, not a measured expert).

    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :param n_steps: total number of transitions (the last episode is a shorter remainder when they do not divide)
    :param seed: seed of the resets (episode ``i`` is reset with ``seed + i``) and of the actions
    :param dataset_id: Minari id; default ``sb3_adt/antmaze-<maze>-v0``
    :param overwrite: replace an existing dataset with this id
    :param episode_length: steps per episode; default the env's time limit (700 umaze, 1000 medium / large)
    :param action_noise: stationary std of the correlated Gaussian actions (clipped to [-1, 1])
    :param n_ref_episodes: episodes averaged by the random reference score
    :param progress: show a progress bar
    :return: the dataset
    """
    if maze not in MAZES:
        raise ValueError(f"Unknown maze {maze!r}, choose one of {sorted(MAZES)}")
    if n_steps < 1:
        raise ValueError("n_steps must be positive")
    data_id, default_length = MAZES[maze]
    episode_length = default_length if episode_length is None else int(episode_length)
    dataset_id = dataset_id or f"sb3_adt/antmaze-{maze}-v0"
    existing = check_can_write(dataset_id, overwrite)
    if existing is not None:
        return existing

    env = make_antmaze_env(maze, max_episode_steps=episode_length)
    policy = CorrelatedNoisePolicy(cast(gym.spaces.Box, env.action_space), sigma=action_noise, seed=seed)
    episodes = _collect_episodes(env, policy, n_steps=n_steps, seed=seed, progress=progress)

    eval_env = make_antmaze_env(maze, eval_env=True)
    ref_min = evaluate_returns(eval_env, None, n_ref_episodes, seed=seed + 1, progress=progress, desc="random ref")
    assert eval_env.spec is not None and eval_env.spec.max_episode_steps is not None  # make_antmaze_env sets them
    ref_max = float(eval_env.spec.max_episode_steps)

    description = (
        f"AntMaze {maze} with D4RL/antmaze conventions ({data_id}, continuing task, fixed goal per episode, "
        f"sparse reward within {GOAL_RADIUS}, 27-dim observation without contact forces): {n_steps} steps in "
        f"episodes of {episode_length} steps, each from its own reset and ended by truncation. Actions: AR(1) "
        f"Gaussian noise (correlation {ACTION_CORRELATION}, std {action_noise}), not a goal-reaching policy. "
        f"Evaluation env: fixed reset cell {EVAL_CELLS[maze][0]} and goal cell {EVAL_CELLS[maze][1]}. Reference "
        f"scores: random actions over {n_ref_episodes} episodes (min); the time limit {ref_max:.0f}, an upper "
        f"bound of the return (max). Seed {seed}."
    )
    dataset = write_dataset(
        dataset_id,
        episodes,
        env=env,
        eval_env=eval_env,
        ref_min_score=float(ref_min.mean()),
        ref_max_score=ref_max,
        algorithm_name="AR(1) correlated Gaussian actions",
        description=description,
        num_episodes_average_score=n_ref_episodes,
        overwrite=overwrite,
    )
    env.close()
    eval_env.close()
    return dataset
