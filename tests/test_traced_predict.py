"""predict's traced full-window step: the same actions bit for bit as the eager step, for every algorithm."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_adt.common import export
from sb3_adt.common.evaluation import predict_takes_rewards

from helpers import tiny_model


def _envs(name, n_envs):
    if name in ("gadt", "hiql"):
        from sb3_adt.datasets.pointmaze import _register_maze_envs

        _register_maze_envs()
        kwargs = [dict(continuing_task=False, max_episode_steps=20 + 3 * i) for i in range(n_envs)]
        makers = [lambda k=k: Monitor(gym.make("PointMaze_UMaze-v3", **k)) for k in kwargs]
    else:
        makers = [lambda i=i: Monitor(gym.make("Pendulum-v1", max_episode_steps=9 + 5 * i)) for i in range(n_envs)]
    env = DummyVecEnv(makers)
    env.seed(1)
    return env


def _rollout(model, name, n_envs, steps=60):
    env = _envs(name, n_envs)
    obs, state = env.reset(), None
    starts, rewards = np.ones(n_envs, dtype=bool), np.zeros(n_envs, dtype=np.float32)
    actions = []
    for _ in range(steps):
        feed = {"rewards": rewards} if predict_takes_rewards(model) else {}
        action, state = model.predict(obs, state, episode_start=starts, **feed)
        actions.append(action)
        obs, rewards, starts, _ = env.step(action)
    env.close()
    return np.asarray(actions)


@pytest.mark.parametrize("name", ["vadt", "gadt", "dt", "iql", "hiql"])
@pytest.mark.parametrize("n_envs", [1, 8])
def test_traced_steps_act_exactly_as_the_eager_steps(name, n_envs, inference_datasets):
    model = tiny_model(name, inference_datasets)
    model.learn(3)
    model.policy.traced_predict = False
    eager = _rollout(model, name, n_envs)
    model.policy.traced_predict = True
    traced = _rollout(model, name, n_envs)
    np.testing.assert_array_equal(traced, eager)
    # The trace was kept: it reproduced the eager step when it was made.
    assert [step is not None for step in export._TRACED[model.policy].values()] == [True]


def test_a_changed_setting_is_a_new_trace_and_a_changed_buffer_is_read(inference_datasets):
    model = tiny_model("dt", inference_datasets)
    model.learn(3)
    first = _rollout(model, "dt", 2)
    model.policy.set_target_return(-50.0)  # a buffer, filled in place: the existing trace reads it
    model.policy.high_level.scale = 0.02  # a Python number, a constant of the trace: a new trace
    traced = _rollout(model, "dt", 2)
    assert len(export._TRACED[model.policy]) == 2
    model.policy.traced_predict = False
    np.testing.assert_array_equal(traced, _rollout(model, "dt", 2))
    assert not np.array_equal(first, traced)


def test_weights_changed_by_training_are_seen_by_the_trace(inference_datasets):
    model = tiny_model("vadt", inference_datasets)
    model.learn(3)
    before = _rollout(model, "vadt", 1)
    model.learn(5, reset_num_timesteps=False)
    after = _rollout(model, "vadt", 1)
    model.policy.traced_predict = False
    np.testing.assert_array_equal(after, _rollout(model, "vadt", 1))
    assert not np.array_equal(before, after)
