"""
Speed of ``predict`` with a full context at the paper's actor shape (d 128, 3 layers, 1 head, context 20) on a
Hopper-like task (11-dim state, 3-dim action): median milliseconds per call for 1 and 16 envs, of

- sb3_adt's torch ``predict`` (the reference of the ratios), whose full-window steps run as a traced graph, and the
  same with ``traced_predict=False`` (every step eager, as before the traced graph),
- the same policy exported with ``export_onnx`` and run by onnxruntime (:class:`sb3_adt.onnx.OnnxPolicy`),
- d3rlpy's DecisionTransformer at the same shape through ``StatefulTransformerWrapper.predict``, its inference
  path, which serves one env: 16 envs are 16 wrappers called in turn (when d3rlpy is installed),
- the full-window training forward of the transformer alone (what ``predict`` computed before its inference path).

All are timed in the same process, interleaved in blocks of 50 calls, so that the ratios hold on a noisy machine.
Before timing, the ONNX actions are checked against torch's on the same calls.

    python speed/bench_predict.py [--calls 2000] [--threads 1]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_adt.vadt.policies import VADTPolicy

STATE_DIM, ACTION_DIM = 11, 3


def _stateful(predict: Callable[..., Any], obs: np.ndarray, n_calls: int) -> Callable[[], None]:
    """A call of ``predict`` that carries its state, after ``n_calls`` calls that fill the window."""
    starts = np.zeros(len(obs), dtype=bool)
    holder: dict[str, Any] = {"state": None}
    for _ in range(n_calls):
        _, holder["state"] = predict(obs, holder["state"], episode_start=starts)

    def call() -> None:
        _, holder["state"] = predict(obs, holder["state"], episode_start=starts)

    return call


def d3rlpy_calls(n_envs: int, obs: np.ndarray, context_len: int) -> Callable[[], None] | None:
    """d3rlpy's DT at the same shape, ``n_envs`` stateful wrappers, each window full; None without d3rlpy."""
    try:
        import structlog

        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
        import d3rlpy
    except ImportError:
        return None
    rng = np.random.default_rng(0)
    n = 2000
    terminals = np.zeros(n)
    terminals[999::1000] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(
        rng.normal(size=(n, STATE_DIM)).astype(np.float32), rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32),
        rng.normal(size=n).astype(np.float32), terminals,
    )  # fmt: skip
    algo = d3rlpy.algos.DecisionTransformerConfig(
        context_size=context_len, num_heads=1, num_layers=3, max_timestep=1000, activation_type="gelu",
        encoder_factory=d3rlpy.models.VectorEncoderFactory([128], exclude_last_activation=True),
    ).create(device="cpu:0")  # fmt: skip
    algo.build_with_dataset(dataset)
    wrappers = [algo.as_stateful_wrapper(target_return=1000.0) for _ in range(n_envs)]
    for _ in range(context_len + 5):
        for i, wrapper in enumerate(wrappers):
            wrapper.predict(obs[i], 0.0)

    def call() -> None:
        for i, wrapper in enumerate(wrappers):
            wrapper.predict(obs[i], 0.0)

    return call


def graph_variants(policy: VADTPolicy, ctx: Any, obs: np.ndarray) -> dict[str, Callable[[], None]]:
    """
    The traced full-window step called alone, and two variants not used by ``predict``: ``torch.jit.freeze``
    (the weights become constants, so a trained or loaded model would need a new graph) and ``freeze`` followed by
    ``optimize_for_inference`` (deprecated by torch; it rewrites each linear as a product with a pre-transposed
    weight plus a separate bias add). Each variant's largest action difference from the traced step is printed.
    """
    from sb3_adt.common import export

    n = len(obs)
    inputs = (ctx.window, ctx.window_timesteps, th.as_tensor(ctx.lengths), th.as_tensor(ctx.steps), th.zeros(n),
              th.as_tensor(obs))  # fmt: skip
    step = export.traced_step(policy, inputs)
    assert step is not None
    step.eval()  # freeze needs eval mode; the traced graph itself has no mode-dependent op
    with th.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        graphs = {"traced step alone": step, "traced step, frozen": th.jit.freeze(step)}
        graphs["traced step, frozen + optimize_for_inference"] = th.jit.optimize_for_inference(th.jit.freeze(step))
        reference = step(*inputs)[0]
        for name, graph in graphs.items():
            print(f"{n:2d} env{'s' if n > 1 else ' '} | {name:45s} | largest action difference from the traced "
                  f"step {float((graph(*inputs)[0] - reference).abs().max()):.1e}")  # fmt: skip

    def call(graph: Any) -> Callable[[], None]:
        def run() -> None:
            with th.no_grad():
                graph(*inputs)[0].cpu()

        return run

    return {name: call(graph) for name, graph in graphs.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=2000, help="timed calls per figure")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--skip-d3rlpy", action="store_true")
    parser.add_argument(
        "--graph-variants",
        action="store_true",
        help="also time the traced step alone, frozen, and frozen with optimize_for_inference",
    )
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(0)
    policy = VADTPolicy(
        spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32), spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
        lambda _: 1e-4, d_model=128, n_layers=3, n_heads=1, context_len=20,
    )  # fmt: skip
    policy.set_training_mode(False)
    onnx = None
    try:
        from sb3_adt.common.export import export_onnx
        from sb3_adt.onnx import OnnxPolicy

        path = Path(tempfile.mkdtemp()) / "vadt.onnx"
        onnx = OnnxPolicy(export_onnx(policy, path), threads=args.threads)
    except ImportError as error:
        print(f"onnxruntime rows skipped: {error}")
    rng = np.random.default_rng(0)
    k = policy.context_len
    for n_envs in (1, 16):
        obs = rng.normal(size=(n_envs, STATE_DIM)).astype(np.float32)
        fns: dict[str, Callable[[], None]] = {"torch predict": _stateful(policy.predict, obs, k + 5)}

        def eager_predict(*args: Any, **kwargs: Any) -> Any:
            policy.traced_predict = False
            try:
                return policy.predict(*args, **kwargs)
            finally:
                policy.traced_predict = True

        fns["torch predict, eager (traced_predict=False)"] = _stateful(eager_predict, obs, k + 5)
        if onnx is not None:
            # The same actions before any timing (the window is full in both).
            a, s = policy.predict(obs, None, episode_start=np.ones(n_envs, bool))
            b, t = onnx.predict(obs, None, episode_start=np.ones(n_envs, bool))
            for _ in range(k + 5):
                a, s = policy.predict(obs, s, episode_start=np.zeros(n_envs, bool))
                b, t = onnx.predict(obs, t, episode_start=np.zeros(n_envs, bool))
            assert np.abs(a - b).max() < 1e-5, np.abs(a - b).max()
            fns["onnxruntime predict"] = _stateful(onnx.predict, obs, k + 5)
        d3 = None if args.skip_d3rlpy else d3rlpy_calls(n_envs, obs, k)
        if d3 is not None:
            fns["d3rlpy DT StatefulTransformerWrapper.predict"] = d3
        _, ctx = policy.predict(obs, None, episode_start=np.ones(n_envs, bool))
        for _ in range(k + 5):
            _, ctx = policy.predict(obs, ctx, episode_start=np.zeros(n_envs, bool))
        p, s_dim = policy.high_level.prompt_dim, policy.state_dim
        window, timesteps = ctx.window, ctx.window_timesteps
        inputs = (window[..., :p], window[..., p : p + s_dim], window[..., p + s_dim :], timesteps)

        def forward(inputs: tuple[th.Tensor, ...] = inputs) -> None:
            with th.no_grad():
                policy.transformer(*inputs)[:, -1].cpu()

        fns["full-window training forward alone"] = forward
        if args.graph_variants:
            fns.update(graph_variants(policy, ctx, obs))
        times: dict[str, list[float]] = {name: [] for name in fns}
        for _ in range(max(1, args.calls // 50)):
            for name, fn in fns.items():
                for _ in range(50):
                    start = time.perf_counter()
                    fn()
                    times[name].append(time.perf_counter() - start)
        reference = float(np.median(times["torch predict"]))
        for name, values in times.items():
            ms = 1e3 * float(np.median(values))
            print(f"{n_envs:2d} env{'s' if n_envs > 1 else ' '} | {name:45s} | {ms:7.3f} ms | "
                  f"{reference * 1e3 / ms:5.2f}x torch predict's speed")  # fmt: skip


if __name__ == "__main__":
    main()
