"""Pendulum-v1 dataset of mixed quality: an energy-pumping swing-up controller with per-episode action noise."""

from __future__ import annotations

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer
from minari.storage import get_dataset_path

DEFAULT_ID = "sb3_adt/pendulum-mixed-v0"


def swing_up_action(obs: np.ndarray) -> np.ndarray:
    """A swing-up controller: pump energy (``dE/dt = 3 u thetadot``) far from the top, PD control near it."""
    cos, sin, thdot = obs
    theta = np.arctan2(sin, cos)
    if cos > 0.85:
        u = -(10.0 * theta + 2.0 * thdot)
    else:
        energy = 0.5 * thdot**2 - 15.0 * (1.0 - cos)
        u = 2.0 * np.sign(thdot if abs(thdot) > 1e-3 else 1.0) * (1.0 if energy < 0 else -1.0)
    return np.array([np.clip(u, -2.0, 2.0)], dtype=np.float32)


def make_pendulum_dataset(
    dataset_id: str = DEFAULT_ID,
    n_episodes: int = 100,
    max_noise: float = 3.0,
    seed: int = 0,
    overwrite: bool = False,
) -> minari.MinariDataset:
    """
    Roll out the swing-up controller on ``Pendulum-v1`` with Gaussian action noise whose std is drawn per episode
    from ``[0, max_noise]``, so the data ranges from near-optimal to near-random episodes (200 steps each,
    truncated). Reference scores: the random policy (min) and the noiseless controller (max).

    :param dataset_id: Minari dataset id to create
    :param n_episodes: number of episodes
    :param max_noise: largest per-episode action noise std (the action range is [-2, 2])
    :param seed: seed of the env resets and of the noise
    :param overwrite: replace an existing dataset with this id
    """
    if get_dataset_path(dataset_id).exists():
        if not overwrite:
            raise FileExistsError(
                f"Dataset '{dataset_id}' already exists in the Minari storage; pass overwrite=True to replace it."
            )
        minari.delete_dataset(dataset_id)
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high

    def rollout(ep_seed: int, noise: float, random_policy: bool = False) -> EpisodeBuffer:
        obs, _ = env.reset(seed=ep_seed)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        done = False
        while not done:
            if random_policy:
                action = rng.uniform(low, high).astype(np.float32)
            else:
                action = np.clip(swing_up_action(obs) + noise * rng.standard_normal(1), low, high).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terms.append(bool(terminated))
            truncs.append(bool(truncated))
            done = terminated or truncated
        return EpisodeBuffer(
            observations=np.asarray(observations, dtype=np.float32), actions=np.asarray(actions),
            rewards=rewards, terminations=terms, truncations=truncs, infos={},
        )  # fmt: skip

    buffers = [rollout(seed * 100_003 + i, rng.uniform(0.0, max_noise)) for i in range(n_episodes)]
    ref_seeds = range(10**6, 10**6 + 5)
    ref_min = float(np.mean([sum(rollout(s, 0.0, random_policy=True).rewards) for s in ref_seeds]))
    ref_max = float(np.mean([sum(rollout(s, 0.0).rewards) for s in ref_seeds]))
    return minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        env="Pendulum-v1",
        eval_env="Pendulum-v1",
        algorithm_name="swing-up controller with per-episode Gaussian action noise",
        author="sb3_adt",
        author_email="sb3_adt@users.noreply.github.com",
        code_permalink="https://github.com/sb3-adt/sb3_adt/tree/main/sb3_adt/datasets/pendulum.py",
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        description="Pendulum-v1, swing-up controller with per-episode noise std uniform in [0, max_noise].",
        data_format="hdf5",
    )
