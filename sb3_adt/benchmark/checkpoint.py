"""
Checkpoints inside one benchmark run. A run of the ``cpu`` suite takes up to an hour on one core, longer than many
sittings have left; without a checkpoint a run stopped near its end starts again from step 0.

After every evaluation, :class:`RunCheckpoint` writes ``checkpoint/`` in the run's folder: the model zip (which holds
the optimizer and the training random state, so that ``load`` then ``learn(..., reset_num_timesteps=False)`` goes on
bit for bit) and ``state.json`` (the evaluations so far and the evaluation env's random generators). A run started
again finds it and goes on from that evaluation, and ends with the result an uninterrupted run would have had.
A d3rlpy peer run does the same through :class:`PeerCheckpoint`.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

CHECKPOINT_DIR = "checkpoint"
STATE_FILE = "state.json"


def _random_envs(env: gym.Env) -> list[gym.Env]:
    # The unwrapped env and the envs it holds (PointMaze and AntMaze drive an inner robot env with its own
    # generator); wrappers read their generators from these.
    base = env.unwrapped
    return [base, *(value for value in vars(base).values() if isinstance(value, gym.Env))]


def env_rng_states(env: gym.Env) -> list[dict[str, Any] | None]:
    """The state of every random generator an env's episodes draw from (None for one not created yet)."""
    states = []
    for inner in _random_envs(env):
        generator = getattr(inner, "_np_random", None)
        states.append(None if generator is None else generator.bit_generator.state)
    return states


def set_env_rng_states(env: gym.Env, states: list[dict[str, Any] | None]) -> None:
    """Put back the generators saved by :func:`env_rng_states` (on an env made from the same spec)."""
    envs = _random_envs(env)
    if len(envs) != len(states):
        raise ValueError(f"The checkpoint holds {len(states)} env generators, this env has {len(envs)}.")
    for inner, state in zip(envs, states, strict=True):
        if state is None:
            continue
        generator = np.random.Generator(getattr(np.random, state["bit_generator"])())
        generator.bit_generator.state = state
        inner._np_random = generator  # the generator that reset(seed=None) keeps drawing from


def load_checkpoint(run_dir: str | os.PathLike, key: dict[str, Any]) -> dict[str, Any] | None:
    """
    The checkpoint state of a run, or None when there is none or it was written with other settings (``key``:
    the run's algorithm, data, seed and budget), in which case the run starts from step 0.
    """
    directory = Path(run_dir) / CHECKPOINT_DIR
    path = directory / STATE_FILE
    if not path.exists():
        return None
    state = json.loads(path.read_text())
    if state.get("key") != json.loads(json.dumps(key, default=str)):
        print(f"[benchmark] {directory} was written with other settings: the run starts from step 0", flush=True)
        return None
    if not (directory / state["model"]).exists():
        return None
    state["model_path"] = str(directory / state["model"])
    return state


def restore_eval_callback(callback: EvalCallback, state: dict[str, Any]) -> None:
    """Give a new evaluation callback the evaluations of the checkpoint, so that the curve and ``npz`` go on."""
    callback.evaluations_timesteps = list(state["evaluations_timesteps"])
    callback.evaluations_results = [list(r) for r in state["evaluations_results"]]
    callback.evaluations_length = [list(r) for r in state["evaluations_length"]]
    callback.best_mean_reward = state["best_mean_reward"]
    callback.last_mean_reward = state["last_mean_reward"]
    # EvalCallback evaluates every eval_freq of its own calls: counted from the model's step, the next evaluation
    # falls where it would have without the interruption.
    callback.n_calls = int(state["num_timesteps"])


def _write_state(directory: Path, state: dict[str, Any], models: str) -> None:
    # The state names its model file, written before it: a stop between the two leaves the previous pair whole.
    tmp = directory / f"{STATE_FILE}.tmp"
    tmp.write_text(json.dumps(state, default=str))
    os.replace(tmp, directory / STATE_FILE)
    for old in directory.glob(models):
        if old.name != state["model"]:
            old.unlink(missing_ok=True)


def remove_checkpoint(run_dir: str | os.PathLike) -> None:
    """Delete a run's checkpoint (once its result is complete)."""
    shutil.rmtree(Path(run_dir) / CHECKPOINT_DIR, ignore_errors=True)


class RunCheckpoint(BaseCallback):
    """
    Write the run's checkpoint after each new evaluation of ``eval_callback`` (place it after that callback).

    :param run_dir: the run's folder (the checkpoint goes to ``run_dir/checkpoint``)
    :param eval_callback: the run's evaluation callback
    :param eval_env: the evaluation env (its generators are saved, so that the next episodes are the same)
    :param key: the run's settings; a checkpoint with another key is not resumed
    :param extra: returns more of the run's state to keep (critic time, diagnostics, time spent so far)
    :param total_steps: the run's last step (no checkpoint is written there: the run is complete)
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        eval_callback: EvalCallback,
        eval_env: gym.Env,
        key: dict[str, Any],
        extra: Callable[[], dict[str, Any]],
        total_steps: int,
    ) -> None:
        super().__init__()
        self.directory = Path(run_dir) / CHECKPOINT_DIR
        self.eval_callback = eval_callback
        self.eval_env = eval_env
        self.key = key
        self.extra = extra
        self.total_steps = total_steps
        self._saved = len(eval_callback.evaluations_results)

    def _on_step(self) -> bool:
        evaluated = len(self.eval_callback.evaluations_results)
        if evaluated > self._saved and self.num_timesteps < self.total_steps:
            self.save()
        self._saved = evaluated
        return True

    def save(self) -> None:
        """Write the model, then the state that names it, then remove the older models."""
        self.directory.mkdir(parents=True, exist_ok=True)
        name = f"model_{self.num_timesteps}.zip"
        self.model.save(self.directory / name)
        callback = self.eval_callback
        state = {
            **self.extra(),
            "key": self.key,
            "model": name,
            "num_timesteps": self.num_timesteps,
            "evaluations_timesteps": [int(t) for t in callback.evaluations_timesteps],
            "evaluations_results": [[float(r) for r in rs] for rs in callback.evaluations_results],
            "evaluations_length": [[int(n) for n in ns] for ns in callback.evaluations_length],
            "best_mean_reward": float(callback.best_mean_reward),
            "last_mean_reward": float(callback.last_mean_reward),
            "env_rng": env_rng_states(self.eval_env),
        }
        _write_state(self.directory, state, "model_*.zip")


class PeerCheckpoint:
    """
    The checkpoint of a d3rlpy peer run (:mod:`sb3_adt.benchmark.peers`), written after each evaluation: the whole
    algorithm pickled with cloudpickle (d3rlpy's own ``save_model`` leaves out the step counter, and its warm-up
    schedule is a lambda that plain pickle refuses), the global random states d3rlpy samples its batches and
    dropout from, and the evaluations so far with the evaluation env's generators.

    :param run_dir: the run's folder (the checkpoint goes to ``run_dir/checkpoint``)
    :param key: the run's settings; a checkpoint with another key is not resumed
    :param eval_env: the evaluation env
    :param extra: returns more of the run's state to keep (time spent so far)
    """

    def __init__(
        self, run_dir: str | os.PathLike, key: dict[str, Any], eval_env: gym.Env, extra: Callable[[], dict[str, Any]]
    ) -> None:
        self.run_dir, self.directory = Path(run_dir), Path(run_dir) / CHECKPOINT_DIR
        self.key, self.eval_env, self.extra = key, eval_env, extra
        self.resumed_at: list[int] = []
        self.elapsed_before = 0.0  # seconds the earlier sittings of the run took

    def load(self) -> tuple[Any, list[int], list[list[float]]] | None:
        """
        The algorithm, steps and returns of the last checkpoint, with the random states put back, or None. Call it
        after seeding and building, right before training goes on.
        """
        import cloudpickle
        import torch as th

        state = load_checkpoint(self.run_dir, self.key)
        if state is None:
            return None
        # Unpickling runs code: this reads only the file this run wrote in its own folder, named by its state.
        with open(state["model_path"], "rb") as f:
            algo, rng = cloudpickle.load(f)
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        th.set_rng_state(rng["torch"])
        set_env_rng_states(self.eval_env, state["env_rng"])
        self.resumed_at = [*state["resumed_at"], int(state["steps"][-1])]
        self.elapsed_before = float(state.get("elapsed_s", 0.0))
        return algo, [int(t) for t in state["steps"]], [list(r) for r in state["returns"]]

    def save(self, algo: Any, steps: list[int], returns: list[list[float]]) -> None:
        """Write the algorithm and random states, then the state that names them, then remove the older file."""
        import cloudpickle
        import torch as th

        self.directory.mkdir(parents=True, exist_ok=True)
        name = f"algo_{steps[-1]}.pkl"
        rng = {"numpy": np.random.get_state(), "python": random.getstate(), "torch": th.get_rng_state()}
        with open(self.directory / f"{name}.tmp", "wb") as f:
            cloudpickle.dump((algo, rng), f)
        os.replace(self.directory / f"{name}.tmp", self.directory / name)
        state = {
            **self.extra(), "key": self.key, "model": name, "steps": [int(t) for t in steps],
            "returns": [[float(r) for r in rs] for rs in returns], "resumed_at": self.resumed_at,
            "env_rng": env_rng_states(self.eval_env),
        }  # fmt: skip
        _write_state(self.directory, state, "algo_*.pkl")
