"""
Training and inference speed of sb3_adt against reference implementations, in one process on the same batch shapes.

Timed: the V-ADT actor step (``train_step``, fp32 and ``bf16=True``) against a CORL-style Decision Transformer written
here and d3rlpy's ``DecisionTransformer``; the embedded IQL critic update and the full ``IQL`` baseline update (fp32
and ``bf16=True``) against d3rlpy's ``IQL``; G-ADT's HIQL critic update (fp32 and bf16); the segment sampler;
flattening a 1M-step Minari dataset; and ``predict`` latency with a full context for 1 and 16 envs. Prints a table
(figure, value, unit, target, ratio, pass/fail) and writes it as JSON with the machine it ran on.

    python speed/bench_training.py [--quick] [--threads 1] [--steps 20] [--json PATH] [--skip-d3rlpy]

Every figure is the median of per-step wall times after warm-up steps. Ratios are taken between figures of the same
run (the machines are shared and noisy): a speed-up is the reference's time over sb3_adt's.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from torch import nn

DEFAULT_JSON = Path(__file__).parent / "results" / "training.json"
# Time the sb3_adt of the checkout this script is in, even where another one is installed in the environment.
REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))
# The sibling module, also when this script is loaded by path (the tests do).
if str(Path(__file__).resolve().parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parts import (  # noqa: E402
    Figure,
    ReferenceDT,
    below,
    box_spaces,
    d3rlpy_dataset,
    d3rlpy_dt_step,
    d3rlpy_iql_step,
    d3rlpy_or_none,
    machine_info,
    measured,
    pointmaze_spaces,
    speedup,
    time_calls,
    time_interleaved,
    write_random_dataset,
)

NOT_INSTALLED = "d3rlpy not installed"
SKIPPED = "compile skipped (--skip-compile)"

# The reference DT, the timing, the datasets, the machine and d3rlpy live beside this script (bench_parts.py).

# ---- the benchmark ----------------------------------------------------------------------------------------------


def onnx_policy(model: Any) -> Any:
    """The model exported to ONNX and loaded in onnxruntime, or None when onnx or onnxruntime is missing."""
    try:
        from sb3_adt.onnx import OnnxPolicy

        path = Path(tempfile.mkdtemp()) / "predict.onnx"
        return OnnxPolicy(model.export_onnx(path), threads=th.get_num_threads())
    except ImportError:
        return None


def predict_times(model: Any, n_envs: int, calls: int, rng: np.random.Generator, predictor: Any = None) -> np.ndarray:
    """
    Wall times of ``calls`` calls of ``model.predict(obs, state, episode_start)`` on ``n_envs`` envs, each on a full
    context window (more than K calls are made first); ``predictor`` (an ``OnnxPolicy`` of the model) is called
    instead when given.
    """
    observations = rng.standard_normal((calls + 1, n_envs, model.policy.state_dim)).astype(np.float32)
    predict = model.predict if predictor is None else predictor.predict
    episode_start = np.zeros(n_envs, dtype=bool)
    state = None
    for _ in range(model.context_len + 5):
        _, state = predict(observations[0], state, episode_start, deterministic=True)
    times = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        # predict returns numpy actions, so the device work is done when it returns.
        _, state = predict(observations[i + 1], state, episode_start, deterministic=True)
        times[i] = time.perf_counter() - start
    return times


class Bench:
    """The run's settings and its timer: every figure is timed with the same steps, warm-up and device sync."""

    def __init__(self, args: argparse.Namespace, device: th.device) -> None:
        self.args, self.device = args, device

    def timed(self, fns: dict[str, Callable[[], Any]], n: int | None = None, n_warmup: int | None = None) -> dict:
        n = self.args.steps if n is None else n
        n_warmup = self.args.warmup if n_warmup is None else n_warmup
        return time_interleaved(fns, n, n_warmup, self.device, self.args.min_seconds)

    @staticmethod
    def log(message: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def with_bf16(model: Any, fn: Callable[[], Any]) -> Callable[[], Any]:
    """``fn`` run with the model option ``bf16=True`` (the fp32 and bf16 candidates then share one model)."""

    def step() -> Any:
        model.bf16 = True
        try:
            return fn()
        finally:
            model.bf16 = False

    return step


#: The first call of each compiled step (the compile), in seconds; a row of its own.
COMPILE_SECONDS: dict[str, float] = {}


def with_compiled(model: Any, fn: Callable[[], Any], name: str) -> Callable[[], Any]:
    """
    ``fn`` run with the model's compiled steps (``compile=True``: the actor loss and the critic's losses); the first
    call, which compiles, is timed into ``COMPILE_SECONDS[name]``.
    """
    from sb3_adt.common.precision import compiled
    from sb3_adt.common.training_loop import actor_loss

    critic = getattr(model.policy, "critic", None)
    graphs = {"actor": compiled(actor_loss), "critic": None}
    if critic is not None:
        critic.set_compiled(True)
        graphs["critic"], critic._compiled = critic._compiled, None

    def step() -> Any:
        model._compiled_actor_loss = graphs["actor"]
        if critic is not None:
            critic._compiled = graphs["critic"]
        start = time.perf_counter()
        try:
            return fn()
        finally:
            COMPILE_SECONDS.setdefault(name, time.perf_counter() - start)
            model._compiled_actor_loss = None
            if critic is not None:
                critic._compiled = None

    return step


def actor_steps(bench: Bench, data: Any) -> tuple[Any, dict[str, Callable[[], Any]]]:
    """
    A V-ADT at the given shapes, with its relabeled segment sampler, and the gradient steps of the actor group:
    its ``train_step`` in fp32 and with ``bf16=True``, and the CORL-style reference DT on the same segments.
    """
    from sb3_adt import VADT

    args = bench.args
    vadt = VADT(
        dataset=data, batch_size=args.batch_size, context_len=args.context_len, critic_steps=0,
        critic_batch_size=args.critic_batch_size, critic_net_arch=args.critic_net_arch, seed=args.seed,
        policy_kwargs=dict(d_model=args.d_model, n_layers=args.n_layers, n_heads=args.n_heads), device=bench.device,
    )  # fmt: skip
    vadt.learn(0)  # builds the relabeled segment sampler, as the first learn() does after the critic
    segments = vadt._segment_sampler

    policy = vadt.policy
    ref = ReferenceDT(
        policy.state_dim, policy.action_dim, args.d_model, args.n_layers, args.n_heads, args.context_len,
        vadt.max_timestep,
    ).to(bench.device)  # fmt: skip
    ref.train()
    optimizer = th.optim.AdamW(ref.parameters(), lr=1e-4, weight_decay=1e-4)
    schedule = th.optim.lr_scheduler.LambdaLR(optimizer, lambda step: min((step + 1) / 10_000, 1.0))

    def ref_step() -> float:
        # It samples from the same sampler as train_step, so both figures include the same sampling.
        batch = segments.sample(args.batch_size)
        pred = ref(batch.prompts[..., :1], batch.states, batch.actions, batch.timesteps, batch.masks)
        loss = (((pred - batch.actions) ** 2) * batch.masks[..., None]).mean()
        optimizer.zero_grad()
        loss.backward()
        th.nn.utils.clip_grad_norm_(ref.parameters(), 0.25)
        optimizer.step()
        schedule.step()
        return loss.item()

    steps = {"fp32": vadt.train_step, "bf16": with_bf16(vadt, vadt.train_step), "corl": ref_step}
    if not args.skip_compile:
        steps["compiled"] = with_compiled(vadt, vadt.train_step, "actor, fp32")
        steps["compiled_bf16"] = with_bf16(vadt, with_compiled(vadt, vadt.train_step, "actor, bf16"))
    return vadt, steps


def critic_steps(bench: Bench, vadt: Any, data: Any) -> dict[str, Callable[[], Any]]:
    """
    V-ADT's IQL critic update (Q twin, expectile V, Polyak) and the ``IQL`` baseline's critic-plus-actor update, each
    in fp32 and with ``bf16=True``.
    """
    from sb3_adt import IQL

    args = bench.args
    transitions = vadt._make_transition_sampler()
    iql = IQL(
        dataset=data, batch_size=args.critic_batch_size, critic_steps=0, critic_batch_size=args.critic_batch_size,
        critic_net_arch=args.critic_net_arch, policy_kwargs=dict(net_arch=args.critic_net_arch), seed=args.seed,
        device=bench.device,
    )  # fmt: skip
    iql_transitions = iql._make_transition_sampler()
    iql.learn(0)

    def iql_step() -> None:
        # IQL trains its critic first and its actor after; one critic plus one actor step is d3rlpy's one update.
        iql._critic_update(iql_transitions)
        iql.train_step()

    critic_step = lambda: vadt._critic_update(transitions)  # noqa: E731
    steps = {
        "critic": critic_step, "critic_bf16": with_bf16(vadt, critic_step), "iql": iql_step,
        "iql_bf16": with_bf16(iql, iql_step),
    }  # fmt: skip
    if not args.skip_compile:
        steps["critic_compiled"] = with_compiled(vadt, critic_step, "IQL critic, fp32")
    return steps


def bench_hiql(bench: Bench, goal_data: Any) -> tuple[list[Figure], list[int]]:
    """G-ADT's HIQL critic update (value and high-level policy) at HIQL's default sizes, fp32 and ``bf16=True``."""
    from sb3_adt import GADT

    args = bench.args
    gadt = GADT(
        dataset=goal_data, critic_steps=0, critic_batch_size=args.hiql_batch_size, critic_net_arch=args.hiql_net_arch,
        policy_kwargs=dict(d_model=args.d_model, n_layers=args.n_layers, n_heads=args.n_heads), seed=args.seed,
        device=bench.device,
    )  # fmt: skip
    goals = gadt._make_transition_sampler()
    step = lambda: gadt._critic_update(goals)  # noqa: E731
    steps = {"fp32": step, "bf16": with_bf16(gadt, step)}
    if not args.skip_compile:
        steps["compiled"] = with_compiled(gadt, step, "HIQL critic, fp32")
        steps["compiled_bf16"] = with_bf16(gadt, with_compiled(gadt, step, "HIQL critic, bf16"))
    times = bench.timed(steps)
    hiql = measured("sb3_adt HIQL critic update (G-ADT pretraining)", times["fp32"])
    hiql.note = f"{1e3 / hiql.value:.1f} steps/s"
    bf16 = measured("sb3_adt HIQL critic update, bf16=True", times["bf16"])
    bf16.ratio, bf16.ratio_unit, bf16.note = hiql.value / bf16.value, "x fp32", f"{1e3 / bf16.value:.1f} steps/s"
    rows = [hiql, bf16]
    for key, label in (("compiled", "compile=True"), ("compiled_bf16", "compile=True, bf16=True")):
        row = Figure(f"sb3_adt HIQL critic update, {label}", None, "ms", note=SKIPPED)
        if key in times:
            row = measured(row.name, times[key])
            row.ratio, row.ratio_unit = hiql.value / row.value, "x fp32"
        rows.append(row)
    hidden = [m.out_features for m in gadt.policy.critic.v_nets[0] if isinstance(m, nn.Linear)][:-1]
    return rows, hidden


def run(args: argparse.Namespace) -> tuple[list[Figure], dict[str, Any]]:
    from sb3_adt.common.datasets import OfflineData

    auto = th.device("cuda" if th.cuda.is_available() else "cpu")
    bench = Bench(args, auto if args.device == "auto" else th.device(args.device))
    load_before = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    d3rlpy = d3rlpy_or_none(args.skip_d3rlpy)
    missing = "d3rlpy skipped (--skip-d3rlpy)" if args.skip_d3rlpy else NOT_INSTALLED
    absent = lambda name: Figure(name, None, "ms", note=missing)  # noqa: E731

    obs_space, act_space, env_id = box_spaces(args.state_dim, args.action_dim)
    bench.log(f"writing the {args.dataset_steps:,}-step and {args.flatten_steps:,}-step datasets")
    write_random_dataset("bench/train-v0", args.dataset_steps, obs_space, act_space, env_id, args.seed)
    write_random_dataset("bench/flatten-v0", args.flatten_steps, obs_space, act_space, env_id, args.seed + 1)
    write_random_dataset("bench/goals-v0", args.dataset_steps, *pointmaze_spaces(), None, args.seed + 2)
    # Flattening is done once per training run, so each repeat is a whole from_minari of the dataset id.
    bench.log(f"flattening the {args.flatten_steps:,}-step dataset")
    flatten = measured(
        f"flatten {args.flatten_steps:,}-step Minari dataset (OfflineData.from_minari)",
        time_calls(lambda: OfflineData.from_minari("bench/flatten-v0"), args.flatten_repeats, 0, bench.device),
        unit="s",
    )
    below(flatten, 5.0)
    data = OfflineData.from_minari("bench/train-v0")
    dataset = d3rlpy_dataset(d3rlpy, data) if d3rlpy is not None else None

    bench.log("actor group: V-ADT train_step fp32 and bf16, CORL-style DT" + (", d3rlpy DT" if d3rlpy else ""))
    vadt, steps = actor_steps(bench, data)
    if d3rlpy is not None:
        steps["d3rlpy"] = d3rlpy_dt_step(bench, d3rlpy, dataset, vadt.max_timestep)
    times = bench.timed(steps)
    actor = measured("sb3_adt V-ADT actor step, fp32 (train_step)", times["fp32"])
    actor.note = f"{1e3 / actor.value:.2f} steps/s"
    bf16 = measured("sb3_adt V-ADT actor step, bf16=True", times["bf16"])
    bf16.ratio, bf16.ratio_unit, bf16.note = actor.value / bf16.value, "x fp32", f"{1e3 / bf16.value:.2f} steps/s"
    corl = measured("reference CORL-style DT step (nn.MultiheadAttention, 3 tokens)", times["corl"])
    actor_compiled = []
    for key, label in (("compiled", "compile=True"), ("compiled_bf16", "compile=True, bf16=True")):
        row = Figure(f"sb3_adt V-ADT actor step, {label}", None, "ms", note=SKIPPED)
        if key in times:
            row = measured(row.name, times[key])
            speedup(row, actor, row, 1.6, ">= 1.6x eager fp32")
        actor_compiled.append(row)
    d3_dt = absent("d3rlpy DecisionTransformer update")
    d3_traj = absent("d3rlpy trajectory sampling, per batch")
    if d3rlpy is not None:
        d3_dt = measured(d3_dt.name, times["d3rlpy"])
        sample = lambda: dataset.sample_trajectory_batch(args.batch_size, args.context_len)  # noqa: E731
        d3_traj = measured(d3_traj.name, bench.timed({"sample": sample}, n_warmup=1)["sample"])
    speedup(corl, corl, actor, 3.0, "sb3_adt actor >= 3x faster")
    speedup(d3_dt, d3_dt, actor, 3.0, "sb3_adt actor >= 3x faster")
    # The same references against the bf16 actor (the references have no bf16 option: they run in fp32).
    against_bf16 = []
    for ref in (corl, d3_dt):
        row = replace(ref, name=f"{ref.name.split(' (')[0]}, vs the bf16 actor")
        speedup(row, ref, bf16, 3.0, "sb3_adt bf16 actor >= 3x faster")
        against_bf16.append(row)
    segments = vadt._segment_sampler
    sample = lambda: segments.sample(args.batch_size)  # noqa: E731
    sampler = measured("segment sampler, per batch", bench.timed({"sample": sample}, 5 * args.steps)["sample"])
    sampler.target = "< 2% of an actor step"
    sampler.ratio, sampler.ratio_unit = 100 * sampler.value / actor.value, "% of actor step"
    sampler.passed = sampler.ratio < 2.0
    figures = [actor, bf16, *actor_compiled, corl, d3_dt, *against_bf16, d3_traj, sampler]

    bench.log("critic group: IQL critic and IQL baseline, fp32 and bf16" + (", d3rlpy IQL" if d3rlpy else ""))
    steps = critic_steps(bench, vadt, data)
    if d3rlpy is not None:
        steps["d3rlpy"] = d3rlpy_iql_step(bench, d3rlpy, dataset)
    times = bench.timed(steps)
    critic = measured("sb3_adt IQL critic update (V-ADT pretraining)", times["critic"])
    critic_bf16 = measured("sb3_adt IQL critic update, bf16=True", times["critic_bf16"])
    critic_compiled = Figure("sb3_adt IQL critic update, compile=True", None, "ms", note=SKIPPED)
    if "critic_compiled" in times:
        critic_compiled = measured(critic_compiled.name, times["critic_compiled"])
    full = measured("sb3_adt IQL baseline update (critic + actor)", times["iql"])
    full_bf16 = measured("sb3_adt IQL baseline update, bf16=True", times["iql_bf16"])
    d3_iql = absent("d3rlpy IQL update (critic + actor)")
    d3_trans = absent("d3rlpy transition sampling, per batch")
    if d3rlpy is not None:
        d3_iql = measured(d3_iql.name, times["d3rlpy"])
        sample = lambda: dataset.sample_transition_batch(args.critic_batch_size)  # noqa: E731
        d3_trans = measured(d3_trans.name, bench.timed({"sample": sample}, n_warmup=1)["sample"])
    # d3rlpy's IQL has no bf16 option: its update is the fp32 reference of both sb3_adt rows.
    pairs = [(critic, critic), (critic_bf16, critic), (full, full), (full_bf16, full)]
    if critic_compiled.value is not None:
        pairs.append((critic_compiled, critic))
    for ours, fp32 in pairs:
        speedup(ours, d3_iql, ours, 2.0, ">= 2x faster than d3rlpy IQL")
        if ours is not fp32:
            ours.note = f"{fp32.value / ours.value:.2f}x fp32"
    figures += [critic, critic_bf16, critic_compiled, full, full_bf16, d3_iql, d3_trans]

    bench.log("HIQL critic, fp32 and bf16")
    hiql, hiql_hidden = bench_hiql(bench, OfflineData.from_minari("bench/goals-v0"))
    figures += hiql

    bench.log("predict (torch, and onnxruntime when installed; bench_predict.py adds d3rlpy's)")
    onnx = onnx_policy(vadt)
    for n_envs, limit in ((1, 1.0), (16, 3.0)):
        envs = f"{n_envs} env{'s' if n_envs > 1 else ''}"
        times = predict_times(vadt, n_envs, args.predict_calls, np.random.default_rng(args.seed + n_envs))
        figures.append(measured(f"predict, {envs}, full context", times))
        below(figures[-1], limit)
        torch_row = figures[-1]
        row = Figure(f"onnxruntime OnnxPolicy.predict, {envs}, full context", None, "ms", note="onnx not installed")
        if onnx is not None:
            times = predict_times(vadt, n_envs, args.predict_calls, np.random.default_rng(args.seed + n_envs), onnx)
            row = measured(row.name, times)
            below(row, limit)
            row.note = f"{torch_row.value / row.value:.2f}x torch predict"
        figures.append(row)
    figures.append(flatten)
    for name, seconds in COMPILE_SECONDS.items():
        figures.append(Figure(f"compile time (first compiled step), {name}", seconds, "s"))

    names = (
        "state_dim", "action_dim", "d_model", "n_layers", "n_heads", "context_len", "batch_size", "critic_batch_size",
        "critic_net_arch", "hiql_batch_size", "dataset_steps", "flatten_steps", "flatten_repeats", "steps", "warmup",
        "min_seconds", "predict_calls", "quick", "seed", "skip_compile",
    )  # fmt: skip
    config = {name: getattr(args, name) for name in names}
    config["hiql_net_arch"] = hiql_hidden
    config["d3rlpy"] = d3rlpy.__version__ if d3rlpy is not None else missing
    config["command"] = " ".join(["python", Path(sys.argv[0]).as_posix(), *sys.argv[1:]])
    machine = machine_info(bench.device)
    machine["load_average_before"], machine["load_average_after"] = load_before, machine.pop("load_average")
    return figures, {"machine": machine, "config": config}


def format_table(figures: list[Figure]) -> str:
    rows = [("figure", "value", "unit", "target", "ratio", "pass/fail")]
    for f in figures:
        value = "-" if f.value is None else f"{f.value:.3g}" if f.value < 10 else f"{f.value:.0f}"
        ratio = "-" if f.ratio is None else f"{f.ratio:.2f} {f.ratio_unit}"
        verdict = {True: "pass", False: "FAIL", None: f.note or "-"}[f.passed]
        if f.passed is not None and f.note:
            verdict += f" ({f.note})"
        elif f.passed is None and f.value is not None and f.note:
            verdict = f.note
        rows.append((f.name, value, f.unit, f.target or "-", ratio, verdict))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r[:5], widths, strict=True)) + "  " + r[5] for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[1], formatter_class=argparse.RawTextHelpFormatter
    )
    add = parser.add_argument
    add("--steps", type=int, default=20, help="timed steps per figure (default 20)")
    add("--warmup", type=int, default=3, help="untimed steps before each figure (default 3)")
    add("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    add("--device", default="auto", help="torch device: auto (CUDA when available, as SB3), cpu, cuda")
    add("--quick", action="store_true", help="a fast smoke run: few steps, small datasets")
    add(
        "--json",
        type=Path,
        default=DEFAULT_JSON,
        help="where to write the figures (default speed/results/training.json)",
    )
    add("--skip-d3rlpy", action="store_true", help="leave out the d3rlpy rows even when it is installed")
    add("--skip-compile", action="store_true", help="leave out the compile=True rows (each compile takes tens of s)")
    add("--state-dim", type=int, default=11, help="state dimension (default 11, Hopper's)")
    add("--action-dim", type=int, default=3, help="action dimension (default 3, Hopper's)")
    add("--d-model", type=int, default=128, help="transformer width (paper: 128)")
    add("--n-layers", type=int, default=3, help="transformer blocks (paper: 3)")
    add("--n-heads", type=int, default=1, help="attention heads (paper: 1)")
    add("--context-len", type=int, default=20, help="K, timesteps per segment (paper: 20)")
    add("--batch-size", type=int, default=256, help="actor batch, segments (paper: 256)")
    add("--critic-batch-size", type=int, default=256, help="IQL batch, transitions (paper: 256)")
    add("--critic-net-arch", type=int, nargs="+", default=[256, 256], help="IQL hidden layers (default 256 256)")
    add("--hiql-batch-size", type=int, default=256, help="HIQL critic batch (G-ADT's default 256)")
    add("--hiql-net-arch", type=int, nargs="+", default=None, help="HIQL hidden layers (default HIQL's 512 512 512)")
    add("--dataset-steps", type=int, default=100_000, help="steps of the dataset the updates sample from")
    add("--flatten-steps", type=int, default=1_000_000, help="steps of the dataset whose flattening is timed")
    add("--flatten-repeats", type=int, default=3, help="timed flattenings (default 3)")
    add("--predict-calls", type=int, default=200, help="timed predict calls per env count (default 200)")
    add("--min-seconds", type=float, default=2.0, help="time each figure for at least this long (default 2)")
    add("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.predict_calls, args.flatten_repeats, args.min_seconds = 3, 1, 30, 1, 0.0
        args.dataset_steps, args.flatten_steps = min(args.dataset_steps, 20_000), min(args.flatten_steps, 50_000)
    return args


def main(argv: list[str] | None = None) -> list[Figure]:
    args = parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    print(
        f"torch {th.__version__}, {th.get_num_threads()} threads"
        + (" (torch's default)" if args.threads is None else "")
    )
    root = tempfile.mkdtemp(prefix="sb3_adt-bench-")
    old_root = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = root
    try:
        figures, meta = run(args)
    finally:
        shutil.rmtree(root, ignore_errors=True)
        if old_root is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old_root
    m, c = meta["machine"], meta["config"]
    print()
    print(
        f"{m['cpu']}, {m['cpus_usable']} usable CPUs, torch {m['torch']}, {m['torch_threads']} threads, {m['device']}; "
        f"actor d {c['d_model']}, {c['n_layers']} layers, {c['n_heads']} head(s), context {c['context_len']}, "
        f"batch {c['batch_size']}; state/action {c['state_dim']}/{c['action_dim']}; medians of >= {c['steps']} steps"
    )
    bf16_flags = ", ".join(m["bf16_cpu_flags"]) or "no AMX / AVX-512 BF16"
    print(f"CPU flags (bf16 / vector): {bf16_flags}; {m['vector_flags']}")
    print(format_table(figures))
    failed = [f"{f.name} [{f.target}]" for f in figures if f.passed is False]
    print(
        f"\n{sum(f.passed is True for f in figures)} targets met, {len(failed)} missed"
        + "".join(f"\n  missed: {name}" for name in failed)
    )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({**meta, "figures": [asdict(f) for f in figures]}, indent=2) + "\n")
    print(f"wrote {args.json}")
    return figures


if __name__ == "__main__":
    main()
