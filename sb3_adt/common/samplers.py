"""Vectorized samplers over :class:`~sb3_adt.common.datasets.OfflineData` (array indexing, no per-sample loop)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch as th


class TransitionBatch(NamedTuple):
    states: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    next_states: th.Tensor
    terminals: th.Tensor


class SegmentBatch(NamedTuple):
    """Right-padded segments of length K; ``masks`` is 1 on real steps and 0 on padding."""

    states: th.Tensor  # (B, K, state_dim)
    actions: th.Tensor  # (B, K, action_dim), scaled to [-1, 1]
    prompts: th.Tensor  # (B, K, prompt_dim)
    weights: th.Tensor  # (B, K) per-step loss weights
    timesteps: th.Tensor  # (B, K) long
    masks: th.Tensor  # (B, K)
    indices: np.ndarray  # (B, K) dataset rows (padding points at the episode's last row)


class TransitionSampler:
    """
    Uniform transitions for the critics.

    :param states: normalized states, (N, state_dim)
    :param actions: actions scaled to [-1, 1], (N, action_dim)
    :param rewards: transformed rewards, (N,)
    :param next_states: normalized next states, (N, state_dim)
    :param terminals: 1.0 where the episode terminated (not truncated), (N,)
    :param device: torch device of the batches
    :param seed: seed of the sampler's own generator
    """

    def __init__(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_states: np.ndarray,
        terminals: np.ndarray,
        device: th.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        # Tensors are made once so that a batch is a single gather per field.
        to = lambda x: th.as_tensor(np.asarray(x, dtype=np.float32), device=device)  # noqa: E731
        self.states, self.actions, self.rewards = to(states), to(actions), to(rewards)
        self.next_states, self.terminals = to(next_states), to(terminals)
        self.n = len(self.states)
        self.device = device
        self.rng = np.random.default_rng(seed)

    def sample(self, batch_size: int) -> TransitionBatch:
        idx = th.as_tensor(self.rng.integers(0, self.n, size=batch_size), device=self.device)
        return TransitionBatch(
            self.states[idx], self.actions[idx], self.rewards[idx], self.next_states[idx], self.terminals[idx]
        )


class SegmentSampler:
    """
    Segments of ``context_len`` consecutive steps for the transformer.

    The episode is chosen in proportion to its length and the start uniformly within it, so every dataset step
    starts a segment equally often; steps past the episode end are right-padded (causal attention keeps padding
    from reaching real tokens, unlike left padding, see pitfall 7) and masked out of the loss.

    :param states: normalized states, (N, state_dim)
    :param actions: actions scaled to [-1, 1], (N, action_dim)
    :param prompts: training prompts from the high-level policy, (N, prompt_dim)
    :param weights: per-step loss weights (AWR weights, or ones for regression), (N,)
    :param timesteps: step index within the episode, (N,)
    :param episode_starts: first row of each episode, (E,)
    :param episode_lengths: length of each episode, (E,)
    :param context_len: K, the number of timesteps per segment
    :param device: torch device of the batches
    :param seed: seed of the sampler's own generator
    """

    def __init__(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        prompts: np.ndarray,
        weights: np.ndarray,
        timesteps: np.ndarray,
        episode_starts: np.ndarray,
        episode_lengths: np.ndarray,
        context_len: int,
        device: th.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        to = lambda x: th.as_tensor(np.asarray(x, dtype=np.float32), device=device)  # noqa: E731
        self.states, self.actions, self.prompts, self.weights = to(states), to(actions), to(prompts), to(weights)
        self.timesteps = th.as_tensor(np.asarray(timesteps, dtype=np.int64), device=device)
        self.episode_starts = np.asarray(episode_starts, dtype=np.int64)
        self.episode_lengths = np.asarray(episode_lengths, dtype=np.int64)
        self.episode_probs = self.episode_lengths / self.episode_lengths.sum()
        self.context_len = context_len
        self.device = device
        self.rng = np.random.default_rng(seed)
        self._offsets = np.arange(context_len, dtype=np.int64)

    def sample(self, batch_size: int) -> SegmentBatch:
        episodes = self.rng.choice(len(self.episode_lengths), size=batch_size, p=self.episode_probs)
        lengths = self.episode_lengths[episodes]
        starts = (self.rng.random(batch_size) * lengths).astype(np.int64)
        positions = starts[:, None] + self._offsets[None, :]
        valid = positions < lengths[:, None]
        # Padding gathers the episode's last row so that every index is in range; its mask is zero.
        rows = self.episode_starts[episodes][:, None] + np.minimum(positions, lengths[:, None] - 1)
        idx = th.as_tensor(rows, device=self.device)
        masks = th.as_tensor(valid, dtype=th.float32, device=self.device)
        timesteps = self.timesteps[idx]
        # Padding is zeroed: it can only be seen by later padding (causal attention) and carries no loss.
        return SegmentBatch(
            states=self.states[idx] * masks[..., None],
            actions=self.actions[idx] * masks[..., None],
            prompts=self.prompts[idx] * masks[..., None],
            weights=self.weights[idx] * masks,
            timesteps=timesteps * masks.long(),
            masks=masks,
            indices=rows,
        )
