"""
How much of the gap between sb3_adt's IQL and d3rlpy's on a `cpu` suite dataset is the actor's budget?

The `cpu` suite trains sb3_adt's IQL actor for the suite's ``steps`` (3k) at ``batch_size`` (64) on a critic
pretrained for ``critic_steps`` (20k) at 256; d3rlpy's IQL trains its critic and actor together for the 20k
critic steps at 256, so its actor sees about 27 times the samples. This reruns sb3_adt's IQL on the same cached
critic (nothing is pretrained again) with the actor budget given here, evaluated as the suite evaluates (same
evaluation seeds and episodes), and prints each seed's final return, its median episode and the normalized score.

    python studies/iql_actor_budget.py --dataset halfcheetah-medium-replay --steps 20000 --batch-size 256

Run it after ``python -m sb3_adt.benchmark --suite cpu`` has trained the dataset's V-ADT or IQL runs (``--out`` and
``--minari-root`` as there), so that their critics are in the cache; ``--train-missing-critic`` pretrains a missing
one with the suite's settings instead (the pretraining is deterministic: on one machine a critic trained again is
the cached one to the bit). Its own logs go to a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
from dataclasses import replace

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="halfcheetah-medium-replay", help="a MuJoCo dataset of the cpu suite")
    parser.add_argument("--steps", type=int, default=20_000, help="actor gradient steps")
    parser.add_argument("--batch-size", type=int, default=256, help="actor minibatch size")
    parser.add_argument(
        "--eval-freq", type=int, default=None, help="actor steps between evaluations (default: only at the end)"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--train-missing-critic",
        action="store_true",
        help="pretrain (and cache) a seed's critic with the suite's settings when the cache lacks it",
    )
    parser.add_argument("--out", default="benchmark_results/cpu", help="the suite's output folder")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())

    from sb3_adt.benchmark.report import normalized_scores
    from sb3_adt.benchmark.suites import SUITES, load_offline_data
    from sb3_adt.benchmark.training import train_and_evaluate

    cpu = SUITES["cpu"]
    # Only the actor's budget changes: the critic's settings, and so its cache key, stay the suite's.
    # The evaluation env's resets run on from one evaluation to the next, so only the suite's own steps and
    # eval_freq (3000, 1000) give its runs' returns to the unit; other budgets differ by their reset states too.
    suite = replace(cpu, steps=args.steps, eval_freq=args.eval_freq or args.steps,
                    common={**cpu.common, "batch_size": args.batch_size})  # fmt: skip
    dataset = suite.datasets[args.dataset]
    data, eval_spec, refs = load_offline_data(dataset)
    critic_dir = str((pathlib.Path(args.out) / "critics").resolve())
    print(f"IQL on {args.dataset}: actor {args.steps} steps at batch {args.batch_size}, cached critics")
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as log_dir:
            result = train_and_evaluate("iql", args.dataset, seed, suite, data, eval_spec, refs, log_dir,
                                        critic_dir=critic_dir)  # fmt: skip
        if result.error is not None:
            raise RuntimeError(result.error)
        if not result.critic_cached and not args.train_missing_critic:
            raise RuntimeError(f"seed {seed} had no cached critic and trained one: not the suite's critic")
        returns = np.array(result.final_returns)
        normalized = normalized_scores(dataset.dataset_id, returns.mean())
        score = "" if normalized is None else f", normalized {float(normalized):.1f}"
        print(f"seed {seed}: final return {returns.mean():.0f}, median {np.median(returns):.0f}{score} "
              f"({result.wall_time_s:.0f} s)", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
