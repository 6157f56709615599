"""
What each setting of the ``cpu-time`` suite's levers costs per gradient step, in CPU seconds (``time.process_time``,
the clock the suite's budget counts), on one thread of this machine: the transformer's step at the cpu suite's
shape (d_model 128, 3 blocks, context 20, batch 64) against the smaller transformer (d_model 64, 2 blocks, context
5), the batch of 256, bf16 autocast, IQL's MLP actor, and the critics (IQL's at batch 256, HIQL's at its 3 x 512 /
batch 1024 against 3 x 256). Steps are called in turn, so that every setting sees the same load; printed as the
median CPU milliseconds per step and the ratio to the reference of its group, with steps per 15 CPU-minutes.

    python speed/bench_cpu_levers.py [--steps 30] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))
if str(Path(__file__).resolve().parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parts import box_spaces, machine_info, pointmaze_spaces, write_random_dataset  # noqa: E402

BUDGET_S = 15 * 60


def cpu_times(fns: dict[str, Callable[[], Any]], steps: int, warmup: int) -> dict[str, np.ndarray]:
    """Per-call CPU seconds of each function, called in turn (one call of each per round) after warm-up rounds."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(steps):
        for name, fn in fns.items():
            start = time.process_time()
            fn()
            times[name].append(time.process_time() - start)
    return {name: np.asarray(t) for name, t in times.items()}


def actor_step(cls: Any, dataset_id: str, **kwargs: Any) -> Callable[[], Any]:
    model = cls(dataset=dataset_id, critic_steps=1, warmup_steps=1, seed=0, **kwargs)
    model.learn(1)
    return model.train_step


def critic_step(cls: Any, dataset_id: str, **kwargs: Any) -> Callable[[], Any]:
    model = cls(dataset=dataset_id, critic_steps=1, seed=0, **kwargs)
    sampler = model._make_transition_sampler()
    return lambda: model._critic_update(sampler)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    from sb3_adt import GADT, IQL, VADT

    os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="levers_minari_")
    write_random_dataset("bench/levers-box-v0", 50_000, *box_spaces(11, 3), seed=0)
    write_random_dataset("bench/levers-maze-v0", 50_000, *pointmaze_spaces(), None, seed=0)
    box, maze = "bench/levers-box-v0", "bench/levers-maze-v0"
    cpu_shape = {"d_model": 128, "n_layers": 3, "n_heads": 1, "dropout": 0.1}
    small = {"d_model": 64, "n_layers": 2, "n_heads": 1, "dropout": 0.1}
    groups: dict[str, dict[str, Callable[[], Any]]] = {
        "actor": {
            "transformer d128/3/ctx20 b64 (cpu suite)": actor_step(VADT, box, batch_size=64, context_len=20,
                                                                   policy_kwargs=cpu_shape),
            "transformer d128/3/ctx20 b64, bf16": actor_step(VADT, box, batch_size=64, context_len=20,
                                                             policy_kwargs=cpu_shape, bf16=True),
            "transformer d64/2/ctx5 b64": actor_step(VADT, box, batch_size=64, context_len=5, policy_kwargs=small),
            "transformer d64/2/ctx5 b64, bf16": actor_step(VADT, box, batch_size=64, context_len=5,
                                                           policy_kwargs=small, bf16=True),
            "transformer d128/3/ctx20 b256": actor_step(VADT, box, batch_size=256, context_len=20,
                                                        policy_kwargs=cpu_shape),
            "transformer d64/2/ctx5 b256": actor_step(VADT, box, batch_size=256, context_len=5, policy_kwargs=small),
            "IQL MLP actor 256x2 b64": actor_step(IQL, box, batch_size=64, policy_kwargs={"net_arch": [256, 256]}),
            "IQL MLP actor 256x2 b256": actor_step(IQL, box, batch_size=256, policy_kwargs={"net_arch": [256, 256]}),
        },
        "critic": {
            "IQL critic 256x2 b256": critic_step(VADT, box, critic_batch_size=256),
            "IQL critic 256x2 b256, bf16": critic_step(VADT, box, critic_batch_size=256, bf16=True),
            "HIQL critic 3x512 b1024 (paper)": critic_step(GADT, maze, critic_batch_size=1024,
                                                           critic_net_arch=[512, 512, 512]),
            "HIQL critic 3x256 b1024 (cpu suite)": critic_step(GADT, maze, critic_batch_size=1024,
                                                               critic_net_arch=[256, 256, 256]),
            "HIQL critic 3x256 b256": critic_step(GADT, maze, critic_batch_size=256, critic_net_arch=[256, 256, 256]),
            "HIQL critic 3x256 b1024, bf16": critic_step(GADT, maze, critic_batch_size=1024,
                                                            critic_net_arch=[256, 256, 256], bf16=True),
        },
    }  # fmt: skip
    rows = []
    for group, fns in groups.items():
        times = cpu_times(fns, args.steps, args.warmup)
        reference = float(np.median(next(iter(times.values()))))
        for name, t in times.items():
            median = float(np.median(t))
            rows.append({"group": group, "setting": name, "cpu_ms": 1e3 * median, "ratio": median / reference,
                         "steps_per_15_cpu_min": int(BUDGET_S / median)})  # fmt: skip
    print(f"{'setting':40s} {'CPU ms/step':>12s} {'x ref':>7s} {'steps / 15 CPU-min':>19s}")
    for row in rows:
        print(f"{row['setting']:40s} {row['cpu_ms']:12.2f} {row['ratio']:7.2f} {row['steps_per_15_cpu_min']:19,d}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"machine": machine_info(th.device("cpu")), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
