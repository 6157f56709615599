"""The critic baselines (IQL, HIQL) and V-ADT's ablations of section 5.2: each trains, predicts and reloads."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_adt import IQL, VADT
from sb3_adt.common.evaluation import evaluate_policy
from sb3_adt.common.prompts import NoPrompt
from sb3_adt.high_level import ValuePrompt
from sb3_adt.iql.policies import MlpActor

TINY = dict(batch_size=16, critic_steps=20, critic_batch_size=32, reward_scale=0.1, seed=0)
TRANSFORMER = dict(d_model=16, n_layers=1)


def rollout(model, env_id="Pendulum-v1", steps=6, n_envs=2):
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(env_id, n_envs=n_envs, seed=0)
    obs, state, starts = venv.reset(), None, np.ones(n_envs, bool)
    actions = []
    for _ in range(steps):
        action, state = model.predict(obs, state=state, episode_start=starts)
        obs, _, starts, _ = venv.step(action)
        actions.append(action)
    return np.stack(actions)


def test_iql_trains_predicts_and_reloads(pendulum_dataset, tmp_path):
    model = IQL("MlpPolicy", dataset="test/pendulum-mixed-v0", policy_kwargs=dict(net_arch=[32, 32]), **TINY)
    model.learn(15)
    assert isinstance(model.policy.transformer, MlpActor) and isinstance(model.policy.high_level, NoPrompt)
    assert model.context_len == 1 and model._critic_num_timesteps == 20
    assert len(model.policy.optimizer.param_groups[0]["params"]) == 6  # the actor's 3 layers only
    actions = rollout(model)
    assert actions.shape == (6, 2, 1) and np.all(np.abs(actions) <= 2.0)
    model.save(tmp_path / "iql.zip")
    loaded = IQL.load(tmp_path / "iql.zip")
    obs = np.array([1.0, 0.0, 0.5], dtype=np.float32)
    np.testing.assert_allclose(model.predict(obs)[0], loaded.predict(obs)[0], atol=1e-6)
    # The actor is Markov: the context does not change its action.
    _, state = model.predict(obs)
    np.testing.assert_allclose(model.predict(obs, state)[0], model.predict(obs)[0], atol=1e-6)
    mean, _ = evaluate_policy(model, Monitor(gym.make("Pendulum-v1", max_episode_steps=10)), n_eval_episodes=1)
    assert np.isfinite(mean)


@pytest.mark.parametrize(
    "ablation",
    [
        dict(policy_kwargs=dict(prompt="none", **TRANSFORMER)),
        dict(low_level_loss="regression", policy_kwargs=TRANSFORMER),
        dict(policy_kwargs=dict(tokens_per_step=3, **TRANSFORMER)),
    ],
    ids=["no-prompt", "regression-loss", "3-tokens"],
)
def test_vadt_ablations_train_and_predict(pendulum_dataset, ablation, tmp_path):
    model = VADT("TransformerPolicy", dataset="test/pendulum-mixed-v0", context_len=4, warmup_steps=5,
                 **TINY, **ablation)  # fmt: skip
    model.learn(10)
    policy = model.policy
    states, _, actions = model._dataset_tensors()
    prompts, weights = model._relabel(np.arange(50), states[:50], actions[:50])
    if ablation.get("low_level_loss") == "regression":
        assert th.all(weights == 1) and isinstance(policy.high_level, ValuePrompt)
    else:
        assert not th.all(weights == 1)
    if ablation["policy_kwargs"].get("prompt") == "none":
        assert isinstance(policy.high_level, NoPrompt) and prompts.shape == (50, 0)
    else:
        assert prompts.shape == (50, 1)
    assert policy.transformer.tokens_per_step == ablation["policy_kwargs"].get("tokens_per_step", 2)
    assert rollout(model).shape == (6, 2, 1)
    model.save(tmp_path / "model.zip")
    loaded = VADT.load(tmp_path / "model.zip")
    assert loaded.policy.transformer.tokens_per_step == policy.transformer.tokens_per_step
    assert type(loaded.policy.high_level) is type(policy.high_level)


@pytest.fixture(scope="module")
def goal_dataset(minari_root):
    import gymnasium_robotics

    from helpers import make_dataset, random_rollouts

    gym.register_envs(gymnasium_robotics)
    return make_dataset("test/pointmaze-random-v0", "PointMaze_UMaze-v3",
                        random_rollouts("PointMaze_UMaze-v3", 6, 40, seed=0, continuing_task=True))  # fmt: skip


def test_hiql_trains_predicts_and_reloads(goal_dataset, tmp_path):
    pytest.importorskip("sb3_adt.critics.hiql")
    from sb3_adt.hiql import HIQL

    model = HIQL("MultiInputPolicy", dataset="test/pointmaze-random-v0", batch_size=16, critic_steps=10,
                 critic_batch_size=32, way_steps=5, critic_net_arch=[32], policy_kwargs=dict(net_arch=[32]),
                 seed=0)  # fmt: skip
    model.learn(10)
    assert isinstance(model.policy.transformer, MlpActor) and model.context_len == 1
    assert model.policy.high_level.prompt_dim > 0  # the subgoal
    env = gym.make("PointMaze_UMaze-v3", continuing_task=True, max_episode_steps=10)
    obs, _ = env.reset(seed=0)
    action, state = model.predict(obs)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
    model.save(tmp_path / "hiql.zip")
    loaded = HIQL.load(tmp_path / "hiql.zip")
    np.testing.assert_allclose(loaded.predict(obs)[0], action, atol=1e-6)
    mean, _ = evaluate_policy(model, Monitor(env), n_eval_episodes=1)
    assert np.isfinite(mean)


@pytest.mark.parametrize("algorithm", ["iql", "vadt"])
def test_the_default_policy_trains_on_a_goal_dataset_with_its_env(goal_dataset, algorithm):
    # IQL's default "MlpPolicy" is the same class as its "MultiInputPolicy"; SB3's check for a dict observation
    # space with "MlpPolicy" (a different class in SB3) must not refuse it when the env is given.
    env = Monitor(gym.make("PointMaze_UMaze-v3", continuing_task=True, max_episode_steps=10))
    cls, kwargs = (IQL, dict(policy_kwargs=dict(net_arch=[32]))) if algorithm == "iql" else (VADT, {})
    if algorithm == "vadt":
        kwargs = dict(context_len=4, policy_kwargs=dict(d_model=16, n_layers=1))
    model = cls(dataset="test/pointmaze-random-v0", env=env, batch_size=16, critic_steps=10, critic_batch_size=32,
                seed=0, **kwargs).learn(5)  # fmt: skip
    mean, _ = evaluate_policy(model, env, n_eval_episodes=1)
    assert np.isfinite(mean)


def test_iql_actor_predicts_held_out_actions_of_a_clean_controller(minari_root):
    """
    The learning signal: trained on a noiseless swing-up controller's data, IQL's actor predicts the actions of
    held-out episodes (other reset states) far better than the best constant action, whose error is their variance.
    """
    from sb3_adt.common.datasets import OfflineData
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    make_pendulum_dataset("test/pendulum-clean-v0", n_episodes=10, max_noise=0.0, seed=0)
    held_out = OfflineData.from_minari(
        make_pendulum_dataset("test/pendulum-clean-held-out-v0", n_episodes=4, max_noise=0.0, seed=1)
    )
    th.manual_seed(0)
    model = IQL(dataset="test/pendulum-clean-v0", critic_steps=200, reward_scale=0.1, batch_size=64,
                learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64]), seed=0)  # fmt: skip
    model.learn(500, log_interval=None)
    predicted, _ = model.predict(held_out.states, deterministic=True)
    mse, variance = np.mean((predicted - held_out.actions) ** 2), held_out.actions.var(axis=0).mean()
    # Measured: 0.27 against a variance of 0.68 (0.87 with learning_rate=1e-9, an actor that does not learn).
    assert mse < 0.6 * variance, (mse, variance)


def goal_controller(obs: dict) -> np.ndarray:
    # A PD controller that heads for the episode's desired goal: the data's action is a function of state and goal.
    return np.clip(2.0 * (obs["desired_goal"] - obs["achieved_goal"]) - 0.5 * obs["observation"][2:], -1.0, 1.0)


def goal_rollouts(n_episodes: int, seed: int, noise: float) -> list:
    from minari.data_collector import EpisodeBuffer

    env = gym.make("PointMaze_Open-v3", continuing_task=True, reset_target=False, max_episode_steps=50)
    rng, buffers = np.random.default_rng(seed), []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards = {k: [v] for k, v in obs.items()}, [], []
        for _ in range(50):
            action = np.clip(goal_controller(obs) + noise * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
            obs, reward, _, _, _ = env.step(action)
            for key, value in obs.items():
                observations[key].append(value)
            actions.append(action)
            rewards.append(float(reward))
        buffers.append(EpisodeBuffer(observations={k: np.stack(v) for k, v in observations.items()},
                                     actions=np.stack(actions), rewards=rewards, terminations=[False] * 50,
                                     truncations=[False] * 49 + [True], infos={}))  # fmt: skip
    return buffers


@pytest.mark.slow
def test_hiql_predicts_held_out_actions_of_a_goal_directed_controller(goal_dataset):
    """
    The learning signal: trained on a noisy goal-directed controller, HIQL (subgoal from the high level, action from
    the low level) predicts the noiseless controller's actions on held-out goals better than any constant action.
    """
    from sb3_adt.hiql import HIQL

    from helpers import make_dataset

    # 100 episodes and a 3000-step critic: on 20 episodes and 300 critic steps the error was 0.6x the variance, and a
    # longer critic on those 20 made it worse (its subgoals fit the few goals seen).
    make_dataset("test/pointmaze-open-goal-v0", "PointMaze_Open-v3", goal_rollouts(100, seed=0, noise=0.2))
    th.manual_seed(0)
    model = HIQL(dataset="test/pointmaze-open-goal-v0", batch_size=64, learning_rate=1e-3, critic_steps=3000,
                 critic_batch_size=256, way_steps=5, critic_net_arch=[64, 64], policy_kwargs=dict(net_arch=[64, 64]),
                 seed=0).learn(1000, log_interval=None)  # fmt: skip
    held_out = goal_rollouts(4, seed=1000, noise=0.0)
    predicted = [model.predict({k: v[:-1] for k, v in b.observations.items()}, deterministic=True)[0] for b in held_out]
    actions = np.concatenate([b.actions for b in held_out])
    mse, variance = np.mean((np.concatenate(predicted) - actions) ** 2), actions.var(axis=0).mean()
    # Measured: 0.10 against a variance of 0.29, 0.35x (0.45x and 0.47x on seeds 1 and 2; 0.27, 0.94x, with
    # learning_rate=1e-9, a policy that does not learn).
    assert mse < 0.6 * variance, (mse, variance)
