"""Minari datasets flattened once into contiguous arrays, with one set of state normalization statistics."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import minari
import numpy as np
from gymnasium import spaces

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


class DatasetNotFoundError(FileNotFoundError):
    """A Minari dataset id that is not present in the local Minari storage."""


def is_goal_space(observation_space: spaces.Space) -> bool:
    """Whether ``observation_space`` is a goal-env dict (``observation``, ``achieved_goal``, ``desired_goal``)."""
    return isinstance(observation_space, spaces.Dict) and all(k in observation_space.spaces for k in GOAL_KEYS)


def state_space_dim(observation_space: spaces.Space) -> int:
    """Dimension of the flat state the critic and transformer see (``[observation ; desired_goal]`` for goals)."""
    if is_goal_space(observation_space):
        return int(np.prod(observation_space["observation"].shape) + np.prod(observation_space["desired_goal"].shape))
    if isinstance(observation_space, spaces.Box):
        return int(np.prod(observation_space.shape))
    raise ValueError(
        f"Unsupported observation space {observation_space}: sb3_adt needs a Box or a goal Dict with keys {GOAL_KEYS}."
    )


def observation_to_state(observation: np.ndarray | dict[str, np.ndarray], n_batch_dims: int = 1) -> np.ndarray:
    """Flatten an observation (or a batch of them) into the state vector ``[observation ; desired_goal]``."""
    if isinstance(observation, dict):
        parts = [np.asarray(observation[k]) for k in ("observation", "desired_goal")]
        lead = parts[0].shape[:n_batch_dims]
        return np.concatenate([p.reshape(*lead, -1) for p in parts], axis=-1).astype(np.float32)
    observation = np.asarray(observation, dtype=np.float32)
    return observation.reshape(*observation.shape[:n_batch_dims], -1)


def load_minari(dataset: str | minari.MinariDataset, download: bool = False) -> minari.MinariDataset:
    """
    Return a ``MinariDataset`` for an id or pass one through.

    :param dataset: a Minari dataset id (``"D4RL/pointmaze/large-v2"``) or a ``MinariDataset``
    :param download: download the id from Minari's remote storage when it is not present locally
    """
    if isinstance(dataset, minari.MinariDataset):
        return dataset
    if not isinstance(dataset, str):
        raise TypeError(f"dataset must be a Minari dataset id or a minari.MinariDataset, got {type(dataset).__name__}")
    if not download and dataset not in minari.list_local_datasets():
        where = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
        raise DatasetNotFoundError(
            f"Minari dataset '{dataset}' is not in the local Minari storage ({where}). "
            f"Download it with `minari download {dataset}` (or `minari.download_dataset('{dataset}')`, or pass "
            f"`download=True`), or create a local one with `python -m sb3_adt.datasets list` to see the recipes."
        )
    return minari.load_dataset(dataset, download=download)


@dataclass
class OfflineData:
    """
    A Minari dataset flattened into contiguous per-step arrays.

    Row ``i`` is the transition ``(observations[i], actions[i], rewards[i], next_observations[i])``; episode ``e``
    occupies rows ``episode_starts[e] : episode_starts[e] + episode_lengths[e]``. For goal dict observations,
    ``parts`` and ``next_parts`` keep ``observation``, ``achieved_goal`` and ``desired_goal`` separately and
    ``states`` is ``[observation ; desired_goal]``.
    """

    observation_space: spaces.Space
    action_space: spaces.Space
    states: np.ndarray
    next_states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    timesteps: np.ndarray
    episode_ids: np.ndarray
    episode_starts: np.ndarray
    episode_lengths: np.ndarray
    parts: dict[str, np.ndarray] = field(default_factory=dict)
    next_parts: dict[str, np.ndarray] = field(default_factory=dict)
    dataset_id: str | None = None
    env_spec: object | None = None

    @property
    def n_steps(self) -> int:
        return len(self.actions)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_lengths)

    @property
    def step_episode(self) -> np.ndarray:
        """Episode index (0..n_episodes-1) of every row."""
        return np.repeat(np.arange(self.n_episodes), self.episode_lengths)

    def state_stats(self, eps: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of the states, the one normalization shared by critic and transformer."""
        return self.states.mean(0).astype(np.float32), (self.states.std(0) + eps).astype(np.float32)

    def episode_returns(self) -> np.ndarray:
        return np.add.reduceat(self.rewards, self.episode_starts) if self.n_steps else np.zeros(0)

    @classmethod
    def from_minari(cls, dataset: str | minari.MinariDataset, download: bool = False) -> OfflineData:
        """
        Flatten every episode of a Minari dataset once.

        :param dataset: a Minari dataset id or a ``MinariDataset``
        :param download: download the id when it is not present locally
        """
        ds = load_minari(dataset, download=download)
        obs_space, act_space = ds.observation_space, ds.action_space
        goal = is_goal_space(obs_space)
        if not goal and not isinstance(obs_space, spaces.Box):
            raise ValueError(
                f"Dataset '{ds.id}' has observation space {obs_space}; sb3_adt supports Box observations "
                f"and goal dicts with keys {GOAL_KEYS}."
            )
        keys = GOAL_KEYS if goal else ()
        obs_chunks, next_chunks = [], []
        part_chunks = {k: [] for k in keys}
        next_part_chunks = {k: [] for k in keys}
        act, rew, term, trunc, ids, lengths = [], [], [], [], [], []
        for ep in ds.iterate_episodes():
            n = len(ep.actions)
            if n == 0:
                continue
            # Minari stores T+1 observations against T actions: row t pairs obs[t] with obs[t+1].
            if goal:
                for k in keys:
                    part = np.asarray(ep.observations[k], dtype=np.float32).reshape(n + 1, -1)
                    part_chunks[k].append(part[:-1])
                    next_part_chunks[k].append(part[1:])
                flat = observation_to_state({k: ep.observations[k] for k in keys}, 1)
            else:
                flat = np.asarray(ep.observations, dtype=np.float32).reshape(n + 1, -1)
            obs_chunks.append(flat[:-1])
            next_chunks.append(flat[1:])
            act.append(np.asarray(ep.actions, dtype=np.float32).reshape(n, -1))
            rew.append(np.asarray(ep.rewards, dtype=np.float32).reshape(n))
            term.append(np.asarray(ep.terminations, dtype=bool).reshape(n))
            trunc.append(np.asarray(ep.truncations, dtype=bool).reshape(n))
            ids.append(ep.id)
            lengths.append(n)
            for name, arr in (("observations", flat), ("actions", act[-1]), ("rewards", rew[-1])):
                if not np.all(np.isfinite(arr)):
                    raise ValueError(
                        f"Dataset '{ds.id}', episode {ep.id}: {name} contain NaN or inf. "
                        "Remove or repair that episode (e.g. with minari's filter_episodes) before training."
                    )
        if not lengths:
            raise ValueError(f"Dataset '{ds.id}' has no non-empty episodes.")
        lengths = np.asarray(lengths, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        timesteps = (np.arange(lengths.sum()) - np.repeat(starts, lengths)).astype(np.int64)
        try:
            env_spec = ds.spec.env_spec
        except AttributeError:
            env_spec = None
        return cls(
            observation_space=obs_space,
            action_space=act_space,
            states=np.concatenate(obs_chunks),
            next_states=np.concatenate(next_chunks),
            actions=np.concatenate(act),
            rewards=np.concatenate(rew),
            terminations=np.concatenate(term),
            truncations=np.concatenate(trunc),
            timesteps=timesteps,
            episode_ids=np.asarray(ids, dtype=np.int64),
            episode_starts=starts,
            episode_lengths=lengths,
            parts={k: np.concatenate(v) for k, v in part_chunks.items()},
            next_parts={k: np.concatenate(v) for k, v in next_part_chunks.items()},
            dataset_id=ds.id,
            env_spec=env_spec,
        )
