"""
The replay buffer of offline-to-online fine-tuning (:mod:`sb3_adt.common.online`): the env's completed episodes,
first in first out, and the samplers that mix its rows with the offline dataset's in a fixed ratio.

The buffer never holds the offline dataset: the dataset stays in its own arrays, which nothing here writes, and a
batch takes :func:`online_count` rows from the buffer (a share that ramps up to ``online_fraction`` as the buffer
fills) and the rest from the dataset.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.samplers import SegmentSampler, TransitionSampler

#: Copies of a row that training holds besides the buffer's own (the flat copy a sampler is built from, and the
#: sampler's tensors for the critic and for the actor), for the memory estimate of :func:`check_buffer_memory`.
SAMPLER_COPIES = 3


def row_bytes(state_dim: int, action_dim: int) -> int:
    """Bytes per step of the buffer's arrays: state and next state, action, reward (float32), two flags, timestep."""
    return 4 * (2 * state_dim + action_dim + 1) + 2 + 8


def available_memory() -> int | None:
    """The memory available to a new allocation, in bytes (psutil, else /proc/meminfo, else sysconf; None: unknown)."""
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        pass
    try:
        with open("/proc/meminfo") as file:
            for line in file:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_buffer_memory(buffer_size: int, state_dim: int, action_dim: int, available: int | None = None) -> int:
    """
    Refuse a ``buffer_size`` whose arrays, with the copies training makes of them, would not fit in the memory
    available now. The estimate is ``buffer_size * row_bytes * (1 + SAMPLER_COPIES)``.

    :param buffer_size: steps the buffer holds
    :param state_dim: dimension of the flat state
    :param action_dim: dimension of the action
    :param available: bytes available (default: :func:`available_memory`)
    :return: the estimate, in bytes
    """
    needed = buffer_size * row_bytes(state_dim, action_dim) * (1 + SAMPLER_COPIES)
    available = available_memory() if available is None else available
    if available is not None and needed > available:
        raise MemoryError(
            f"buffer_size={buffer_size:,} needs about {needed / 2**30:.2f} GiB (the buffer's arrays, "
            f"{row_bytes(state_dim, action_dim)} bytes per step, and {SAMPLER_COPIES} copies that training makes of "
            f"them), but only {available / 2**30:.2f} GiB of memory is available. Pass a smaller buffer_size."
        )
    return needed


class OnlineBuffer:
    """
    The completed episodes of the env, first in first out, at most ``buffer_size`` steps: adding an episode that
    does not fit drops the oldest whole episodes (an episode longer than the buffer keeps its last steps).

    The arrays are allocated once, at ``buffer_size`` rows, and episodes are kept contiguous, oldest first, so that
    :meth:`as_data` is a copy of the first :attr:`size` rows. States are the policy's flat raw states (the
    ``state_keys`` parts of a goal dict), actions are in the env's units.

    :param buffer_size: the most steps it holds
    :param observation_space: the model's observation space (kept to check a loaded buffer against a model)
    :param action_space: the model's action space
    :param state_dim: dimension of the flat state
    """

    def __init__(
        self, buffer_size: int, observation_space: spaces.Space, action_space: spaces.Space, state_dim: int
    ) -> None:
        self.buffer_size, self.state_dim = int(buffer_size), int(state_dim)
        self.observation_space, self.action_space = observation_space, action_space
        self.action_dim = int(np.prod(action_space.shape or ()))
        self._allocate()
        self.size = 0
        self.episode_lengths: list[int] = []
        #: Episodes added since the buffer was made (dropped ones included); also each episode's id.
        self.n_added = 0
        self.episode_ids: list[int] = []

    def _allocate(self) -> None:
        n, s, a = self.buffer_size, self.state_dim, self.action_dim
        self.states, self.next_states = np.empty((n, s), np.float32), np.empty((n, s), np.float32)
        self.actions, self.rewards = np.empty((n, a), np.float32), np.empty(n, np.float32)
        self.terminations, self.truncations = np.empty(n, bool), np.empty(n, bool)
        self.timesteps = np.empty(n, np.int64)

    _FIELDS = ("states", "next_states", "actions", "rewards", "terminations", "truncations", "timesteps")

    def __getstate__(self) -> dict[str, Any]:
        # Only the rows in use are pickled: a buffer of a million steps holding a thousand saves a thousand.
        state = self.__dict__.copy()
        for name in self._FIELDS:
            state[name] = state[name][: self.size].copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        rows = {name: state.pop(name) for name in self._FIELDS}
        self.__dict__.update(state)
        self._allocate()
        for name, values in rows.items():
            getattr(self, name)[: self.size] = values

    @property
    def n_episodes(self) -> int:
        return len(self.episode_lengths)

    def add_episode(
        self,
        states: np.ndarray,
        next_states: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminations: np.ndarray,
        truncations: np.ndarray,
    ) -> None:
        """
        Append one completed episode (arrays of its T steps), dropping the oldest episodes it does not fit beside.

        :param states: raw flat states s_t, (T, state_dim)
        :param next_states: raw flat states s_{t+1} (the terminal observation at the last step), (T, state_dim)
        :param actions: the actions taken, in the env's units, (T, action_dim)
        :param rewards: (T,)
        :param terminations: (T,) True at a last step that terminated
        :param truncations: (T,) True at a last step cut by a time limit
        """
        length = len(rewards)
        timesteps = np.arange(length, dtype=np.int64)
        fields = [states, next_states, actions, rewards, terminations, truncations, timesteps]
        if length > self.buffer_size:  # keep the last steps, with their timesteps
            fields = [np.asarray(f)[length - self.buffer_size :] for f in fields]
            length = self.buffer_size
        drop_rows, drop_episodes = 0, 0
        while self.size - drop_rows + length > self.buffer_size:
            drop_rows += self.episode_lengths[drop_episodes]
            drop_episodes += 1
        if drop_rows:
            kept = self.size - drop_rows
            for name in self._FIELDS:
                array = getattr(self, name)
                array[:kept] = array[drop_rows : self.size]
            self.size = kept
            del self.episode_lengths[:drop_episodes], self.episode_ids[:drop_episodes]
        for name, values in zip(self._FIELDS, fields, strict=True):
            target = getattr(self, name)
            target[self.size : self.size + length] = np.asarray(values).reshape(target[:length].shape)
        self.size += length
        self.episode_lengths.append(length)
        self.episode_ids.append(self.n_added)
        self.n_added += 1

    def as_data(self) -> OfflineData:
        """The buffer's episodes as an :class:`OfflineData` of copies (samplers made from it share no memory)."""
        n = self.size
        lengths = np.asarray(self.episode_lengths, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if len(lengths) else lengths
        return OfflineData(
            observation_space=self.observation_space,
            action_space=self.action_space,
            states=self.states[:n].copy(),
            next_states=self.next_states[:n].copy(),
            actions=self.actions[:n].copy(),
            rewards=self.rewards[:n].copy(),
            terminations=self.terminations[:n].copy(),
            truncations=self.truncations[:n].copy(),
            timesteps=self.timesteps[:n].copy(),
            episode_ids=np.asarray(self.episode_ids, dtype=np.int64),
            episode_starts=starts,
            episode_lengths=lengths,
            dataset_id="online",
        )


def online_count(batch_size: int, online_fraction: float, online_rows: int, ramp: int = 0) -> int:
    """
    Rows of a batch drawn from the online buffer: ``round(share * batch_size)``, where the share grows with the
    buffer's rows, ``online_fraction * min(1, online_rows / ramp)`` (``online_fraction`` at once for ``ramp=0``),
    and is 0 while the buffer is empty.

    :param batch_size: rows of the batch
    :param online_fraction: the share once the buffer holds ``ramp`` rows
    :param online_rows: the rows the buffer holds
    :param ramp: the rows at which the share reaches ``online_fraction``
    """
    if online_rows <= 0:
        return 0
    share = online_fraction if ramp <= 0 else online_fraction * min(1.0, online_rows / ramp)
    return int(round(share * batch_size))


def _cat(parts: list[th.Tensor | np.ndarray]) -> Any:
    if isinstance(parts[0], np.ndarray):
        return np.concatenate(parts)
    return th.cat(parts)  # type: ignore[arg-type]


class MixedSampler:
    """
    Batches of :func:`online_count` rows of ``online`` and the rest of ``offline`` (all of ``offline`` while
    ``online`` is None), concatenated field by field; each sampler keeps its own generator.

    Why a ramp: at a fixed share, the first one or two online episodes would make half of every batch at the start
    of fine-tuning, each of their rows drawn hundreds of times more often than a row of the dataset. Growing the
    share with the buffer's rows (``ramp``) keeps a row's weight bounded while the buffer fills.

    The random state it reports, and takes, is the offline sampler's, so that a model saved during online training
    stays one that offline ``learn`` resumes (the online samplers' draws are not saved: see
    :meth:`~sb3_adt.common.online.OnlineFineTuning.learn_online`).

    :param offline: the sampler of the offline dataset (a TransitionSampler or a SegmentSampler)
    :param online: the same kind of sampler over the online buffer, or None
    :param online_fraction: the share of every batch drawn from ``online`` once it holds ``ramp`` rows
    :param ramp: the rows of ``online`` at which its share reaches ``online_fraction`` (0: at once)
    """

    def __init__(self, offline: Any, online: Any | None, online_fraction: float, ramp: int = 0) -> None:
        self.offline, self.online, self.online_fraction, self.ramp = offline, online, online_fraction, ramp

    @property
    def online_rows(self) -> int:
        """The rows of the online sampler (0 while there is none)."""
        return 0 if self.online is None else len(self.online.states)

    def sample(self, batch_size: int) -> Any:
        n_online = online_count(batch_size, self.online_fraction, self.online_rows, self.ramp)
        if n_online == 0 or self.online is None:
            return self.offline.sample(batch_size)
        if n_online == batch_size:
            return self.online.sample(batch_size)
        first, second = self.offline.sample(batch_size - n_online), self.online.sample(n_online)
        return type(first)(*(_cat([a, b]) for a, b in zip(first, second, strict=True)))

    def get_rng_state(self) -> dict:
        return self.offline.get_rng_state()

    def set_rng_state(self, state: dict) -> None:
        self.offline.set_rng_state(state)


def carry_rng(new: TransitionSampler | SegmentSampler, old: TransitionSampler | SegmentSampler | None) -> Any:
    """``new`` with the generator state of ``old`` (a rebuilt sampler continues its draws rather than restarting)."""
    if old is not None:
        new.set_rng_state(old.get_rng_state())
    return new
