import gymnasium_robotics  # noqa: F401  (registers PointMaze)
import numpy as np
import pytest

from sb3_adt import VADT, DatasetNotFoundError, OfflineData
from sb3_adt.common.samplers import SegmentSampler, TransitionSampler

from helpers import make_dataset, random_rollouts


@pytest.fixture(scope="module")
def maze_dataset(minari_root):
    return make_dataset("test/umaze-random-v0", "PointMaze_UMaze-v3", random_rollouts("PointMaze_UMaze-v3", 4, 12))


@pytest.fixture(scope="module")
def short_dataset(minari_root):
    """Pendulum episodes of 3 to 7 steps: shorter than the context."""
    buffers = [b for n in (3, 5, 7) for b in random_rollouts("Pendulum-v1", 1, n, seed=n)]
    return make_dataset("test/pendulum-short-v0", "Pendulum-v1", buffers)


def test_flatten_aligns_observations_with_actions(pendulum_dataset):
    data = OfflineData.from_minari("test/pendulum-mixed-v0")
    assert data.n_steps == pendulum_dataset.total_steps == 30 * 200
    assert data.n_episodes == 30
    np.testing.assert_array_equal(data.episode_starts, np.arange(30) * 200)
    np.testing.assert_array_equal(data.timesteps[:201], np.r_[np.arange(200), 0])
    for i, ep in enumerate(pendulum_dataset.iterate_episodes()):
        rows = slice(data.episode_starts[i], data.episode_starts[i] + data.episode_lengths[i])
        # Minari's T+1 observations: obs[t] pairs with action[t], obs[t+1] is the next state.
        np.testing.assert_allclose(data.states[rows], ep.observations[:-1], rtol=1e-6)
        np.testing.assert_allclose(data.next_states[rows], ep.observations[1:], rtol=1e-6)
        np.testing.assert_allclose(data.actions[rows], ep.actions, rtol=1e-6)
        if i == 2:
            break
    assert data.truncations[199] and not data.truncations[198] and not data.terminations.any()


def test_goal_dict_observations_are_kept_as_parts(maze_dataset):
    data = OfflineData.from_minari(maze_dataset)
    assert set(data.parts) == {"observation", "achieved_goal", "desired_goal"}
    # Nothing is dropped: [observation ; achieved_goal ; desired_goal].
    assert data.states.shape == (data.n_steps, 4 + 2 + 2)
    np.testing.assert_array_equal(data.states, np.concatenate([data.parts["observation"], data.parts["achieved_goal"],
                                                               data.parts["desired_goal"]], axis=1))  # fmt: skip
    np.testing.assert_array_equal(data.next_parts["achieved_goal"][:11], data.parts["achieved_goal"][1:12])


def test_missing_id_explains_how_to_get_it(minari_root):
    with pytest.raises(DatasetNotFoundError, match=r"minari download D4RL/pointmaze/large-v2.*sb3_adt.datasets"):
        OfflineData.from_minari("D4RL/pointmaze/large-v2")


def test_nan_in_rewards_names_the_episode(minari_root):
    buffers = random_rollouts("Pendulum-v1", 3, 10)
    buffers[1].rewards[4] = float("nan")
    make_dataset("test/pendulum-nan-v0", "Pendulum-v1", buffers)
    with pytest.raises(ValueError, match="episode 1: rewards contain NaN"):
        OfflineData.from_minari("test/pendulum-nan-v0")


def test_discrete_actions_are_refused(minari_root):
    make_dataset("test/cartpole-v0", "CartPole-v1", random_rollouts("CartPole-v1", 2, 10))
    with pytest.raises(ValueError, match="supports only continuous Box action spaces"):
        VADT(dataset="test/cartpole-v0")


def test_normalization_is_shared_and_saved(pendulum_dataset):
    model = VADT(dataset="test/pendulum-mixed-v0", policy_kwargs=dict(d_model=16, n_layers=1))
    # Computed from Minari's own episodes, not from state_stats(): every observation that precedes an action, and
    # the documented epsilon of 1e-3 added to the std.
    states = np.concatenate([ep.observations[:-1] for ep in pendulum_dataset.iterate_episodes()]).astype(np.float64)
    np.testing.assert_allclose(model.policy.state_mean.numpy(), states.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(model.policy.state_std.numpy(), states.std(0) + 1e-3, rtol=1e-5, atol=1e-6)
    assert "state_mean" in model.policy.state_dict()


def test_segment_sampler_pads_short_episodes(short_dataset):
    data = OfflineData.from_minari(short_dataset)
    k = 10
    sampler = SegmentSampler(data.states, data.actions, np.ones((data.n_steps, 1)), np.full(data.n_steps, 2.0),
                             data.timesteps, data.episode_starts, data.episode_lengths, k, seed=0)  # fmt: skip
    batch = sampler.sample(512)
    assert batch.states.shape == (512, k, 3) and batch.actions.shape == (512, k, 1)
    assert batch.prompts.shape == (512, k, 1) and batch.masks.shape == (512, k)
    masks = batch.masks.numpy()
    n_valid = masks.sum(1)
    # Right padding: ones then zeros, at most the longest episode, at least one step.
    assert np.all(np.diff(masks, axis=1) <= 0) and n_valid.max() <= 7 and n_valid.min() >= 1
    pad = masks == 0
    assert np.all(batch.states.numpy()[pad] == 0) and np.all(batch.weights.numpy()[pad] == 0)
    assert np.all(batch.weights.numpy()[~pad] == 2.0)
    # Valid steps are consecutive rows of one episode with consecutive timesteps.
    rows, ts = batch.indices, batch.timesteps.numpy()
    for r, t, m in zip(rows, ts, masks, strict=True):
        v = m.astype(bool)
        assert np.all(np.diff(r[v]) == 1) and np.all(np.diff(t[v]) == 1)
        np.testing.assert_array_equal(data.timesteps[r[v]], t[v])


def test_segment_sampler_picks_episodes_by_length(short_dataset):
    data = OfflineData.from_minari(short_dataset)
    sampler = SegmentSampler(data.states, data.actions, np.zeros((data.n_steps, 0)), np.ones(data.n_steps),
                             data.timesteps, data.episode_starts, data.episode_lengths, 4, seed=1)  # fmt: skip
    first = sampler.sample(30_000).indices[:, 0]
    episode = np.searchsorted(data.episode_starts, first, side="right") - 1
    np.testing.assert_allclose(np.bincount(episode) / len(first), np.array([3, 5, 7]) / 15, atol=0.015)
    # Uniform start: every row of the dataset begins a segment about equally often.
    counts = np.bincount(first, minlength=data.n_steps)
    assert counts.min() > 0.8 * counts.mean() and counts.max() < 1.2 * counts.mean()


@pytest.mark.parametrize("anchor", ["start", "end"])
def test_segment_anchor_decides_which_steps_are_trained_less(short_dataset, anchor):
    data = OfflineData.from_minari(short_dataset)
    k = 4
    sampler = SegmentSampler(data.states, data.actions, np.zeros((data.n_steps, 0)), np.ones(data.n_steps),
                             data.timesteps, data.episode_starts, data.episode_lengths, k, seed=2,
                             anchor=anchor)  # fmt: skip
    batch = sampler.sample(60_000)
    trained = np.bincount(batch.indices[batch.masks.numpy() == 1], minlength=data.n_steps)
    # Every row is drawn equally often; a row is trained by each drawn row whose segment holds it.
    j, length = data.timesteps, np.repeat(data.episode_lengths, data.episode_lengths)
    expected = np.minimum(j + 1, k) if anchor == "start" else np.minimum(length - j, k)
    np.testing.assert_allclose(trained / trained.sum(), expected / expected.sum(), atol=0.004)
    first, middle = data.episode_starts[2], data.episode_starts[2] + 3  # the 7-step episode's steps 0 and 3
    ratio = trained[first] / trained[middle]
    # Drawn starts train an episode's first step K times less than a middle one; drawn ends as much.
    assert ratio == pytest.approx(1 / k if anchor == "start" else 1.0, rel=0.1)


def test_segment_sampler_refuses_an_unknown_anchor(short_dataset):
    data = OfflineData.from_minari(short_dataset)
    with pytest.raises(ValueError, match="anchor must be one of 'start', 'end', 'mixed', got 'middle'"):
        SegmentSampler(data.states, data.actions, np.zeros((data.n_steps, 0)), np.ones(data.n_steps),
                       data.timesteps, data.episode_starts, data.episode_lengths, 4, anchor="middle")  # fmt: skip


def test_transition_sampler(pendulum_dataset):
    data = OfflineData.from_minari(pendulum_dataset)
    sampler = TransitionSampler(data.states, data.actions, data.rewards, data.next_states,
                                data.terminations, seed=0)  # fmt: skip
    batch = sampler.sample(64)
    assert batch.states.shape == (64, 3) and batch.actions.shape == (64, 1) and batch.rewards.shape == (64,)
    assert batch.next_states.shape == (64, 3) and batch.terminals.shape == (64,)


def test_dataset_without_episodes_is_refused(pendulum_dataset):
    empty = pendulum_dataset.filter_episodes(lambda episode: False)
    assert empty.total_episodes == 0
    with pytest.raises(ValueError, match="no non-empty episodes.*filter_episodes"):
        OfflineData.from_minari(empty)


def test_filtered_dataset_flattens_only_its_episodes(pendulum_dataset):
    kept = pendulum_dataset.filter_episodes(lambda episode: episode.id % 3 == 0)
    data = OfflineData.from_minari(kept)
    np.testing.assert_array_equal(data.episode_ids, np.arange(0, 30, 3))
    for i, episode in enumerate(kept.iterate_episodes()):
        rows = slice(data.episode_starts[i], data.episode_starts[i] + data.episode_lengths[i])
        np.testing.assert_allclose(data.next_states[rows], episode.observations[1:], rtol=1e-6)
        np.testing.assert_allclose(data.rewards[rows], episode.rewards, rtol=1e-6)


@pytest.mark.parametrize("dataset_name", ["pendulum", "maze"])
def test_bulk_reader_matches_minari_storage(dataset_name, pendulum_dataset, maze_dataset):
    """The hdf5 reader of from_minari returns what Minari's own storage returns, field by field."""
    from sb3_adt.common.datasets import GOAL_KEYS, _read_episodes

    ds = pendulum_dataset if dataset_name == "pendulum" else maze_dataset
    keys = GOAL_KEYS if dataset_name == "maze" else ()
    ours = list(_read_episodes(ds, keys))
    theirs = list(ds.storage.get_episodes(ds.episode_indices))
    assert len(ours) == len(theirs) == ds.total_episodes
    for mine, minari_episode in zip(ours, theirs, strict=True):
        assert mine["id"] == minari_episode["id"]
        for name in ("actions", "rewards", "terminations", "truncations"):
            assert mine[name].dtype == minari_episode[name].dtype
            np.testing.assert_array_equal(mine[name], minari_episode[name])
        if keys:
            for k in keys:
                np.testing.assert_array_equal(mine["observations"][k], minari_episode["observations"][k])
        else:
            np.testing.assert_array_equal(mine["observations"], minari_episode["observations"])


def test_one_step_episodes_are_data_but_cannot_train_a_transformer(minari_root):
    from sb3_adt import IQL

    make_dataset("test/pendulum-one-step-v0", "Pendulum-v1", random_rollouts("Pendulum-v1", 5, 1))
    data = OfflineData.from_minari("test/pendulum-one-step-v0")
    assert data.n_steps == data.n_episodes == 5 and np.all(data.timesteps == 0)
    with pytest.raises(ValueError, match=r"only episodes of 1 step.*context_len=10.*Record whole episodes"):
        VADT(dataset=data, context_len=10)
    # A Markov policy learns from transitions alone.
    assert IQL(dataset=data, critic_steps=1).context_len == 1


@pytest.mark.parametrize(("field", "episode"), [("observations", 2), ("actions", 0), ("rewards", 1)])
def test_non_finite_values_name_the_episode_and_field(minari_root, field, episode):
    buffers = random_rollouts("Pendulum-v1", 3, 10)
    getattr(buffers[episode], field)[4] = np.inf if field == "actions" else float("nan")
    dataset_id = f"test/pendulum-bad-{field}-v0"
    make_dataset(dataset_id, "Pendulum-v1", buffers)
    with pytest.raises(ValueError, match=rf"episode {episode}: {field} contain NaN or inf\. Remove or repair"):
        OfflineData.from_minari(dataset_id)


def test_non_finite_goal_names_the_part(minari_root):
    buffers = random_rollouts("PointMaze_UMaze-v3", 2, 6)
    buffers[1].observations["desired_goal"][3, 1] = float("nan")
    make_dataset("test/umaze-bad-goal-v0", "PointMaze_UMaze-v3", buffers)
    with pytest.raises(ValueError, match=r"episode 1: observations\['desired_goal'\] contain NaN"):
        OfflineData.from_minari("test/umaze-bad-goal-v0")


def test_actions_outside_the_bounds_are_clipped_with_a_warning(minari_root):
    buffers = random_rollouts("Pendulum-v1", 3, 10)
    buffers[0].actions[2] = 3.0
    buffers[2].actions[7] = -2.5
    make_dataset("test/pendulum-out-of-bounds-v0", "Pendulum-v1", buffers)
    with pytest.warns(UserWarning, match=r"2 of 30 action rows lie outside .*low \[-2\.0\], high \[2\.0\].*clipped"):
        data = OfflineData.from_minari("test/pendulum-out-of-bounds-v0")
    assert data.actions[2, 0] == 2.0 and data.actions[27, 0] == -2.0
    inside = np.ones(30, dtype=bool)
    inside[[2, 27]] = False
    expected = np.concatenate([b.actions for b in buffers]).astype(np.float32)
    np.testing.assert_array_equal(data.actions[inside], expected[inside])
