"""
Offline-to-online fine-tuning (``learn_online``) against SB3's SAC from scratch, on the stitch task, Pendulum and
a MuJoCo dataset of the ``cpu`` suite.

For each seed: V-ADT and IQL are trained offline with the budgets and settings of the benchmark suite the task
comes from (``quick`` for stitch and Pendulum, ``cpu`` for the MuJoCo row), evaluated, fine-tuned for
``--online-steps`` env steps and evaluated again on the same evaluation episodes (the same env seed), so that the
gain is paired by seed; SAC (SB3's defaults, ``learning_starts`` 100) is trained for the same number of env steps
from scratch and evaluated. The table gives mean ± std over the seeds of the return (the normalized score on the
MuJoCo row) and of the paired gain, online minus offline.

    OMP_NUM_THREADS=1 python studies/online_finetune.py --tasks stitch pendulum --seeds 0 1 2 \\
        --online-steps 2000 --out benchmark_results/online/stitch-pendulum

Every finished run is appended to ``results.json`` in ``--out`` at once, and a rerun skips the runs found there,
so a study stopped part-way goes on where it stopped (a run in progress starts again). Critics are cached in
``--critic-dir`` as the benchmark runner caches them, so V-ADT and IQL, whose critic settings are the same,
pretrain one critic per (dataset, seed) between them, and a run started again does not pretrain it again.

``--smoke`` cuts every budget to seconds (a check that the script runs, not a result).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise

from sb3_adt import DT, IQL, VADT
from sb3_adt.benchmark.critic_cache import pretrain_or_load_critic
from sb3_adt.benchmark.suites import SUITES, DatasetSpec, load_offline_data
from sb3_adt.benchmark.training import run_kwargs, source_commit
from sb3_adt.common.evaluation import evaluate_policy

#: Each task's suite and dataset in it (the smoke suite's stand-in for a quick check).
TASKS = {
    "stitch": ("quick", "stitch"),
    "pendulum": ("quick", "pendulum"),
    "pendulum-weak": ("quick", "pendulum-weak"),
    "pendulum-timid": ("quick", "pendulum-timid"),
    "halfcheetah-medium-replay": ("cpu", "halfcheetah-medium-replay"),
    "hopper-medium-replay": ("cpu", "hopper-medium-replay"),
    "walker2d-medium-replay": ("cpu", "walker2d-medium-replay"),
}
#: The algorithms fine-tuned from an offline model, and their changes from the suite's settings: DT online is
#: Online DT's (a stochastic policy under an entropy target, trained offline the same way before it goes online).
ALGORITHMS: dict[str, tuple[type, dict[str, Any]]] = {
    "vadt": (VADT, {}), "iql": (IQL, {}), "dt": (DT, {"stochastic": True}),
}  # fmt: skip
#: The tasks whose table gives the normalized score (D4RL's, from the dataset's reference scores).
NORMALIZED = ("halfcheetah-medium-replay", "hopper-medium-replay", "walker2d-medium-replay")


def pendulum_weak() -> DatasetSpec:
    """
    30 episodes of a weak controller: energy pumping that swings the pendulum up but never holds it there, with
    action noise of std up to 0.1 (returns about -530 on average; the swing-up controller that holds the top about
    -150). The noise is kept small on purpose: under noise of std up to 2 the data holds every action near the top,
    and V-ADT learned offline to hold it (-135 on seed 0), leaving fine-tuning nothing to do. With this little
    noise the data holds one action per state, so an offline policy can only follow the controller, and what it
    gains online it learns from its own episodes.
    """
    quick = SUITES["quick"].datasets["pendulum"]
    kwargs = {"n_episodes": 30, "controller": "pump", "max_noise": 0.1}
    return replace(quick, dataset_id="bench/pendulum-weak-v0", recipe_kwargs=kwargs)


def pendulum_timid() -> DatasetSpec:
    """
    The weak controller's 30 episodes with its torques clipped to 0.5 (the env's limit is 2). The pump data of
    :func:`pendulum_weak` left V-ADT nothing to gain online: offline it was already at SAC's level after 6,000 env
    steps, because bang-bang pumping at full torque shows near the top the torques that hold it there. Clipped to
    0.5, the data shows no torque that can hold the top from most states: the swing-up controller clipped the same
    way returns about -660 (against -184 unclipped, 20 episodes), so an offline policy that keeps to the data's
    actions leaves room that only its own episodes can show it.
    """
    quick = SUITES["quick"].datasets["pendulum"]
    kwargs = {"n_episodes": 30, "controller": "pump", "max_noise": 0.1, "torque_limit": 0.5}
    return replace(quick, dataset_id="bench/pendulum-timid-v0", recipe_kwargs=kwargs)


SPECS = {"pendulum-weak": pendulum_weak, "pendulum-timid": pendulum_timid}


def task_setup(task: str, smoke: bool) -> tuple[Any, Any]:
    """The suite and dataset spec of ``task`` (``--smoke`` takes the smoke suite's budgets and small datasets)."""
    suite_name, dataset = TASKS[task]
    spec = SPECS[dataset]() if dataset in SPECS else SUITES[suite_name].datasets[dataset]
    if smoke:
        smoke_suite = SUITES["smoke"]
        return smoke_suite, smoke_suite.datasets.get(dataset, spec)
    return SUITES[suite_name], spec


def score(model: Any, env_id: str, episodes: int, seed: int) -> float:
    """Mean return over ``episodes`` from the env seeded with ``10_000 + seed``."""
    env = make_vec_env(env_id, n_envs=1, seed=10_000 + seed)
    return float(evaluate_policy(model, env, n_eval_episodes=episodes)[0])


def normalized(value: float | None, refs: tuple[float, float] | None) -> float | None:
    return None if value is None or refs is None else 100.0 * (value - refs[0]) / (refs[1] - refs[0])


def run_adt(task: str, algorithm: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    suite, spec = task_setup(task, args.smoke)
    data, eval_spec, refs = load_offline_data(spec)
    # The run's own arguments (the reward scale for the algorithms with a critic; DT refuses one).
    kwargs = run_kwargs(suite, algorithm, spec, seed, data)
    env_id = eval_spec.id
    cls, changes = ALGORITHMS[algorithm]
    model = cls(dataset=data, env=make_vec_env(env_id, n_envs=1, seed=seed), **{**kwargs, **changes})
    start = time.time()
    # DT has no critic; Online DT explores by sampling its stochastic policy, not by added noise.
    cached = algorithm != "dt" and pretrain_or_load_critic(model, args.critic_dir, spec.dataset_id, seed)
    model.learn(suite.steps)
    offline = score(model, env_id, args.eval_episodes, seed)
    action_dim = int(np.prod(model.action_space.shape))
    noise = None if algorithm == "dt" else NormalActionNoise(np.zeros(action_dim), args.noise * np.ones(action_dim))
    model.learn_online(
        args.online_steps, online_fraction=args.online_fraction, utd_ratio=args.utd_ratio, action_noise=noise,
        online_ramp=args.online_ramp, buffer_size=max(args.online_steps, 1_000),
    )  # fmt: skip
    online = score(model, env_id, args.eval_episodes, seed)
    return {
        "offline": offline, "online": online, "offline_normalized": normalized(offline, refs),
        "online_normalized": normalized(online, refs), "critic_cached": cached, "seconds": time.time() - start,
    }  # fmt: skip


def run_sac(task: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    _, spec = task_setup(task, args.smoke)
    _, eval_spec, refs = load_offline_data(spec)
    start = time.time()
    model = SAC("MlpPolicy", make_vec_env(eval_spec.id, n_envs=1, seed=seed), learning_starts=100, seed=seed)
    model.learn(args.online_steps)
    online = score(model, eval_spec.id, args.eval_episodes, seed)
    return {
        "offline": None, "online": online, "offline_normalized": None, "online_normalized": normalized(online, refs),
        "seconds": time.time() - start,
    }  # fmt: skip


def table(results: list[dict[str, Any]]) -> str:
    """The RESULTS.md table: per task, online budget and algorithm, the seeds' values and their mean ± std."""

    def cell(values: list[float | None]) -> str:
        kept = [v for v in values if v is not None]
        if not kept:
            return "-"
        return " / ".join(f"{v:.1f}" for v in kept) + f" ({np.mean(kept):.1f} ± {np.std(kept):.1f})"

    lines = [
        "| task | online steps | algorithm | offline | after fine-tuning | paired gain | seeds |",
        "|---|---|---|---|---|---|---|",
    ]
    order = {name: i for i, name in enumerate(TASKS)}
    keys = {(r["task"], r["online_steps"], r["algorithm"]) for r in results}
    for task, steps, algorithm in sorted(keys, key=lambda k: (order[k[0]], k[1], [*ALGORITHMS, "sac"].index(k[2]))):
        group = [r for r in results if (r["task"], r["online_steps"], r["algorithm"]) == (task, steps, algorithm)]
        rows = sorted(group, key=lambda r: r["seed"])
        key = "_normalized" if task in NORMALIZED else ""  # MuJoCo rows in normalized score, the others in return
        offline, online = [r[f"offline{key}"] for r in rows], [r[f"online{key}"] for r in rows]
        gains = [b - a if a is not None else None for a, b in zip(offline, online, strict=True)]
        lines.append(f"| {task} | {steps:,} | {algorithm} | {cell(offline)} | {cell(online)} | {cell(gains)} | "
                     f"{len(rows)} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["stitch", "pendulum"], choices=sorted(TASKS))
    parser.add_argument("--algorithms", nargs="+", default=["vadt", "iql", "sac"], choices=[*ALGORITHMS, "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--online-steps", type=int, default=20_000)
    parser.add_argument("--online-fraction", type=float, default=0.5)
    parser.add_argument("--utd-ratio", type=float, default=1.0)
    parser.add_argument("--online-ramp", type=int, default=1_000, help="learn_online's (its default)")
    parser.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise (scaled actions)")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("benchmark_results/online"))
    parser.add_argument("--critic-dir", type=Path, default=None, help="critic cache (default: OUT/critics)")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets: checks that it runs")
    parser.add_argument("--table", nargs="+", type=Path, default=None, metavar="RESULTS_JSON",
                        help="print the table of these results.json files and stop (RESULTS.md's table)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.table:
        print(table([r for path in args.table for r in json.loads(path.read_text())]))
        return
    if args.smoke:
        args.online_steps, args.eval_episodes = 200, 2
    args.critic_dir = args.critic_dir or args.out / "critics"
    th.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "results.json"
    results: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    done = {(r["task"], r["algorithm"], r["seed"], r["online_steps"]) for r in results}
    for task in args.tasks:
        for seed in args.seeds:
            for algorithm in args.algorithms:
                if (task, algorithm, seed, args.online_steps) in done:
                    continue
                run = run_sac(task, seed, args) if algorithm == "sac" else run_adt(task, algorithm, seed, args)
                results.append({"task": task, "algorithm": algorithm, "seed": seed,
                                "online_steps": args.online_steps, **run, **source_commit()})  # fmt: skip
                print(json.dumps(results[-1]), flush=True)
                path.write_text(json.dumps(results, indent=2))
    print(table(results))


if __name__ == "__main__":
    main()
