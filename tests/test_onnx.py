"""ONNX export: the exported step acts as ``predict`` over whole episodes, and OnnxPolicy drives evaluate_policy."""

import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_adt.common.evaluation import evaluate_policy, predict_takes_rewards

from helpers import tiny_model

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from sb3_adt.onnx import OnnxPolicy  # noqa: E402


def _envs(name, n_envs):
    if name in ("gadt", "hiql"):
        from sb3_adt.datasets.pointmaze import _register_maze_envs

        _register_maze_envs()
        # Episodes end at the goal, so the envs restart at different steps.
        return make_vec_env("PointMaze_UMaze-v3", n_envs=n_envs, seed=1, env_kwargs=dict(continuing_task=False,
                            max_episode_steps=40))  # fmt: skip
    # Time limits of different lengths: the envs restart at different steps, past a full window and before one.
    env = DummyVecEnv(
        [lambda i=i: Monitor(gym.make("Pendulum-v1", max_episode_steps=9 + 5 * i)) for i in range(n_envs)]
    )
    env.seed(1)
    return env


@pytest.mark.parametrize("name", ["vadt", "gadt", "dt", "iql", "hiql"])
@pytest.mark.parametrize("n_envs", [1, 8])
def test_the_exported_policy_acts_as_predict_over_whole_episodes(name, n_envs, inference_datasets, tmp_path):
    model = tiny_model(name, inference_datasets)
    model.learn(3)
    onnx = OnnxPolicy(model.export_onnx(tmp_path / f"{name}.onnx"))
    env = _envs(name, n_envs)
    obs = env.reset()
    state = onnx_state = None
    starts, rewards = np.ones(n_envs, dtype=bool), np.zeros(n_envs, dtype=np.float32)
    episodes = np.zeros(n_envs, dtype=int)
    feed = {"rewards": rewards} if predict_takes_rewards(model) else {}
    for _ in range(80):
        action, state = model.predict(obs, state, episode_start=starts, **feed)
        onnx_action, onnx_state = onnx.predict(obs, onnx_state, episode_start=starts, rewards=rewards)
        np.testing.assert_allclose(onnx_action, action, rtol=0, atol=1e-5)
        if state is not None:  # IQL's and HIQL's predict return None, as SB3's MLP policies
            np.testing.assert_array_equal(onnx_state.lengths, state.lengths)
        obs, rewards, starts, _ = env.step(action)
        feed = {"rewards": rewards} if feed else {}
        episodes += starts
    assert episodes.min() >= 1  # every env finished an episode and went on from a fresh context
    env.close()


@pytest.mark.parametrize("name", ["vadt", "dt"])
def test_evaluate_policy_gives_the_same_mean_return_from_both(name, inference_datasets, tmp_path):
    model = tiny_model(name, inference_datasets)
    model.learn(3)
    onnx = OnnxPolicy(model.export_onnx(tmp_path / f"{name}.onnx"))
    # SB3's evaluate_policy for V-ADT; sb3_adt's, which feeds the rewards, for DT's return-to-go.
    evaluate = sb3_evaluate_policy if name == "vadt" else evaluate_policy
    means = []
    for policy in (model, onnx):
        env = Monitor(gym.make("Pendulum-v1", max_episode_steps=30))
        env.reset(seed=5)
        means.append(evaluate(policy, env, n_eval_episodes=3)[0])
    assert means[0] == pytest.approx(means[1], rel=1e-5, abs=1e-4)


def test_export_writes_a_single_env_observation_without_a_batch(inference_datasets, tmp_path):
    model = tiny_model("gadt", inference_datasets)
    onnx = OnnxPolicy(model.export_onnx(tmp_path / "gadt.onnx"))
    env = gym.make("PointMaze_UMaze-v3", continuing_task=False)
    obs, _ = env.reset(seed=0)
    action, state = model.predict(obs, None, episode_start=np.ones(1, bool))
    onnx_action, onnx_state = onnx.predict(obs, None, episode_start=np.ones(1, bool))
    assert onnx_action.shape == action.shape == env.action_space.shape
    np.testing.assert_allclose(onnx_action, action, atol=1e-5)
    assert onnx.metadata["observation_keys"] == ["achieved_goal", "desired_goal", "observation"]


def test_onnx_policy_without_onnxruntime_names_the_extra(inference_datasets, tmp_path, monkeypatch):
    path = tiny_model("vadt", inference_datasets).export_onnx(tmp_path / "vadt.onnx")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ImportError, match=r"sb3_adt\[onnx\]"):
        OnnxPolicy(path)


def test_export_without_onnx_names_the_extra_and_leaves_no_file(inference_datasets, tmp_path, monkeypatch):
    model = tiny_model("vadt", inference_datasets)
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(ImportError, match=r"sb3_adt\[onnx\]"):
        model.export_onnx(tmp_path / "vadt.onnx")
    assert list(tmp_path.iterdir()) == []


def test_a_file_not_exported_by_sb3_adt_is_refused(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    node = helper.make_node("Identity", ["x"], ["y"])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])  # fmt: skip
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "other.onnx")
    with pytest.raises(ValueError, match="not written by sb3_adt"):
        OnnxPolicy(tmp_path / "other.onnx")
