"""Minari datasets flattened once into contiguous arrays, with one set of state normalization statistics."""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, TypeGuard

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces
from minari.dataset.minari_storage import is_image_space

try:
    from minari.dataset._storages.hdf5_storage import HDF5Storage
except ImportError:  # Minari without its hdf5 extra (h5py)
    HDF5Storage = None

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")
#: The parts of a goal dict that describe the robot, whatever the goal: its ``observation`` and its
#: ``achieved_goal``. Both are needed: in AntMaze the ant's x, y are only in ``achieved_goal``.
ROBOT_KEYS = ("observation", "achieved_goal")
#: The state of a goal-conditioned algorithm (V-ADT, DT, IQL on goal data): the robot and the goal it must reach.
STATE_KEYS = (*ROBOT_KEYS, "desired_goal")
#: The state of the models saved by sb3_adt 0.1.0, which dropped ``achieved_goal`` (and so AntMaze's position).
LEGACY_STATE_KEYS = ("observation", "desired_goal")


class DatasetNotFoundError(FileNotFoundError):
    """A Minari dataset id that is not present in the local Minari storage."""


def is_goal_space(observation_space: spaces.Space) -> TypeGuard[spaces.Dict]:
    """Whether ``observation_space`` is a goal-env dict (``observation``, ``achieved_goal``, ``desired_goal``)."""
    return isinstance(observation_space, spaces.Dict) and all(k in observation_space.spaces for k in GOAL_KEYS)


def is_nested_goal_space(observation_space: spaces.Space) -> TypeGuard[spaces.Dict]:
    """Whether a goal dict has a part that is itself a dict (Kitchen's goals map each task to a Box)."""
    if not is_goal_space(observation_space):
        return False
    return any(isinstance(space, spaces.Dict) for space in observation_space.spaces.values())


def flatten_goal_space(observation_space: spaces.Space) -> spaces.Space:
    """
    The goal dict with every part that is a dict flattened into one Box by ``gymnasium.spaces.flatten_space``:
    its leaves concatenated in the order of the dict's keys (gymnasium sorts them), each leaf flattened in C order.
    Other spaces are returned unchanged. Datasets and envs (:class:`~sb3_adt.common.wrappers.FlattenGoalDict`)
    use this one order.
    """
    if not is_nested_goal_space(observation_space):
        return observation_space
    return spaces.Dict(
        {
            key: spaces.flatten_space(space) if isinstance(space, spaces.Dict) else space
            for key, space in observation_space.spaces.items()
        }
    )


def check_state_keys(state_keys: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``state_keys`` as a tuple, checked: parts of a goal dict, each once, in the order of ``STATE_KEYS``."""
    keys = tuple(state_keys)
    ordered = tuple(k for k in STATE_KEYS if k in keys)
    if not keys or len(set(keys)) != len(keys) or keys != ordered or "observation" not in keys:
        raise ValueError(
            f"state_keys must hold 'observation' and optionally 'achieved_goal' and 'desired_goal', each once and in "
            f"the order {STATE_KEYS}, got {keys}."
        )
    return keys


def state_space_dim(observation_space: spaces.Space, state_keys: tuple[str, ...] = STATE_KEYS) -> int:
    """
    Dimension of the flat state the critics and the transformer see: a Box's size, or for a goal dict the sizes of
    its ``state_keys`` parts (all three by default: ``[observation ; achieved_goal ; desired_goal]``).
    """
    if is_goal_space(observation_space):
        return sum(spaces.flatdim(observation_space[k]) for k in state_keys)
    if isinstance(observation_space, spaces.Box):
        return int(np.prod(observation_space.shape))
    raise ValueError(
        f"Unsupported observation space {observation_space}: sb3_adt needs a Box or a goal Dict with keys {GOAL_KEYS}."
    )


def observation_to_state(
    observation: np.ndarray | dict[str, np.ndarray], n_batch_dims: int = 1, state_keys: tuple[str, ...] = STATE_KEYS
) -> np.ndarray:
    """Flatten an observation (or a batch of them) into the state vector (the ``state_keys`` parts of a dict)."""
    if isinstance(observation, dict):
        parts = [np.asarray(observation[k]) for k in state_keys]
        lead = parts[0].shape[:n_batch_dims]
        return np.concatenate([p.reshape(*lead, -1) for p in parts], axis=-1).astype(np.float32)
    observation = np.asarray(observation, dtype=np.float32)
    return observation.reshape(*observation.shape[:n_batch_dims], -1)


def discounted_returns(
    rewards: np.ndarray, episode_starts: np.ndarray, episode_lengths: np.ndarray, gamma: float
) -> np.ndarray:
    """
    The discounted return from each row to its episode's end, ``G_t = r_t + gamma * G_{t+1}``, restarting at every
    episode (a time-limit cut ends the sum there).

    :param rewards: per-row rewards, (N,)
    :param episode_starts: first row of each episode, (E,)
    :param episode_lengths: rows of each episode, (E,)
    :param gamma: discount factor
    :return: ``G``, (N,) float64
    """
    returns = np.zeros(len(rewards), dtype=np.float64)
    for start, length in zip(episode_starts, episode_lengths, strict=True):
        running = 0.0
        for row in range(start + length - 1, start - 1, -1):
            running = float(rewards[row]) + gamma * running
            returns[row] = running
    return returns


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
        if dataset in gym.registry:
            # SB3's habit, PPO("MlpPolicy", "Pendulum-v1"): here the second argument is the dataset.
            raise DatasetNotFoundError(
                f"'{dataset}' is a Gymnasium env id, not a Minari dataset (none of that id is in {where}): the "
                "second argument of the sb3_adt algorithms is the dataset to learn from, and the env goes in env=, "
                f"e.g. VADT('TransformerPolicy', dataset='<minari id>', env='{dataset}'). `python -m sb3_adt.datasets "
                "list` shows the recipes that create a local dataset (pendulum for Pendulum-v1)."
            )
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
    ``parts`` and ``next_parts`` keep ``observation``, ``achieved_goal`` and ``desired_goal`` separately (a part
    that is a dict, as Kitchen's goals, flattened by :func:`flatten_goal_space`, which ``observation_space`` then
    describes) and ``states`` is ``[observation ; achieved_goal ; desired_goal]``; :meth:`state_arrays` gives the
    state of other ``state_keys``.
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

    def fingerprint(self) -> str:
        """
        A short hash of the data itself (states, actions, rewards, episode ends and lengths): equal for the same
        dataset made again by the same recipe, so that results kept from another sitting or machine can be checked
        to come from the same data.
        """
        digest = hashlib.sha256()
        for array in (self.states, self.actions, self.rewards, self.terminations, self.truncations,
                      self.episode_lengths):  # fmt: skip
            array = np.ascontiguousarray(array)
            digest.update(f"{array.dtype}{array.shape}".encode())
            digest.update(array.tobytes())
        return digest.hexdigest()[:16]

    def state_arrays(
        self, state_keys: tuple[str, ...] | None = None, rows: np.ndarray | slice = slice(None)
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        States and next states of ``rows`` made of the ``state_keys`` parts of goal dict observations (``states``
        and ``next_states`` themselves for Box observations, or when ``state_keys`` is None or ``STATE_KEYS``).
        """
        if not self.parts or state_keys is None or tuple(state_keys) == STATE_KEYS:
            return self.states[rows], self.next_states[rows]
        return (
            np.concatenate([self.parts[k][rows] for k in state_keys], axis=1),
            np.concatenate([self.next_parts[k][rows] for k in state_keys], axis=1),
        )

    def state_stats(
        self, state_keys: tuple[str, ...] | None = None, eps: float = 1e-3
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of the states (see :meth:`state_arrays`), the one normalization of critic and transformer."""
        states = self.state_arrays(state_keys)[0]
        return states.mean(0).astype(np.float32), (states.std(0) + eps).astype(np.float32)

    def episode_returns(self) -> np.ndarray:
        return np.add.reduceat(self.rewards, self.episode_starts) if self.n_steps else np.zeros(0)

    @classmethod
    def from_minari(cls, dataset: str | minari.MinariDataset, download: bool = False) -> OfflineData:
        """
        Flatten every episode of a Minari dataset once.

        Episodes are read in bulk from the dataset's Minari storage (hdf5 files directly, one read per field and
        episode; other storages through ``storage.get_episodes``), concatenated, then checked as whole arrays:

        - a dataset without episodes (or with only empty ones) is an error;
        - NaN or inf in observations, actions or rewards is an error naming the first such episode and the field;
        - actions outside the bounds of a Box action space are clipped to them, with a warning that gives the
          number of rows and the bounds (the transformer's tanh cannot produce them, and the critic would
          value actions the policy can never take).

        :param dataset: a Minari dataset id or a ``MinariDataset``
        :param download: download the id when it is not present locally
        """
        ds = load_minari(dataset, download=download)
        obs_space, act_space = flatten_goal_space(ds.observation_space), ds.action_space
        goal = is_goal_space(obs_space)
        if not goal and not isinstance(obs_space, spaces.Box):
            raise ValueError(
                f"Dataset '{ds.id}' has observation space {obs_space}; sb3_adt supports Box observations "
                f"and goal dicts with keys {GOAL_KEYS}."
            )
        keys = GOAL_KEYS if goal else ()
        episodes = [ep for ep in _read_episodes(ds, keys) if len(ep["actions"]) > 0]
        if goal:
            for ep in episodes:
                ep["observations"] = {k: _flatten_part(ep["observations"][k], ds.observation_space[k]) for k in keys}
        if not episodes:
            raise ValueError(
                f"Dataset '{ds.id}' has no non-empty episodes ({ds.total_episodes} episodes selected). "
                "Check the dataset id, or the condition of filter_episodes, and rebuild or download the dataset."
            )
        lengths = np.array([len(ep["actions"]) for ep in episodes], dtype=np.int64)
        ids = np.array([ep["id"] for ep in episodes], dtype=np.int64)
        n_steps = int(lengths.sum())
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        # Minari stores T+1 observations against T actions: row t pairs obs[t] with obs[t+1]. In the concatenated
        # observations, the step rows of episode e are shifted by e (one final observation per earlier episode).
        obs_rows = np.arange(n_steps) + np.repeat(np.arange(len(lengths)), lengths)
        obs_episode = np.repeat(np.arange(len(lengths)), lengths + 1)
        step_episode = np.repeat(np.arange(len(lengths)), lengths)

        def column(name: str, dtype: type) -> np.ndarray:
            return np.concatenate(
                [np.asarray(ep[name]).reshape(n, -1) for ep, n in zip(episodes, lengths, strict=True)]
            ).astype(dtype, copy=False)

        if goal:
            raw = {k: _concat_rows([ep["observations"][k] for ep in episodes]) for k in keys}
            for k in keys:
                _check_finite(ds.id, f"observations['{k}']", raw[k], obs_episode, ids)
            parts = {k: v[obs_rows] for k, v in raw.items()}
            next_parts = {k: v[obs_rows + 1] for k, v in raw.items()}
            states = np.concatenate([parts[k] for k in STATE_KEYS], axis=1)
            next_states = np.concatenate([next_parts[k] for k in STATE_KEYS], axis=1)
        else:
            flat = _concat_rows([ep["observations"] for ep in episodes])
            _check_finite(ds.id, "observations", flat, obs_episode, ids)
            states, next_states = flat[obs_rows], flat[obs_rows + 1]
            parts, next_parts = {}, {}
        actions = column("actions", np.float32)
        rewards = column("rewards", np.float32).reshape(n_steps)
        _check_finite(ds.id, "actions", actions, step_episode, ids)
        _check_finite(ds.id, "rewards", rewards, step_episode, ids)
        if isinstance(act_space, spaces.Box) and actions.shape[1] == int(np.prod(act_space.shape)):
            _clip_actions(ds.id, actions, act_space)
        try:
            env_spec = ds.spec.env_spec
        except AttributeError:
            env_spec = None
        return cls(
            observation_space=obs_space,
            action_space=act_space,
            states=states,
            next_states=next_states,
            actions=actions,
            rewards=rewards,
            terminations=column("terminations", bool).reshape(n_steps),
            truncations=column("truncations", bool).reshape(n_steps),
            timesteps=(np.arange(n_steps) - np.repeat(starts, lengths)).astype(np.int64),
            episode_ids=ids,
            episode_starts=starts,
            episode_lengths=lengths,
            parts=parts,
            next_parts=next_parts,
            dataset_id=ds.id,
            env_spec=env_spec,
        )


def _flatten_part(value: np.ndarray | dict[str, Any], space: spaces.Space) -> np.ndarray:
    """
    One part of a goal dict's episode observations as a (T+1, features) array; a dict part (Kitchen's goals, one
    Box per task) is flattened in the order of ``gymnasium.spaces.flatten_space`` (its space's key order).
    """
    if isinstance(space, spaces.Dict):
        if not isinstance(value, dict) or set(value) != set(space.spaces):
            found = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise ValueError(f"Episode observations do not match the space {space}: found {found}.")
        parts = [_flatten_part(value[k], s) for k, s in space.spaces.items()]
        return np.concatenate(parts, axis=1)
    value = np.asarray(value)
    return value.reshape(len(value), -1)


def _concat_rows(arrays: list[np.ndarray]) -> np.ndarray:
    """Per-episode arrays of any per-step shape as one float32 (rows, features) array."""
    return np.concatenate([np.asarray(a).reshape(len(a), -1) for a in arrays]).astype(np.float32, copy=False)


def _check_finite(dataset_id: str, name: str, values: np.ndarray, row_episode: np.ndarray, ids: np.ndarray) -> None:
    """Raise on NaN or inf in ``values``, naming the first episode (Minari id) that holds one and the field."""
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        episodes = ids[np.unique(row_episode[bad])]
        more = f" (and {len(episodes) - 1} more episodes)" if len(episodes) > 1 else ""
        raise ValueError(
            f"Dataset '{dataset_id}', episode {episodes[0]}: {name} contain NaN or inf{more}. "
            "Remove or repair those episodes (e.g. with minari's filter_episodes) before training."
        )


def _clip_actions(dataset_id: str, actions: np.ndarray, action_space: spaces.Box) -> None:
    """Clip, in place and with a warning, the actions that lie outside the bounds of ``action_space``."""
    low = np.broadcast_to(action_space.low, action_space.shape).reshape(-1).astype(np.float32)
    high = np.broadcast_to(action_space.high, action_space.shape).reshape(-1).astype(np.float32)
    outside = ((actions < low) | (actions > high)).any(axis=1)
    n_outside = int(outside.sum())
    if n_outside:
        warnings.warn(
            f"Dataset '{dataset_id}': {n_outside} of {len(actions)} action rows lie outside the action space "
            f"bounds (low {low.tolist()}, high {high.tolist()}); they are clipped to the bounds. Clip the actions "
            "when recording the dataset to silence this warning.",
            stacklevel=3,
        )
        np.clip(actions, low, high, out=actions)


def _read_episodes(ds: minari.MinariDataset, obs_keys: tuple[str, ...]) -> Iterator[dict[str, Any]]:
    """
    The selected episodes of ``ds`` as dicts of arrays in Minari's layout (``id``, ``observations``, ``actions``,
    ``rewards``, ``terminations``, ``truncations``), without their infos.

    Minari's hdf5 storage spends most of its time per episode in h5py's high-level API and in decoding infos, which
    h5py's low-level calls skip (``speed/bench_flatten.py``; the figures are in BENCHMARKS.md). Anything else
    (arrow storage, JPEG-encoded images) goes through the storage's own ``get_episodes``.

    :param ds: the Minari dataset (its ``episode_indices`` select the episodes)
    :param obs_keys: for dict observations, the keys to read
    """
    storage = ds.storage
    file_path = getattr(storage, "_file_path", None)
    obs_spaces = [ds.observation_space[k] for k in obs_keys] if obs_keys else [ds.observation_space]
    jpeg = storage.jpeg_encoding and any(is_image_space(s) for s in (*obs_spaces, ds.action_space))
    if HDF5Storage is not None and isinstance(storage, HDF5Storage) and file_path is not None and not jpeg:
        return _read_hdf5_episodes(file_path, ds.episode_indices, {k: ds.observation_space[k] for k in obs_keys})
    return iter(storage.get_episodes(ds.episode_indices))


def _hdf5_names(prefix: str, space: spaces.Space) -> Any:
    """The hdf5 dataset name of a Box observation part, or a dict of them for a dict part (Minari nests groups)."""
    if isinstance(space, spaces.Dict):
        return {key: _hdf5_names(f"{prefix}/{key}", sub) for key, sub in space.spaces.items()}
    return prefix.encode()


def _read_hdf5_episodes(
    file_path: str, indices: np.ndarray, obs_spaces: dict[str, spaces.Space]
) -> Iterator[dict[str, Any]]:
    import h5py

    # Each field keeps the dtype of its first episode: HDF5 converts any other on reading, and asking every
    # dataset for its type costs as much as reading it.
    dtypes: dict[bytes, np.dtype] = {}

    def read(group: Any, name: bytes) -> np.ndarray:
        dataset = h5py.h5d.open(group, name)
        dtype = dtypes.get(name)
        if dtype is None:
            dtype = dtypes[name] = dataset.dtype
        out = np.empty(dataset.shape, dtype)
        if out.size:
            dataset.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
        return out

    def read_part(group: Any, names: Any) -> Any:
        if isinstance(names, dict):
            return {key: read_part(group, sub) for key, sub in names.items()}
        return read(group, names)

    fields = (b"actions", b"rewards", b"terminations", b"truncations")
    obs_names = {k: _hdf5_names(f"observations/{k}", space) for k, space in obs_spaces.items()}
    with h5py.File(file_path, "r") as file:
        for index in indices:
            # Objects are opened relative to their episode's group, one episode at a time: HDF5 slows down a lot
            # with thousands of open objects, and paths from the root search the file's large root group.
            group = h5py.h5g.open(file.id, f"episode_{index}".encode())
            episode: dict[str, Any] = {"id": int(index)}
            for name in fields:
                episode[name.decode()] = read(group, name)
            if obs_names:
                episode["observations"] = {k: read_part(group, names) for k, names in obs_names.items()}
            else:
                episode["observations"] = read(group, b"observations")
            yield episode
