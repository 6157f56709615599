"""
The parts of ``bench_training.py`` that are not the benchmark itself: the CORL-style Decision Transformer it times
sb3_adt's actor against, the interleaved timing and its figures, and the random datasets it times on.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import platform
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_adt.common.precision import cpu_model

# ---- the reference Decision Transformer (CORL's design, written for this benchmark) ----------------------------


class ReferenceBlock(nn.Module):
    """
    Pre-LayerNorm block on ``nn.MultiheadAttention`` with a boolean causal ``attn_mask`` and a key padding mask.

    :param d_model: embedding dimension
    :param n_heads: attention heads
    :param seq_len: the longest token sequence (3 tokens per timestep)
    :param dropout: attention and residual dropout
    """

    def __init__(self, d_model: int, n_heads: int, seq_len: int, dropout: float) -> None:
        super().__init__()
        self.ln_attn, self.ln_mlp = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.attn = nn.MultiheadAttention(d_model, n_heads, dropout=dropout, batch_first=True)
        self.drop = nn.Dropout(dropout)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, 4 * d_model), nn.GELU(), nn.Linear(4 * d_model, d_model), nn.Dropout(dropout)
        )
        # True marks a key a query may not attend to (a later token).
        self.register_buffer("blocked", ~th.ones(seq_len, seq_len, dtype=th.bool).tril())

    def forward(self, x: th.Tensor, padding: th.Tensor) -> th.Tensor:
        n = x.shape[1]
        h = self.ln_attn(x)
        y, _ = self.attn(h, h, h, attn_mask=self.blocked[:n, :n], key_padding_mask=padding, need_weights=False)
        x = x + self.drop(y)
        return x + self.mlp(self.ln_mlp(x))


class ReferenceDT(nn.Module):
    """
    A Decision Transformer as CORL builds it: separate return, state and action tokens per timestep, a learned
    timestep embedding added to each, LayerNorm and dropout on the embeddings, pre-LN blocks, and the action read
    from the state token through ``tanh``.

    :param state_dim: dimension of s_t
    :param action_dim: dimension of a_t
    :param d_model: embedding dimension
    :param n_layers: blocks
    :param n_heads: attention heads
    :param context_len: K, timesteps per segment
    :param max_timestep: size of the timestep embedding
    :param dropout: embedding, attention and residual dropout
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        d_model: int,
        n_layers: int,
        n_heads: int,
        context_len: int,
        max_timestep: int,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.embed_return = nn.Linear(1, d_model)
        self.embed_state = nn.Linear(state_dim, d_model)
        self.embed_action = nn.Linear(action_dim, d_model)
        self.embed_timestep = nn.Embedding(max_timestep, d_model)
        self.ln_in, self.drop = nn.LayerNorm(d_model), nn.Dropout(dropout)
        self.blocks = nn.ModuleList(
            [ReferenceBlock(d_model, n_heads, 3 * context_len, dropout) for _ in range(n_layers)]
        )
        self.ln_out = nn.LayerNorm(d_model)
        self.head = nn.Sequential(nn.Linear(d_model, action_dim), nn.Tanh())

    def forward(
        self, returns: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor, masks: th.Tensor
    ) -> th.Tensor:
        """
        :param returns: (B, T, 1) return prompts
        :param states: (B, T, state_dim)
        :param actions: (B, T, action_dim)
        :param timesteps: (B, T) long
        :param masks: (B, T), 1 on real steps, 0 on right padding
        :return: predicted actions, (B, T, action_dim)
        """
        b, t = states.shape[:2]
        time_emb = self.embed_timestep(timesteps)
        tokens = [self.embed_return(returns), self.embed_state(states), self.embed_action(actions)]
        x = th.stack([tok + time_emb for tok in tokens], dim=2).reshape(b, 3 * t, -1)
        x = self.drop(self.ln_in(x))
        padding = (masks == 0).repeat_interleave(3, dim=1)
        for block in self.blocks:
            x = block(x, padding)
        return self.head(self.ln_out(x)[:, 1::3])


# ---- timing -----------------------------------------------------------------------------------------------------


def time_interleaved(
    fns: dict[str, Callable[[], Any]], steps: int, warmup: int, device: th.device, min_seconds: float = 0.0
) -> dict[str, np.ndarray]:
    """
    Per-call wall times in seconds of each function, called in turn (one call of each per round) so that a candidate
    and its references see the same load on a shared machine. ``warmup`` untimed rounds first; then ``steps``
    rounds, or more until ``min_seconds`` have passed (a cheap update gets a median over many calls).
    """
    sync = th.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    sync()
    times: dict[str, list[float]] = {name: [] for name in fns}
    begin, rounds = time.perf_counter(), 0
    while rounds < steps or (time.perf_counter() - begin < min_seconds and rounds < 1000 * steps):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            sync()
            times[name].append(time.perf_counter() - start)
        rounds += 1
    return {name: np.asarray(t) for name, t in times.items()}


def time_calls(
    fn: Callable[[], Any], steps: int, warmup: int, device: th.device, min_seconds: float = 0.0
) -> np.ndarray:
    """Per-call wall times in seconds of one function (see :func:`time_interleaved`)."""
    return time_interleaved({"fn": fn}, steps, warmup, device, min_seconds)["fn"]


@dataclass
class Figure:
    """One row of the table; ``value`` None means not measured (``note`` says why)."""

    name: str
    value: float | None
    unit: str
    target: str = ""
    ratio: float | None = None
    ratio_unit: str = "x"
    passed: bool | None = None
    note: str = ""
    p25: float | None = None
    p75: float | None = None


def measured(name: str, times: np.ndarray, unit: str = "ms", **kwargs: Any) -> Figure:
    scale = {"ms": 1e3, "s": 1.0}[unit]
    q25, q50, q75 = np.percentile(times * scale, [25, 50, 75])
    return Figure(name, float(q50), unit, p25=float(q25), p75=float(q75), **kwargs)


def speedup(row: Figure, slow: Figure, fast: Figure, target: float, label: str) -> None:
    """Mark ``row`` with how many times faster ``fast`` is than ``slow``, pass/fail against ``target``."""
    row.target = label
    if slow.value is None or fast.value is None:
        row.note = slow.note or fast.note
        return
    row.ratio = slow.value / fast.value
    row.passed = row.ratio >= target


def below(figure: Figure, limit: float) -> None:
    figure.target = f"< {limit:g} {figure.unit}"
    figure.ratio, figure.ratio_unit = figure.value / limit, "of target"
    figure.passed = figure.value < limit


# ---- data -------------------------------------------------------------------------------------------------------


def episode_lengths(n_steps: int, min_len: int, max_len: int, rng: np.random.Generator) -> list[int]:
    lengths, total = [], 0
    while total < n_steps:
        lengths.append(min(int(rng.integers(min_len, max_len + 1)), n_steps - total))
        total += lengths[-1]
    return lengths


def write_random_dataset(
    dataset_id: str,
    n_steps: int,
    observation_space: spaces.Space,
    action_space: spaces.Box,
    env_id: str | None,
    seed: int,
    min_len: int = 200,
    max_len: int = 1000,
) -> None:
    """
    A real Minari dataset (hdf5) of random arrays in the given spaces: episodes of ``min_len..max_len`` steps,
    terminated when shorter than ``max_len`` and truncated otherwise, as in the MuJoCo datasets. Goal dict
    observations take their achieved goal from the first observation dims and a fixed desired goal per episode.

    :param dataset_id: Minari id, written under the current ``MINARI_DATASETS_PATH``
    :param n_steps: total steps
    :param observation_space: Box, or a goal Dict (``observation``, ``achieved_goal``, ``desired_goal``)
    :param action_space: bounded Box
    :param env_id: Gymnasium id recorded as the dataset's env (its spaces must be these), or None
    :param seed: seed of the arrays
    :param min_len: shortest episode
    :param max_len: longest episode (the time limit)
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    goal = isinstance(observation_space, spaces.Dict)
    obs_dim = observation_space["observation"].shape[0] if goal else observation_space.shape[0]
    action_dim = action_space.shape[0]
    lengths = episode_lengths(n_steps, min_len, max_len, rng)
    # One draw for all episodes; each takes a T+1-row view of it (Minari's layout: T + 1 observations, T actions).
    all_obs = rng.standard_normal((n_steps + len(lengths), obs_dim))
    all_actions = rng.uniform(-1.0, 1.0, (n_steps, action_dim)).astype(np.float32)
    all_rewards = rng.standard_normal(n_steps)
    buffers, row, step = [], 0, 0
    for i, t in enumerate(lengths):
        obs = all_obs[row : row + t + 1]
        if goal:
            goal_dim = observation_space["desired_goal"].shape[0]
            desired = np.repeat(rng.standard_normal((1, goal_dim)), t + 1, axis=0)
            obs = {"observation": obs, "achieved_goal": obs[:, :goal_dim].copy(), "desired_goal": desired}
        ends = np.zeros(t, dtype=bool)
        terminated, truncated = ends.copy(), ends.copy()
        (terminated if t < max_len else truncated)[-1] = True
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=obs,
                actions=all_actions[step : step + t],
                rewards=all_rewards[step : step + t],
                terminations=terminated,
                truncations=truncated,
                infos={},
            )  # fmt: skip
        )
        row, step = row + t + 1, step + t
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari's reminders about descriptions and e-mails
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=buffers, env=env_id, observation_space=observation_space,
            action_space=action_space, algorithm_name="random", author="sb3_adt benchmark",
            author_email="bench@example.org", code_permalink="speed/bench_training.py", data_format="hdf5",
        )  # fmt: skip


def box_spaces(state_dim: int, action_dim: int) -> tuple[spaces.Box, spaces.Box, str | None]:
    """Hopper-v5's spaces (and its id) at its dims 11/3, plain boxes of the same kinds otherwise."""
    observation = spaces.Box(-np.inf, np.inf, (state_dim,), np.float64)
    action = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
    return observation, action, "Hopper-v5" if (state_dim, action_dim) == (11, 3) else None


def pointmaze_spaces() -> tuple[spaces.Dict, spaces.Box]:
    """PointMaze_UMaze-v3's spaces: a 4-dim observation, 2-dim goals and actions."""
    box = lambda n: spaces.Box(-np.inf, np.inf, (n,), np.float64)  # noqa: E731
    observation = spaces.Dict({"achieved_goal": box(2), "desired_goal": box(2), "observation": box(4)})
    return observation, spaces.Box(-1.0, 1.0, (2,), np.float32)


# ---- the machine and d3rlpy ----------------------------------------------------------------------------------


def machine_info(device: th.device) -> dict[str, Any]:
    flags: set[str] = set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    info = {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "bf16_cpu_flags": sorted(flags & {"amx_bf16", "avx512_bf16"}),
        "vector_flags": " ".join(sorted(flags & {"avx2", "fma", "avx512f", "avx512_vnni", "amx_tile", "amx_int8"})),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": th.__version__,
        "torch_threads": th.get_num_threads(),
        "device": str(device),
    }
    if device.type == "cuda":
        info["gpu"] = th.cuda.get_device_name(device)
    return info


def d3rlpy_or_none(skip: bool) -> Any:
    if skip:
        return None
    try:
        import logging

        import structlog

        # d3rlpy logs its import and every build at info level; the table is the output here.
        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
        import d3rlpy
    except ImportError:
        return None
    return d3rlpy


def d3rlpy_dataset(d3rlpy: Any, data: Any) -> Any:
    """d3rlpy's MDPDataset of the same arrays (states, actions in [-1, 1], rewards, terminals, timeouts)."""
    return d3rlpy.dataset.MDPDataset(
        observations=data.states, actions=data.actions, rewards=data.rewards,
        terminals=data.terminations.astype(np.float32), timeouts=data.truncations.astype(np.float32),
    )  # fmt: skip


def d3rlpy_device(device: th.device) -> str:
    return f"{device.type}:{device.index or 0}"


def d3rlpy_dt_step(bench: Any, d3rlpy: Any, dataset: Any, max_timestep: int) -> Callable[[], Any]:
    """One ``update`` of d3rlpy's DecisionTransformer at the same shapes, on pre-sampled batches."""
    args = bench.args
    algo = d3rlpy.algos.DecisionTransformerConfig(
        batch_size=args.batch_size, context_size=args.context_len, learning_rate=1e-4, num_heads=args.n_heads,
        num_layers=args.n_layers, max_timestep=max_timestep, activation_type="gelu",
        # The embedding size of d3rlpy's DT is its encoder's output size.
        encoder_factory=d3rlpy.models.VectorEncoderFactory([args.d_model], exclude_last_activation=True),
        optim_factory=d3rlpy.optimizers.AdamWFactory(
            weight_decay=1e-4, clip_grad_norm=0.25,
            lr_scheduler_factory=d3rlpy.optimizers.WarmupSchedulerFactory(warmup_steps=10_000),
        ),
    ).create(device=d3rlpy_device(bench.device))  # fmt: skip
    algo.build_with_dataset(dataset)
    # d3rlpy's fit() samples with dataset.sample_trajectory_batch (a Python loop over the batch), then calls
    # update(batch). This figure excludes that sampling (it is a row of its own), which favours d3rlpy: sb3_adt's
    # train_step includes its sampler. update() itself includes d3rlpy's numpy-to-torch conversion of the batch.
    batches = itertools.cycle([dataset.sample_trajectory_batch(args.batch_size, args.context_len) for _ in range(8)])
    return lambda: algo.update(next(batches))


def d3rlpy_iql_step(bench: Any, d3rlpy: Any, dataset: Any) -> Callable[[], Any]:
    """One ``update`` of d3rlpy's IQL (Q twin, V, and its Gaussian AWR actor), on pre-sampled batches."""
    args = bench.args
    encoder = d3rlpy.models.VectorEncoderFactory(args.critic_net_arch)
    algo = d3rlpy.algos.IQLConfig(
        batch_size=args.critic_batch_size, actor_encoder_factory=encoder, critic_encoder_factory=encoder,
        value_encoder_factory=encoder,
    ).create(device=d3rlpy_device(bench.device))  # fmt: skip
    algo.build_with_dataset(dataset)
    # As for the DT: the update on pre-sampled batches; d3rlpy's transition sampling is a row of its own.
    batches = itertools.cycle([dataset.sample_transition_batch(args.critic_batch_size) for _ in range(8)])
    return lambda: algo.update(next(batches))
