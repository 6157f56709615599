import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_adt import DT, VADT
from sb3_adt.common.evaluation import evaluate_policy, predict_takes_rewards
from sb3_adt.common.prompts import ReturnToGoPrompt
from sb3_adt.dt.dt import returns_to_go

SMALL = dict(context_len=4, batch_size=16, warmup_steps=5, return_scale=0.01,
             policy_kwargs=dict(d_model=16, n_layers=1), seed=0)  # fmt: skip


@pytest.fixture(scope="module")
def dt(pendulum_dataset):
    return DT("TransformerPolicy", dataset="test/pendulum-mixed-v0", **SMALL).learn(20)


def test_returns_to_go_per_episode():
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    np.testing.assert_allclose(returns_to_go(rewards, np.array([0, 2, 5])), [3, 2, 12, 9, 5, 6])


def test_dt_is_critic_free_regression_with_return_to_go_labels(dt):
    assert dt.critic_steps == 0 and dt.policy.critic is None and dt.num_timesteps == 20
    assert dt.policy.transformer.tokens_per_step == 3  # DT's own tokenization by default
    data = dt.data
    assert dt.target_return == pytest.approx(float(data.episode_returns().max()))
    states, _, actions = dt._dataset_tensors()
    rows = np.arange(data.episode_lengths[0])
    prompts, weights = dt._relabel(rows, states[rows], actions[rows])
    assert th.all(weights == 1)
    expected = np.cumsum(data.rewards[rows][::-1])[::-1] * 0.01
    np.testing.assert_allclose(prompts.squeeze(-1).numpy(), expected, rtol=1e-4, atol=1e-4)


def test_predict_decrements_return_to_go_and_resets(dt):
    obs = np.zeros((2, 3), dtype=np.float32)
    target = dt.target_return * 0.01
    _, state = dt.predict(obs)
    np.testing.assert_allclose(state.prompts[:, 0, 0], [target, target], rtol=1e-5)
    _, state = dt.predict(obs, state, episode_start=np.zeros(2, bool), rewards=np.array([-10.0, -20.0]))
    np.testing.assert_allclose(state.prompts[:, 1, 0], [target + 0.1, target + 0.2], rtol=1e-5)
    for _ in range(5):  # past the context window the return-to-go keeps being carried
        _, state = dt.predict(obs, state, episode_start=np.zeros(2, bool), rewards=np.array([-10.0, 0.0]))
    np.testing.assert_allclose(state.prompts[:, -1, 0], [target + 0.6, target + 0.2], rtol=1e-5)
    _, state = dt.predict(obs, state, episode_start=np.array([True, False]), rewards=np.array([-50.0, -50.0]))
    assert state.lengths.tolist() == [1, 4]
    np.testing.assert_allclose(state.prompts[0, 0, 0], target, rtol=1e-5)
    np.testing.assert_allclose(state.prompts[1, -1, 0], target + 0.7, rtol=1e-5)


def test_predict_without_rewards_warns_and_keeps_target(pendulum_dataset):
    model = DT("TransformerPolicy", dataset="test/pendulum-mixed-v0", **SMALL)
    obs = np.zeros(3, dtype=np.float32)
    _, state = model.predict(obs)
    with pytest.warns(UserWarning, match="no rewards"):
        _, state = model.predict(obs, state)
    np.testing.assert_allclose(state.prompts[0, :2, 0], model.target_return * 0.01, rtol=1e-5)


def test_target_return_is_saved(dt, tmp_path):
    dt.policy.set_target_return(-123.0)
    dt.save(tmp_path / "dt.zip")
    loaded = DT.load(tmp_path / "dt.zip")
    assert float(loaded.policy.high_level.target_return) == -123.0
    obs = np.zeros(3, dtype=np.float32)
    a1, _ = dt.predict(obs)
    a2, _ = loaded.predict(obs)
    np.testing.assert_allclose(a1, a2, atol=1e-6)


def test_segment_anchor_reaches_the_sampler_and_is_saved(pendulum_dataset, tmp_path):
    model = DT("TransformerPolicy", dataset="test/pendulum-mixed-v0", segment_anchor="end", **SMALL).learn(2)
    assert model._segment_sampler.anchor == "end"
    model.save(tmp_path / "dt.zip")
    loaded = DT.load(tmp_path / "dt.zip", dataset="test/pendulum-mixed-v0").learn(2)
    assert loaded.segment_anchor == "end" and loaded._segment_sampler.anchor == "end"
    assert DT("TransformerPolicy", dataset="test/pendulum-mixed-v0", **SMALL).segment_anchor == "start"
    with pytest.raises(ValueError, match="segment_anchor must be one of 'start', 'end', 'mixed', got 'begin'"):
        DT("TransformerPolicy", dataset="test/pendulum-mixed-v0", segment_anchor="begin", **SMALL)


def test_return_to_go_prompt_relabel_needs_returns():
    prompt = ReturnToGoPrompt(10.0, scale=0.5)
    states = th.zeros(3, 2)
    assert th.all(prompt(states) == 5.0) and prompt(states).shape == (3, 1)
    with pytest.raises(ValueError, match="returns_to_go"):
        prompt.relabel(states, th.zeros(3, 1))
    np.testing.assert_allclose(prompt.decrement(np.array([[5.0]]), np.array([2.0])), [[4.0]])


class RecordingModel:
    """Stands for a DT: records the rewards it is fed and acts at random."""

    def __init__(self, env):
        self.space, self.seen = env.action_space, []

    def predict(self, observation, state=None, episode_start=None, deterministic=True, rewards=None):
        self.seen.append((np.array(rewards), np.array(episode_start)))
        return np.stack([self.space.sample() for _ in range(len(observation))]), state


def test_evaluate_policy_feeds_rewards():
    env = Monitor(gym.make("Pendulum-v1", max_episode_steps=5))
    env.action_space.seed(0)
    model = RecordingModel(env)
    returns, lengths = evaluate_policy(model, env, n_eval_episodes=2, return_episode_rewards=True)
    assert lengths == [5, 5] and predict_takes_rewards(model)
    fed = np.concatenate([r for r, _ in model.seen])
    assert fed[0] == 0.0 and np.all(fed[1:5] < 0)  # first call: no reward yet, then the previous step's
    assert sum(fed[1:5]) + fed[5] == pytest.approx(returns[0], rel=1e-5)
    assert model.seen[5][1].all()  # the reset observation comes with episode_start


def test_evaluate_policy_matches_sb3_for_models_without_rewards(pendulum_dataset):
    model = VADT("TransformerPolicy", dataset="test/pendulum-mixed-v0", context_len=4, batch_size=16,
                 critic_steps=5, warmup_steps=5, policy_kwargs=dict(d_model=16, n_layers=1), seed=0)  # fmt: skip
    model.learn(5)
    assert not predict_takes_rewards(model)
    envs = [Monitor(gym.make("Pendulum-v1", max_episode_steps=20)) for _ in range(2)]
    for env in envs:
        env.reset(seed=0)  # the same start states for both evaluations
    ours = evaluate_policy(model, envs[0], n_eval_episodes=3, return_episode_rewards=True)
    theirs = sb3_evaluate_policy(model, envs[1], n_eval_episodes=3, return_episode_rewards=True)
    np.testing.assert_allclose(ours[0], theirs[0], rtol=1e-6)
    assert ours[1] == theirs[1]


def test_vadt_predict_ignores_rewards(pendulum_dataset):
    model = VADT("TransformerPolicy", dataset="test/pendulum-mixed-v0", context_len=4, batch_size=16,
                 critic_steps=5, warmup_steps=5, policy_kwargs=dict(d_model=16, n_layers=1), seed=0)  # fmt: skip
    obs = np.random.default_rng(0).normal(size=(3, 2, 3)).astype(np.float32)
    s1 = s2 = None
    for t in range(3):
        a1, s1 = model.policy.predict(obs[t], s1)
        a2, s2 = model.policy.predict(obs[t], s2, rewards=np.array([5.0, -5.0]))
        np.testing.assert_allclose(a1, a2)
        np.testing.assert_allclose(s1.prompts, s2.prompts)


def test_dt_reaches_a_rewarding_end_of_the_stitch_task_unlike_a_random_policy(minari_root):
    """
    The learning signal: prompted with the data's best return, DT follows the data's best path out of the start
    (a->f, about 4.5) on the tiny stitch env, where random actions almost never reach a rewarding end.
    """
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_adt.datasets.stitch import STITCH_ENV_ID, make_stitch_dataset, register_stitch_env

    register_stitch_env()
    dataset = make_stitch_dataset(n_episodes=100, seed=0, dataset_id="test/stitch-dt-v0", n_ref_episodes=1)
    th.manual_seed(0)
    model = DT(dataset=dataset, context_len=5, batch_size=32, warmup_steps=20, learning_rate=1e-3,
               policy_kwargs=dict(d_model=32, n_layers=1), seed=0).learn(400, log_interval=None)  # fmt: skip
    dt_mean, _ = evaluate_policy(model, make_vec_env(STITCH_ENV_ID, n_envs=4, seed=123), n_eval_episodes=8)
    env, rng, random_returns = gym.make(STITCH_ENV_ID), np.random.default_rng(0), []
    for i in range(8):
        env.reset(seed=123 + i)
        ret, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, size=2))
            ret, done = ret + reward, terminated or truncated
        random_returns.append(ret)
    # Measured: DT 4.25 (dataset seeds 0 and 1; 2.0 on seed 2), random 0.125, 0.0 with learning_rate=1e-9.
    assert dt_mean > np.mean(random_returns) + 1.0, (dt_mean, np.mean(random_returns))
