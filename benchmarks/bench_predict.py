"""
Speed of ``predict`` with a full context at the paper's actor shape (d 128, 3 layers, 1 head, context 20) on a
Hopper-like task (11-dim state, 3-dim action): median milliseconds per call for 1 and 16 envs.

The reference, timed in the same process and interleaved with it, is the training forward of the transformer on
the same full window (the whole K-step window through every block, one position read), which is what ``predict``
computed before its inference path; the ratio holds on a noisy shared machine.

    python benchmarks/bench_predict.py [--calls 2000] [--threads 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_adt.vadt.policies import VADTPolicy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=2000, help="timed calls per figure")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(0)
    policy = VADTPolicy(
        spaces.Box(-np.inf, np.inf, (11,), np.float32), spaces.Box(-1.0, 1.0, (3,), np.float32), lambda _: 1e-4,
        d_model=128, n_layers=3, n_heads=1, context_len=20,
    ).to(args.device)  # fmt: skip
    rng = np.random.default_rng(0)
    for n_envs in (1, 16):
        obs = rng.normal(size=(n_envs, 11)).astype(np.float32)
        starts = np.zeros(n_envs, dtype=bool)
        state = None
        for _ in range(policy.context_len + 5):  # a full window
            _, state = policy.predict(obs, state, episode_start=starts)
        p, s = policy.high_level.prompt_dim, policy.state_dim
        window, timesteps = state.window, state.window_timesteps
        inputs = (window[..., :p], window[..., p : p + s], window[..., p + s :], timesteps)

        def reference(inputs: tuple[th.Tensor, ...] = inputs) -> None:
            with th.no_grad():
                policy.transformer(*inputs)[:, -1].cpu()

        times: dict[str, list[float]] = {"predict": [], "reference": []}
        for _ in range(max(1, args.calls // 50)):  # interleaved blocks, so that both see the same machine load
            for _ in range(50):
                start = time.perf_counter()
                _, state = policy.predict(obs, state, episode_start=starts)
                times["predict"].append(time.perf_counter() - start)
            for _ in range(50):
                start = time.perf_counter()
                reference()
                times["reference"].append(time.perf_counter() - start)
        ours, theirs = (1e3 * float(np.median(times[key])) for key in ("predict", "reference"))
        print(f"{n_envs:2d} envs: predict {ours:.3f} ms | full-window training forward alone {theirs:.3f} ms "
              f"| ratio {theirs / ours:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
