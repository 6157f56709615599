"""
Train G-ADT on a PointMaze UMaze dataset made locally, evaluate it on 4 envs, save it, reload it.

    python examples/train_gadt_pointmaze.py                    # about 6.5 min on one thread of a busy 2-core CPU
    python examples/train_gadt_pointmaze.py --paper            # HIQL's 3 x 512 critic, 1M / 100k steps (GPU)

Measured with the defaults, the dataset made on the way (100k steps), on a 2-core CPU with other training
beside it; with the dataset already made it is shorter. The --paper budget is days on a CPU (an estimate from
the critic speeds in RESULTS.md, not measured).

The dataset goes to Minari's storage (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``) and is reused
by later runs.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import gymnasium_robotics
import minari
import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import GADT
from sb3_adt.common.wrappers import SuccessInfoWrapper
from sb3_adt.datasets import make_pointmaze_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="sb3_adt/pointmaze-umaze-diverse-v0")
    parser.add_argument("--dataset-steps", type=int, default=100_000, help="transitions of a new dataset")
    parser.add_argument("--critic-steps", type=int, default=3_000)
    parser.add_argument("--steps", type=int, default=1_000, help="gradient steps of the transformer")
    parser.add_argument("--paper", action="store_true", help="the paper's / HIQL's architecture and budget")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--out", default="gadt_pointmaze_umaze.zip")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    gym.register_envs(gymnasium_robotics)

    if args.dataset not in minari.list_local_datasets():
        print(f"making {args.dataset} ({args.dataset_steps} steps)")
        make_pointmaze_dataset("umaze", n_steps=args.dataset_steps, seed=args.seed, dataset_id=args.dataset)

    # continuing_task=False ends an episode when its goal is reached; the wrapper copies info["success"] into
    # info["is_success"], which SB3's EvalCallback turns into eval/success_rate.
    env = make_vec_env(
        "PointMaze_UMaze-v3", n_envs=4, seed=args.seed + 1000, env_kwargs=dict(continuing_task=False),
        wrapper_class=SuccessInfoWrapper,
    )  # fmt: skip
    if args.paper:
        model = GADT(dataset=args.dataset, env=env, critic_steps=1_000_000, seed=args.seed, verbose=1)
        steps = 100_000
    else:
        # A CPU-sized budget: a smaller critic whose target tracks faster, and a smaller transformer.
        model = GADT(
            dataset=args.dataset, env=env, critic_steps=args.critic_steps, critic_net_arch=[128, 128],
            critic_learning_rate=1e-3, critic_polyak=0.05, batch_size=64, learning_rate=3e-4, warmup_steps=200,
            policy_kwargs=dict(d_model=64, n_layers=2), seed=args.seed, verbose=1,
        )  # fmt: skip
        steps = args.steps
    model.learn(steps, log_interval=max(1, steps // 5))

    successes: list[bool] = []

    def record_success(locals_: dict, _globals: dict) -> None:
        if locals_["done"]:
            successes.append(bool(locals_["info"].get("is_success", False)))

    mean_return, _ = evaluate_policy(model, env, n_eval_episodes=args.episodes, callback=record_success)
    print(f"G-ADT success rate {np.mean(successes):.2f} over {len(successes)} episodes (return {mean_return:.2f})")

    model.save(args.out)
    loaded = GADT.load(args.out, env=env)
    obs = env.reset()
    states: list = [None, None]
    starts = np.ones(env.num_envs, dtype=bool)
    for _ in range(50):
        action, states[0] = model.predict(obs, state=states[0], episode_start=starts)
        reloaded, states[1] = loaded.predict(obs, state=states[1], episode_start=starts)
        if not np.array_equal(action, reloaded):
            raise SystemExit("the reloaded model acts differently")
        obs, _, starts, _ = env.step(action)
    print(f"saved to {args.out}; the reloaded model takes identical actions")


if __name__ == "__main__":
    main()
