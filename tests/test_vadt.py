import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import VADT

SMALL = dict(context_len=5, batch_size=32, warmup_steps=10, critic_steps=50, critic_batch_size=64,
             reward_scale=0.1, policy_kwargs=dict(d_model=16, n_layers=1), seed=0)  # fmt: skip


@pytest.fixture(scope="module")
def trained(pendulum_dataset):
    model = VADT("TransformerPolicy", dataset="test/pendulum-mixed-v0", **SMALL)
    return model.learn(30)


def rollout_actions(model, n_envs=3, steps=12, seed=3):
    venv = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=seed)
    obs, state, starts, out = venv.reset(), None, np.ones(n_envs, bool), []
    for _ in range(steps):
        action, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        out.append(action)
        obs, _, dones, _ = venv.step(action)
        starts = dones
    return np.stack(out)


def test_learn_counts_transformer_steps_and_pretrains_critic_once(trained):
    assert trained.num_timesteps == 30 and trained.critic_pretrained
    assert trained._critic_num_timesteps == 50
    critic = {k: v.clone() for k, v in trained.policy.critic.state_dict().items()}
    trained.learn(5, reset_num_timesteps=False)
    assert trained.num_timesteps == 35 and trained._critic_num_timesteps == 50
    for key, value in trained.policy.critic.state_dict().items():
        th.testing.assert_close(value, critic[key])


def test_predict_shapes_and_bounds(trained):
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=0)
    action, state = trained.predict(obs)
    assert action.shape == (1,) and state.lengths.tolist() == [1]
    assert np.all(np.abs(action) <= 2.0)
    actions = rollout_actions(trained, n_envs=4, steps=8)
    assert actions.shape == (8, 4, 1)
    with pytest.raises(ValueError, match="env.reset"):
        trained.predict(env.reset(seed=0))


def test_context_window_and_episode_start(trained):
    obs = np.random.default_rng(0).uniform(-1, 1, size=(9, 2, 3)).astype(np.float32)
    state = None
    for t in range(9):
        action, state = trained.predict(obs[t], state=state, episode_start=np.array([t == 0, t in (0, 6)]))
    assert state.lengths.tolist() == [5, 3] and state.steps.tolist() == [9, 3]
    # env 1 restarted at t=6: its action equals that of a fresh context fed the same three observations.
    fresh = None
    for t in range(6, 9):
        fresh_action, fresh = trained.predict(obs[t, 1:], state=fresh)
    np.testing.assert_allclose(action[1], fresh_action[0], rtol=1e-5)
    # The state the caller holds is never modified in place.
    before = state.states.copy()
    trained.predict(obs[0], state=state)
    np.testing.assert_array_equal(state.states, before)


def test_evaluate_policy_with_one_and_four_envs(trained):
    """Four envs stepped together give each env the episode it gets alone: the contexts of a batch never mix."""
    together, lengths = evaluate_policy(trained, make_vec_env("Pendulum-v1", n_envs=4, seed=0), n_eval_episodes=4,
                                        return_episode_rewards=True)  # fmt: skip
    # All four episodes end at the 200-step limit on the same step, so they are listed in the envs' order.
    assert lengths == [200] * 4
    alone = [evaluate_policy(trained, make_vec_env("Pendulum-v1", n_envs=1, seed=i), n_eval_episodes=1)[0]
             for i in range(4)]  # fmt: skip
    np.testing.assert_allclose(together, alone, rtol=1e-4)
    # The four reset states differ, so the comparison is not between four copies of one episode.
    assert len(set(np.round(together, 3))) == 4


def test_save_load_identical_actions_in_a_fresh_process(trained, tmp_path):
    path = tmp_path / "vadt.zip"
    trained.save(path)
    expected = rollout_actions(trained)
    loaded = VADT.load(path)
    np.testing.assert_array_equal(rollout_actions(loaded), expected)
    for key, value in trained.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[key], value, rtol=0, atol=0)
    assert loaded.policy.critic.q_optimizer.state_dict()["state"], "critic optimizer state is saved"
    code = (
        "import sys, numpy as np; sys.path.insert(0, sys.argv[2]); from test_vadt import rollout_actions; "
        "from sb3_adt import VADT; np.save(sys.argv[3], rollout_actions(VADT.load(sys.argv[1])))"
    )
    subprocess.run([sys.executable, "-c", code, str(path), str(tmp_path.parent.parent), str(tmp_path / "a.npy")],
                   check=True, cwd=str(__import__("pathlib").Path(__file__).parent))  # fmt: skip
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), expected)


def test_load_refuses_a_mismatched_env_and_keeps_the_file(trained, tmp_path):
    path = tmp_path / "vadt.zip"
    trained.save(path)
    size = path.stat().st_size
    with pytest.raises(ValueError, match="does not match the model"):
        VADT.load(path, env=make_vec_env("MountainCarContinuous-v0", n_envs=1))
    assert path.stat().st_size == size


def test_loaded_model_needs_a_dataset_to_train_and_never_pretrains_again(trained, tmp_path, pendulum_dataset):
    path = tmp_path / "vadt.zip"
    trained.save(path)
    loaded = VADT.load(path)
    with pytest.raises(ValueError, match="set_dataset"):
        loaded.learn(2)
    loaded = VADT.load(path, dataset="test/pendulum-mixed-v0")
    loaded.learn(3)
    assert loaded._critic_num_timesteps == trained._critic_num_timesteps


def test_env_with_other_spaces_is_refused(pendulum_dataset):
    with pytest.raises(ValueError, match="does not match the model/dataset"):
        VADT(dataset="test/pendulum-mixed-v0", env="MountainCarContinuous-v0", **SMALL)


def test_eval_and_checkpoint_callbacks(pendulum_dataset, tmp_path):
    model = VADT(dataset="test/pendulum-mixed-v0", env="Pendulum-v1", **SMALL)
    eval_cb = EvalCallback(make_vec_env("Pendulum-v1", n_envs=2, seed=0), n_eval_episodes=2, eval_freq=10,
                           log_path=str(tmp_path), best_model_save_path=str(tmp_path), verbose=0)  # fmt: skip
    ckpt = CheckpointCallback(save_freq=15, save_path=str(tmp_path / "ckpt"), name_prefix="vadt")
    model.learn(30, callback=[eval_cb, ckpt], progress_bar=True)
    evaluations = np.load(tmp_path / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [10, 20, 30]
    assert (tmp_path / "best_model.zip").exists()
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["vadt_15_steps.zip", "vadt_30_steps.zip"]
    VADT.load(tmp_path / "ckpt" / "vadt_30_steps.zip").predict(np.zeros(3, np.float32))


def test_logger_writes_critic_and_train_keys(pendulum_dataset, tmp_path):
    from stable_baselines3.common.logger import configure

    model = VADT(dataset="test/pendulum-mixed-v0", **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(20, log_interval=10)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"critic/v_loss", "critic/q_loss", "train/actor_loss", "time/total_timesteps"} <= set(header)


@pytest.mark.parametrize("kwargs", [dict(train_prompt="q"), dict(low_level_loss="regression"), dict(bf16=True),
                                    dict(tokens_per_step=3), dict(prompt="none")])  # fmt: skip
def test_variants_train_and_predict(pendulum_dataset, kwargs):
    model = VADT(dataset="test/pendulum-mixed-v0", **{**SMALL, **kwargs}).learn(5)
    assert rollout_actions(model, n_envs=2, steps=3).shape == (3, 2, 1)
    if "tokens_per_step" in kwargs:
        assert model.policy.transformer.tokens_per_step == 3
    if "prompt" in kwargs:
        assert model.policy.high_level.prompt_dim == 0


def test_bad_arguments_are_refused(pendulum_dataset):
    with pytest.raises(ValueError, match="low_level_loss"):
        VADT(dataset="test/pendulum-mixed-v0", low_level_loss="mse")
    with pytest.raises(ValueError, match="train_prompt"):
        VADT(dataset="test/pendulum-mixed-v0", train_prompt="g", **SMALL)
    with pytest.raises(ValueError, match="needs a dataset"):
        VADT()


@pytest.mark.slow  # a learning test of about a minute; the default run keeps DT's and the smaller ones
def test_vadt_stitches_where_behavior_cloning_of_the_same_data_cannot(minari_root):
    """
    The learning signal, on the paper's stitching task: from start a the data holds a -> b -> c (0.1 per step at c)
    and a -> f (a dead end); only stitching to the second half of d -> b -> e episodes reaches e (1 per step, the
    return of 13 that the scripted stitched policy gets). V-ADT gets there; behavior cloning of the same data with
    the same transformer and budget (no prompt, unweighted regression) cannot, and neither can random actions.
    """
    from sb3_adt.datasets.stitch import make_stitch_dataset

    dataset = make_stitch_dataset(n_episodes=100, seed=0, dataset_id="test/stitch-learning-v0")
    common = dict(dataset=dataset, context_len=5, batch_size=64, warmup_steps=50, learning_rate=1e-3, gamma=0.99,
                  seed=0, policy_kwargs=dict(d_model=32, n_layers=1))  # fmt: skip
    vadt = VADT(critic_steps=3000, beta=3.0, value_prompt_scale=0.1, expectile=0.9, **common).learn(600)
    bc = VADT(critic_steps=0, low_level_loss="regression", **{**common, "policy_kwargs": dict(
        d_model=32, n_layers=1, prompt="none")}).learn(600)  # fmt: skip

    def score(model: VADT) -> float:
        env = make_vec_env(lambda: dataset.recover_environment(eval_env=True), n_envs=4, seed=1)
        return float(evaluate_policy(model, env, n_eval_episodes=8)[0])

    # Measured on dataset seeds 0-3: V-ADT 13.0 / 13.0 / 10.1 / 13.0, behavior cloning 0.0 / 0.0 / 0.3 / 0.0.
    vadt_score, bc_score = score(vadt), score(bc)
    assert vadt_score > bc_score + 6.5, (vadt_score, bc_score)
    rng = np.random.default_rng(0)
    env = dataset.recover_environment(eval_env=True)
    random_returns = []
    for episode in range(8):
        env.reset(seed=episode)
        ret, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32))
            ret, done = ret + float(r), term or trunc
        random_returns.append(ret)
    assert vadt_score > np.mean(random_returns) + 6.5, (vadt_score, np.mean(random_returns))


def test_vadt_on_goal_dict_observations(minari_root):
    import gymnasium_robotics  # noqa: F401

    from helpers import make_dataset, random_rollouts

    make_dataset("test/umaze-vadt-v0", "PointMaze_UMaze-v3", random_rollouts("PointMaze_UMaze-v3", 3, 15, seed=5))
    model = VADT("MultiInputPolicy", dataset="test/umaze-vadt-v0", **SMALL).learn(5)
    assert model.policy.state_dim == 4 + 2 + 2  # [observation ; achieved_goal ; desired_goal]
    venv = make_vec_env("PointMaze_UMaze-v3", n_envs=2, seed=0, env_kwargs=dict(max_episode_steps=10))
    mean, _ = evaluate_policy(model, venv, n_eval_episodes=2)
    assert np.isfinite(mean)


def test_degenerate_awr_weights_are_logged_and_warned(pendulum_dataset, tmp_path):
    """The weights' effective sample size is logged; a tiny one (a few steps carry the loss) warns with the fix."""
    from stable_baselines3.common.logger import configure

    kwargs = dict(SMALL, critic_steps=300, reward_scale=1.0)
    # beta 100 puts the share about ten times below the warning's 1% (0.1%), so that the float differences between
    # CPUs cannot lift it over (beta 50 gave 1.3% on one machine, below 1% on others).
    model = VADT(dataset=pendulum_dataset, beta=100.0, weight_clip=1e8, **kwargs)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    with pytest.warns(UserWarning, match=r"effective sample size is .*% .*Lower `beta`"):
        model.learn(1, log_interval=None)
    ess = model.logger.name_to_value["relabel/weights_ess"]
    weights = model._segment_sampler.weights.double()
    assert ess == pytest.approx(float(weights.sum() ** 2 / (weights.pow(2).sum() * len(weights))))
    assert ess < 0.01
    calm = VADT(dataset=pendulum_dataset, beta=3.0, **dict(kwargs, reward_scale=0.1))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        calm.learn(1, log_interval=None)


def test_segment_ends_are_the_default_and_starts_stay_reachable(pendulum_dataset):
    # Drawn segment ends became V-ADT's default (measured in RESULTS.md); starts, the authors' sampling, remain.
    model = VADT("TransformerPolicy", "test/pendulum-mixed-v0", **SMALL).learn(1)
    assert model.segment_anchor == "end" and model._segment_sampler.anchor == "end"
    starts = VADT("TransformerPolicy", "test/pendulum-mixed-v0", segment_anchor="start", **SMALL).learn(1)
    assert starts._segment_sampler.anchor == "start"
