"""
The true discounted value of a policy from given start states, by rolling it out in an env whose state can be set
exactly (the stitch task, Pendulum): what FQE's estimate is checked against.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_adt.common.offline_algorithm import OfflineAlgorithm


def _place_stitch(env: gym.Env, observation: np.ndarray) -> np.ndarray:
    env.unwrapped._position = np.asarray(observation, dtype=np.float64).copy()  # type: ignore[attr-defined]
    return env.unwrapped._obs()  # type: ignore[attr-defined]


def _place_pendulum(env: gym.Env, observation: np.ndarray) -> np.ndarray:
    cos, sin, velocity = np.asarray(observation, dtype=np.float64)
    env.unwrapped.state = np.array([np.arctan2(sin, cos), velocity])  # type: ignore[attr-defined]
    return env.unwrapped._get_obs()  # type: ignore[attr-defined]


#: How to put an env of each id into the state an observation describes (both observations are the full state).
PLACERS: dict[str, Callable[[gym.Env, np.ndarray], np.ndarray]] = {
    "sb3_adt/Stitch-v0": _place_stitch,
    "Pendulum-v1": _place_pendulum,
}


def rollout_values(
    model: OfflineAlgorithm,
    env_id: str,
    initial_observations: np.ndarray,
    gamma: float,
    horizon: int,
    env_kwargs: dict[str, Any] | None = None,
) -> np.ndarray:
    """
    The discounted return ``sum_t gamma^t r_t`` of ``model``'s policy from each initial observation, over
    ``horizon`` steps without the env's time limit (``gamma ** horizon`` bounds the part left out), or until a
    termination. The envs step together, so a transformer acts on its own context as in ``evaluate_policy``.

    :param model: the model (its ``predict``; DT's gets the rewards)
    :param env_id: an env id of :data:`PLACERS` (its state is set from the observation)
    :param initial_observations: (E, obs_dim) start observations, e.g. a dataset's first states
    :param gamma: discount factor
    :param horizon: steps rolled out
    :param env_kwargs: arguments of ``gym.make``
    :return: (E,) discounted returns
    """
    if env_id not in PLACERS:
        raise ValueError(f"No way to set the state of {env_id!r}: rollout_values knows {sorted(PLACERS)}.")
    envs = [gym.make(env_id, **(env_kwargs or {})).unwrapped for _ in initial_observations]
    observations = []
    for i, (env, observation) in enumerate(zip(envs, initial_observations, strict=True)):
        env.reset(seed=i)
        observations.append(PLACERS[env_id](env, observation))
    obs = np.stack(observations).astype(np.float32)
    n = len(envs)
    takes_rewards = "rewards" in inspect.signature(model.predict).parameters
    values, discount = np.zeros(n), np.ones(n)
    alive, rewards, state = np.ones(n, dtype=bool), np.zeros(n, dtype=np.float32), None
    for t in range(horizon):
        extra = {"rewards": rewards} if takes_rewards else {}
        actions, state = model.predict(obs, state=state, episode_start=np.full(n, t == 0), **extra)  # type: ignore[arg-type]
        for i, env in enumerate(envs):
            if not alive[i]:
                continue
            next_obs, reward, terminated, _, _ = env.step(actions[i])
            values[i] += discount[i] * float(reward)
            rewards[i], obs[i] = reward, next_obs
            alive[i] = not terminated
        discount *= gamma
        if not alive.any():
            break
    for env in envs:
        env.close()
    return values
