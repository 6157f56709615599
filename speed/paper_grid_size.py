"""
The size of the ``paper`` suite's grid: its runs and critics, and per step of each algorithm at the paper's settings
(batch 256, the paper's architecture) the wall time on this CPU, the aten operations and the FLOPs. From these it
prints the grid in CPU core-hours (measured step times times the steps) and an *estimate* of its GPU-hours from two
stated assumptions, since no GPU was timed: a step on a GPU takes at least ``--us-per-op`` microseconds per aten
operation (eager PyTorch's per-operation cost there: these steps are small enough to be bound by it) and at least
its FLOPs at ``--gpu-tflops`` TFLOP/s. The figures are on the cluster page of the guide (docs/guide/cluster.rst).

    python speed/paper_grid_size.py [--steps 4] [--threads 1] [--us-per-op 10] [--gpu-tflops 50]

The step times use small local datasets (Pendulum for the MuJoCo rows, a PointMaze UMaze for the goal rows, made
under a temporary MINARI_DATASETS_PATH): a step's cost is set by the batch and the networks, not by the data's size.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import Counter
from typing import Any

import torch as th
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode


class OpCounter(TorchDispatchMode):
    """Counts the aten operations dispatched (forward, backward and optimizer: what a GPU launches kernels for)."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        self.count += 1
        return func(*args, **(kwargs or {}))


def per_step(step: Any, n: int) -> tuple[float, float, float]:
    """Median seconds, aten operations and FLOPs of one call of ``step(k)`` (k steps), from ``k = 1`` and ``k = n``."""
    step(1)  # warm-up
    times = []
    for _ in range(3):
        start = time.perf_counter()
        step(n)
        times.append((time.perf_counter() - start) / n)
    counts = []
    for k in (1, 1 + n):
        ops, flops = OpCounter(), FlopCounterMode(display=False)
        with ops, flops:
            step(k)
        counts.append((ops.count, flops.get_total_flops()))
    # The difference leaves out what every call does once (its setup), whatever its number of steps.
    return sorted(times)[1], (counts[1][0] - counts[0][0]) / n, (counts[1][1] - counts[0][1]) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=4, help="steps per timed call (3 calls, the median is kept)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--us-per-op", type=float, default=10.0, help="assumed GPU microseconds per aten operation")
    parser.add_argument("--gpu-tflops", type=float, default=50.0, help="assumed TFLOP/s a GPU reaches on these steps")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="paper-grid-")

    from sb3_adt.benchmark.suites import ALGORITHMS, GOAL_ALGORITHMS, SUITES, algorithm_applies, import_object
    from sb3_adt.benchmark.training import build_kwargs
    from sb3_adt.common.datasets import OfflineData
    from sb3_adt.datasets import make_pointmaze_dataset
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    suite = SUITES["paper"]
    data = {
        False: OfflineData.from_minari(make_pendulum_dataset("grid/pendulum-v0", n_episodes=20, seed=0)),
        True: OfflineData.from_minari(make_pointmaze_dataset("umaze", n_steps=6000, episode_length=150)),
    }
    rows = {False: suite.datasets["hopper-medium"], True: suite.datasets["pointmaze-umaze"]}
    runs: Counter[str] = Counter()
    for spec in suite.datasets.values():
        for algorithm in suite.algorithms:
            if algorithm_applies(algorithm, spec):
                runs[algorithm] += suite.seeds
    goal_rows = sum(spec.goal for spec in suite.datasets.values())
    # One IQL critic per (dataset, seed) under V-ADT, its ablations and IQL; one HIQL critic per (goal dataset, seed)
    # under G-ADT and HIQL (the runner's critic cache).
    critics = {"vadt": len(suite.datasets) * suite.seeds, "gadt": goal_rows * suite.seeds}

    n_runs, n_critics = sum(runs.values()), sum(critics.values())
    print(f"torch {th.__version__}, {args.threads} thread(s); {n_runs} runs, {n_critics} critics of "
          f"{suite.critic_steps} steps, {suite.steps} actor steps per run")  # fmt: skip
    print("| part | runs or critics | CPU ms/step | aten ops/step | GFLOP/step | GPU ms/step (estimate) |")
    print("|---|---|---|---|---|---|")
    cpu_h = gpu_h = 0.0
    for algorithm in suite.algorithms:
        goal = algorithm in GOAL_ALGORITHMS
        kwargs = build_kwargs(suite, algorithm, rows[goal], 0)
        if "critic_steps" in kwargs:
            kwargs["critic_steps"] = args.steps
        model = import_object(ALGORITHMS[algorithm].path)(dataset=data[goal], **kwargs)
        parts = []
        if algorithm in critics:

            def critic(k: int, model: Any = model) -> None:
                model.critic_steps = k
                model.critic_pretrained = False
                model._critic_num_timesteps = 0
                model.pretrain_critic()

            parts.append((f"{algorithm} critic", critics[algorithm], suite.critic_steps, per_step(critic, args.steps)))
        model.pretrain_critic()

        def actor(k: int, model: Any = model) -> None:
            model.learn(k, reset_num_timesteps=False)

        parts.append((f"{algorithm} actor", runs[algorithm], suite.steps, per_step(actor, args.steps)))
        for name, count, steps, (seconds, ops, flops) in parts:
            gpu_s = max(ops * args.us_per_op * 1e-6, flops / (args.gpu_tflops * 1e12))
            cpu_h += count * steps * seconds / 3600
            gpu_h += count * steps * gpu_s / 3600
            print(f"| {name} | {count} | {1e3 * seconds:.1f} | {ops:.0f} | {flops / 1e9:.2f} | {1e3 * gpu_s:.2f} |",
                  flush=True)  # fmt: skip
    print(f"\nTraining alone (no evaluations): {cpu_h:,.0f} CPU core-hours at {args.threads} thread(s) per run, "
          f"measured step times; estimated {gpu_h:,.0f} GPU-hours at {args.us_per_op:g} us per operation and "
          f"{args.gpu_tflops:g} TFLOP/s (assumptions, not measurements).")  # fmt: skip


if __name__ == "__main__":
    main()
