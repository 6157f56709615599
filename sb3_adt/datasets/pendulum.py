"""Pendulum-v1 datasets: an energy-pumping swing-up controller (or a weak one) with per-episode action noise."""

from __future__ import annotations

from typing import cast

import gymnasium as gym
import minari
import numpy as np

from sb3_adt.datasets._writer import check_can_write, evaluate_returns, make_episode_buffer, recipe, write_dataset

DEFAULT_ID = "sb3_adt/pendulum-mixed-v0"


def swing_up_action(obs: np.ndarray) -> np.ndarray:
    """A swing-up controller: pump energy (``dE/dt = 3 u thetadot``) far from the top, PD control near it."""
    cos, sin, thdot = obs
    theta = np.arctan2(sin, cos)
    if cos > 0.85:
        u = -(10.0 * theta + 2.0 * thdot)
        return np.array([np.clip(u, -2.0, 2.0)], dtype=np.float32)
    return pump_action(obs)


def pump_action(obs: np.ndarray) -> np.ndarray:
    """A weak controller: the swing-up controller's energy pumping everywhere, so it never holds the top."""
    cos, _, thdot = obs
    energy = 0.5 * thdot**2 - 15.0 * (1.0 - cos)
    return np.array([2.0 * np.sign(thdot if abs(thdot) > 1e-3 else 1.0) * (1.0 if energy < 0 else -1.0)], np.float32)


@recipe
def make_pendulum_dataset(
    dataset_id: str = DEFAULT_ID,
    n_episodes: int = 100,
    max_noise: float = 3.0,
    seed: int = 0,
    controller: str = "swing-up",
    torque_limit: float = 2.0,
    overwrite: bool = False,
) -> minari.MinariDataset:
    """
    Roll out a controller (the swing-up one by default) on ``Pendulum-v1`` with Gaussian action noise whose std is
    drawn per episode from ``[0, max_noise]``, so the data ranges from the controller's level to near-random
    episodes (200 steps each, truncated). Reference scores: the random policy (min) and the noiseless swing-up
    controller (max).

    :param dataset_id: Minari dataset id to create
    :param n_episodes: number of episodes
    :param max_noise: largest per-episode action noise std (the action range is [-2, 2])
    :param seed: seed of the env resets and of the noise
    :param controller: ``"swing-up"`` (:func:`swing_up_action`) or ``"pump"`` (:func:`pump_action`: a weak
        controller that swings the pendulum up but never holds it there, whose data leaves a policy room to improve
        online; its reference max is still the swing-up controller's)
    :param torque_limit: the controller's torques are clipped to ``[-torque_limit, torque_limit]`` before the noise
        (the env's own limit is 2): a timid controller whose data shows a policy no large torque, so that an offline
        policy, which keeps to the data's actions, leaves room to improve online
    :param overwrite: replace an existing dataset with this id
    """
    controllers = {"swing-up": swing_up_action, "pump": pump_action}
    if controller not in controllers:
        raise ValueError(f"controller must be one of {sorted(controllers)}, got {controller!r}")
    if not 0.0 < torque_limit <= 2.0:
        raise ValueError(f"torque_limit must be in (0, 2] (Pendulum-v1's largest torque is 2), got {torque_limit}")
    act = controllers[controller]
    existing = check_can_write(dataset_id, overwrite)
    if existing is not None:
        return existing
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    action_space = cast(gym.spaces.Box, env.action_space)
    low, high = action_space.low, action_space.high
    episodes = []
    for episode in range(n_episodes):
        noise = rng.uniform(0.0, max_noise)
        obs, _ = env.reset(seed=seed * 100_003 + episode)
        observations, actions, rewards, truncations = [obs], [], [], []
        done = False
        while not done:
            action = np.clip(
                np.clip(act(obs), -torque_limit, torque_limit) + noise * rng.standard_normal(1), low, high
            ).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            truncations.append(bool(truncated))
            done = terminated or truncated
        episodes.append(make_episode_buffer(
            episode, np.stack(observations), np.stack(actions), np.asarray(rewards), np.zeros(len(rewards), bool),
            np.asarray(truncations), seed=seed * 100_003 + episode,
        ))  # fmt: skip
    n_ref = 5
    timid = f" (torques clipped to {torque_limit})" if torque_limit < 2.0 else ""
    ref_min = evaluate_returns(env, None, n_ref, seed=10**6 + seed).mean()
    ref_max = evaluate_returns(env, swing_up_action, n_ref, seed=10**6 + seed).mean()
    return write_dataset(
        dataset_id,
        episodes,
        env="Pendulum-v1",
        eval_env="Pendulum-v1",
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        algorithm_name=f"{controller} controller{timid} with per-episode Gaussian action noise",
        description=f"Pendulum-v1, {controller} controller{timid} with per-episode noise std uniform in "
        f"[0, {max_noise}]. "
        f"{n_episodes} episodes of 200 steps, truncations only. Reference scores over {n_ref} episodes: random "
        "actions (min), the noiseless controller (max).",
        num_episodes_average_score=n_ref,
        overwrite=overwrite,
    )
