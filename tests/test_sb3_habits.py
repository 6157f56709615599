"""What an SB3 user does in the first hour: predict in a loop, set_dataset, policy save/load, set_env, imports."""

import subprocess
import sys
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import DT, GADT, HIQL, IQL, VADT
from sb3_adt.common.datasets import OfflineData

SMALL = dict(context_len=5, batch_size=16, warmup_steps=1, critic_steps=20, critic_batch_size=32, seed=0,
             policy_kwargs=dict(d_model=16, n_layers=1))  # fmt: skip


@pytest.fixture(scope="module")
def vadt(pendulum_dataset):
    return VADT(dataset=pendulum_dataset, **SMALL).learn(5, log_interval=None)


def test_a_stateless_predict_loop_warns_once(vadt):
    """`action, _ = model.predict(obs)` in a loop gives a context of 1 step: a warning says so, once."""
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    with pytest.warns(UserWarning, match=r"context of 1 step instead of 5.*pass the returned state back") as record:
        for _ in range(4):
            action, _ = vadt.predict(obs)
            obs, *_ = env.step(action)
    assert len([w for w in record if "state=None again" in str(w.message)]) == 1
    # The stateful loop, evaluate_policy and one-off calls with episode_start say nothing.
    fresh = VADT(dataset=vadt.data, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        state = None
        for t in range(4):
            action, state = fresh.predict(obs, state, episode_start=np.array([t == 0]))
            obs, *_ = env.step(action)
        evaluate_policy(fresh, make_vec_env("Pendulum-v1", n_envs=2, env_kwargs=dict(max_episode_steps=5)), 2)
        for _ in range(3):
            fresh.predict(obs, episode_start=np.array([True]))


@pytest.mark.parametrize("algorithm", [VADT, GADT], ids=lambda a: a.__name__)
def test_set_dataset_gives_an_untrained_model_the_datasets_statistics(algorithm, pendulum_dataset, minari_root):
    dataset = pendulum_dataset if algorithm is VADT else goal_dataset(minari_root)
    data = OfflineData.from_minari(dataset)
    env = dataset.recover_environment()
    kwargs = {k: v for k, v in SMALL.items() if k != "seed"}
    model = algorithm("TransformerPolicy", env=env, **kwargs)
    assert not model.policy.state_mean.any()  # built without data
    model.set_dataset(dataset)
    reference = algorithm(dataset=dataset, **kwargs)
    th.testing.assert_close(model.policy.state_mean, reference.policy.state_mean)
    th.testing.assert_close(model.policy.state_std, reference.policy.state_std)
    if algorithm is GADT:
        th.testing.assert_close(model.policy.goal_mean, reference.policy.goal_mean)
        th.testing.assert_close(model.policy.goal_std, reference.policy.goal_std)
    # A trained model keeps its own statistics, whatever data comes next.
    reference.learn(1, log_interval=None)
    before = reference.policy.state_mean.clone()
    shifted = OfflineData(**{**data.__dict__, "states": data.states + 5.0, "next_states": data.next_states + 5.0})
    if algorithm is GADT:
        shifted.parts = {k: v + 5.0 for k, v in data.parts.items()}
    reference.set_dataset(shifted)
    th.testing.assert_close(reference.policy.state_mean, before)


def goal_dataset(minari_root):
    import minari

    from helpers import make_dataset, random_rollouts

    if "test/umaze-habits-v0" in minari.list_local_datasets():
        return minari.load_dataset("test/umaze-habits-v0")
    import gymnasium_robotics  # noqa: F401

    return make_dataset("test/umaze-habits-v0", "PointMaze_UMaze-v3",
                        random_rollouts("PointMaze_UMaze-v3", 3, 20, seed=1))  # fmt: skip


@pytest.mark.parametrize("algorithm", [VADT, DT, IQL, GADT, HIQL], ids=lambda a: a.__name__)
def test_policy_save_and_load_round_trip_exactly(algorithm, pendulum_dataset, minari_root, tmp_path):
    goal = algorithm in (GADT, HIQL)
    dataset = goal_dataset(minari_root) if goal else pendulum_dataset
    kwargs = dict(SMALL)
    if algorithm in (IQL, HIQL):
        kwargs.pop("context_len"), kwargs.pop("policy_kwargs")
    if algorithm is DT:
        kwargs.pop("critic_steps"), kwargs.pop("critic_batch_size")
    model = algorithm(dataset=dataset, **kwargs).learn(3, log_interval=None)
    model.policy.save(tmp_path / "policy.pth")
    loaded = type(model.policy).load(tmp_path / "policy.pth")
    reference = model.policy.state_dict()
    assert set(loaded.state_dict()) == set(reference)
    for key, value in loaded.state_dict().items():
        assert th.equal(value, reference[key]), key
    env = dataset.recover_environment()
    obs, _ = env.reset(seed=0)
    state_a = state_b = None
    for t in range(6):
        start = np.array([t == 0])
        action_a, state_a = model.policy.predict(obs, state_a, episode_start=start)
        action_b, state_b = loaded.predict(obs, state_b, episode_start=start)
        np.testing.assert_array_equal(action_a, action_b)
        obs, *_ = env.step(action_a)


def test_set_env_after_load_takes_any_number_of_envs(vadt, tmp_path):
    from stable_baselines3.common.callbacks import EvalCallback

    vadt.save(tmp_path / "model.zip")
    model = VADT.load(tmp_path / "model.zip", dataset=vadt.data)
    env = make_vec_env("Pendulum-v1", n_envs=4, env_kwargs=dict(max_episode_steps=5))
    model.set_env(env)
    assert model.get_env() is env and model.n_envs == 4
    model.set_env(make_vec_env("Pendulum-v1", n_envs=2, env_kwargs=dict(max_episode_steps=5)))
    assert model.n_envs == 2
    # EvalCallback asks the model for an env: one added after loading serves it.
    model.learn(2, callback=EvalCallback(model.get_env(), eval_freq=1, n_eval_episodes=2), log_interval=None)
    with pytest.raises(ValueError, match="does not match"):
        model.set_env(make_vec_env("MountainCarContinuous-v0", n_envs=1))


def test_hiql_is_exported_from_the_package():
    out = subprocess.run([sys.executable, "-c", "from sb3_adt import HIQL; print(HIQL.__module__)"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert out.stdout.strip() == "sb3_adt.hiql.hiql"


def test_fps_counts_transformer_steps_over_transformer_time(pendulum_dataset):
    from stable_baselines3.common.callbacks import BaseCallback

    class Start(BaseCallback):
        def _on_training_start(self) -> None:
            self.start, self.now = self.model.start_time, time.time_ns()

        def _on_step(self) -> bool:
            return True

    model = VADT(dataset=pendulum_dataset, **dict(SMALL, critic_steps=400))
    pretrain, critic_done = model.pretrain_critic, []

    def pretrain_and_mark(*args, **kwargs):
        pretrain(*args, **kwargs)
        critic_done.append(time.time_ns())

    model.pretrain_critic = pretrain_and_mark
    callback, before = Start(), time.time_ns()
    model.learn(5, callback=callback, log_interval=None)
    # The clock of time/fps starts when the transformer does, after the critic's 400 steps, not when learn() did.
    assert before < critic_done[0] <= callback.start <= callback.now


def test_tensorboard_runs_are_named_after_the_algorithm(pendulum_dataset, tmp_path):
    pytest.importorskip("tensorboard")
    VADT(dataset=pendulum_dataset, tensorboard_log=str(tmp_path), **SMALL).learn(2, log_interval=1)
    assert [p.name for p in tmp_path.iterdir()] == ["VADT_1"]


@pytest.mark.parametrize("algorithm", [VADT, DT], ids=lambda a: a.__name__)
def test_mlp_policy_is_not_an_alias_of_the_transformer(algorithm, pendulum_dataset):
    with pytest.raises(ValueError, match=r"no policy 'MlpPolicy'.*TransformerPolicy.*sb3_adt\.IQL"):
        algorithm("MlpPolicy", dataset=pendulum_dataset)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(prompt="bad"), "prompt must be one of 'value', 'none', got 'bad'"),
        (dict(tokens_per_step=4), "tokens_per_step must be one of 2, 3, got 4"),
        (dict(train_prompt="x"), "train_prompt must be one of"),
        (dict(policy_kwargs={"d_modle": 8}), "unknown key 'd_modle' for VADTPolicy. Did you mean 'd_model'"),
    ],
)
def test_every_argument_is_checked_before_the_dataset_is_read(minari_root, kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        VADT(dataset="missing/not-there-v0", **kwargs)


@pytest.mark.parametrize("kwargs", [dict(context_len=7), dict(value_prompt_scale=2.0), dict(tokens_per_step=3)])
def test_iql_refuses_arguments_that_do_not_apply(minari_root, kwargs):
    with pytest.raises(ValueError, match=f"IQL does not take {next(iter(kwargs))}"):
        IQL(dataset="missing/not-there-v0", **kwargs)
    with pytest.raises(ValueError, match="HIQL does not take context_len"):
        HIQL(dataset="missing/not-there-v0", context_len=7)


def test_the_warm_up_is_never_more_than_a_tenth_of_the_run(pendulum_dataset):
    """learn(50) with the default warm-up of 10k steps used to train at a two-hundredth of its learning rate."""
    kwargs = {k: v for k, v in SMALL.items() if k != "warmup_steps"}
    model = VADT(dataset=pendulum_dataset, learning_rate=1e-3, **kwargs)
    assert model.warmup_steps == 10_000
    model.learn(50, log_interval=None)
    assert model.warmup_length == 5
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    model.learn(50, reset_num_timesteps=False, log_interval=None)  # the run now ends at 100 steps
    assert model.warmup_length == 10
    short = VADT(dataset=pendulum_dataset, learning_rate=1e-3, warmup_steps=3, **kwargs).learn(50, log_interval=None)
    assert short.warmup_length == 3


# ---- the second hour: rl-zoo3 habits, hidden arguments, the critic's budget -----------------------------------


def test_a_vec_normalize_env_is_refused_wherever_the_model_takes_an_env(vadt, pendulum_dataset, tmp_path):
    """VecNormalize's observations would be normalized again by the model's dataset statistics: wrong, silently."""
    from stable_baselines3.common.vec_env import VecNormalize

    normalized = VecNormalize(make_vec_env("Pendulum-v1", n_envs=2), norm_reward=False)
    why = r"VecNormalize.*normalize observations themselves.*statistics of their dataset.*without VecNormalize"
    with pytest.raises(ValueError, match=why):
        VADT(dataset=pendulum_dataset, env=normalized, **SMALL)
    with pytest.raises(ValueError, match=why):
        vadt.set_env(normalized)
    vadt.save(tmp_path / "vadt.zip")
    with pytest.raises(ValueError, match=why):
        VADT.load(tmp_path / "vadt.zip", env=normalized)
    vadt.set_env(normalized.venv)  # the unwrapped VecEnv, as the error says
    assert vadt.get_vec_normalize_env() is None


ALL_ALGORITHMS = [VADT, GADT, DT, IQL, HIQL]


@pytest.mark.parametrize("algorithm", ALL_ALGORITHMS, ids=lambda a: a.__name__)
def test_every_constructor_argument_is_in_the_signature_and_documented(algorithm):
    import inspect

    parameters = inspect.signature(algorithm.__init__).parameters
    assert not any(p.kind is p.VAR_KEYWORD for p in parameters.values())
    shared = {"warmup_steps", "max_grad_norm", "seed", "verbose", "device", "tensorboard_log", "policy_kwargs"}
    critic = {"critic_steps", "critic_batch_size", "reward_scale"}
    assert shared | (set() if algorithm is DT else critic) <= set(parameters)
    for name in set(parameters) - {"self"}:
        assert f":param {name}:" in algorithm.__doc__, f"{algorithm.__name__} does not document {name}"


@pytest.mark.parametrize("algorithm", ALL_ALGORITHMS, ids=lambda a: a.__name__)
def test_a_misspelled_keyword_names_the_algorithm_and_the_closest_argument(algorithm, minari_root):
    with pytest.raises(TypeError, match=rf"{algorithm.__name__}\(\) got an unexpected keyword argument 'warmup_step'"
                                        r"\. Did you mean 'warmup_steps'\?"):  # fmt: skip
        algorithm(dataset="missing/not-there-v0", warmup_step=10)


def test_dt_refuses_critic_arguments_with_the_reason(minari_root):
    with pytest.raises(ValueError, match="DT does not take critic_steps=5: DT has no critic"):
        DT(dataset="missing/not-there-v0", critic_steps=5)


def test_a_critic_that_dwarfs_learn_is_announced_at_once_with_its_time(pendulum_dataset):
    """learn(1000) with the default 1M critic steps ran for hours without a word at verbose=0."""
    model = VADT(dataset=pendulum_dataset, verbose=0, critic_net_arch=[16], critic_batch_size=32, seed=0,
                 policy_kwargs=dict(d_model=16, n_layers=1))  # fmt: skip
    assert model.critic_steps == 1_000_000
    update, start = model._critic_update, time.time()

    def update_at_most_50_times(sampler):
        if model._critic_num_timesteps >= 50:
            raise RuntimeError("no warning within the critic's first 50 steps")
        return update(sampler)

    model._critic_update = update_at_most_50_times
    with warnings.catch_warnings():
        # As an error, the warning also stops the pretraining: it came within the first steps.
        warnings.simplefilter("error", UserWarning)
        announced = (
            r"VADT\.learn\(1000\) first pretrains the critic for 1,000,000 gradient steps .*about [\d.]+ (h|min)"
        )
        with pytest.raises(UserWarning, match=announced + r" at the [\d,]+ steps/s"):
            model.learn(1000)
    assert time.time() - start < 30 and model._critic_num_timesteps < 10
    # A critic in proportion to the run says nothing.
    small = VADT(dataset=pendulum_dataset, **dict(SMALL, critic_steps=40))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        small.learn(5, log_interval=None)


def test_predict_raises_no_warning_in_an_evaluate_policy_loop(vadt):
    """torch.jit.trace's deprecation notices came out of every first full-window step of an evaluation."""
    from sb3_adt.common import export

    export._TRACED.pop(vadt.policy, None)  # a fresh trace, as in a new process
    env = make_vec_env("Pendulum-v1", n_envs=3, env_kwargs=dict(max_episode_steps=12), seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # pytest's own filters hide DeprecationWarning
        evaluate_policy(vadt, env, n_eval_episodes=3)
    assert [str(w.message) for w in caught] == []
    assert any(step is not None for step in export._TRACED[vadt.policy].values())  # the traced path ran


@pytest.mark.parametrize("algorithm", [IQL, HIQL], ids=lambda a: a.__name__)
def test_the_mlp_baselines_return_no_state_as_sb3s_mlp_policies(algorithm, pendulum_dataset, minari_root):
    if algorithm is IQL:
        model = IQL(dataset=pendulum_dataset, critic_steps=5, batch_size=8, critic_net_arch=[16], seed=0,
                    policy_kwargs=dict(net_arch=[16]))  # fmt: skip
        env = make_vec_env("Pendulum-v1", n_envs=2, env_kwargs=dict(max_episode_steps=8), seed=0)
    else:
        from sb3_adt.datasets import make_pointmaze_dataset
        from sb3_adt.datasets.pointmaze import _register_maze_envs

        maze = make_pointmaze_dataset("umaze", n_steps=300, episode_length=50, dataset_id="test/state-umaze-v0")
        model = HIQL(dataset=maze, critic_steps=5, critic_batch_size=16, batch_size=8, way_steps=5, seed=0,
                     critic_net_arch=[16], high_level_net_arch=[16], policy_kwargs=dict(net_arch=[16]))  # fmt: skip
        _register_maze_envs()
        env = make_vec_env("PointMaze_UMaze-v3", n_envs=2, env_kwargs=dict(max_episode_steps=8), seed=0)
    model.learn(2, log_interval=None)
    obs, state = env.reset(), None
    for t in range(10):
        action, state = model.predict(obs, state, episode_start=np.array([t == 0] * 2))
        assert state is None
        np.testing.assert_array_equal(action, model.predict(obs)[0])  # the observation alone decides
        obs, *_ = env.step(action)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=2)
    assert np.isfinite(mean)
