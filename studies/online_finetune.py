"""
Offline-to-online fine-tuning (``learn_online``) against SB3's SAC from scratch, on the stitch task and Pendulum.

For each seed: V-ADT and IQL are trained offline (the ``quick`` suite's budgets and domain settings), evaluated,
fine-tuned for ``--online-steps`` env steps and evaluated again; SAC (SB3's defaults, ``learning_starts`` 100) is
trained for the same number of env steps from scratch and evaluated. The table gives the mean return over
``--eval-episodes`` episodes, mean ± std over the seeds; ``results.json`` in ``--out`` keeps every figure.

    OMP_NUM_THREADS=1 python studies/online_finetune.py --tasks stitch pendulum --seeds 0 1 2 \\
        --online-steps 20000 --out benchmark_results/online

``--smoke`` cuts every budget to seconds (a check that the script runs, not a result).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise

from sb3_adt import IQL, VADT
from sb3_adt.benchmark.suites import SUITES, ensure_dataset
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.evaluation import evaluate_policy

#: The evaluation (and fine-tuning) env of each task.
ENVS = {"stitch": "sb3_adt/Stitch-v0", "pendulum": "Pendulum-v1"}
ALGORITHMS = {"vadt": VADT, "iql": IQL}


def offline_settings(task: str, algorithm: str, smoke: bool) -> tuple[dict[str, Any], int]:
    """The constructor arguments and offline gradient steps of ``algorithm`` on ``task`` (the ``quick`` suite's)."""
    suite = SUITES["smoke" if smoke else "quick"]
    spec = SUITES["quick"].datasets[task]
    kwargs: dict[str, Any] = {**spec.settings(algorithm), "critic_steps": suite.critic_steps}
    common = dict(suite.common)
    if algorithm == "iql":
        kwargs.update(batch_size=common["batch_size"], critic_batch_size=common["critic_batch_size"])
        kwargs["policy_kwargs"] = dict(net_arch=suite.mlp["net_arch"])
    else:
        kwargs.update(common, policy_kwargs=dict(suite.transformer))
    return kwargs, suite.steps


def score(model: Any, task: str, episodes: int, seed: int) -> float:
    env = make_vec_env(ENVS[task], n_envs=1, seed=10_000 + seed)
    return float(evaluate_policy(model, env, n_eval_episodes=episodes)[0])


def run_adt(task: str, algorithm: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    spec = SUITES["smoke" if args.smoke else "quick"].datasets[task]
    data = OfflineData.from_minari(ensure_dataset(spec))
    kwargs, steps = offline_settings(task, algorithm, args.smoke)
    model = ALGORITHMS[algorithm](dataset=data, env=make_vec_env(ENVS[task], n_envs=1, seed=seed), seed=seed, **kwargs)
    start = time.time()
    model.learn(steps)
    offline = score(model, task, args.eval_episodes, seed)
    action_dim = int(np.prod(model.action_space.shape))
    noise = NormalActionNoise(np.zeros(action_dim), args.noise * np.ones(action_dim))
    model.learn_online(
        args.online_steps, online_fraction=args.online_fraction, utd_ratio=args.utd_ratio, action_noise=noise,
        relabel_interval=args.relabel_interval, buffer_size=args.online_steps,
    )  # fmt: skip
    online = score(model, task, args.eval_episodes, seed)
    return {"offline": offline, "online": online, "seconds": time.time() - start}


def run_sac(task: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    start = time.time()
    model = SAC("MlpPolicy", make_vec_env(ENVS[task], n_envs=1, seed=seed), learning_starts=100, seed=seed)
    model.learn(args.online_steps)
    return {"offline": None, "online": score(model, task, args.eval_episodes, seed), "seconds": time.time() - start}


def table(results: list[dict[str, Any]], online_steps: int) -> str:
    def cell(values: list[float | None]) -> str:
        kept = [v for v in values if v is not None]
        return f"{np.mean(kept):.2f} ± {np.std(kept):.2f}" if kept else "-"

    lines = [f"| task | algorithm | offline | after {online_steps:,} online steps | seeds |", "|---|---|---|---|---|"]
    keys = sorted({(r["task"], r["algorithm"]) for r in results})
    for task, algorithm in keys:
        rows = [r for r in results if (r["task"], r["algorithm"]) == (task, algorithm)]
        offline, online = cell([r["offline"] for r in rows]), cell([r["online"] for r in rows])
        lines.append(f"| {task} | {algorithm} | {offline} | {online} | {len(rows)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["stitch", "pendulum"], choices=sorted(ENVS))
    parser.add_argument("--algorithms", nargs="+", default=["vadt", "iql", "sac"], choices=["vadt", "iql", "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--online-steps", type=int, default=20_000)
    parser.add_argument("--online-fraction", type=float, default=0.5)
    parser.add_argument("--utd-ratio", type=float, default=1.0)
    parser.add_argument("--relabel-interval", type=int, default=1_000)
    parser.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise (scaled actions)")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("benchmark_results/online"))
    parser.add_argument("--smoke", action="store_true", help="tiny budgets: checks that it runs")
    args = parser.parse_args(argv)
    if args.smoke:
        args.online_steps, args.eval_episodes, args.relabel_interval = 200, 2, 100
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for task in args.tasks:
        for seed in args.seeds:
            for algorithm in args.algorithms:
                run = run_sac(task, seed, args) if algorithm == "sac" else run_adt(task, algorithm, seed, args)
                results.append({"task": task, "algorithm": algorithm, "seed": seed, **run})
                print(json.dumps(results[-1]), flush=True)
                (args.out / "results.json").write_text(json.dumps(results, indent=2))
    print(table(results, args.online_steps))


if __name__ == "__main__":
    main()
