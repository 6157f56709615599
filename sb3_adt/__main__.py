"""
The main job on its embedded default: make a small Pendulum-v1 dataset locally (Minari storage), train V-ADT
CPU-sized (a few minutes on 2 cores), evaluate it with SB3's ``evaluate_policy``, print the score and save the zip.

    python -m sb3_adt [--critic-steps N] [--steps N] [--out DIR]
    python -m sb3_adt info MODEL.zip [--json]     # a saved model's seed, dataset, counters and package versions
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import cast

import minari
import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import VADT
from sb3_adt.datasets.pendulum import DEFAULT_ID, make_pendulum_dataset


def info(argv: list[str]) -> None:
    """``python -m sb3_adt info MODEL.zip``: print the metadata of a saved model without loading it."""
    from sb3_adt.common.save_util import format_model_info, model_info

    parser = argparse.ArgumentParser(prog="python -m sb3_adt info", description=info.__doc__)
    parser.add_argument("path", help="a model zip written by model.save")
    parser.add_argument("--json", action="store_true", help="print the metadata as JSON")
    args = parser.parse_args(argv)
    try:
        metadata = model_info(args.path)
    except (OSError, ValueError) as error:
        parser.exit(1, f"error: {error}\n")
    print(json.dumps(metadata, indent=2) if args.json else format_model_info(metadata))


def main(argv: list[str] | None = None) -> float | None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["info"]:
        info(argv[1:])
        return None
    parser = argparse.ArgumentParser(
        prog="python -m sb3_adt",
        description=__doc__.split("\n\n")[0],
        epilog="python -m sb3_adt info MODEL.zip shows a saved model's metadata.",
    )
    parser.add_argument("--dataset", default=DEFAULT_ID, help="Minari dataset id (made locally if it is the default)")
    parser.add_argument("--critic-steps", type=int, default=10_000, help="IQL critic pretraining steps")
    parser.add_argument("--steps", type=int, default=6_000, help="transformer gradient steps")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (one is steadier on a busy machine)")
    parser.add_argument("--out", default="runs", help="folder of the saved model (a new subfolder per run)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    start = time.time()

    if args.dataset == DEFAULT_ID and DEFAULT_ID not in minari.list_local_datasets():
        print(f"Creating the local Minari dataset {DEFAULT_ID} (100 Pendulum-v1 episodes of mixed quality)...")
        make_pendulum_dataset(DEFAULT_ID, n_episodes=100, seed=args.seed)
    dataset = minari.load_dataset(args.dataset)

    model = VADT(
        "TransformerPolicy", dataset=dataset, context_len=10, batch_size=64, learning_rate=3e-4, warmup_steps=500,
        beta=3.0, critic_steps=args.critic_steps, reward_scale=0.1, policy_kwargs=dict(d_model=64, n_layers=2),
        verbose=0, seed=args.seed,
    )  # fmt: skip
    model.learn(args.steps, progress_bar=True)
    train_time = time.time() - start

    env = make_vec_env(lambda: dataset.recover_environment(eval_env=True), n_envs=4, seed=args.seed + 1000)
    # Without return_episode_rewards, SB3's evaluate_policy returns the mean and std.
    mean, std = cast(tuple[float, float], evaluate_policy(model, env, n_eval_episodes=args.episodes))
    out = Path(args.out) / time.strftime("vadt-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=False)
    model.save(out / "vadt.zip")

    returns = np.array([ep.rewards.sum() for ep in dataset.iterate_episodes()])
    print(f"dataset {dataset.id}: {dataset.total_episodes} episodes, "
          f"return {returns.mean():.1f} +- {returns.std():.1f}")  # fmt: skip
    print(f"V-ADT score: {mean:.1f} +- {std:.1f} over {args.episodes} episodes", end="")
    try:
        print(f" (normalized {float(minari.get_normalized_score(dataset, np.array([mean]))[0]) * 100:.1f})")
    except ValueError:
        print()
    print(f"trained in {train_time:.0f} s; total {time.time() - start:.0f} s; model saved to {out / 'vadt.zip'}")
    return mean


if __name__ == "__main__":
    main()
