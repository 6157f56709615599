"""
Is FQE's estimate of a fixed policy within 10% of its true discounted value, where the truth is known exactly?

On the stitch task and Pendulum (``bench/stitch-v0``, 200 episodes; ``bench/pendulum-mixed-v0``, 100 episodes, the
recipes of the ``quick`` suite) a V-ADT and an IQL are trained with a ``CheckpointCallback``; for each checkpoint,
the true value is the discounted return of its policy rolled out from every dataset episode's first state (both envs
can be put in the state an observation describes: ``sb3_adt.fqe.rollout``) for 1,000 steps without the time limit,
averaged over the episodes, and FQE (``FQE(model, dataset, gamma=0.99)``, the default network, step size 3e-4)
estimates the same from the dataset (20,000 steps, a target copy every 25: 800 copies, so that the part of the
value the iteration has not yet reached, ``gamma ** copies`` = 3e-4, is under 1%). Each result also records the
discounted return over the env's time limit (20 steps on stitch, 200 on Pendulum), the horizon the data covers.
Each checkpoint's result is written to ``--out``'s ``result.json`` as it comes (a rerun skips those done) and
``--plot`` draws the estimate against the truth.

    python studies/fqe_check.py                     # both tasks, 8 checkpoints
    python studies/fqe_check.py --plot-only --plot docs/results/fqe_check.png

The results are on the docs page docs/guide/fqe.rst.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent

#: The tasks: the env whose state is set for the truth, the dataset recipe, and the models' settings.
TASKS = {
    "stitch": dict(env_id="sb3_adt/Stitch-v0", dataset_id="bench/stitch-v0", reward_scale=1.0, time_limit=20),
    "pendulum": dict(env_id="Pendulum-v1", dataset_id="bench/pendulum-mixed-v0", reward_scale=0.1, time_limit=200),
}
#: FQE steps between two saves of a fit (a stopped run resumes from the last).
FIT_CHUNK = 5000
#: Actor steps at which each model is saved (and evaluated).
CHECKPOINTS = (500, 2000)


def make_dataset(task: str):  # noqa: ANN201
    from sb3_adt.datasets import make_pendulum_dataset, make_stitch_dataset

    if task == "stitch":
        return make_stitch_dataset(n_episodes=200, dataset_id=TASKS[task]["dataset_id"])
    return make_pendulum_dataset(TASKS[task]["dataset_id"], n_episodes=100)


def train_checkpoints(task: str, algorithm: str, data, folder: pathlib.Path) -> list[pathlib.Path]:  # noqa: ANN001
    """Train ``algorithm`` on the task's data, saving it at :data:`CHECKPOINTS`; the zips already there are kept."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    from sb3_adt import IQL, VADT

    paths = [folder / f"{algorithm}_{steps}_steps.zip" for steps in CHECKPOINTS]
    if all(path.is_file() for path in paths):
        return paths
    common = dict(dataset=data, critic_steps=5000, batch_size=64, reward_scale=TASKS[task]["reward_scale"], seed=0)
    if algorithm == "vadt":
        model = VADT(**common, context_len=10, warmup_steps=100, value_prompt_scale=0.1,
                     policy_kwargs=dict(d_model=64, n_layers=2))  # fmt: skip
    else:
        model = IQL(**common)
    checkpoint = CheckpointCallback(CHECKPOINTS[0], str(folder), name_prefix=algorithm)
    model.learn(CHECKPOINTS[-1], callback=checkpoint)
    return [path for path in paths if path.is_file()]


def plot(results: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [task for task in TASKS if any(r["task"] == task for r in results)]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        rows = [r for r in results if r["task"] == task]
        for algorithm, marker in (("vadt", "o"), ("iql", "s")):
            mine = [r for r in rows if r["algorithm"] == algorithm]
            ax.scatter([r["true_value"] for r in mine], [r["fqe_estimate"] for r in mine], marker=marker,
                       label=algorithm.upper().replace("VADT", "V-ADT"), zorder=3)  # fmt: skip
            for r in mine:
                ax.annotate(f"{r['num_timesteps']}", (r["true_value"], r["fqe_estimate"]), fontsize=7,
                            xytext=(4, 2), textcoords="offset points")  # fmt: skip
        values = [r["true_value"] for r in rows] + [r["fqe_estimate"] for r in rows]
        low, high = min(values), max(values)
        pad = 0.05 * (high - low or 1.0)
        line = [low - pad, high + pad]
        ax.plot(line, line, "k-", lw=0.8, label="estimate = truth")
        ax.fill_between(line, [0.9 * x if x > 0 else 1.1 * x for x in line],
                        [1.1 * x if x > 0 else 0.9 * x for x in line], color="0.85", label="within 10%",
                        zorder=0)  # fmt: skip
        ax.set_title(f"{task}: {len(rows)} checkpoints")
        ax.set_xlabel("true discounted value (rolled out)")
        ax.set_ylabel("FQE estimate (from the data)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--algorithms", nargs="+", default=["vadt", "iql"], choices=["vadt", "iql"])
    parser.add_argument("--fqe-steps", type=int, default=20_000, help="FQE gradient steps per checkpoint")
    parser.add_argument("--fqe-target-update-interval", type=int, default=25, help="FQE steps between target copies")
    parser.add_argument("--fqe-learning-rate", type=float, default=3e-4, help="FQE's Adam learning rate")
    parser.add_argument(
        "--context-actions-from",
        default="dataset",
        choices=["dataset", "policy"],
        help="the past actions of the transformer's context (FQE's context_actions_from)",
    )
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--horizon", type=int, default=1000, help="steps of the true value's rollouts")
    parser.add_argument("--out", default="benchmark_results/fqe", help="folder of result.json (and the zips)")
    parser.add_argument("--minari-root", default=None, help="Minari storage (default: a temporary folder)")
    parser.add_argument("--plot", default=None, help="draw the estimates against the truth into this image")
    parser.add_argument("--plot-only", action="store_true", help="only draw --plot from the kept result.json")
    args = parser.parse_args()
    out = ROOT / args.out if not os.path.isabs(args.out) else pathlib.Path(args.out)
    result_file = out / "result.json"
    results: list[dict] = json.loads(result_file.read_text())["checkpoints"] if result_file.is_file() else []
    if args.plot_only:
        plot([r for r in results if r.get("fqe_estimate") is not None], args.plot)
        return
    os.environ["MINARI_DATASETS_PATH"] = args.minari_root or tempfile.mkdtemp(prefix="fqe_check_minari_")
    import torch as th

    th.set_num_threads(1)
    from sb3_adt import FQE
    from sb3_adt.benchmark.training import cpu_model
    from sb3_adt.common.datasets import OfflineData
    from sb3_adt.fqe import load_model
    from sb3_adt.fqe.rollout import rollout_values

    def write() -> None:
        out.mkdir(parents=True, exist_ok=True)
        result_file.write_text(json.dumps(dict(
            question="FQE's estimate against the true discounted value, per checkpoint",
            command="python studies/fqe_check.py", gamma=args.gamma, horizon=args.horizon,
            fqe_learning_rate=args.fqe_learning_rate, fqe_target_update_interval=args.fqe_target_update_interval,
            fqe_context_actions_from=args.context_actions_from, cpu=cpu_model(), torch_threads=1, checkpoints=results,
        ), indent=2))  # fmt: skip

    for task in args.tasks:
        data = OfflineData.from_minari(make_dataset(task))
        initial = data.states[data.episode_starts]
        for algorithm in args.algorithms:
            folder = out / "checkpoints" / task
            for path in train_checkpoints(task, algorithm, data, folder):
                name = str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)
                row = next((r for r in results if r["checkpoint"] == name), None)
                if row is not None and row.get("fqe_estimate") is not None:
                    continue
                model = load_model(path)
                if row is None:
                    # The truth is kept as soon as it is known: a run stopped during the FQE fit resumes there.
                    env_id, limit = TASKS[task]["env_id"], TASKS[task]["time_limit"]
                    true = rollout_values(model, env_id, initial, args.gamma, args.horizon).mean()
                    true_limit = rollout_values(model, env_id, initial, args.gamma, limit).mean()
                    row = dict(task=task, algorithm=algorithm, checkpoint=name, num_timesteps=int(model.num_timesteps),
                               true_value=float(true), true_value_time_limit=float(true_limit),
                               fqe_estimate=None)  # fmt: skip
                    results.append(row)
                    write()
                started = time.process_time()
                # The fit is saved every FIT_CHUNK steps with its minibatch stream, so that a stopped run resumes it
                # where it was and draws the same minibatches as one uninterrupted fit.
                partial = out / "fits" / f"{task}_{path.stem}"
                if partial.with_suffix(".zip").is_file():
                    fqe = FQE.load(partial.with_suffix(".zip"), model=model, dataset=data)
                    fqe._generator.set_state(th.load(partial.with_suffix(".rng")))
                else:
                    fqe = FQE(
                        model,
                        dataset=data,
                        gamma=args.gamma,
                        learning_rate=args.fqe_learning_rate,
                        target_update_interval=args.fqe_target_update_interval,
                        context_actions_from=args.context_actions_from,
                        seed=0,
                    )
                while fqe.num_timesteps < args.fqe_steps:
                    fqe.learn(min(FIT_CHUNK, args.fqe_steps - fqe.num_timesteps), reset_num_timesteps=False)
                    partial.parent.mkdir(parents=True, exist_ok=True)
                    fqe.save(partial.with_suffix(".zip"))
                    th.save(fqe._generator.get_state(), partial.with_suffix(".rng"))
                    row["fqe_cpu_seconds_so_far"] = (
                        row.get("fqe_cpu_seconds_so_far", 0.0) + time.process_time() - started
                    )
                    started = time.process_time()
                    write()
                estimate, true = fqe.estimate(), row["true_value"]
                row.update(fqe_estimate=estimate, relative_error=(estimate - true) / abs(true),
                           fqe_steps=args.fqe_steps, fqe_cpu_seconds=row.pop("fqe_cpu_seconds_so_far", 0.0),
                           policy_actions_seconds=fqe.policy_actions_seconds)  # fmt: skip
                error, seconds = 100 * row["relative_error"], row["fqe_cpu_seconds"]
                print(f"{task} {name}: true {true:.2f}, FQE {estimate:.2f} ({error:+.1f}%, {seconds:.0f} CPU s)",
                      flush=True)  # fmt: skip
                write()
    if args.plot:
        plot([r for r in results if r.get("fqe_estimate") is not None], args.plot)


if __name__ == "__main__":
    main()
