"""Small real Minari datasets built with Minari's own API, for the tests."""

from __future__ import annotations

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer


def random_rollouts(env_id: str, n_episodes: int, max_steps: int, seed: int = 0, **make_kwargs) -> list[EpisodeBuffer]:
    """Episodes of a uniform random policy on a real env, as Minari episode buffers."""
    env = gym.make(env_id, max_episode_steps=max_steps, **make_kwargs)
    env.action_space.seed(seed)
    buffers = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terms.append(bool(terminated))
            truncs.append(bool(truncated))
            done = terminated or truncated
        if isinstance(observations[0], dict):
            stacked = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
        else:
            stacked = np.stack(observations)
        buffers.append(EpisodeBuffer(observations=stacked, actions=np.stack(actions), rewards=rewards,
                                     terminations=terms, truncations=truncs, infos={}))  # fmt: skip
    env.close()
    return buffers


def make_dataset(dataset_id: str, env_id: str, buffers: list[EpisodeBuffer]) -> minari.MinariDataset:
    return minari.create_dataset_from_buffers(
        dataset_id=dataset_id, buffer=buffers, env=env_id, author="tests", author_email="tests@example.org",
        code_permalink="https://example.org/tests", algorithm_name="random", data_format="hdf5",
    )  # fmt: skip
