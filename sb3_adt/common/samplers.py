"""Vectorized samplers over :class:`~sb3_adt.common.datasets.OfflineData` (array indexing, no per-sample loop)."""

from __future__ import annotations

from typing import NamedTuple, Protocol, cast

import numpy as np
import torch as th

from sb3_adt.common.validation import check_choice, check_int

#: What the uniformly drawn step of a segment is (see :class:`SegmentSampler`).
SEGMENT_ANCHORS = ("start", "end", "mixed")
SEGMENT_DRAWS = ("uniform", "weighted")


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


class SegmentSource(Protocol):
    """What the transformer's step draws its batches from (a SegmentSampler, or a mix of them)."""

    def sample(self, batch_size: int) -> SegmentBatch: ...


class TransitionSource(Protocol):
    """What a critic's step draws its transitions from (a TransitionSampler, or a mix of them)."""

    def sample(self, batch_size: int) -> TransitionBatch: ...


class _SamplerRng:
    """The state of a sampler's own generator, so that a saved model resumes the same draws (see ``save``)."""

    rng: np.random.Generator

    def get_rng_state(self) -> dict:
        """The generator's ``bit_generator.state``: a dict of plain ints and strings (JSON-serializable)."""
        return cast(dict, self.rng.bit_generator.state)  # a dict, which numpy types as a Mapping

    def set_rng_state(self, state: dict) -> None:
        """Continue the draws from a state returned by :meth:`get_rng_state`."""
        self.rng.bit_generator.state = state


class TransitionSampler(_SamplerRng):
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
        states: th.Tensor | np.ndarray,
        actions: th.Tensor | np.ndarray,
        rewards: np.ndarray,
        next_states: th.Tensor | np.ndarray,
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


class SegmentSampler(_SamplerRng):
    """
    Segments of ``context_len`` consecutive steps for the transformer.

    The episode is chosen in proportion to its length, then one of its steps uniformly: with ``anchor="start"``
    (the original DT's sampling) that step starts the segment, with ``anchor="end"`` it ends it. Steps past the
    segment's last real step are right-padded (causal attention keeps right padding from reaching real tokens,
    while left padding would shift the real tokens' positions) and masked out of the loss.

    The anchor decides which steps get less loss. Drawn starts put step ``j < K - 1`` of an episode in only
    ``j + 1`` of the ``K`` segments that hold a middle step, so an episode's first steps, where every evaluation
    episode begins with a short history, are trained least; drawn ends do the same to its last ``K - 1`` steps
    instead. Where the data's behaviours part at the first steps (a medium-expert mix started from the same
    reset states), ``"end"`` fits them better.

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
    :param anchor: ``"start"`` or ``"end"``: whether the drawn step starts or ends its segment; ``"mixed"``: each
        segment one or the other at even odds, so that an episode's first and last steps are both trained (half as
        much as its middle steps)
    :param draw: ``"uniform"`` (every step alike) or ``"weighted"``: each segment drawn in proportion to its weight
        mass (the sum of its steps' loss weights), its weights then divided by that mass over the mean mass, so that
        the expected loss is the uniform draw's (importance sampling; see :meth:`segment_masses`)
    """

    def __init__(
        self,
        states: th.Tensor | np.ndarray,
        actions: th.Tensor | np.ndarray,
        prompts: th.Tensor | np.ndarray,
        weights: th.Tensor | np.ndarray,
        timesteps: np.ndarray,
        episode_starts: np.ndarray,
        episode_lengths: np.ndarray,
        context_len: int,
        device: th.device | str = "cpu",
        seed: int | None = None,
        anchor: str = "start",
        draw: str = "uniform",
    ) -> None:
        check_choice("anchor", anchor, SEGMENT_ANCHORS)
        check_choice("draw", draw, SEGMENT_DRAWS)
        self.anchor, self.draw = anchor, draw
        to = lambda x: th.as_tensor(np.asarray(x, dtype=np.float32), device=device)  # noqa: E731
        self.states, self.actions, self.prompts, self.weights = to(states), to(actions), to(prompts), to(weights)
        self.timesteps = th.as_tensor(np.asarray(timesteps, dtype=np.int64), device=device)
        self.episode_starts = np.asarray(episode_starts, dtype=np.int64)
        self.episode_lengths = np.asarray(episode_lengths, dtype=np.int64)
        self.episode_probs = self.episode_lengths / self.episode_lengths.sum()
        # rng.choice(p=...) rebuilds this CDF on every call; the same draw from it is one searchsorted.
        self._episode_cdf = np.cumsum(self.episode_probs)
        self._episode_cdf /= self._episode_cdf[-1]
        self.context_len = context_len
        self.device = device
        self.rng = np.random.default_rng(seed)
        self._offsets = np.arange(context_len, dtype=np.int64)
        if draw == "weighted":
            masses = self.segment_masses()
            self._row_cdf = np.cumsum(masses)
            self._row_cdf /= self._row_cdf[-1]
            self._episode_of_row = np.repeat(np.arange(len(self.episode_lengths)), self.episode_lengths)
            # q(c) / p(c) of the drawn segment c: the uniform draw's probability over the weighted one's.
            self._correction = th.as_tensor(masses.mean() / np.maximum(masses, 1e-12), dtype=th.float32,
                                            device=device)  # fmt: skip

    def _kinds(self) -> list[bool]:
        """The anchors a segment can have, as "the drawn step starts it": one, or both for ``"mixed"``."""
        return {"start": [True], "end": [False], "mixed": [True, False]}[self.anchor]

    def segment_masses(self) -> np.ndarray:
        """
        The weight mass ``W(c)`` of every segment the sampler can draw, (N,) or, for ``anchor="mixed"``, (2N,) with
        the segments each row starts before those it ends: the sum of the loss weights of its real steps. A uniform
        draw takes each with probability ``q(c) = 1 / len(W)`` and its loss is ``sum_k w_k l_k``; drawing it with
        ``p(c) = W(c) / sum W`` and multiplying its weights by ``q(c) / p(c) = mean(W) / W(c)`` leaves the
        expected loss the same, and each drawn segment's weights then sum to ``mean(W)``: a batch carries the
        weight mass evenly, where a uniform one has most of it in a few segments. The corrected weights are at
        most ``mean(W)``, whatever the weights, so no draw explodes.
        """
        weights = self.weights.detach().cpu().double().numpy()
        prefix = np.concatenate([[0.0], np.cumsum(weights)])
        episode = np.repeat(np.arange(len(self.episode_lengths)), self.episode_lengths)
        first = self.episode_starts[episode]
        drawn = np.arange(len(weights)) - first
        masses = []
        for is_start in self._kinds():
            starts, ends = self._bounds(drawn, self.episode_lengths[episode], np.full(len(weights), is_start))
            masses.append(prefix[first + ends + 1] - prefix[first + starts])
        return np.concatenate(masses)

    def _bounds(self, drawn: np.ndarray, lengths: np.ndarray, is_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first and last real step (within the episode) of the segments the drawn steps start or end."""
        starts = np.where(is_start, drawn, np.maximum(drawn - self.context_len + 1, 0))
        ends = np.where(is_start, np.minimum(drawn + self.context_len, lengths) - 1, drawn)
        return starts, ends

    def sample(self, batch_size: int) -> SegmentBatch:
        if self.draw == "weighted":
            candidates = self._row_cdf.searchsorted(self.rng.random(batch_size), side="right")
            n_rows = len(self.weights)
            kinds = np.asarray(self._kinds())
            anchors, is_start = candidates % n_rows, kinds[candidates // n_rows]
            episodes = self._episode_of_row[anchors]
            drawn = anchors - self.episode_starts[episodes]
        else:
            episodes = self._episode_cdf.searchsorted(self.rng.random(batch_size), side="right")
            drawn = (self.rng.random(batch_size) * self.episode_lengths[episodes]).astype(np.int64)
            if self.anchor == "mixed":
                is_start = self.rng.random(batch_size) < 0.5
            else:
                is_start = np.full(batch_size, self.anchor == "start")
        lengths = self.episode_lengths[episodes]
        starts, ends = self._bounds(drawn, lengths, is_start)
        positions = starts[:, None] + self._offsets[None, :]
        valid = positions <= ends[:, None]
        # Padding gathers the segment's last real row so that every index is in range; its mask is zero.
        rows = self.episode_starts[episodes][:, None] + np.minimum(positions, ends[:, None])
        idx = th.as_tensor(rows, device=self.device)
        masks = th.as_tensor(valid, dtype=th.float32, device=self.device)
        timesteps = self.timesteps[idx]
        weights = self.weights[idx] * masks
        if self.draw == "weighted":
            weights = weights * self._correction[th.as_tensor(candidates, device=self.device)][:, None]
        # Padding is zeroed: it can only be seen by later padding (causal attention) and carries no loss.
        return SegmentBatch(
            states=self.states[idx] * masks[..., None],
            actions=self.actions[idx] * masks[..., None],
            prompts=self.prompts[idx] * masks[..., None],
            weights=weights,
            timesteps=timesteps * masks.long(),
            masks=masks,
            indices=rows,
        )


class GoalBatch(NamedTuple):
    """A goal-relabeled batch for the HIQL critic; every tensor is normalized with the shared statistics."""

    observations: th.Tensor  # (B, obs_dim) s_t
    next_observations: th.Tensor  # (B, obs_dim) s_{t+1}
    goals: th.Tensor  # (B, goal_dim) g, in the goal space
    rewards: th.Tensor  # (B,) success - 1
    masks: th.Tensor  # (B,) 1 - success
    subgoal_observations: th.Tensor  # (B, obs_dim) s_{t'}, the high-level target, t' = min(t + k, high goal row)
    subgoal_targets: th.Tensor  # (B, prompt_dim) the jump s_{t'} - s_t, in the prompt space
    high_goals: th.Tensor | None = None  # (B, goal_dim) the high-level policy's goal (None: ``goals``)


def episode_last_rows(episode_starts: np.ndarray, episode_lengths: np.ndarray) -> np.ndarray:
    """For every dataset row, the last row of its episode, (N,)."""
    episode_starts, episode_lengths = np.asarray(episode_starts), np.asarray(episode_lengths)
    return np.repeat(episode_starts + episode_lengths - 1, episode_lengths).astype(np.int64)


def hindsight_subgoal_rows(rows: np.ndarray, last_rows: np.ndarray, way_steps: int) -> np.ndarray:
    """
    The row ``k = way_steps`` steps ahead of each row in the same episode, clamped at the episode's last row.

    :param rows: dataset rows t
    :param last_rows: last row of the episode of every dataset row (:func:`episode_last_rows`)
    :param way_steps: k
    """
    rows = np.asarray(rows, dtype=np.int64)
    return np.minimum(rows + way_steps, last_rows[rows])


def check_goal_sampling(way_steps: int, p_curr: float, p_traj: float, p_random: float, gamma: float) -> np.ndarray:
    """Validate HIQL's goal-sampling arguments; return the probabilities (current, trajectory, random)."""
    check_int("way_steps", way_steps, 1)
    probs = np.array([p_curr, p_traj, p_random], dtype=np.float64)
    if np.any(probs < 0) or abs(probs.sum() - 1.0) > 1e-6:
        raise ValueError(f"p_curr, p_traj and p_random must be non-negative and sum to 1, got {probs.tolist()}")
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1) for the geometric goal offset, got {gamma}")
    return probs


class GoalSampler(_SamplerRng):
    """
    HIQL's goal relabeling: transitions with a goal, its success reward and mask, and the hindsight subgoal.

    For a uniformly drawn row t the goal is, with probability ``p_curr``, the goal-space point of t itself, with
    ``p_traj`` the one of a future step of the same episode at a geometric offset (``P(offset = j) = (1 - gamma)
    gamma^(j - 1)``, j >= 1, clamped at the episode end), and with ``p_random`` the one of a uniformly random
    dataset row. The goal counts as reached at t when the achieved goal of t lies within ``goal_radius`` of it
    (PointMaze and AntMaze count a goal as reached within 0.45): ``reward = success - 1`` and
    ``mask = 1 - success``, so that V(s, g) is minus the discounted number of steps to reach g and 0 at g. Success
    is measured at s_t (HIQL's convention), not on the dataset's rewards or terminals, which describe the data's
    own goals, not relabeled ones.

    The high-level policy learns the jump from s_t to a target s_{t'} towards a goal of its own. With
    ``high_level_goals="hiql"`` (HIQL's sampling) that goal is a state of the same episode drawn uniformly from
    t + 1 to the episode's end, and the target is clamped at it, ``t' = min(t + k, goal row)``, so that a subgoal
    never overshoots a goal nearer than k steps. With ``"value"`` it reuses the value's goal and
    ``t' = min(t + k, episode end)`` (the hindsight subgoal whatever the goal; sb3_adt 0.1.0).

    :param observations: normalized observations s_t (the value's state, without the episode's goal), (N, obs_dim)
    :param next_observations: normalized s_{t+1}, (N, obs_dim)
    :param goals: normalized goal-space point of every row (its achieved goal), (N, goal_dim)
    :param achieved_goals: raw achieved goals, for the success distance, (N, goal_dim)
    :param subgoal_points: normalized prompt-space point of every row (the observation, or the achieved goal),
        (N, prompt_dim)
    :param episode_starts: first row of each episode, (E,)
    :param episode_lengths: length of each episode, (E,)
    :param way_steps: k, the steps between a state and its hindsight subgoal
    :param p_curr: probability of the current step as goal
    :param p_traj: probability of a geometric-future step of the same episode as goal
    :param p_random: probability of a uniformly random dataset step as goal
    :param gamma: discount of the geometric offset
    :param goal_radius: distance within which a goal counts as reached
    :param device: torch device of the batches
    :param seed: seed of the sampler's own generator
    :param high_level_goals: ``"hiql"`` or ``"value"``, the goals of the high-level policy (see above)
    """

    CURRENT, TRAJECTORY, RANDOM = 0, 1, 2

    def __init__(
        self,
        observations: th.Tensor | np.ndarray,
        next_observations: th.Tensor | np.ndarray,
        goals: th.Tensor | np.ndarray,
        achieved_goals: np.ndarray,
        subgoal_points: th.Tensor | np.ndarray,
        episode_starts: np.ndarray,
        episode_lengths: np.ndarray,
        way_steps: int,
        p_curr: float = 0.2,
        p_traj: float = 0.5,
        p_random: float = 0.3,
        gamma: float = 0.99,
        goal_radius: float = 0.45,
        device: th.device | str = "cpu",
        seed: int | None = None,
        high_level_goals: str = "hiql",
    ) -> None:
        probs = check_goal_sampling(way_steps, p_curr, p_traj, p_random, gamma)
        check_choice("high_level_goals", high_level_goals, ("hiql", "value"))
        self.high_level_goals = high_level_goals
        to = lambda x: th.as_tensor(x, dtype=th.float32, device=device)  # noqa: E731
        self.observations, self.next_observations = to(observations), to(next_observations)
        self.goals, self.subgoal_points = to(goals), to(subgoal_points)
        self.achieved_goals = to(achieved_goals)
        self.last_rows = episode_last_rows(episode_starts, episode_lengths)
        self.n = len(self.last_rows)
        self.way_steps, self.gamma, self.goal_radius = way_steps, gamma, goal_radius
        self.cum_probs = np.cumsum(probs)
        self.device = device
        self.rng = np.random.default_rng(seed)

    def sample_goals(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Goal rows for the rows ``rows``, and their kind (``CURRENT``, ``TRAJECTORY`` or ``RANDOM``).

        :param rows: dataset rows t
        :return: the goal rows and the kinds, both (n,)
        """
        rows = np.asarray(rows, dtype=np.int64)
        kinds = np.searchsorted(self.cum_probs, self.rng.random(len(rows)), side="right")
        # Rounding can leave the last cumulative probability a hair under 1.
        kinds = np.minimum(kinds, self.RANDOM)
        future = np.minimum(rows + self.rng.geometric(1.0 - self.gamma, size=len(rows)), self.last_rows[rows])
        random = self.rng.integers(0, self.n, size=len(rows))
        goal_rows = np.where(kinds == self.CURRENT, rows, np.where(kinds == self.TRAJECTORY, future, random))
        return goal_rows, kinds

    def sample(self, batch_size: int) -> GoalBatch:
        rows = self.rng.integers(0, self.n, size=batch_size)
        goal_rows, _ = self.sample_goals(rows)
        t = lambda x: th.as_tensor(x, device=self.device)  # noqa: E731
        high_goals = None  # the value's goals
        if self.high_level_goals == "hiql":
            high_goal_rows = self.sample_high_level_goals(rows)
            sub_rows = np.minimum(rows + self.way_steps, high_goal_rows)
            high_goals = self.goals[t(high_goal_rows)]
        else:
            sub_rows = hindsight_subgoal_rows(rows, self.last_rows, self.way_steps)
        rows_t, goal_t, sub_t = t(rows), t(goal_rows), t(sub_rows)
        distance = th.linalg.vector_norm(self.achieved_goals[rows_t] - self.achieved_goals[goal_t], dim=-1)
        success = (distance <= self.goal_radius).float()
        return GoalBatch(
            observations=self.observations[rows_t],
            next_observations=self.next_observations[rows_t],
            goals=self.goals[goal_t],
            rewards=success - 1.0,
            masks=1.0 - success,
            subgoal_observations=self.observations[sub_t],
            subgoal_targets=self.subgoal_points[sub_t] - self.subgoal_points[rows_t],
            high_goals=high_goals,
        )

    def sample_high_level_goals(self, rows: np.ndarray) -> np.ndarray:
        """
        HIQL's high-level goal rows: uniform from ``t + 1`` to the episode's last row (the last row itself there).

        :param rows: dataset rows t
        """
        last = self.last_rows[rows]
        u = self.rng.random(len(rows))
        return np.round(np.minimum(rows + 1, last) * u + last * (1.0 - u)).astype(np.int64)
