"""
Why segments drawn by their AWR weight mass (``segment_sampling="weighted"``) lost to uniform draws on the stitch
task at 15 CPU-minutes, although both have the same expected loss: what each draw does to a batch, and which
rows get the gradient once every step is clipped to the same length.

The model is the ``cpu-time`` suite's V-ADT on the row, with the suite's cached critic (run the suite first, or the
critic is pretrained here for its 225 CPU-seconds). For each draw it reports, over ``--batches`` batches:

- ``batch_ess``: the effective sample share of a batch's loss weights, ``(sum w)^2 / (n sum w^2) / n``, over its
  real steps;
- ``distinct_rows``: the share of a batch's real steps that are distinct dataset rows;
- ``clipped``: the share of batches whose gradient norm (of the fresh transformer) is above ``max_grad_norm``;
- ``step_share``: what each dataset row gets of the update once the step is clipped. A clipped step has a fixed
  length, so a row's share of it is its weight over the batch's weight sum; summed over the batches and divided by
  their number, the shares of all rows add to one. Reported: their effective sample share over the rows, the
  share of rows that get less than a tenth of an even share, and the share that the top 1% of rows get.

    OMP_NUM_THREADS=1 python studies/weighted_draw_shares.py --minari-root /tmp/minari \\
        --critics benchmark_results/cpu-time/critics --out benchmark_results/cpu-time/weighted_draw_shares.json
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor

from sb3_adt.benchmark.budget import CPUClock
from sb3_adt.benchmark.critic_cache import pretrain_or_load_critic
from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, import_object, load_offline_data
from sb3_adt.benchmark.training import run_kwargs, source_commit
from sb3_adt.common.samplers import SegmentSampler
from sb3_adt.common.training_loop import actor_loss


def draw_statistics(model: Any, sampler: SegmentSampler, n_batches: int, n_grad: int) -> dict[str, Any]:
    n_rows = len(sampler.weights)
    shares = np.zeros(n_rows)
    ess, distinct, clipped = [], [], []
    for i in range(n_batches):
        batch = sampler.sample(model.batch_size)
        w = batch.weights[batch.masks > 0].double().numpy()
        rows = np.asarray(batch.indices)[batch.masks.numpy() > 0]
        ess.append(w.sum() ** 2 / (len(w) * (w**2).sum()))
        distinct.append(len(np.unique(rows)) / len(rows))
        np.add.at(shares, rows, w / w.sum())
        if i < n_grad:
            model.policy.transformer.zero_grad(set_to_none=True)
            actor_loss(model.policy.transformer, batch, "cpu", False, model.self_normalize_weights).backward()
            norm = th.nn.utils.clip_grad_norm_(model.policy.transformer.parameters(), float("inf"))
            clipped.append(float(norm) > model.max_grad_norm)
    shares /= n_batches
    top = np.sort(shares)[::-1][: max(1, n_rows // 100)].sum()
    return {
        "batch_ess": float(np.mean(ess)),
        "distinct_rows": float(np.mean(distinct)),
        "clipped": float(np.mean(clipped)),
        "step_share": {
            "ess": float(shares.sum() ** 2 / (n_rows * (shares**2).sum())),
            "starved": float(np.mean(shares < 0.1 / n_rows)),
            "top1pct": float(top),
        },
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="stitch", help="a dataset of the cpu-time suite")
    parser.add_argument("--minari-root", required=True, help="Minari storage of the suite's datasets")
    parser.add_argument("--critics", default="benchmark_results/cpu-time/critics", help="the suite's critic cache")
    parser.add_argument("--batches", type=int, default=2000)
    parser.add_argument("--grad-batches", type=int, default=50, help="batches whose gradient norm is measured")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="where to write the statistics (JSON)")
    args = parser.parse_args(argv)
    os.environ["MINARI_DATASETS_PATH"] = args.minari_root
    th.set_num_threads(1)

    suite = SUITES["cpu-time"]
    spec = suite.datasets[args.dataset]
    data, eval_spec, _ = load_offline_data(spec)
    kwargs = run_kwargs(suite, "vadt", spec, args.seed, data)
    model = import_object(ALGORITHMS["vadt"].path)(dataset=data, env=Monitor(gym.make(eval_spec)), **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))
    clock = CPUClock(suite.cpu_minutes * 60.0, suite.eval_fractions)
    pretrain_or_load_critic(model, args.critics, spec.dataset_id, args.seed, clock,
                            suite.critic_share * clock.budget_s)  # fmt: skip
    results: dict[str, Any] = {"dataset": args.dataset, "seed": args.seed, "batch_size": model.batch_size,
                               "max_grad_norm": model.max_grad_norm, "anchor": model.segment_anchor,
                               **source_commit()}  # fmt: skip
    for draw in ("uniform", "weighted"):
        model.segment_sampling = draw
        th.manual_seed(args.seed)
        results[draw] = draw_statistics(model, model._make_segment_sampler(), args.batches, args.grad_batches)
        print(draw, json.dumps(results[draw]))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
