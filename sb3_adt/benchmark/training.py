"""
One run of the benchmark: train one algorithm on one dataset with one seed at the suite's budget, evaluate it along
the way, and return its :class:`RunResult`. Critics are cached per (dataset, seed, critic settings), so that
algorithms whose critics are the same (V-ADT and IQL; G-ADT and HIQL) share one pretrained critic and differ only
in what they put above it.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_adt.benchmark.suites import ALGORITHMS, DatasetSpec, Suite, import_object

#: The algorithm attributes that shape a pretrained critic (and G-ADT's and HIQL's high-level policy, trained with
#: it). Two models whose values agree on all of those present, on the same data and seed, train the same critic.
CRITIC_ATTRIBUTES = (
    "gamma", "expectile", "reward_scale", "reward_shift", "critic_batch_size", "critic_steps", "critic_learning_rate",
    "critic_polyak", "critic_net_arch", "way_steps", "p_curr", "p_traj", "p_random", "high_level_goals",
    "goal_radius", "high_level_net_arch", "high_level_beta", "bf16",
)  # fmt: skip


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


def cpu_model() -> str:
    """The CPU's model name as ``lscpu`` prints it (speed figures differ between CPU kinds), or the platform's."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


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
    }


def build_kwargs(suite: Suite, algorithm: str, dataset: DatasetSpec, seed: int) -> dict[str, Any]:
    """Constructor arguments of one run: the suite's budget and architecture, the dataset's domain, the variant."""
    spec = ALGORITHMS[algorithm]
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


def reward_scale_of(dataset: DatasetSpec, data: Any) -> float | None:
    """IQL's MuJoCo reward scale ``1000 / (max - min episode return)`` when the dataset asks for it, else None."""
    if dataset.reward_normalization is None:
        return None
    if dataset.reward_normalization != "returns":
        raise ValueError(f"Unknown reward_normalization {dataset.reward_normalization!r}; known: 'returns'")
    returns = data.episode_returns()
    spread = float(returns.max() - returns.min())
    return 1000.0 / spread if spread > 0 else 1.0


def critic_key(model: Any, dataset_id: str, seed: int) -> str:
    """The name of a model's pretrained critic in the cache: its critic class, the data, the seed, the settings."""
    settings = {name: getattr(model, name) for name in CRITIC_ATTRIBUTES if hasattr(model, name)}
    settings["state_keys"] = list(model.policy.state_keys)
    settings["critic"] = type(model.policy.critic).__name__
    # The data itself, not only its id: a dataset made again under the same id by another library version is
    # other data, and a critic trained on the old one must not be reused on it.
    if getattr(model, "data", None) is not None:
        settings["data"] = model.data.fingerprint()
    digest = hashlib.sha1(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return f"{settings['critic']}-{dataset_id.replace('/', '_')}-seed{seed}-{digest}"


def _critic_state_keys(model: Any) -> list[str]:
    # The critic and the normalization statistics it was trained with (states, and goals for HIQL's critic).
    prefixes = ("critic.", "state_", "goal_")
    return [k for k in model.policy.state_dict() if k.startswith(prefixes)]


def pretrain_or_load_critic(model: Any, cache_dir: str | os.PathLike, dataset_id: str, seed: int) -> bool:
    """
    Load the model's critic from ``cache_dir`` when a model with the same critic settings has trained it on this
    dataset and seed; otherwise pretrain it and store it there. Returns whether it came from the cache.
    """
    import torch as th

    path = Path(cache_dir) / f"{critic_key(model, dataset_id, seed)}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = _critic_state_keys(model)
    lock = path.with_suffix(".lock")
    # One run trains a shared critic while the others that need it wait for it, instead of training it twice.
    while not path.exists() and not _take_lock(lock):
        time.sleep(5.0)
    if path.exists():
        state = th.load(path, map_location=model.device, weights_only=True)
        missing = set(keys) - set(state)
        if missing:
            raise ValueError(f"The cached critic {path} lacks {sorted(missing)[:3]}; delete it to retrain it.")
        model.policy.load_state_dict({k: state[k] for k in keys}, strict=False)
        model._critic_num_timesteps = model.critic_steps
        model.critic_pretrained = True
        return True
    # A pretraining stopped part-way (the HIQL critic takes 20-45 minutes) goes on from its last partial save.
    partial = path.with_suffix(".partial.pt")
    try:
        if partial.exists():
            _load_partial_critic(model, partial)
        model.pretrain_critic(checkpoint=lambda m: _save_partial_critic(m, partial, keys),
                              checkpoint_every=max(1, model.critic_steps // 20))  # fmt: skip
        own = model.policy.state_dict()
        # Written under another name and renamed, so that a run interrupted while writing leaves no half file.
        th.save({k: own[k].detach().clone() for k in keys}, f"{path}.tmp")
        os.replace(f"{path}.tmp", path)
        partial.unlink(missing_ok=True)
    finally:
        lock.unlink(missing_ok=True)
    return False


def _save_partial_critic(model: Any, path: Path, keys: list[str]) -> None:
    # The critic's weights (targets and high-level policy included), its optimizers, its step and its random
    # state: what pretrain_critic needs to go on exactly.
    import torch as th
    from stable_baselines3.common.save_util import recursive_getattr

    own = model.policy.state_dict()
    state = {
        "policy": {k: own[k].detach().clone() for k in keys},
        "optimizers": {name: recursive_getattr(model, name).state_dict() for name in model._critic_optimizer_names()},
        "steps": int(model._critic_num_timesteps),
        "rng": model._get_rng_state(),
    }
    th.save(state, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def _load_partial_critic(model: Any, path: Path) -> None:
    import torch as th
    from stable_baselines3.common.save_util import recursive_getattr

    state = th.load(path, map_location=model.device, weights_only=True)
    model.policy.load_state_dict(state["policy"], strict=False)
    for name, optimizer_state in state["optimizers"].items():
        recursive_getattr(model, name).load_state_dict(optimizer_state)
    model._critic_num_timesteps = state["steps"]
    model._pending_rng_state = state["rng"]


def _take_lock(lock: Path) -> bool:
    """Create ``lock`` (host and pid inside) unless a live process holds it; a dead holder's lock is taken over."""
    import socket

    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        try:
            host, pid = lock.read_text().split()
        except (OSError, ValueError):
            return False
        if host == socket.gethostname() and not _alive(int(pid)):
            lock.unlink(missing_ok=True)  # left by an interrupted sitting
        return False
    with os.fdopen(fd, "w") as f:
        f.write(f"{socket.gethostname()} {os.getpid()}")
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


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
    spec = ALGORITHMS[algorithm]
    result = RunResult(algorithm, dataset_name, dataset.dataset_id, seed, log_dir=out_dir,
                       dataset_fingerprint=data.fingerprint())  # fmt: skip
    start = time.time()
    os.makedirs(out_dir, exist_ok=True)
    n_eval_episodes = dataset.n_eval_episodes or suite.n_eval_episodes
    kwargs = build_kwargs(suite, algorithm, dataset, seed)
    scale = reward_scale_of(dataset, data)
    if scale is not None and spec.uses_critic and "reward_scale" not in spec.kwargs:
        kwargs["reward_scale"] = scale
    eval_env = Monitor(gym.make(eval_spec))
    eval_env.reset(seed=10_000 + seed)
    freq = max(1, min(suite.eval_freq, suite.steps))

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
        steps, returns = import_object(spec.path)(data, settings, budget, seed, evaluate, checkpoint=peer_saver)
        start -= peer_saver.elapsed_before
        result.resumed_at = peer_saver.resumed_at
        checkpoint.remove_checkpoint(out_dir)
        result.steps, result.mean_returns = steps, [float(np.mean(r)) for r in returns]
    else:
        cls = import_object(spec.path)
        key = {"algorithm": algorithm, "dataset_id": dataset.dataset_id, "seed": seed, "steps": suite.steps,
               "eval_freq": freq, "n_eval_episodes": n_eval_episodes, "kwargs": kwargs}  # fmt: skip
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
            # SB3's logger truncates its files: the logs of each sitting after the first go to a folder of their own.
            log_dir = os.path.join(out_dir, f"resumed_at_{model.num_timesteps}")
        model.set_logger(configure(log_dir, ["stdout", "csv", "json"] if verbose else ["csv", "json"]))
        if resume is None:
            if spec.uses_critic and critic_dir is not None:
                result.critic_cached = pretrain_or_load_critic(model, critic_dir, dataset.dataset_id, seed)
            elif spec.uses_critic:
                model.pretrain_critic()
            result.critic_time_s = time.time() - start
            if spec.uses_critic and not dataset.goal:
                result.diagnostics = critic_diagnostics(model)
        normalize = None if refs is None else (lambda r: 100.0 * (r - refs[0]) / (refs[1] - refs[0]))
        callback = RewardFeedingEvalCallback(
            eval_env, n_eval_episodes=n_eval_episodes, eval_freq=freq, log_path=out_dir, deterministic=True,
            verbose=0, warn=False, normalize=normalize,
        )  # fmt: skip
        if resume is not None:
            checkpoint.restore_eval_callback(callback, resume)
        saver = checkpoint.RunCheckpoint(
            out_dir, callback, eval_env, key, total_steps=suite.steps,
            extra=lambda: {"critic_cached": result.critic_cached, "critic_time_s": result.critic_time_s,
                           "diagnostics": result.diagnostics, "resumed_at": result.resumed_at,
                           "elapsed_s": time.time() - start},
        )  # fmt: skip
        model.learn(suite.steps - model.num_timesteps, callback=[callback, saver], log_interval=max(1, freq // 2),
                    reset_num_timesteps=resume is None)  # fmt: skip
        if suite.steps % freq != 0:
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
    result.final_returns = [float(r) for r in returns[-1]]
    result.final_return = result.mean_returns[-1]
    result.wall_time_s = time.time() - start
    return result
