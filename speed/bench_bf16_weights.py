"""
Whether the bf16 actor step gains from a bf16 copy of the weights instead of autocast's per-op casts.

Three versions of the transformer's gradient step (forward, weighted squared error, backward, gradient clipping,
AdamW) at the paper's shape (d 128, 3 layers, 1 head, context 20, 11-dim state, 3-dim action) on random segments:

- ``fp32``: the fp32 step;
- ``autocast``: the forward under bfloat16 autocast, as ``bf16=True`` trains today;
- ``bf16 weights``: the forward through ``torch.func.functional_call`` on a bf16 copy of the weights, with the
  inputs cast once; the gradients of the copy are cast to the fp32 master weights' ``.grad``, AdamW updates the
  master weights, and the copy is refreshed from them after each step. Nothing is cast inside the forward.

Timed in one process, interleaved in blocks, one thread by default; the ratios are against ``autocast``.

    python speed/bench_bf16_weights.py [--batch-size 256] [--threads 1] [--rounds 15]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch as th
from torch.func import functional_call

from sb3_adt.common.losses import weighted_regression
from sb3_adt.common.transformer import CausalTransformer

STATE_DIM, ACTION_DIM = 11, 3


def steps(batch_size: int, context_len: int) -> dict[str, Callable[[], None]]:
    """The three step functions, sharing one model and optimizer (each step changes the weights a little)."""
    model = CausalTransformer(STATE_DIM, 1, ACTION_DIM, d_model=128, n_layers=3, n_heads=1, context_len=context_len)
    optimizer = th.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    shape = (batch_size, context_len)
    prompts, states = th.randn(*shape, 1), th.randn(*shape, STATE_DIM)
    actions = th.rand(*shape, ACTION_DIM) * 2 - 1
    timesteps, weights, masks = th.randint(0, 1000, shape), th.rand(shape) * 10, th.ones(shape)
    names, master = zip(*model.named_parameters(), strict=True)
    copy = [p.detach().to(th.bfloat16).requires_grad_() for p in master]

    def update() -> None:
        th.nn.utils.clip_grad_norm_(master, 0.25, foreach=True)
        optimizer.step()

    def fp32() -> None:
        optimizer.zero_grad(set_to_none=True)
        weighted_regression(model(prompts, states, actions, timesteps), actions, weights, masks).backward()
        update()

    def autocast() -> None:
        with th.autocast("cpu", dtype=th.bfloat16):
            pred = model(prompts, states, actions, timesteps)
        optimizer.zero_grad(set_to_none=True)
        weighted_regression(pred.float(), actions, weights, masks).backward()
        update()

    def bf16_weights() -> None:
        inputs = (prompts.bfloat16(), states.bfloat16(), actions.bfloat16(), timesteps)
        pred = functional_call(model, dict(zip(names, copy, strict=True)), inputs)
        for p in copy:
            p.grad = None
        weighted_regression(pred.float(), actions, weights, masks).backward()
        for p, c in zip(master, copy, strict=True):
            p.grad = c.grad.float() if c.grad is not None else None
        update()
        with th.no_grad():
            th._foreach_copy_(copy, list(master))

    return {"fp32": fp32, "autocast": autocast, "bf16 weights": bf16_weights}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch-size", type=int, default=256, help="segments per step (paper: 256)")
    parser.add_argument("--context-len", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=15, help="interleaved rounds of 3 steps per version")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(0)
    fns = steps(args.batch_size, args.context_len)
    for fn in fns.values():
        for _ in range(3):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(args.rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            for _ in range(3):
                fn()
            times[name].append((time.perf_counter() - start) / 3)
    reference = float(np.median(times["autocast"]))
    print(f"batch {args.batch_size}, context {args.context_len}, {args.threads} thread(s)")
    for name, values in times.items():
        ms = 1e3 * float(np.median(values))
        print(f"{name:13s} | {ms:7.1f} ms per step | {reference * 1e3 / ms:5.2f}x autocast's speed")


if __name__ == "__main__":
    main()
