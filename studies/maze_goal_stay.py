"""
Does a policy stay at the maze goal once it gets there? Read from the `cpu` suite's saved PointMaze runs.

The suite's maze evaluation is a continuing task with a fixed goal and a sparse reward, so an episode's return is
the number of its steps within the goal radius: a policy that reaches the goal and moves on scores little. This
prints:

- for the dataset, the share of its observations that lie within the goal radius of their own ``desired_goal``.
  The data env draws a new goal each time one is reached, so a policy conditioned on the recorded goal is shown
  how to get to a goal, never what to do once there;
- for each saved run, from deterministic episodes from the suite's evaluation seed: the return, the step of the
  first arrival, the share of the steps after it spent at the goal, the speed at arrival and the number of exits.

    python studies/maze_goal_stay.py --dataset pointmaze-large --algos vadt iql dt gadt hiql

Run it after ``python -m sb3_adt.benchmark --suite cpu`` has trained the runs (``--out`` and ``--minari-root`` as
there).
"""

from __future__ import annotations

import argparse
import os
import pathlib
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th


def arrivals(positions: np.ndarray, goal: np.ndarray, velocities: np.ndarray, radius: float) -> dict[str, float]:
    """First arrival, share of the later steps at the goal, speed at arrival and exits of one episode."""
    inside = np.linalg.norm(positions - goal, axis=1) < radius
    if not inside.any():
        return {"first": -1, "share_after": float("nan"), "speed": float("nan"), "exits": 0}
    first = int(np.argmax(inside))
    exits = int((inside[:-1] & ~inside[1:]).sum())
    return {"first": first, "share_after": float(inside[first:].mean()),
            "speed": float(np.linalg.norm(velocities[first])), "exits": exits}  # fmt: skip


def rollout(model: Any, env: gym.Env, n_episodes: int, radius: float) -> tuple[list[float], list[dict[str, float]]]:
    """Deterministic episodes of ``model`` by sb3_adt's evaluate_policy: their returns and their arrivals."""
    from sb3_adt.common.evaluation import evaluate_policy

    steps: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    episodes: list[dict[str, float]] = []

    def record(local: dict[str, Any], _: dict[str, Any]) -> None:
        # At an episode's end the vectorized env has already reset: its last observation is in the info.
        obs = (
            local["info"]["terminal_observation"]
            if local["done"]
            else {k: v[0] for k, v in local["observations"].items()}
        )
        steps.append((obs["achieved_goal"], obs["desired_goal"], obs["observation"][2:4]))
        if local["done"]:
            positions, goals, velocities = (np.array(part) for part in zip(*steps, strict=True))
            episodes.append(arrivals(positions, goals[0], velocities, radius))
            steps.clear()

    returns, _ = evaluate_policy(model, env, n_eval_episodes=n_episodes, callback=record, return_episode_rewards=True,
                                 warn=False)  # fmt: skip
    return [float(r) for r in returns], episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="pointmaze-large", help="a PointMaze dataset of the cpu suite")
    parser.add_argument("--algos", nargs="+", default=["vadt", "iql", "dt", "gadt", "hiql"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--episodes", type=int, default=10, help="deterministic evaluation episodes per run")
    parser.add_argument("--out", default="benchmark_results/cpu", help="the suite's output folder")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())
    th.set_num_threads(1)

    from stable_baselines3.common.monitor import Monitor

    from sb3_adt import DT, GADT, HIQL, IQL, VADT
    from sb3_adt.benchmark.suites import SUITES, ensure_dataset
    from sb3_adt.datasets.pointmaze import GOAL_RADIUS

    classes: dict[str, Any] = {"vadt": VADT, "iql": IQL, "dt": DT, "gadt": GADT, "hiql": HIQL}
    dataset = ensure_dataset(SUITES["cpu"].datasets[args.dataset])
    reached = [
        np.linalg.norm(ep.observations["achieved_goal"][:-1] - ep.observations["desired_goal"][:-1], axis=1)
        for ep in dataset.iterate_episodes()
    ]
    distances = np.concatenate(reached)
    print(f"{args.dataset}: {len(distances)} observations; within {GOAL_RADIUS} of their desired goal: "
          f"{int((distances < GOAL_RADIUS).sum())}; within 1.0: {(distances < 1.0).mean():.3f}")  # fmt: skip
    recovered = dataset.recover_environment(eval_env=True)
    eval_spec = recovered.spec
    recovered.close()
    for algo in args.algos:
        for seed in args.seeds:
            path = pathlib.Path(args.out) / "runs" / algo / args.dataset / f"seed_{seed}" / "model.zip"
            if not path.exists():
                print(f"{algo} seed {seed}: no model at {path}")
                continue
            model = classes[algo].load(path, device="cpu")
            env = Monitor(gym.make(eval_spec))
            env.reset(seed=10_000 + seed)
            returns, episodes = rollout(model, env, args.episodes, GOAL_RADIUS)
            env.close()
            arrived = [e for e in episodes if e["first"] >= 0]
            share = [e["share_after"] for e in arrived]
            print(f"{algo} seed {seed}: returns {[int(r) for r in returns]}; arrived in {len(arrived)} of "
                  f"{len(episodes)}; share of the steps after arrival at the goal: median "
                  f"{np.median(share) if share else float('nan'):.2f} (min {min(share, default=float('nan')):.2f}, "
                  f"max {max(share, default=float('nan')):.2f}); speed at arrival "
                  f"{np.mean([e['speed'] for e in arrived]) if arrived else float('nan'):.1f}; exits "
                  f"{sum(int(e['exits']) for e in arrived)}")  # fmt: skip


if __name__ == "__main__":
    main()
