"""
The benchmark's cache of pretrained critics: one file per (critic class, dataset, seed, critic settings), so that
algorithms whose critics are the same (V-ADT and IQL; G-ADT and HIQL) share one pretrained critic, with its
optimizers, and a pretraining stopped part-way goes on from its last partial save. A lock file lets one run train
a shared critic while the others that need it wait.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

from sb3_adt.benchmark.budget import CPUClock

#: The algorithm attributes that shape a pretrained critic (and G-ADT's and HIQL's high-level policy, trained with
#: it). Two models whose values agree on all of those present, on the same data and seed, train the same critic.
CRITIC_ATTRIBUTES = (
    "gamma", "expectile", "reward_scale", "reward_shift", "critic_batch_size", "critic_steps", "critic_learning_rate",
    "critic_polyak", "critic_net_arch", "way_steps", "p_curr", "p_traj", "p_random", "high_level_goals",
    "goal_radius", "high_level_net_arch", "high_level_beta", "bf16",
)  # fmt: skip


def critic_key(model: Any, dataset_id: str, seed: int, critic_cpu_s: float | None = None) -> str:
    """
    The name of a model's pretrained critic in the cache: its critic class, the data, the seed, the settings, and
    for a critic pretrained for a CPU time rather than a number of steps, that time.
    """
    settings = {name: getattr(model, name) for name in CRITIC_ATTRIBUTES if hasattr(model, name)}
    if critic_cpu_s is not None:
        settings["critic_cpu_s"] = round(float(critic_cpu_s), 3)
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


def pretrain_or_load_critic(
    model: Any,
    cache_dir: str | os.PathLike,
    dataset_id: str,
    seed: int,
    clock: CPUClock | None = None,
    critic_cpu_s: float | None = None,
) -> bool:
    """
    Load the model's critic from ``cache_dir`` when a model with the same critic settings has trained it on this
    dataset and seed; otherwise pretrain it and store it there. Returns whether it came from the cache.

    With a ``clock``, the critic pretrains until the clock has spent ``critic_cpu_s``, and the CPU seconds and
    steps it took are stored beside it (``<name>.json``): a run that loads it is charged those seconds.
    """
    import torch as th
    from stable_baselines3.common.save_util import recursive_getattr

    timed = clock is not None and critic_cpu_s is not None
    path = Path(cache_dir) / f"{critic_key(model, dataset_id, seed, critic_cpu_s if timed else None)}.pt"
    spent = path.with_suffix(".json")
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = _critic_state_keys(model)
    lock = path.with_suffix(".lock")
    # One run trains a shared critic while the others that need it wait for it, instead of training it twice.
    while not path.exists() and not _take_lock(lock):
        time.sleep(5.0)
    if path.exists():
        if timed and not spent.exists():
            raise ValueError(
                f"The cached critic {path} has no record of the CPU time its pretraining took ({spent.name}), which "
                f"a run under a CPU budget is charged: put that file back beside it (it is written with the critic), "
                f"or delete {path.name} to pretrain the critic again."
            )
        state = th.load(path, map_location=model.device, weights_only=True)
        # Since the critic's optimizers are cached with it: {"policy": weights, "optimizers": states}; a file of
        # weights alone is an older cache's, whose runs fine-tune with fresh Adam moments.
        weights, optimizers = (state["policy"], state["optimizers"]) if "optimizers" in state else (state, {})
        missing = set(keys) - set(weights)
        if missing:
            raise ValueError(f"The cached critic {path} lacks {sorted(missing)[:3]}; delete it to retrain it.")
        model.policy.load_state_dict({k: weights[k] for k in keys}, strict=False)
        for name, optimizer_state in optimizers.items():
            recursive_getattr(model, name).load_state_dict(optimizer_state)
        if clock is not None and critic_cpu_s is not None:
            record = json.loads(spent.read_text())
            clock.charge(record["cpu_s"])
            model.critic_steps = int(record["steps"])
        model._critic_num_timesteps = model.critic_steps
        model.critic_pretrained = True
        return True
    # A pretraining stopped part-way (the HIQL critic takes 20-45 minutes) goes on from its last partial save; a
    # timed one is minutes long and starts again.
    partial = path.with_suffix(".partial.pt")
    try:
        if clock is not None and critic_cpu_s is not None:
            before, end = clock.spent(), critic_cpu_s
            model.pretrain_critic(stop=lambda: clock.spent() >= end)
            spent.write_text(json.dumps({"cpu_s": clock.spent() - before, "steps": int(model.critic_steps)}))
        else:
            if partial.exists():
                _load_partial_critic(model, partial)
            model.pretrain_critic(checkpoint=lambda m: _save_partial_critic(m, partial, keys),
                                  checkpoint_every=max(1, model.critic_steps // 20))  # fmt: skip
        # Written under another name and renamed, so that a run interrupted while writing leaves no half file.
        th.save(_critic_state(model, keys), f"{path}.tmp")
        os.replace(f"{path}.tmp", path)
        partial.unlink(missing_ok=True)
    finally:
        lock.unlink(missing_ok=True)
    return False


def _critic_state(model: Any, keys: list[str]) -> dict[str, Any]:
    """
    The critic's weights (targets and high-level policy included) and its optimizers' states: a run that loads a
    cached critic fine-tunes it online from the Adam moments that a run pretraining it itself has.
    """
    from stable_baselines3.common.save_util import recursive_getattr

    own = model.policy.state_dict()
    return {
        "policy": {k: own[k].detach().clone() for k in keys},
        "optimizers": {name: recursive_getattr(model, name).state_dict() for name in model._critic_optimizer_names()},
    }


def _save_partial_critic(model: Any, path: Path, keys: list[str]) -> None:
    # The critic's weights (targets and high-level policy included), its optimizers, its step and its random
    # state: what pretrain_critic needs to go on exactly.
    import torch as th

    state = {
        **_critic_state(model, keys),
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
    """
    Create ``lock`` (host, pid and Ray node inside) unless a live process holds it; a dead holder's lock is taken
    over: a process of this host that no longer runs, or one on a Ray node that died (on another host).
    """
    import socket

    from sb3_adt.benchmark import cluster

    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        try:
            host, pid, *node = lock.read_text().split()
            dead = (
                not _alive(int(pid)) if host == socket.gethostname() else bool(node) and not cluster.node_alive(node[0])
            )
        except (OSError, ValueError):
            return False
        if dead:
            lock.unlink(missing_ok=True)  # left by an interrupted sitting, or by a run lost with its node
        return False
    with os.fdopen(fd, "w") as f:
        f.write(" ".join([socket.gethostname(), str(os.getpid()), cluster.node_info().get("node_id", "")]).strip())
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
