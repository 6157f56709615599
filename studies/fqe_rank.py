"""
Does FQE rank checkpoints as the env does, on the five MuJoCo rows of the `cpu` suite?

For each row (hopper, walker2d, halfcheetah medium-replay; hopper, walker2d medium-expert) V-ADT, DT and IQL are
trained with the `cpu` suite's settings (its budget of 3k actor steps and 20k critic steps, its architecture,
``sb3_adt.benchmark.training.build_kwargs``) and saved every ``--save-freq`` actor steps: with the defaults (3
algorithms, 1 seed, every 750 steps) 12 checkpoints per row. Each checkpoint is then

- rolled out in the evaluation env (``--episodes`` episodes from its resets, the suite's 1,000-step time limit):
  its mean return and its mean discounted return at ``--gamma``, averaged over the episodes;
- scored by FQE on the row's dataset (``FQE(model, dataset, gamma)``, ``--fqe-steps`` steps).

Per row it reports Spearman's rank correlation of the FQE estimates with the env's discounted and undiscounted
returns, and the regret of choosing by FQE: the best checkpoint's return less the return of FQE's first choice.

It is resumable: the checkpoints are kept under ``--out``/checkpoints, and each checkpoint's result is written to
``--out``/result.json as it comes (a rerun skips what is done; an interrupted training is run again from its start).
Cost, from one timed FQE fit (docs/guide/fqe.rst, "Run time"): about 6.5 core-hours for the FQE fits of the 60
checkpoints (40 of transformers, whose actions at some 150k next states cost most), half an hour of rollouts, and
the 15 trainings of the `cpu` suite's budget on top.

    python studies/fqe_rank.py --minari-root benchmark_results/minari   # the suite's datasets (made if missing)
    python studies/fqe_rank.py --rows hopper-medium-replay --fqe-steps 20000
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
ROWS = ("hopper-medium-replay", "walker2d-medium-replay", "halfcheetah-medium-replay", "hopper-medium-expert",
        "walker2d-medium-expert")  # fmt: skip


def spearman(x: list[float], y: list[float]) -> float:
    """Spearman's rank correlation (average ranks for ties)."""
    import numpy as np
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    return float(np.corrcoef(rx, ry)[0, 1])


def train(row: str, algorithm: str, seed: int, save_freq: int, folder: pathlib.Path, data, suite) -> list[pathlib.Path]:  # noqa: ANN001
    """The run's checkpoints, trained now unless all are there (an incomplete run is trained again)."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    from sb3_adt.benchmark.suites import ALGORITHMS, import_object
    from sb3_adt.benchmark.training import build_kwargs, reward_scale_of

    prefix = f"{algorithm}_seed{seed}"
    paths = [folder / f"{prefix}_{steps}_steps.zip" for steps in range(save_freq, suite.steps + 1, save_freq)]
    if all(path.is_file() for path in paths):
        return paths
    spec, dataset = ALGORITHMS[algorithm], suite.datasets[row]
    kwargs = build_kwargs(suite, algorithm, dataset, seed)
    scale = reward_scale_of(dataset, data)
    if scale is not None and spec.uses_critic and "reward_scale" not in spec.kwargs:
        kwargs["reward_scale"] = scale
    model = import_object(spec.path)(dataset=data, **kwargs)
    model.learn(suite.steps, callback=CheckpointCallback(save_freq, str(folder), name_prefix=prefix))
    return paths


def roll_out(model, eval_spec, episodes: int, gamma: float, seed: int) -> tuple[float, float]:  # noqa: ANN001
    """Mean return and mean discounted return of ``episodes`` episodes from the env's resets."""
    import gymnasium as gym
    import numpy as np

    from sb3_adt import DT

    env = gym.make(eval_spec)
    returns, discounted = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        state, reward, done, t, total, disc = None, 0.0, False, 0, 0.0, 0.0
        while not done:
            extra = {"rewards": np.array([reward], np.float32)} if isinstance(model, DT) else {}
            action, state = model.predict(obs, state=state, episode_start=np.array([t == 0]), **extra)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            disc += gamma**t * float(reward)
            done, t = terminated or truncated, t + 1
        returns.append(total)
        discounted.append(disc)
    env.close()
    return float(np.mean(returns)), float(np.mean(discounted))


def summary(results: list[dict]) -> dict[str, dict]:
    rows = {}
    for row in ROWS:
        mine = [r for r in results if r["row"] == row]
        if len(mine) < 3:
            continue
        estimates = [r["fqe_estimate"] for r in mine]
        chosen = max(mine, key=lambda r: r["fqe_estimate"])
        rows[row] = dict(
            checkpoints=len(mine),
            spearman_discounted=spearman(estimates, [r["discounted_return"] for r in mine]),
            spearman_return=spearman(estimates, [r["return"] for r in mine]),
            regret=max(r["return"] for r in mine) - chosen["return"],
            chosen=chosen["checkpoint"],
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--algorithms", nargs="+", default=["vadt", "dt", "iql"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--save-freq", type=int, default=750, help="actor steps between checkpoints")
    parser.add_argument("--fqe-steps", type=int, default=30_000, help="FQE gradient steps per checkpoint")
    parser.add_argument("--fqe-learning-rate", type=float, default=3e-4)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per checkpoint")
    parser.add_argument("--out", default="benchmark_results/fqe_rank")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())
    import torch as th

    th.set_num_threads(args.threads)
    from sb3_adt import FQE
    from sb3_adt.benchmark.suites import SUITES, load_offline_data
    from sb3_adt.fqe import load_model

    suite = SUITES["cpu"]
    out = pathlib.Path(args.out)
    result_file = out / "result.json"
    results: list[dict] = json.loads(result_file.read_text())["checkpoints"] if result_file.is_file() else []
    for row in args.rows:
        data, eval_spec, _ = load_offline_data(suite.datasets[row])
        for algorithm in args.algorithms:
            for seed in args.seeds:
                folder = out / "checkpoints" / row
                for path in train(row, algorithm, seed, args.save_freq, folder, data, suite):
                    if any(r["checkpoint"] == str(path) for r in results):
                        continue
                    model = load_model(path)
                    mean_return, discounted = roll_out(model, eval_spec, args.episodes, args.gamma, 10_000 + seed)
                    started = time.process_time()
                    fqe = FQE(model, dataset=data, gamma=args.gamma, learning_rate=args.fqe_learning_rate, seed=0)
                    fqe.learn(args.fqe_steps)
                    results.append(dict(row=row, algorithm=algorithm, seed=seed, checkpoint=str(path),
                                        num_timesteps=int(model.num_timesteps), fqe_estimate=fqe.estimate(),
                                        discounted_return=discounted, **{"return": mean_return},
                                        fqe_cpu_seconds=time.process_time() - started))  # fmt: skip
                    print(f"{path}: return {mean_return:.0f}, discounted {discounted:.1f}, "
                          f"FQE {results[-1]['fqe_estimate']:.1f}", flush=True)  # fmt: skip
                    out.mkdir(parents=True, exist_ok=True)
                    result_file.write_text(json.dumps(dict(command="python studies/fqe_rank.py", gamma=args.gamma,
                                                           fqe_steps=args.fqe_steps, checkpoints=results,
                                                           rows=summary(results)), indent=2))  # fmt: skip
    print(json.dumps(summary(results), indent=2))


if __name__ == "__main__":
    main()
