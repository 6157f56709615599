"""
RewardFeedingEvalCallback prints what SB3's EvalCallback prints, line by line, on the same model and env; and the
rl-zoo3 launcher swaps rl-zoo3's EvalCallback only while its own train / enjoy runs.
"""

import pytest
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_adt import IQL
from sb3_adt.common.evaluation import RewardFeedingEvalCallback
from sb3_adt.common.wrappers import recover_env
from sb3_adt.datasets import make_pointmaze_dataset


@pytest.fixture(scope="module")
def maze_model(minari_root):
    dataset = make_pointmaze_dataset("umaze", n_steps=300, n_ref_episodes=1)
    model = IQL(dataset=dataset, critic_steps=3, batch_size=8, critic_batch_size=16, critic_net_arch=[16, 16], seed=0)
    model.learn(2)
    return dataset, model


def printed_evaluation(callback_class, dataset, model, capsys) -> list[str]:
    # Episodes that end at the goal or after 15 steps, so that both is_success and the lengths vary.
    env = make_vec_env(lambda: recover_env(dataset, continuing_task=False, max_episode_steps=15), n_envs=2, seed=0)
    capsys.readouterr()
    model.set_logger(configure(None, ["stdout"]))  # made while capsys holds stdout, so its table is captured
    callback = callback_class(env, eval_freq=1, n_eval_episodes=6, deterministic=True, verbose=1)
    model.set_env(env)  # SB3's callbacks ask the model for its env
    callback.init_callback(model)
    callback.on_step()
    env.close()
    return capsys.readouterr().out.splitlines()


def test_prints_what_sb3s_eval_callback_prints(maze_model, capsys):
    dataset, model = maze_model
    expected = printed_evaluation(EvalCallback, dataset, model, capsys)
    got = printed_evaluation(RewardFeedingEvalCallback, dataset, model, capsys)
    assert any(line.startswith("Episode length: ") and " +/- " in line for line in expected), expected
    assert any(line.startswith("Success rate: ") for line in expected), expected
    assert got == expected


def test_the_zoo_launcher_leaves_rl_zoo3_as_it_found_it():
    exp_manager = pytest.importorskip("rl_zoo3.exp_manager")
    from sb3_adt.zoo import register_algorithms
    from sb3_adt.zoo.launcher import rewards_fed_to_evaluation

    register_algorithms()
    assert exp_manager.EvalCallback is EvalCallback  # registering adds algorithms, and nothing else
    with rewards_fed_to_evaluation():
        assert exp_manager.EvalCallback is RewardFeedingEvalCallback
    assert exp_manager.EvalCallback is EvalCallback
