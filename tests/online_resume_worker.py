"""
One process of test_online_resume's kill test: ``straight`` (an online run, saved at its end), ``checkpointed``
(the same run with checkpoints, killed from outside) or ``resume`` (the latest checkpoint continued to the end).
"""

import sys

import torch as th
from stable_baselines3.common.env_util import make_vec_env
from test_online import SETTINGS, STITCH_ENV_ID, noise

from sb3_adt import VADT
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.online_checkpoint import OnlineCheckpointCallback
from sb3_adt.datasets.stitch import register_stitch_env

RUN = dict(total_timesteps=600, utd_ratio=1.5, train_freq=3)


def main(mode: str, *paths: str) -> None:
    th.set_num_threads(1)
    register_stitch_env()
    data = OfflineData.from_minari("test/stitch-d-only-v0")
    if mode == "resume":
        model = VADT.resume_online(paths[0], env=make_vec_env(STITCH_ENV_ID, n_envs=2, seed=7), dataset=data)
        out = paths[1]
    else:
        model = VADT(dataset=data, env=make_vec_env(STITCH_ENV_ID, n_envs=2, seed=0), seed=0, **SETTINGS[VADT])
        callback = OnlineCheckpointCallback(save_freq=60, save_path=paths[0]) if mode == "checkpointed" else None
        model.learn_online(**RUN, action_noise=noise(), callback=callback)
        out = paths[0]
    model.save(out)
    model.save_replay_buffer(f"{out}.pkl")


if __name__ == "__main__":
    main(*sys.argv[1:])
