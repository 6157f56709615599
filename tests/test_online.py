"""Offline-to-online fine-tuning (learn_online): the learning signal, the untouched dataset, saving, bad input."""

import pickle

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from test_save_load import differing

from sb3_adt import DT, GADT, HIQL, IQL, VADT
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.online_buffer import OnlineBuffer, check_buffer_memory
from sb3_adt.common.relabel import dataset_tensors
from sb3_adt.datasets.stitch import STITCH_ENV_ID, register_stitch_env

from helpers import make_dataset, random_rollouts

TRANSFORMER = dict(context_len=5, batch_size=16, warmup_steps=1, policy_kwargs=dict(d_model=16, n_layers=1))
SETTINGS = {
    VADT: dict(critic_steps=100, critic_batch_size=64, value_prompt_scale=0.1, **TRANSFORMER),
    IQL: dict(critic_steps=100, critic_batch_size=64, batch_size=16),
    DT: dict(return_scale=0.1, **TRANSFORMER),
}
ALGORITHMS = [VADT, IQL, DT]
#: Exploration whose mean is far from any action of the data: the online actions are told apart from the actor's.
SHIFT = np.array([0.8, -0.8])


def noise(mean=SHIFT, sigma=0.1):
    return NormalActionNoise(mean=np.asarray(mean, dtype=np.float64), sigma=sigma * np.ones(2))


@pytest.fixture(scope="module")
def d_only(minari_root):
    return d_only_data()


def d_only_data():
    """Random-action episodes of the stitch env started at d only: the region around a (the env's start) lacks."""
    register_stitch_env()
    dataset_id = "test/stitch-d-only-v0"
    if dataset_id not in minari.list_local_datasets():
        make_dataset(dataset_id, STITCH_ENV_ID, random_rollouts(STITCH_ENV_ID, 12, 20, seed=0, start="d"))
    return OfflineData.from_minari(dataset_id)


def model_of(algorithm, data, env=STITCH_ENV_ID, seed=0, **kwargs):
    return algorithm(dataset=data, env=env, seed=seed, **{**SETTINGS[algorithm], **kwargs})


def fine_tuned(algorithm, data, online_fraction, steps=200, **kwargs):
    model = model_of(algorithm, data)
    model.learn(20)
    return model.learn_online(steps, online_fraction=online_fraction, action_noise=noise(), online_ramp=0,
                              utd_ratio=2.0, **kwargs)  # fmt: skip


def actor_error(model, data):
    """The actor's mean squared error, in the scaled action space, on the segments of ``data`` (its own actions)."""
    states, _, actions = dataset_tensors(data, model.policy, model.device)
    with th.no_grad():  # the critic's labels of the rows (DT's: their returns-to-go)
        critic = model.policy.critic is not None
        labels = model._relabel(np.arange(len(states)), states, actions) if critic else None
        prompts, _ = labels or model._relabel_online(data, states, actions)
    model.policy.set_training_mode(False)
    errors = []
    with th.no_grad():
        for start, length in zip(data.episode_starts, data.episode_lengths, strict=True):
            for first in range(start, start + length, model.context_len):
                rows = th.arange(first, min(first + model.context_len, start + length))
                timesteps = th.as_tensor(data.timesteps[rows.numpy()])[None]
                pred = model.policy.transformer(prompts[rows][None], states[rows][None], actions[rows][None], timesteps)
                errors.append((pred[0] - actions[rows]).pow(2).sum(-1))
    return float(th.cat(errors).mean())


def critic_td_error(model, data):
    """The critic's squared TD error of Q on the transitions of ``data``."""
    states, next_states, actions = dataset_tensors(data, model.policy, model.device)
    critic = model.policy.critic
    rewards = th.as_tensor(data.rewards * model.reward_scale + model.reward_shift)
    with th.no_grad():
        target = rewards + critic.gamma * (1 - th.as_tensor(data.terminations, dtype=th.float32)) * critic.value(
            next_states
        )
        return float((critic.q_value(states, actions, target=False) - target).pow(2).mean())


# ---- the learning signal -----------------------------------------------------------------------------------------


# V-ADT's run is the longest (about 25 s): it runs with the slow tests, IQL's and DT's in the default run.
@pytest.mark.parametrize(
    "algorithm", [pytest.param(VADT, marks=pytest.mark.slow), IQL, DT], ids=lambda cls: cls.__name__
)
def test_online_episodes_reach_the_critic_and_the_actor(algorithm, d_only):
    """
    The dataset starts at d, the env at a; the exploration noise pushes the actions off the actor's. The same run
    with online_fraction=0 (no online row ever sampled) is the control: on the online episodes of the run that
    mixes them in, its actor (and critic) fit worse.
    """
    mixed = fine_tuned(algorithm, d_only, online_fraction=0.5)
    control = fine_tuned(algorithm, d_only, online_fraction=0.0)
    online = mixed.replay_buffer.as_data()
    assert online.n_episodes == 10 and np.all(online.states[online.episode_starts, 1] > 0.5), "episodes start at a"
    mixed_error, control_error = actor_error(mixed, online), actor_error(control, online)
    print(f"{algorithm.__name__}: actor error {mixed_error:.4f} against {control_error:.4f}", end="; ")
    assert mixed_error < 0.5 * control_error, (mixed_error, control_error)  # 0.02 to 0.17 of it at seed 0
    if algorithm is not DT:
        mixed_td, control_td = critic_td_error(mixed, online), critic_td_error(control, online)
        print(f"critic TD error {mixed_td:.4f} against {control_td:.4f}")
        assert mixed_td < 0.7 * control_td, (mixed_td, control_td)  # 0.38 and 0.47 of it at seed 0
        assert mixed._online_critic_updates == control._online_critic_updates == 2 * 200


def test_the_context_records_the_action_taken_and_dt_gets_its_rewards(d_only):
    for algorithm in (VADT, DT):
        model = model_of(algorithm, d_only, env=DummyVecEnv([lambda: gym.make(STITCH_ENV_ID)] * 2))
        model.learn_online(13, action_noise=noise(), learning_starts=100)  # 6 steps of 2 envs, no training
        context, taken = model._online_rollout.context, model._online_rollout.partial
        for env in range(2):
            actions = np.stack([step[2] for step in taken[env]])[-model.context_len :]
            np.testing.assert_allclose(context.actions[env], model.policy.scale_action(actions), atol=1e-6)
        if algorithm is DT:
            # The prompt of step t is target - (r_0 + ... + r_{t-1}), scaled: the rewards were fed to predict.
            rewards = np.array([step[3] for step in taken[0]])
            expected = (model.target_return - np.concatenate([[0.0], np.cumsum(rewards)[:-1]])) * model.return_scale
            np.testing.assert_allclose(context.prompts[0, :, 0], expected[-model.context_len :], atol=1e-5)


# ---- the dataset, the buffer, saving -----------------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_the_offline_dataset_is_untouched(algorithm, d_only):
    model = model_of(algorithm, d_only)
    before = {name: np.array(value, copy=True) for name, value in vars(d_only).items() if isinstance(value, np.ndarray)}
    model.learn_online(100, action_noise=noise())
    assert model.replay_buffer.n_episodes == 5 and model.data is d_only
    for name, value in before.items():
        after = getattr(d_only, name)
        assert after.dtype == value.dtype and after.tobytes() == value.tobytes(), name


def test_the_buffer_is_first_in_first_out_by_whole_episodes():
    space = gym.spaces.Box(-1, 1, (2,), np.float32)
    buffer = OnlineBuffer(10, space, space, state_dim=2)

    def episode(length, tag):
        rows = np.full((length, 2), tag, np.float32)
        return rows, rows + 0.5, rows, np.full(length, tag, np.float32), np.zeros(length, bool), np.eye(length)[-1] > 0

    for length, tag in ((4, 1), (4, 2), (3, 3)):
        buffer.add_episode(*episode(length, tag))
    assert buffer.episode_lengths == [4, 3] and buffer.episode_ids == [1, 2] and buffer.size == 7
    data = buffer.as_data()
    assert data.rewards.tolist() == [2] * 4 + [3] * 3 and data.episode_starts.tolist() == [0, 4]
    assert data.timesteps.tolist() == [0, 1, 2, 3, 0, 1, 2] and data.truncations.tolist() == [0, 0, 0, 1, 0, 0, 1]
    buffer.add_episode(*episode(12, 4))  # longer than the buffer: its last 10 steps
    assert buffer.episode_lengths == [10] and buffer.timesteps[:10].tolist() == list(range(2, 12))
    assert data.rewards.tolist() == [2] * 4 + [3] * 3, "as_data is a copy"
    restored = pickle.loads(pickle.dumps(buffer))
    assert restored.states.shape == (10, 2) and restored.size == 10
    assert restored.as_data().states.tobytes() == buffer.as_data().states.tobytes()
    small = OnlineBuffer(1000, space, space, state_dim=2)
    small.add_episode(*episode(3, 1))
    assert len(pickle.dumps(small)) < 2000, "only the rows in use are pickled"


@pytest.mark.parametrize("algorithm", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_save_and_load_of_an_online_run_with_its_replay_buffer(algorithm, d_only, tmp_path):
    model = model_of(algorithm, d_only)
    model.learn_online(100, action_noise=noise())
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = algorithm.load(tmp_path / "model.zip", dataset=d_only, env=gym.make(STITCH_ENV_ID))
    assert loaded.replay_buffer is None, "save() leaves the buffer out, as SB3's"
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert differing(loaded, model) == []
    assert loaded._online_critic_updates == model._online_critic_updates
    ours, theirs = loaded.replay_buffer.as_data(), model.replay_buffer.as_data()
    for name in OnlineBuffer._FIELDS:
        assert getattr(ours, name).tobytes() == getattr(theirs, name).tobytes(), name
    assert loaded.replay_buffer.episode_lengths == model.replay_buffer.episode_lengths
    loaded.learn_online(40, reset_num_timesteps=False)  # goes on from the loaded buffer
    assert loaded.num_timesteps == 140 and loaded.replay_buffer.n_episodes == 7


@pytest.mark.parametrize("algorithm", ALGORITHMS, ids=lambda cls: cls.__name__)
def test_a_saved_online_run_resumes_exactly(algorithm, d_only, tmp_path):
    """
    Saved with its buffer part-way, loaded and fine-tuned on in a new env, a run equals the one that went on
    without the save in the same new env: the weights, the optimizers, the buffer. The episodes in progress at the
    save are dropped in both (a new env starts new episodes); the action noise's numpy draws are resumed.
    """

    def env(seed):
        return make_vec_env(STITCH_ENV_ID, n_envs=1, seed=seed)

    def settings():
        return dict(action_noise=noise())

    straight = model_of(algorithm, d_only)
    straight.learn_online(110, env=env(1), **settings())  # 5 episodes and 10 steps of a sixth
    straight.save(tmp_path / "model.zip")
    straight.save_replay_buffer(tmp_path / "buffer")
    straight.learn_online(90, env=env(2), reset_num_timesteps=False, **settings())
    resumed = algorithm.load(tmp_path / "model.zip", dataset=d_only)
    np.random.seed(12345)  # whatever the process drew since, the resumed run draws the saved run's noise
    resumed.load_replay_buffer(tmp_path / "buffer.pkl")
    resumed.learn_online(90, env=env(2), reset_num_timesteps=False, **settings())
    assert differing(resumed, straight) == []
    ours, theirs = resumed.replay_buffer.as_data(), straight.replay_buffer.as_data()
    assert resumed.replay_buffer.n_episodes == 9
    for name in OnlineBuffer._FIELDS:
        assert getattr(ours, name).tobytes() == getattr(theirs, name).tobytes(), name


@pytest.mark.parametrize("algorithm", [VADT, DT], ids=lambda cls: cls.__name__)
def test_the_same_seed_gives_the_same_online_run(algorithm, d_only):
    runs = [model_of(algorithm, d_only).learn_online(60, action_noise=noise()) for _ in range(2)]
    assert differing(*runs) == []
    assert runs[0].replay_buffer.as_data().fingerprint() == runs[1].replay_buffer.as_data().fingerprint()


def test_callbacks_logger_and_progress_bar(d_only, tmp_path):
    model = model_of(VADT, d_only, env=make_vec_env(STITCH_ENV_ID, n_envs=2, seed=0))
    model.set_logger(configure(str(tmp_path), ["csv"]))
    checkpoints = CheckpointCallback(save_freq=25, save_path=str(tmp_path / "ckpt"), name_prefix="vadt")
    model.learn_online(100, callback=checkpoints, log_interval=2, progress_bar=True, train_freq=(1, "episode"))
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["vadt_100_steps.zip", "vadt_50_steps.zip"]
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    wanted = {"rollout/ep_rew_mean", "train/actor_loss", "train/critic_q_loss", "online/buffer_steps", "time/fps"}
    assert wanted <= set(header)
    # Trained at the end of every round of 2 episodes (one per env) and at the end of the run, at utd 1.
    assert model._online_critic_updates == 100


# ---- bad input, refused before any step --------------------------------------------------------------------------


class NanReward(gym.Wrapper):
    def __init__(self, env, at_step):
        super().__init__(env)
        self.at_step, self.t = at_step, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return obs, float("nan") if self.t == self.at_step + 1 else reward, terminated, truncated, info


def test_bad_input_is_refused_before_any_step(d_only, minari_root):
    model = model_of(VADT, d_only)
    with pytest.raises(ValueError, match="does not match the model/dataset"):
        model.learn_online(10, env="Pendulum-v1")
    with pytest.raises(ValueError, match="VecNormalize"):
        model.learn_online(10, env=VecNormalize(DummyVecEnv([lambda: gym.make(STITCH_ENV_ID)])))
    with pytest.raises(MemoryError, match="buffer_size=10,000,000,000,000 needs about .* GiB"):
        model.learn_online(10, buffer_size=10**13)
    bad = [(dict(online_fraction=1.5), "online_fraction"), (dict(utd_ratio=0), "utd_ratio"),
           (dict(train_freq=(2, "epoch")), "unit of train_freq"), (dict(buffer_size=0), "buffer_size")]  # fmt: skip
    for kwargs, message in bad:
        with pytest.raises(ValueError, match=message):
            model.learn_online(10, **kwargs)
    assert model.num_timesteps == 0 and model.replay_buffer is None and not model.critic_pretrained
    env = DummyVecEnv([lambda: gym.make(STITCH_ENV_ID), lambda: NanReward(gym.make(STITCH_ENV_ID), at_step=3)])
    with pytest.raises(ValueError, match=r"Env 1 of the VecEnv returned a non-finite reward \(nan\) at step 3"):
        model.learn_online(50, env=env)
    assert model.replay_buffer.size == 0, "nothing of the episode with the NaN was stored"
    with pytest.raises(MemoryError, match="only 0.00 GiB"):
        check_buffer_memory(1000, 3, 1, available=1000)


def test_gadt_and_hiql_refuse_with_the_reason(minari_root):
    import gymnasium_robotics  # noqa: F401

    dataset_id = "test/umaze-online-v0"
    if dataset_id not in minari.list_local_datasets():
        make_dataset(dataset_id, "PointMaze_UMaze-v3", random_rollouts("PointMaze_UMaze-v3", 3, 15, seed=7))
    gadt = GADT(dataset=dataset_id, way_steps=5, critic_steps=1, batch_size=8, context_len=5, seed=0,
                policy_kwargs=dict(d_model=16, n_layers=1))  # fmt: skip
    hiql = HIQL(dataset=dataset_id, way_steps=5, critic_steps=1, batch_size=8, seed=0)
    for model in (gadt, hiql):
        name = type(model).__name__
        with pytest.raises(NotImplementedError, match=f"{name}.learn_online is not available: .*hindsight goal relab"):
            model.learn_online(10)
        # Refused before anything ran: no env step, no buffer.
        assert model.num_timesteps == 0 and model.replay_buffer is None
