"""
One run of the benchmark: train one algorithm on one dataset with one seed at the suite's budget, evaluate it along
the way, and return its :class:`RunResult`. Critics come from :mod:`sb3_adt.benchmark.critic_cache`, so that
algorithms whose critics are the same (V-ADT and IQL; G-ADT and HIQL) share one pretrained critic and differ only
in what they put above it.
"""

from __future__ import annotations

import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_adt.benchmark.budget import CPUBudgetCallback, CPUClock
from sb3_adt.benchmark.critic_cache import pretrain_or_load_critic
from sb3_adt.benchmark.suites import ALGORITHMS, AlgorithmSpec, DatasetSpec, Suite, import_object
from sb3_adt.common.precision import cpu_model

#: Under a CPU budget the clock ends the critic's pretraining and the actor's training; these only bound them.
CRITIC_STEP_CAP, ACTOR_STEP_CAP = 10_000_000, 1_000_000_000


@dataclass
class RunResult:
    """The outcome of one (algorithm, dataset, seed): the learning curve, the final evaluation, the diagnostics."""

    algorithm: str
    dataset: str
    dataset_id: str
    seed: int
    steps: list[int] = field(default_factory=list)
    mean_returns: list[float] = field(default_factory=list)
    normalized: list[float | None] = field(default_factory=list)
    final_returns: list[float] = field(default_factory=list)
    final_return: float = float("nan")
    final_normalized: float | None = None
    wall_time_s: float = 0.0
    critic_time_s: float = 0.0
    critic_cached: bool = False
    diagnostics: dict[str, Any] = field(default_factory=dict)
    log_dir: str = ""
    error: str | None = None
    resumed_at: list[int] = field(default_factory=list)
    dataset_fingerprint: str = ""
    #: When and on what the run was made (date, package versions, CPU model): see :func:`run_provenance`.
    provenance: dict[str, Any] = field(default_factory=dict)
    #: A run of a CPU-time budget (:mod:`sb3_adt.benchmark.budget`): the budget, the CPU seconds spent at each
    #: evaluation, how many of the budget's evaluation points each evaluation covers (the points passed while the
    #: critic pretrained share the first evaluation after it), and the critic's CPU seconds and steps.
    cpu_budget_s: float | None = None
    cpu_s: list[float] = field(default_factory=list)
    eval_points: list[int] = field(default_factory=list)
    critic_cpu_s: float = 0.0
    critic_steps: int | None = None


def run_provenance() -> dict[str, Any]:
    """The date (UTC), the versions of the packages a score depends on and the CPU model, kept in ``result.json``."""
    import datetime
    from importlib.metadata import PackageNotFoundError, version

    import torch as th

    versions = {}
    for package in ("sb3_adt", "torch", "stable_baselines3", "gymnasium", "gymnasium_robotics", "mujoco", "minari",
                    "d3rlpy"):  # fmt: skip
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            continue
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "versions": versions,
        "cpu": cpu_model(),
        "torch_threads": th.get_num_threads(),
        # A CPU second does less work on a busy machine (shared caches and cores), so a run under a CPU budget says
        # how busy its machine was: the load averages of the last 1, 5 and 15 minutes when it was written.
        "load_average": [round(load, 2) for load in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        **source_commit(),
    }


def source_commit() -> dict[str, Any]:
    """
    The git commit of the code that runs (``commit``) and whether its package files differ from it (``clean``),
    when sb3_adt runs from a checkout: a kept result names the code that made it, and a rerun from that commit
    reproduces it. An installed wheel has no checkout, and gives nothing.
    """
    import subprocess

    package = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(package), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=True, timeout=10).stdout.strip()  # fmt: skip
        changed = subprocess.run(["git", "-C", str(package), "status", "--porcelain", "--untracked-files=no", "."],
                                 capture_output=True, text=True, check=True, timeout=10).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"commit": commit, "clean": not changed}


def build_kwargs(
    suite: Suite, algorithm: str, dataset: DatasetSpec, seed: int, spec: AlgorithmSpec | None = None
) -> dict[str, Any]:
    """
    Constructor arguments of one run: the suite's budget and architecture, the dataset's domain, the variant
    (``spec``, by default the registered algorithm of that name).
    """
    spec = spec or ALGORITHMS[algorithm]
    kwargs: dict[str, Any] = {**suite.common, **dataset.settings(algorithm), **spec.kwargs, "seed": seed}
    if spec.uses_critic:
        kwargs["critic_steps"] = suite.critic_steps
    else:
        kwargs.pop("critic_batch_size", None)
    if not spec.uses_transformer:
        kwargs.pop("context_len", None)
        kwargs.pop("warmup_steps", None)
        policy_kwargs = dict(suite.mlp)
    else:
        policy_kwargs = dict(suite.transformer)
    policy_kwargs.update(spec.policy_kwargs)
    kwargs["policy_kwargs"] = policy_kwargs
    if not spec.uses_critic:
        for key in ("beta", "expectile", "value_prompt_scale", "reward_scale", "reward_shift", "gamma"):
            kwargs.pop(key, None)
    return kwargs


def run_kwargs(
    suite: Suite, algorithm: str, dataset: DatasetSpec, seed: int, data: Any, spec: AlgorithmSpec | None = None
) -> dict[str, Any]:
    """
    The constructor arguments a run of the benchmark trains with: :func:`build_kwargs`, the reward scale of a
    dataset whose critic rewards are normalized (:func:`reward_scale_of`), and under a CPU budget the critic's
    step count as a cap only (the clock ends the pretraining). A study that builds a run's model itself takes
    these, so that its critic is the run's (and the cache's).
    """
    spec = spec or ALGORITHMS[algorithm]
    kwargs = build_kwargs(suite, algorithm, dataset, seed, spec)
    scale = reward_scale_of(dataset, data)
    if scale is not None and spec.uses_critic and "reward_scale" not in spec.kwargs:
        kwargs["reward_scale"] = scale
    if suite.cpu_minutes is not None and spec.uses_critic:
        kwargs["critic_steps"] = CRITIC_STEP_CAP
    return kwargs


def reward_scale_of(dataset: DatasetSpec, data: Any) -> float | None:
    """IQL's MuJoCo reward scale ``1000 / (max - min episode return)`` when the dataset asks for it, else None."""
    if dataset.reward_normalization is None:
        return None
    if dataset.reward_normalization != "returns":
        raise ValueError(f"Unknown reward_normalization {dataset.reward_normalization!r}; known: 'returns'")
    returns = data.episode_returns()
    spread = float(returns.max() - returns.min())
    return 1000.0 / spread if spread > 0 else 1.0


def train_and_evaluate(
    algorithm: str,
    dataset_name: str,
    seed: int,
    suite: Suite,
    data: Any,
    eval_spec: Any,
    refs: tuple[float, float] | None,
    out_dir: str,
    threads: int = 1,
    verbose: int = 0,
    critic_dir: str | None = None,
    charged_cpu_s: float = 0.0,
    spec: AlgorithmSpec | None = None,
) -> RunResult:
    """
    Train one algorithm on one dataset with the suite's budget, evaluating every ``eval_freq`` gradient steps and
    at the end, logging through SB3's logger (CSV and JSON lines under ``out_dir``).

    :param algorithm: name in :data:`~sb3_adt.benchmark.suites.ALGORITHMS`
    :param dataset_name: name of the dataset in the suite
    :param seed: seed of the run (model and evaluation env)
    :param suite: the suite (budget, architecture)
    :param data: the dataset, an ``OfflineData``
    :param eval_spec: gymnasium ``EnvSpec`` of the evaluation env
    :param refs: reference scores (min, max) for the normalized score logged during training, or None
    :param out_dir: folder of this run's logs
    :param threads: torch threads of this run (1: steadier on shared cores, where torch's threads wait for each other)
    :param verbose: 1 prints the SB3 logger's tables
    :param critic_dir: folder of the shared critic cache (None: every run pretrains its own critic)
    :param charged_cpu_s: CPU seconds spent for this run elsewhere (the dataset's flattening in the driver), counted
        against a suite's CPU budget (``Suite.cpu_minutes``); a suite without one ignores it
    :param spec: the algorithm (default: the one registered as ``algorithm``); the runner sends it, so that a
        study's own probes, registered in the driver only, run on any worker

    With a CPU budget, the run trains until its :class:`~sb3_adt.benchmark.budget.CPUClock` has spent
    ``cpu_minutes``: the critic first, up to ``critic_share`` of the budget (the algorithm's, else the suite's),
    then the actor; it is evaluated at the suite's ``eval_fractions`` of the budget instead of every ``eval_freq``
    steps.
    """
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.monitor import Monitor

    import sb3_adt.datasets  # noqa: F401  (registers sb3_adt/Stitch-v0 in this process)
    from sb3_adt.benchmark import checkpoint
    from sb3_adt.benchmark.diagnostics import actor_fit, critic_diagnostics
    from sb3_adt.common.evaluation import RewardFeedingEvalCallback, evaluate_policy

    th.set_num_threads(threads)
    dataset = suite.datasets[dataset_name]
    spec = spec or ALGORITHMS[algorithm]
    result = RunResult(algorithm, dataset_name, dataset.dataset_id, seed, log_dir=out_dir,
                       dataset_fingerprint=data.fingerprint())  # fmt: skip
    start = time.time()
    os.makedirs(out_dir, exist_ok=True)
    n_eval_episodes = dataset.n_eval_episodes or suite.n_eval_episodes
    kwargs = run_kwargs(suite, algorithm, dataset, seed, data, spec)
    scale = reward_scale_of(dataset, data)
    eval_env = Monitor(gym.make(eval_spec))
    eval_env.reset(seed=10_000 + seed)
    freq = max(1, min(suite.eval_freq, suite.steps))
    clock = None
    if suite.cpu_minutes is not None:
        clock = CPUClock(60.0 * suite.cpu_minutes, suite.eval_fractions, charged_s=charged_cpu_s)
        result.cpu_budget_s = clock.budget_s
        critic_share = spec.critic_share if spec.critic_share is not None else suite.critic_share

    if spec.peer:

        def evaluate(policy: Any) -> list[float]:
            returns, _ = evaluate_policy(policy, eval_env, n_eval_episodes=n_eval_episodes, warn=False,
                                         return_episode_rewards=True)  # fmt: skip
            return [float(r) for r in returns]

        budget = {
            "critic_steps": suite.critic_steps, "critic_batch_size": suite.common.get("critic_batch_size", 256),
            "net_arch": suite.mlp.get("net_arch", [256, 256]), "steps": suite.steps,
            "batch_size": suite.common.get("batch_size", 64), "context_len": kwargs.get("context_len", 20),
            "warmup_steps": suite.common.get("warmup_steps", 0), "transformer": suite.transformer,
            "n_evaluations": max(1, suite.steps // freq),
        }  # fmt: skip
        settings = {**dataset.settings(algorithm.split("-", 1)[1]), **({"reward_scale": scale} if scale else {})}
        key = {"algorithm": algorithm, "dataset_id": dataset.dataset_id, "seed": seed, "budget": budget,
               "settings": settings, "n_eval_episodes": n_eval_episodes}  # fmt: skip
        peer_saver = checkpoint.PeerCheckpoint(
            out_dir, key, eval_env, extra=lambda: {"elapsed_s": time.time() - start + peer_saver.elapsed_before}
        )
        # Under a CPU budget a peer keeps no checkpoint: a stopped run starts again (minutes).
        steps, returns = import_object(spec.path)(data, settings, budget, seed, evaluate,
                                                  checkpoint=peer_saver if clock is None else None,
                                                  clock=clock)  # fmt: skip
        start -= peer_saver.elapsed_before
        result.resumed_at = peer_saver.resumed_at
        checkpoint.remove_checkpoint(out_dir)
        result.steps, result.mean_returns = steps, [float(np.mean(r)) for r in returns]
    else:
        cls = import_object(spec.path)
        key = {"algorithm": algorithm, "dataset_id": dataset.dataset_id, "seed": seed, "steps": suite.steps,
               "eval_freq": freq, "n_eval_episodes": n_eval_episodes, "kwargs": kwargs}  # fmt: skip
        if clock is not None:
            key.update(cpu_budget_s=clock.budget_s, eval_fractions=list(clock.fractions), critic_share=critic_share)
        resume = checkpoint.load_checkpoint(out_dir, key)
        # The model holds an env of its own only because SB3's callbacks require one; training never steps it.
        if resume is None:
            model = cls(dataset=data, env=Monitor(gym.make(eval_spec)), **kwargs)
            log_dir = out_dir
        else:
            device = kwargs.get("device", "auto")
            model = cls.load(  # type: ignore[attr-defined]
                resume["model_path"], env=Monitor(gym.make(eval_spec)), device=device, dataset=data
            )
            checkpoint.set_env_rng_states(eval_env, resume["env_rng"])
            result.resumed_at = [*resume["resumed_at"], model.num_timesteps]
            result.critic_cached, result.critic_time_s = resume["critic_cached"], resume["critic_time_s"]
            result.diagnostics = resume["diagnostics"]
            start -= resume["elapsed_s"]
            if clock is not None:
                # The clock goes on from the checkpoint's seconds (which hold the first sitting's flattening).
                clock = CPUClock(clock.budget_s, clock.fractions, charged_s=resume["cpu_spent_s"])
                clock.evaluations = [(float(s), int(n)) for s, n in resume["cpu_evaluations"]]
                result.critic_cpu_s, result.critic_steps = resume["critic_cpu_s"], resume["critic_steps"]
            # SB3's logger truncates its files: the logs of each sitting after the first go to a folder of their own.
            log_dir = os.path.join(out_dir, f"resumed_at_{model.num_timesteps}")
        model.set_logger(configure(log_dir, ["stdout", "csv", "json"] if verbose else ["csv", "json"]))
        if resume is None:
            critic_cpu_s = None if clock is None else critic_share * clock.budget_s
            before = 0.0 if clock is None else clock.spent()
            if spec.uses_critic and critic_dir is not None:
                result.critic_cached = pretrain_or_load_critic(model, critic_dir, dataset.dataset_id, seed, clock,
                                                               critic_cpu_s)  # fmt: skip
            elif spec.uses_critic and clock is not None:
                timed, end = clock, critic_share * clock.budget_s
                model.pretrain_critic(stop=lambda: timed.spent() >= end)
            elif spec.uses_critic:
                model.pretrain_critic()
            result.critic_time_s = time.time() - start
            if spec.uses_critic:
                result.critic_steps = int(model.critic_steps)
            if clock is not None and spec.uses_critic:
                result.critic_cpu_s = clock.spent() - before
            if spec.uses_critic and not dataset.goal:
                # A measurement of the benchmark's, not training: off the clock.
                with nullcontext() if clock is None else clock.paused():
                    result.diagnostics = critic_diagnostics(model)
        normalize = None if refs is None else (lambda r: 100.0 * (r - refs[0]) / (refs[1] - refs[0]))
        callback = RewardFeedingEvalCallback(
            eval_env, n_eval_episodes=n_eval_episodes, eval_freq=freq if clock is None else 0, log_path=out_dir,
            deterministic=True, verbose=0, warn=False, normalize=normalize,
        )  # fmt: skip
        if resume is not None:
            checkpoint.restore_eval_callback(callback, resume)
        callbacks: list[Any] = [callback]
        total_steps = suite.steps
        if clock is not None:
            callbacks.append(CPUBudgetCallback(clock, callback.evaluate_now))
            total_steps = ACTOR_STEP_CAP
        saver = checkpoint.RunCheckpoint(
            out_dir, callback, eval_env, key, total_steps=total_steps,
            extra=lambda: {"critic_cached": result.critic_cached, "critic_time_s": result.critic_time_s,
                           "diagnostics": result.diagnostics, "resumed_at": result.resumed_at,
                           "elapsed_s": time.time() - start, "critic_cpu_s": result.critic_cpu_s,
                           "critic_steps": result.critic_steps,
                           **({} if clock is None else {"cpu_spent_s": clock.spent(), "cpu_evaluations":
                                                        clock.evaluations})},
        )  # fmt: skip
        model.learn(total_steps - model.num_timesteps, callback=[*callbacks, saver], log_interval=max(1, freq // 2),
                    reset_num_timesteps=resume is None)  # fmt: skip
        if clock is None and suite.steps % freq != 0:
            callback.evaluate_now()
        sampler = getattr(model, "_segment_sampler", None)
        if sampler is not None and getattr(sampler, "weights", None) is not None:
            from sb3_adt.common.losses import effective_sample_share

            result.diagnostics["train_weights_ess"] = effective_sample_share(sampler.weights)
        if sampler is not None:
            result.diagnostics["actor_fit"] = actor_fit(model, seed=seed)
        model.env.close()
        # The trained model, for pictures and further evaluation (sb3_adt.plots, evaluate_policy on a load).
        model.save(Path(out_dir) / "model.zip")
        checkpoint.remove_checkpoint(out_dir)
        result.steps = [int(s) for s in callback.evaluations_timesteps]
        result.mean_returns = [float(np.mean(r)) for r in callback.evaluations_results]
        returns = callback.evaluations_results
    eval_env.close()
    if clock is not None:
        result.cpu_s = [round(spent, 3) for spent, _ in clock.evaluations]
        result.eval_points = [passed for _, passed in clock.evaluations]
    result.final_returns = [float(r) for r in returns[-1]]
    result.final_return = result.mean_returns[-1]
    result.wall_time_s = time.time() - start
    return result
