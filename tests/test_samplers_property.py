"""
Property tests of the samplers over random episode lengths, context sizes and batches: every index, mask, padding,
timestep and goal stays inside its episode.
"""

import numpy as np
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_adt.common.samplers import GoalSampler, SegmentSampler, TransitionSampler, episode_last_rows

SETTINGS = settings(max_examples=50, deadline=None)
episode_lengths = st.lists(st.integers(1, 50), min_size=1, max_size=6)
seeds = st.integers(0, 2**32 - 1)


def layout(lengths: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Episode starts, per-row episode, in-episode timestep and the row indices themselves of a flat dataset."""
    lengths = np.asarray(lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    episode = np.repeat(np.arange(len(lengths)), lengths)
    rows = np.arange(lengths.sum())
    return starts, episode, rows - starts[episode], rows


@SETTINGS
@given(lengths=episode_lengths, context_len=st.integers(1, 30), batch_size=st.integers(1, 16), seed=seeds,
       anchor=st.sampled_from(["start", "end"]))  # fmt: skip
def test_segments_stay_inside_their_episode(lengths, context_len, batch_size, seed, anchor):
    starts, episode, timesteps, rows = layout(lengths)
    # Every field holds its row number (+1 for the weights, so that a zeroed weight is not a real one).
    values = rows.astype(np.float32)[:, None]
    sampler = SegmentSampler(values, values.repeat(2, 1), values, rows + 1.0, timesteps, starts, lengths, context_len,
                             seed=seed, anchor=anchor)  # fmt: skip
    batch = sampler.sample(batch_size)
    idx, masks = batch.indices, batch.masks.numpy()
    assert idx.shape == masks.shape == (batch_size, context_len)

    first = idx[:, 0]
    ep = episode[first]
    last = starts[ep] + np.asarray(lengths)[ep] - 1
    # Each segment starts on a real step and every row it gathers lies in that step's episode.
    assert np.all(masks[:, 0] == 1)
    assert np.all((idx >= starts[ep][:, None]) & (idx <= last[:, None]))
    # Real steps: a prefix of consecutive rows, K of them unless the episode cuts the segment: at its end when
    # the drawn step is the segment's start, at its start when it is the segment's end.
    n_real = masks.sum(1).astype(np.int64)
    offsets = np.arange(context_len)
    np.testing.assert_array_equal(masks, (offsets[None] < n_real[:, None]).astype(np.float32))
    if anchor == "start":
        np.testing.assert_array_equal(n_real, np.minimum(context_len, last - first + 1))
    else:
        cut = n_real < context_len
        np.testing.assert_array_equal(first[cut], starts[ep][cut])
    real = masks.astype(bool)
    np.testing.assert_array_equal(idx[real], (first[:, None] + offsets[None])[real])
    # Padding repeats the segment's last real row (for drawn starts, the episode's last row).
    segment_end = first + n_real - 1
    np.testing.assert_array_equal(idx[~real], np.broadcast_to(segment_end[:, None], idx.shape)[~real])

    states, actions, prompts = batch.states.numpy(), batch.actions.numpy(), batch.prompts.numpy()
    weights, steps = batch.weights.numpy(), batch.timesteps.numpy()
    np.testing.assert_array_equal(states[..., 0][real], idx[real])
    np.testing.assert_array_equal(actions[real], np.repeat(idx[real][:, None], 2, axis=1))
    np.testing.assert_array_equal(prompts[..., 0][real], idx[real])
    np.testing.assert_array_equal(weights[real], idx[real] + 1.0)
    for padding in (states[~real], actions[~real], prompts[~real], weights[~real], steps[~real]):
        assert not padding.any()
    # Timesteps are the rows' in-episode steps and go up by one along the real steps.
    assert batch.timesteps.dtype == th.long
    np.testing.assert_array_equal(steps[real], timesteps[idx[real]])
    np.testing.assert_array_equal(np.diff(steps, axis=1)[real[:, 1:]], 1)


@st.composite
def goal_probabilities(draw):
    weights = np.array([draw(st.integers(0, 4)) for _ in range(3)], dtype=np.float64)
    if weights.sum() == 0:
        weights[1] = 1.0
    return weights / weights.sum()


@SETTINGS
@given(lengths=episode_lengths, way_steps=st.integers(1, 60), probs=goal_probabilities(),
       gamma=st.floats(0.05, 0.995), batch_size=st.integers(1, 64), seed=seeds)  # fmt: skip
def test_goals_and_subgoals_stay_inside_their_episode(lengths, way_steps, probs, gamma, batch_size, seed):
    starts, episode, _, rows = layout(lengths)
    values = rows.astype(np.float32)[:, None]
    sampler = GoalSampler(values, values + 1.0, values, values, values, starts, lengths, way_steps, *probs,
                          gamma=gamma, seed=seed)  # fmt: skip
    last_rows = episode_last_rows(starts, lengths)
    n = len(rows)

    query = np.random.default_rng(seed).integers(0, n, size=batch_size)
    goal_rows, kinds = sampler.sample_goals(query)
    assert np.all((goal_rows >= 0) & (goal_rows < n))
    assert set(np.unique(kinds)) <= {kind for kind, p in enumerate(probs) if p > 0}
    current, trajectory = kinds == GoalSampler.CURRENT, kinds == GoalSampler.TRAJECTORY
    np.testing.assert_array_equal(goal_rows[current], query[current])
    in_episode = (goal_rows >= query) & (goal_rows <= last_rows[query]) & (episode[goal_rows] == episode[query])
    assert np.all(in_episode[current | trajectory])
    # A future goal is at least one step ahead, unless the row is its episode's last (clamped there).
    at_end = query == last_rows[query]
    assert np.all((goal_rows - query >= 1)[trajectory & ~at_end])
    np.testing.assert_array_equal(goal_rows[trajectory & at_end], query[trajectory & at_end])

    batch = sampler.sample(batch_size)
    t = batch.observations[:, 0].numpy().astype(np.int64)
    np.testing.assert_array_equal(batch.next_observations[:, 0].numpy(), t + 1)
    # HIQL's high-level goal lies in the same episode, after t (at t for an episode's last row); the target is
    # k steps ahead, clamped at that goal (and so at the episode's end).
    high = batch.high_goals[:, 0].numpy().astype(np.int64)
    assert np.all(((high > t) | (t == last_rows[t])) & (high <= last_rows[t]) & (episode[high] == episode[t]))
    expected = np.minimum(t + way_steps, high)
    np.testing.assert_array_equal(batch.subgoal_observations[:, 0].numpy(), expected)
    np.testing.assert_array_equal(batch.subgoal_targets[:, 0].numpy(), expected - t)
    goals = batch.goals[:, 0].numpy()
    assert np.all((goals >= 0) & (goals < n))
    # Achieved goals are the row numbers, so within the radius 0.45 only the row itself is reached.
    np.testing.assert_array_equal(batch.masks.numpy(), (goals != t).astype(np.float32))
    np.testing.assert_array_equal(batch.rewards.numpy(), -batch.masks.numpy())


@SETTINGS
@given(n=st.integers(1, 300), batch_size=st.integers(1, 128), seed=seeds)
def test_transitions_come_from_one_row_in_range(n, batch_size, seed):
    rows = np.arange(n, dtype=np.float32)
    sampler = TransitionSampler(rows[:, None], -rows[:, None], rows * 2, rows[:, None] + 0.5, rows % 2, seed=seed)
    batch = sampler.sample(batch_size)
    picked = batch.states[:, 0].numpy()
    assert batch.states.shape == (batch_size, 1)
    assert np.all((picked >= 0) & (picked < n)) and np.all(picked == np.round(picked))
    # Every field of a transition comes from the same row.
    np.testing.assert_array_equal(batch.actions[:, 0].numpy(), -picked)
    np.testing.assert_array_equal(batch.rewards.numpy(), picked * 2)
    np.testing.assert_array_equal(batch.next_states[:, 0].numpy(), picked + 0.5)
    np.testing.assert_array_equal(batch.terminals.numpy(), picked % 2)
