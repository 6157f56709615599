"""
Do the AWR weights pick the expert half of a medium-expert dataset? Read from the `cpu` suite's saved runs.

The medium-expert recipes hold the medium policy's episodes first and the expert's after them, both from the same
reset states. For each saved V-ADT (or IQL) run of the suite, this prints, from the critic inside its model:

- the expert half's share of the AWR weights ``min(exp(beta * (Q - V)), clip)``, over all rows and over each
  episode's first steps (where both policies start from the same states), beside its share of those rows;
- at t = 0, where the prompt V(s) and the history cannot tell the halves apart, the weighted mean of the dataset's
  first actions and the model's own first action in the evaluation env, each as a position on the line from the
  medium half's mean first action (0) to the expert half's (1). An actor that picks one half sits near 0 or 1; one
  that regresses onto the weighted mean of both sits between them;
- one deterministic evaluation episode (the suite's evaluation seed): its return and length;
- with ``--clock-offsets``, the same episode again for each offset, with the transformer's episode clock (its
  timestep embedding's input) started at that offset instead of 0: how much one input that no other part of the
  evaluation varies decides whether the walker falls (IQL has no clock, so it is left out there).

    python studies/medium_expert_blend.py --dataset walker2d-medium-expert --algos vadt iql
    python studies/medium_expert_blend.py --dataset walker2d-medium-expert --algos vadt --clock-offsets 0 1 2 5 10

Run it after ``python -m sb3_adt.benchmark --suite cpu`` has trained the runs (``--out`` and ``--minari-root`` as
there); the behavior policies are needed only if the dataset must be made again.
"""

from __future__ import annotations

import argparse
import os
import pathlib
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th


def expert_share(weights: np.ndarray, expert: np.ndarray, rows: np.ndarray) -> str:
    """The expert half's share of the weight on ``rows``, and (in brackets) its share of the rows."""
    return f"{weights[rows & expert].sum() / weights[rows].sum():.2f} ({(rows & expert).sum() / rows.sum():.2f})"


def on_line(action: np.ndarray, medium: np.ndarray, expert: np.ndarray) -> float:
    """Where ``action`` projects on the line from ``medium`` (0) to ``expert`` (1)."""
    line = expert - medium
    return float(np.dot(action - medium, line) / np.dot(line, line))


def episode(model: Any, env: gym.Env, seed: int, clock: int = 0) -> tuple[float, int, np.ndarray]:
    """One deterministic episode from the reset of ``seed``: its return, its length and the first action."""
    from sb3_adt.common.context import TransformerContext

    policy = model.policy
    obs, _ = env.reset(seed=seed)
    state, start = None, np.array([True])
    if clock:
        # An empty context whose episode clock starts at ``clock``: what predict makes at an episode start, shifted.
        width = policy.high_level.prompt_dim + policy.state_dim + policy.action_dim
        window = th.zeros(1, policy.context_len, width)
        timesteps = th.zeros(1, policy.context_len, dtype=th.long)
        state = TransformerContext(policy.context_owner, window, timesteps, np.array([0]), np.array([clock]))
        start = None
    episode_return, length, done, first = 0.0, 0, False, None
    while not done:
        action, state = model.predict(obs[None], state, episode_start=start)
        start = None if clock else np.array([False])
        first = action[0] if first is None else first
        obs, reward, terminated, truncated, _ = env.step(action[0])
        episode_return, length, done = episode_return + float(reward), length + 1, terminated or truncated
    return episode_return, length, first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="walker2d-medium-expert", help="a medium-expert dataset of the cpu suite")
    parser.add_argument("--algos", nargs="+", default=["vadt", "iql"], choices=["vadt", "iql"])
    parser.add_argument("--out", default="benchmark_results/cpu", help="the suite's output folder")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    parser.add_argument("--clock-offsets", nargs="*", type=int, default=[], help="episode clock offsets to try")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())
    th.set_num_threads(1)

    from sb3_adt.benchmark.suites import SUITES, load_offline_data
    from sb3_adt.common.losses import awr_weights
    from sb3_adt.common.relabel import CHUNK_ROWS, dataset_tensors
    from sb3_adt.iql import IQL
    from sb3_adt.vadt import VADT

    data, eval_spec, _ = load_offline_data(SUITES["cpu"].datasets[args.dataset])
    half = data.n_episodes // 2
    expert = data.step_episode >= half
    first = data.episode_starts
    returns = np.add.reduceat(data.rewards, data.episode_starts)
    print(f"{args.dataset}: {data.n_episodes} episodes; mean return medium {returns[:half].mean():.0f}, expert "
          f"{returns[half:].mean():.0f}; expert half's share of the rows {expert.mean():.3f}")  # fmt: skip
    env = gym.make(eval_spec)
    for algo in args.algos:
        cls = IQL if algo == "iql" else VADT
        for seed in range(SUITES["cpu"].seeds):
            path = pathlib.Path(args.out) / "runs" / algo / args.dataset / f"seed_{seed}" / "model.zip"
            if not path.exists():
                print(f"{algo} seed {seed}: no model at {path}")
                continue
            model = cls.load(path, dataset=data, device="cpu")
            policy = model.policy
            states, _, actions = dataset_tensors(data, policy, model.device)
            with th.no_grad():
                adv = th.cat([policy.critic.advantage(states[i:i + CHUNK_ROWS], actions[i:i + CHUNK_ROWS])
                              for i in range(0, len(states), CHUNK_ROWS)]).numpy()  # fmt: skip
            weights = awr_weights(adv, model.beta, model.weight_clip).numpy()

            t = data.timesteps
            first_actions = actions[first].numpy()
            medium_mean, expert_mean = first_actions[:half].mean(0), first_actions[half:].mean(0)
            means = (medium_mean, expert_mean)

            w0 = weights[first]
            weighted_first = (w0[:, None] * first_actions).sum(0) / w0.sum()
            episode_return, length, first_action = episode(model, env, 10_000 + seed)
            model_first = np.clip(policy.scale_action(first_action), -1.0, 1.0)
            shares = ", ".join(f"{name} {expert_share(weights, expert, rows)}" for name, rows in (
                ("all", t >= 0), ("t < 10", t < 10), ("t < 50", t < 50), ("t = 0", t == 0)))  # fmt: skip
            print(f"{algo} seed {seed}: expert half's share of the weight (of the rows): {shares}; first action on "
                  f"the medium (0) - expert (1) line: weighted mean {on_line(weighted_first, *means):+.2f}, "
                  f"the model's {on_line(model_first, *means):+.2f} "
                  f"({np.linalg.norm(model_first - weighted_first):.2f} from the weighted mean; the halves' means are "
                  f"{np.linalg.norm(expert_mean - medium_mean):.2f} apart); one evaluation episode: return "
                  f"{episode_return:.0f} in {length} steps")  # fmt: skip
            if args.clock_offsets and algo != "iql":
                runs = [(clock, *episode(model, env, 10_000 + seed, clock)[:2]) for clock in args.clock_offsets]
                print(f"{algo} seed {seed}, the episode with the clock started at an offset: "
                      + "; ".join(f"+{clock}: return {ret:.0f} in {n} steps" for clock, ret, n in runs))  # fmt: skip


if __name__ == "__main__":
    main()
