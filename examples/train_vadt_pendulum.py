"""
A client of the public API: make a Pendulum dataset, train V-ADT, evaluate it in a 4-env VecEnv, save it, reload it
and compare the reloaded model's actions.

    python examples/train_vadt_pendulum.py          # about 3 min on one thread of a busy 2-core CPU (measured)

The dataset goes to a fresh temporary Minari storage unless ``MINARI_DATASETS_PATH`` is set.
"""

from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--critic-steps", type=int, default=3000, help="IQL critic pretraining steps")
    parser.add_argument("--steps", type=int, default=1500, help="gradient steps of the transformer")
    parser.add_argument("--episodes", type=int, default=8, help="evaluation episodes")
    parser.add_argument("--out", default="vadt_pendulum.zip", help="where the model is saved")
    args = parser.parse_args()
    th.set_num_threads(1)  # the fastest on a small or busy CPU
    os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="minari-"))

    from sb3_adt import VADT
    from sb3_adt.datasets import make_pendulum_dataset

    dataset = make_pendulum_dataset("example/pendulum-mixed-v0", n_episodes=50, seed=0)
    model = VADT(
        "TransformerPolicy",
        dataset=dataset,
        context_len=10,
        batch_size=64,
        warmup_steps=100,
        learning_rate=3e-4,
        critic_steps=args.critic_steps,
        reward_scale=0.1,
        policy_kwargs=dict(d_model=64, n_layers=2),
    )
    model.learn(total_timesteps=args.steps, progress_bar=True)

    env = make_vec_env("Pendulum-v1", n_envs=4, seed=7)
    mean, std = evaluate_policy(model, env, n_eval_episodes=args.episodes)
    print(f"V-ADT: {mean:.1f} +- {std:.1f}")

    model.save(args.out)
    loaded = VADT.load(args.out, env=env)
    obs = env.reset()
    state, loaded_state, starts = None, None, np.ones(4, dtype=bool)
    for _ in range(50):
        action, state = model.predict(obs, state=state, episode_start=starts)
        loaded_action, loaded_state = loaded.predict(obs, state=loaded_state, episode_start=starts)
        assert np.array_equal(action, loaded_action)
        obs, _, starts, _ = env.step(action)
    print("identical actions after reload")


if __name__ == "__main__":
    main()
