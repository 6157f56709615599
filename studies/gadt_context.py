"""
G-ADT against HIQL on the PointMaze recipes at a CPU budget: success rates per variant, maze and seed.

Each variant is G-ADT (or HIQL) with one set of choices; variants with the same critic settings share one pretrained
HIQL critic per (maze, seed), so that they differ only in what they change. Every finished run is written to
``<out>/runs/<variant>-<maze>-<seed>.json`` at once and skipped by a rerun, so the command can be stopped and run
again; ``<out>/table.md`` is rebuilt from whatever has finished.

    python studies/gadt_context.py --mazes medium large --seeds 0 1 2 --out results/gadt_context
    python studies/gadt_context.py --variants new-ctx10 new-ctx1 hiql --jobs 2

The datasets are the recipes ``sb3_adt/pointmaze-<maze>-diverse-v0`` (made when missing, under
``MINARI_DATASETS_PATH``); evaluation is ``PointMaze_<Maze>_Diverse_GR-v3`` with ``continuing_task=False``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time
from typing import Any

#: The training settings every G-ADT variant shares at this budget (warm-up: a tenth of the actor steps).
GADT_BASE: dict[str, Any] = dict(learning_rate=3e-4, batch_size=64, way_steps=25, beta=1.0)
#: sb3_adt 0.1.0's G-ADT: goal states without achieved_goal and with desired_goal in the low level, no embedding
#: LayerNorm, critic batch 256, the value's goals for the high-level policy.
OLD = dict(
    critic_batch_size=256,
    high_level_goals="value",
    policy_kwargs=dict(state_keys=("observation", "desired_goal"), embedding_norm=False),
)
VARIANTS: dict[str, dict[str, Any]] = {
    "old-ctx10": dict(algo="gadt", critic="old", context_len=10, **OLD),
    "old-ctx1": dict(algo="gadt", critic="old", context_len=1, **OLD),
    "new-ctx10": dict(algo="gadt", critic="new", context_len=10),
    "new-ctx1": dict(algo="gadt", critic="new", context_len=1),
    "new-ctx10+goal": dict(algo="gadt", critic="new", context_len=10, low_level_goal=True),
    "new-ctx10-ln": dict(algo="gadt", critic="new", context_len=10, policy_kwargs=dict(embedding_norm=False)),
    "new-ctx10-policyprompt": dict(algo="gadt", critic="new", context_len=10, train_prompt="policy"),
    "new-ctx1-policyprompt": dict(algo="gadt", critic="new", context_len=1, train_prompt="policy"),
    # The action tokens carry no action (zeros), in training and at prediction: the context holds the past
    # prompts and states only.
    "new-ctx10-noactions": dict(algo="gadt", critic="new", context_len=10, context_actions=False),
    # Three times the actor budget: whether the context's cost is one of training time.
    "new-ctx10-x3": dict(algo="gadt", critic="new", context_len=10, actor_steps_factor=3),
    "new-ctx10-b256": dict(algo="gadt", critic="new-b256", context_len=10, critic_batch_size=256),
    "new-ctx10-valuegoals": dict(algo="gadt", critic="new-valuegoals", context_len=10, high_level_goals="value"),
    "hiql": dict(algo="hiql", critic="new", way_steps=25),
}


#: Episode length of the "<maze>-stitch" datasets: short pieces of the stream, so that reaching a far goal at
#: evaluation means stitching several of them.
STITCH_EPISODE_LENGTH = 100


def _dataset(maze: str) -> str:
    """The recipe's dataset of ``maze`` (``"medium"``), or its short-episode variant (``"medium-stitch"``)."""
    from sb3_adt.datasets._writer import dataset_exists
    from sb3_adt.datasets.pointmaze import make_pointmaze_dataset

    base, _, stitch = maze.partition("-")
    dataset_id = f"sb3_adt/pointmaze-{base}-{'stitch' if stitch else 'diverse'}-v0"
    if not dataset_exists(dataset_id):
        length = STITCH_EPISODE_LENGTH if stitch else None
        make_pointmaze_dataset(base, episode_length=length, dataset_id=dataset_id)
    return dataset_id


def _critic_state(model: Any) -> dict[str, Any]:
    import torch as th

    return {
        k: v.clone() for k, v in model.policy.state_dict().items() if k.startswith(("critic.", "goal_", "state_"))
    } | {"_steps": th.tensor(model._critic_num_timesteps)}


def run_one(variant: str, maze: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """Train one variant on one maze with one seed (its critic loaded when cached) and evaluate it."""
    import numpy as np
    import torch as th
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.logger import configure

    from sb3_adt import GADT, HIQL
    from sb3_adt.common.wrappers import SuccessInfoWrapper
    from sb3_adt.datasets.pointmaze import MAZES, _register_maze_envs

    th.set_num_threads(1)
    _register_maze_envs()
    spec = dict(VARIANTS[variant])
    algo, critic = spec.pop("algo"), spec.pop("critic")
    actor_steps = args.actor_steps * spec.pop("actor_steps_factor", 1)
    cls = HIQL if algo == "hiql" else GADT
    kwargs: dict[str, Any] = {} if algo == "hiql" else dict(GADT_BASE, warmup_steps=actor_steps // 10)
    kwargs.update(spec, critic_steps=args.critic_steps, seed=seed, critic_net_arch=args.critic_net_arch)
    if algo != "hiql":
        kwargs["policy_kwargs"] = dict(d_model=128, n_layers=3, n_heads=1, **kwargs.get("policy_kwargs", {}))
    model = cls(dataset=_dataset(maze), **kwargs)
    model.set_logger(configure(None, []))
    cache = pathlib.Path(args.out) / "critics" / f"{critic}-{maze}-{seed}-{args.critic_steps}.pt"
    start = time.time()
    if cache.exists():
        state = th.load(cache)
        model._critic_num_timesteps = int(state.pop("_steps"))
        own = model.policy.state_dict()
        # A variant with more in its state (low_level_goal) takes its own statistics; those of the robot state,
        # which the critic sees, are the same numbers.
        state = {k: v for k, v in state.items() if own[k].shape == v.shape}
        model.policy.load_state_dict(state, strict=False)
        model.critic_pretrained = True
    else:
        model.pretrain_critic()
        cache.parent.mkdir(parents=True, exist_ok=True)
        th.save(_critic_state(model), f"{cache}.tmp")
        os.replace(f"{cache}.tmp", cache)
    critic_time = time.time() - start
    model.learn(actor_steps, log_interval=None)
    ess = model._segment_sampler.weights
    ess = float(ess.sum() ** 2 / (ess.pow(2).sum() * len(ess)))
    actor_time = time.time() - start - critic_time
    env = make_vec_env(
        MAZES[maze.partition("-")[0]][1], n_envs=10, seed=10_000 + seed, env_kwargs=dict(continuing_task=False),
        wrapper_class=SuccessInfoWrapper,
    )  # fmt: skip
    successes: list[bool] = []

    def record(local: dict, _: dict) -> None:
        if local["done"]:
            successes.append(bool(local["info"].get("is_success", False)))

    returns, _ = evaluate_policy(
        model, env, n_eval_episodes=args.eval_episodes, callback=record, return_episode_rewards=True
    )
    return {
        "variant": variant, "maze": maze, "seed": seed, "success": float(np.mean(successes)),
        "return": float(np.mean(returns)), "episodes": len(successes), "weights_ess": ess,
        "critic_steps": args.critic_steps, "actor_steps": actor_steps, "critic_seconds": critic_time,
        "actor_seconds": actor_time,
    }  # fmt: skip


def table(out: pathlib.Path, variants: list[str], mazes: list[str], seeds: list[int]) -> str:
    """The markdown table of mean +- std success over the finished seeds; missing runs are counted."""
    import numpy as np

    lines = ["| variant | " + " | ".join(mazes) + " |", "|---|" + "---|" * len(mazes)]
    for variant in variants:
        cells = []
        for maze in mazes:
            found = [out / "runs" / f"{variant}-{maze}-{seed}.json" for seed in seeds]
            values = [json.loads(f.read_text())["success"] for f in found if f.exists()]
            missing = len(seeds) - len(values)
            cell = f"{np.mean(values):.2f} +- {np.std(values):.2f}" if values else "-"
            cells.append(cell + (f" ({len(values)}/{len(seeds)} seeds)" if missing else ""))
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", nargs="+", default=["old-ctx10", "old-ctx1", "new-ctx10", "new-ctx1", "hiql"])
    parser.add_argument("--mazes", nargs="+", default=["medium", "large"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--critic-steps", type=int, default=6000)
    parser.add_argument("--critic-net-arch", type=int, nargs="+", default=[256, 256, 256])
    parser.add_argument("--actor-steps", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel (one torch thread each)")
    parser.add_argument("--out", default="results/gadt_context")
    parser.add_argument("--one", nargs=3, metavar=("VARIANT", "MAZE", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    out = pathlib.Path(args.out)
    if args.one:
        variant, maze, seed = args.one[0], args.one[1], int(args.one[2])
        result = run_one(variant, maze, seed, args)
        path = out / "runs" / f"{variant}-{maze}-{seed}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.with_suffix(".tmp").write_text(json.dumps(result, indent=1))
        os.replace(path.with_suffix(".tmp"), path)
        print(json.dumps(result), flush=True)
        return
    unknown = set(args.variants) - set(VARIANTS)
    if unknown:
        parser.error(f"unknown variants {sorted(unknown)}; choose from {sorted(VARIANTS)}")
    for maze in args.mazes:
        _dataset(maze)
    # In the order of --variants, so that the first ones finish on every maze and seed first.
    todo = [(v, m, s) for v in args.variants for s in args.seeds for m in args.mazes
            if not (out / "runs" / f"{v}-{m}-{s}.json").exists()]  # fmt: skip
    # Runs whose log is being written (another invocation's) are left to it, and hold a job slot until they end.
    done = lambda j: (out / "runs" / f"{j[0]}-{j[1]}-{j[2]}.json").exists()  # noqa: E731
    log_of = lambda j: out / "logs" / f"{j[0]}-{j[1]}-{j[2]}.log"  # noqa: E731
    elsewhere = [j for j in todo if j in _running_elsewhere()]
    todo = [j for j in todo if j not in elsewhere]
    passed = [a for a in sys.argv[1:]]
    running: list[tuple[subprocess.Popen, tuple]] = []
    claimed: set[tuple[str, str, int]] = set()
    while todo or running or elsewhere:
        for proc, job in list(running):
            if proc.poll() is not None:
                running.remove((proc, job))
                print(f"{job}: {'done' if proc.returncode == 0 else f'FAILED ({proc.returncode})'}", flush=True)
        elsewhere = [j for j in elsewhere if not done(j) and j in _running_elsewhere()]
        while todo and len(running) + len(elsewhere) < args.jobs:
            # Two jobs never pretrain the same critic at once: the second waits for the first's cache.
            pick = next((j for j in todo if (VARIANTS[j[0]]["critic"], j[1], j[2]) not in claimed
                         or _cached(out, j, args)), None)  # fmt: skip
            if pick is None:
                break
            todo.remove(pick)
            claimed.add((VARIANTS[pick[0]]["critic"], pick[1], pick[2]))
            log = log_of(pick)
            log.parent.mkdir(parents=True, exist_ok=True)
            command = [sys.executable, __file__, *passed, "--one", pick[0], pick[1], str(pick[2])]
            env = dict(os.environ, OMP_NUM_THREADS="1")
            running.append((subprocess.Popen(command, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env), pick))
        time.sleep(2)
    text = table(out, args.variants, args.mazes, args.seeds)
    (out / "table.md").write_text(text + "\n")
    print(text)


def _running_elsewhere() -> set[tuple[str, str, int]]:
    """The runs that processes of this script are training now (read from /proc; empty where there is none)."""
    runs = set()
    for cmdline in pathlib.Path("/proc").glob("[0-9]*/cmdline"):
        try:
            argv = cmdline.read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "--one" in argv and any(arg.endswith("gadt_context.py") for arg in argv):
            i = argv.index("--one")
            runs.add((argv[i + 1], argv[i + 2], int(argv[i + 3])))
    return runs


def _cached(out: pathlib.Path, job: tuple[str, str, int], args: argparse.Namespace) -> bool:
    variant, maze, seed = job
    return (out / "critics" / f"{VARIANTS[variant]['critic']}-{maze}-{seed}-{args.critic_steps}.pt").exists()


if __name__ == "__main__":
    main()
