"""Exact resume of an online run: checkpoints of learn_online, the replay of the episodes in progress, a SIGKILL."""

import os
import pathlib
import random
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from test_online import STITCH_ENV_ID, d_only_data, model_of, noise
from test_save_load import differing

from sb3_adt import DT, IQL, VADT
from sb3_adt.common.online_buffer import OnlineBuffer
from sb3_adt.common.online_checkpoint import OnlineCheckpointCallback, latest_checkpoint

WORKER = pathlib.Path(__file__).with_name("online_resume_worker.py")
# 2 envs of 20-step episodes: the checkpoints fall inside episodes, inside rounds of train_freq, with a fraction of
# an update owed (utd 1.5 over rounds of 3 steps of 2 envs: 9 updates a round).
RUN = dict(total_timesteps=160, utd_ratio=1.5, train_freq=3)


@pytest.fixture(scope="module")
def d_only(minari_root):
    return d_only_data()


def envs(seed):
    return make_vec_env(STITCH_ENV_ID, n_envs=2, seed=seed)


def same_buffers(a, b):
    ours, theirs = a.replay_buffer.as_data(), b.replay_buffer.as_data()
    return all(getattr(ours, name).tobytes() == getattr(theirs, name).tobytes() for name in OnlineBuffer._FIELDS)


@pytest.mark.parametrize("algorithm", [VADT, IQL, DT], ids=lambda cls: cls.__name__)
def test_a_run_resumed_from_a_checkpoint_is_the_uninterrupted_run(algorithm, d_only, tmp_path):
    straight = model_of(algorithm, d_only, env=envs(0)).learn_online(**RUN, action_noise=noise())
    saving = model_of(algorithm, d_only, env=envs(0))
    checkpoints = OnlineCheckpointCallback(save_freq=50, save_path=tmp_path)
    saving.learn_online(**RUN, action_noise=noise(), callback=checkpoints)
    assert differing(saving, straight) == [], "the checkpoints do not change the run"
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["online_100_steps", "online_150_steps", "online_50_steps"], names
    np.random.seed(999)  # whatever the process drew since: the action noise goes on from the checkpoint's state
    # A new VecEnv, seeded otherwise: the episodes in progress are replayed into it from their seeded resets.
    resumed = algorithm.resume_online(tmp_path / "online_50_steps", env=envs(123), dataset=d_only)
    assert resumed.num_timesteps == straight.num_timesteps == 160
    assert resumed._online_critic_updates == straight._online_critic_updates
    assert resumed._n_updates == straight._n_updates
    assert differing(resumed, straight) == []
    assert same_buffers(resumed, straight)
    assert resumed.replay_buffer.n_episodes == straight.replay_buffer.n_episodes == 8


def test_the_latest_complete_checkpoint_is_taken(d_only, tmp_path):
    model = model_of(VADT, d_only, env=envs(0))
    model.learn_online(60, callback=OnlineCheckpointCallback(save_freq=20, save_path=tmp_path, keep_last=2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["online_40_steps", "online_60_steps"]
    (tmp_path / "online_90_steps").mkdir()  # a folder without its files (a kill while writing leaves none)
    assert latest_checkpoint(tmp_path) == tmp_path / "online_60_steps"
    resumed = VADT.resume_online(tmp_path, env=envs(0))  # the zip's dataset id, found locally
    assert resumed.data.fingerprint() == d_only.fingerprint() and resumed.num_timesteps == 60
    with pytest.raises(FileNotFoundError, match="OnlineCheckpointCallback"):
        latest_checkpoint(tmp_path / "online_90_steps")


class UnseededNoise(gym.Wrapper):
    """Dynamics that draw from a generator no reset seeds: a replay of the actions lands elsewhere."""

    def __init__(self, env):
        super().__init__(env)
        self.noise = np.random.default_rng()

    def step(self, action):
        return self.env.step(np.clip(action + self.noise.normal(0, 0.3, np.shape(action)), -1, 1))


def test_an_env_whose_monitor_refuses_early_resets_is_not_seeded():
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    from sb3_adt.common.online_rollout import seedable

    assert seedable(envs(0))
    assert not seedable(DummyVecEnv([lambda: Monitor(gym.make(STITCH_ENV_ID), allow_early_resets=False)]))
    assert not seedable(VecFrameStack(envs(0), 2))


def test_an_env_that_replays_otherwise_starts_a_new_episode_with_a_warning(d_only, tmp_path):
    def noisy():
        return make_vec_env(STITCH_ENV_ID, n_envs=2, seed=0, wrapper_class=UnseededNoise)

    model = model_of(VADT, d_only, env=noisy())
    model.learn_online(70, callback=OnlineCheckpointCallback(save_freq=50, save_path=tmp_path))
    with pytest.warns(UserWarning, match=r"envs \[0, 1\] could not be rebuilt"):
        resumed = VADT.resume_online(tmp_path, env=noisy(), dataset=d_only)
    assert resumed.num_timesteps == 70
    # Checkpointed at 50 env steps (25 of each env: 5 into the second episodes, dropped), then 10 steps of each.
    assert resumed.replay_buffer.n_episodes == 2


def test_bad_resumes_are_refused(d_only, tmp_path):
    model = model_of(VADT, d_only, env=envs(0))
    model.learn_online(30, callback=OnlineCheckpointCallback(save_freq=20, save_path=tmp_path))
    with pytest.raises(ValueError, match="stepped 2 envs; resume it with a VecEnv of 2 envs, not 1"):
        VADT.resume_online(tmp_path, env=envs(0).envs[0], dataset=d_only)
    with pytest.raises(RuntimeError, match="inside learn_online"):
        model.learn(2, callback=OnlineCheckpointCallback(save_freq=1, save_path=tmp_path / "offline"))
    with pytest.raises(FileNotFoundError, match="No online checkpoint"):
        VADT.resume_online(tmp_path / "nothing", env=envs(0), dataset=d_only)


@pytest.mark.slow
def test_a_run_killed_at_a_random_moment_resumes_to_the_uninterrupted_model(d_only, minari_root, tmp_path):
    """A real SIGKILL from outside, at a random moment after the first checkpoint; resumed in a new process."""
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root), "OMP_NUM_THREADS": "1"}

    def worker(*args):
        return subprocess.Popen([sys.executable, str(WORKER), *map(str, args)], env=env)

    assert worker("straight", tmp_path / "straight.zip").wait() == 0
    killed = worker("checkpointed", tmp_path / "ckpt")
    while not any((tmp_path / "ckpt").glob("online_*_steps/run.pkl")):
        assert killed.poll() is None, "the run ended before its first checkpoint"
        time.sleep(0.05)
    moment = random.uniform(0.0, 0.7)
    time.sleep(moment)
    killed.send_signal(signal.SIGKILL)
    assert killed.wait() == -signal.SIGKILL, f"the run had ended before the kill at {moment:.2f} s"
    assert worker("resume", tmp_path / "ckpt", tmp_path / "resumed.zip").wait() == 0
    straight = VADT.load(tmp_path / "straight.zip", dataset=d_only)
    resumed = VADT.load(tmp_path / "resumed.zip", dataset=d_only)
    assert straight.num_timesteps == resumed.num_timesteps
    assert differing(resumed, straight) == [], f"killed {moment:.2f} s after the first checkpoint"
    straight.load_replay_buffer(tmp_path / "straight.zip.pkl")
    resumed.load_replay_buffer(tmp_path / "resumed.zip.pkl")
    assert same_buffers(resumed, straight)
