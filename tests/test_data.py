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
    assert data.states.shape == (data.n_steps, 4 + 2)
    np.testing.assert_array_equal(data.states, np.concatenate([data.parts["observation"],
                                                               data.parts["desired_goal"]], axis=1))  # fmt: skip
    np.testing.assert_array_equal(data.next_parts["achieved_goal"][:11], data.parts["achieved_goal"][1:12])


def test_missing_id_explains_how_to_get_it(minari_root):
    with pytest.raises(DatasetNotFoundError, match=r"minari download D4RL/pointmaze/large-v2.*sb3_adt.datasets"):
        OfflineData.from_minari("D4RL/pointmaze/large-v2")


def test_nan_in_data_names_the_episode(minari_root):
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
    mean, std = OfflineData.from_minari(pendulum_dataset).state_stats()
    np.testing.assert_allclose(model.policy.state_mean.numpy(), mean)
    np.testing.assert_allclose(model.policy.state_std.numpy(), std)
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


def test_transition_sampler(pendulum_dataset):
    data = OfflineData.from_minari(pendulum_dataset)
    sampler = TransitionSampler(data.states, data.actions, data.rewards, data.next_states,
                                data.terminations, seed=0)  # fmt: skip
    batch = sampler.sample(64)
    assert batch.states.shape == (64, 3) and batch.actions.shape == (64, 1) and batch.rewards.shape == (64,)
    assert batch.next_states.shape == (64, 3) and batch.terminals.shape == (64,)
