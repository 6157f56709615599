"""
Command line of the dataset recipes: ``python -m sb3_adt.datasets <recipe> [options]`` (or ``sb3-adt-datasets``).

Examples::

    python -m sb3_adt.datasets list
    python -m sb3_adt.datasets pointmaze --maze medium
    python -m sb3_adt.datasets antmaze --maze medium
    python -m sb3_adt.datasets kitchen --variant complete
    python -m sb3_adt.datasets mujoco --env hopper --level medium --episodes 100
    python -m sb3_adt.datasets stitch

Datasets go to Minari's storage (``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections.abc import Sequence
from typing import Any

#: recipe -> one-line description, shown by ``list``
RECIPES: dict[str, str] = {
    "pointmaze": "PointMaze diverse (umaze/medium/large): BFS planner + noisy PD controller -> "
    "sb3_adt/pointmaze-<maze>-diverse-v0",
    "mujoco": "MuJoCo v5 (hopper/walker2d/halfcheetah) from SB3 policies: medium, expert, medium-replay, "
    "medium-expert -> sb3_adt/<env>-<level>-v0",
    "antmaze": "AntMaze umaze/medium/large with D4RL/antmaze structure (27-dim obs, continuing task, sparse reward), "
    "correlated random actions -> sb3_adt/antmaze-<maze>-v0",
    "kitchen": "FrankaKitchen-v1 complete/partial/mixed with D4RL/kitchen structure, correlated random actions "
    "(needs mujoco<3.12; --structured: synthetic numbers, no env) -> sb3_adt/kitchen-<variant>-v0",
    "stitch": "tiny stitching task (a->b->c, a->f, d->b->e) on sb3_adt/Stitch-v0 -> sb3_adt/stitch-v0",
    "pendulum": "Pendulum-v1, swing-up controller with per-episode action noise -> sb3_adt/pendulum-mixed-v0",
}


def _pendulum_available() -> bool:
    return importlib.util.find_spec("sb3_adt.datasets.pendulum") is not None


def _add_common(parser: argparse.ArgumentParser, default_seed: int = 0) -> None:
    parser.add_argument("--seed", type=int, default=default_seed, help="seed; the same seed gives the same data")
    parser.add_argument("--dataset-id", default=None, help="Minari dataset id (default: the recipe's sb3_adt/... id)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset with the same id")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def build_parser() -> argparse.ArgumentParser:
    """
    The argument parser of the CLI.

    :return: parser with one subcommand per recipe and ``list``
    """
    from sb3_adt.datasets import antmaze, kitchen
    from sb3_adt.datasets.mujoco import DEFAULT_N_EPISODES, LEVELS, MUJOCO_ENVS
    from sb3_adt.datasets.pointmaze import DEFAULT_N_STEPS, MAZES

    parser = argparse.ArgumentParser(
        prog="python -m sb3_adt.datasets",
        description="Make reproducible local Minari datasets (stored under MINARI_DATASETS_PATH or ~/.minari).",
    )
    sub = parser.add_subparsers(dest="recipe", required=True, metavar="{list," + ",".join(RECIPES) + "}")

    sub.add_parser("list", help="show the recipes and the datasets present locally")

    pointmaze = sub.add_parser("pointmaze", help=RECIPES["pointmaze"])
    pointmaze.add_argument("--maze", choices=sorted(MAZES), default="umaze")
    pointmaze.add_argument("--steps", type=int, default=DEFAULT_N_STEPS, help="total transitions")
    pointmaze.add_argument("--episode-length", type=int, default=None, help="default: eval time limit (300/600/800)")
    pointmaze.add_argument("--noise", type=float, default=0.5, help="std of the Gaussian action noise")
    pointmaze.add_argument("--dense", action="store_true", help="dense reward exp(-distance) instead of sparse")
    pointmaze.add_argument(
        "--truncate-on-success", action="store_true", help="also end an episode at each reached goal (Minari style)"
    )
    pointmaze.add_argument("--ref-episodes", type=int, default=20, help="episodes per reference score")
    _add_common(pointmaze)

    ant = sub.add_parser("antmaze", help=RECIPES["antmaze"])
    ant.add_argument("--maze", choices=sorted(antmaze.MAZES), default="umaze")
    ant.add_argument("--steps", type=int, default=antmaze.DEFAULT_N_STEPS, help="total transitions")
    ant.add_argument("--episode-length", type=int, default=None, help="default: the time limit (700/1000)")
    ant.add_argument("--noise", type=float, default=0.5, help="std of the correlated Gaussian actions")
    ant.add_argument("--ref-episodes", type=int, default=2, help="episodes of the random reference score")
    _add_common(ant)

    kit = sub.add_parser("kitchen", help=RECIPES["kitchen"])
    kit.add_argument("--variant", choices=sorted(kitchen.KITCHEN_TASKS), default="complete")
    kit.add_argument("--episodes", type=int, default=kitchen.DEFAULT_N_EPISODES)
    kit.add_argument("--noise", type=float, default=0.3, help="std of the correlated Gaussian actions")
    kit.add_argument("--ref-episodes", type=int, default=2, help="episodes of the random reference score")
    kit.add_argument(
        "--structured", action="store_true", help="synthetic numbers (not physics) with the same structure, no env"
    )
    kit.add_argument("--episode-length", type=int, default=None, help="--structured only; default the time limit")
    _add_common(kit)

    mujoco = sub.add_parser("mujoco", help=RECIPES["mujoco"])
    mujoco.add_argument("--env", default="hopper", help=f"one of {sorted(MUJOCO_ENVS)} or a Gymnasium id")
    mujoco.add_argument("--level", choices=LEVELS, default="medium")
    mujoco.add_argument(
        "--policy", default=None, help="medium policy zip (default: <env>-medium-sac.zip in the behavior folder)"
    )
    mujoco.add_argument(
        "--expert-policy", default=None, help="expert policy zip (default: <env>-expert-sac.zip in the behavior folder)"
    )
    mujoco.add_argument("--replay", default=None, help="replay buffer npz for medium-replay")
    mujoco.add_argument("--episodes", type=int, default=DEFAULT_N_EPISODES, help="episodes per policy")
    mujoco.add_argument("--algo", default="sac", help="SB3 algorithm of the zips")
    mujoco.add_argument("--deterministic", action="store_true", help="deterministic instead of sampled actions")
    mujoco.add_argument("--noise", type=float, default=0.0, help="extra Gaussian action noise std (x half range)")
    mujoco.add_argument("--max-episode-steps", type=int, default=None, help="shorter time limit (tests)")
    mujoco.add_argument("--ref-min-score", type=float, default=None, help="random return (default: measured)")
    mujoco.add_argument("--ref-max-score", type=float, default=None, help="expert return (default: measured)")
    mujoco.add_argument("--ref-episodes", type=int, default=10, help="episodes per measured reference score")
    mujoco.add_argument(
        "--behavior-dir",
        default=None,
        help="where default policies are looked up (default: $SB3_ADT_BEHAVIOR_DIR, else ./behavior)",
    )
    mujoco.add_argument(
        "--train-target", type=float, default=None, help="train a SAC medium policy to this return if none (slow)"
    )
    _add_common(mujoco)

    stitch = sub.add_parser("stitch", help=RECIPES["stitch"])
    stitch.add_argument("--episodes", type=int, default=200)
    stitch.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise")
    _add_common(stitch)

    pendulum = sub.add_parser("pendulum", help=RECIPES["pendulum"])
    pendulum.add_argument("--episodes", type=int, default=None, help="number of episodes (default: the recipe's)")
    pendulum.add_argument("--controller", choices=("swing-up", "pump"), default="swing-up",
                          help="pump: a weak controller that never holds the top")  # fmt: skip
    pendulum.add_argument("--max-noise", type=float, default=3.0, help="largest per-episode action noise std")
    pendulum.add_argument(
        "--torque-limit", type=float, default=2.0, help="clip the controller's torques (before noise)"
    )
    _add_common(pendulum)
    return parser


def _describe(dataset: Any) -> str:
    metadata = dataset.storage.metadata
    return (
        f"{dataset.spec.dataset_id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps, "
        f"ref scores min {metadata.get('ref_min_score')} / max {metadata.get('ref_max_score')}"
    )


def _list() -> None:
    import minari

    print("Recipes:")
    for name, text in RECIPES.items():
        note = "" if name != "pendulum" or _pendulum_available() else " (not available: no sb3_adt.datasets.pendulum)"
        print(f"  {name:10s} {text}{note}")
    print(f"\nLocal datasets ({minari.storage.get_dataset_path()}):")
    datasets = minari.list_local_datasets()
    if not datasets:
        print("  (none)")
    for dataset_id, metadata in sorted(datasets.items()):
        print(
            f"  {dataset_id}: {metadata.get('total_episodes')} episodes, {metadata.get('total_steps')} steps, "
            f"ref scores {metadata.get('ref_min_score')} / {metadata.get('ref_max_score')}"
        )


def run(args: argparse.Namespace) -> Any:
    """
    Run the recipe named by parsed arguments.

    :param args: parsed arguments of :func:`build_parser`
    :return: the dataset made (None for ``list``)
    """
    import torch

    # Generation is dominated by single-sample inference; more threads only contend on shared machines.
    torch.set_num_threads(1)
    progress = not getattr(args, "no_progress", True)
    if args.recipe == "list":
        _list()
        return None
    common = {"seed": args.seed, "dataset_id": args.dataset_id, "overwrite": args.overwrite}
    if args.recipe == "pointmaze":
        from sb3_adt.datasets.pointmaze import make_pointmaze_dataset

        return make_pointmaze_dataset(
            maze=args.maze,
            n_steps=args.steps,
            episode_length=args.episode_length,
            action_noise=args.noise,
            truncate_on_success=args.truncate_on_success,
            reward_type="dense" if args.dense else "sparse",
            n_ref_episodes=args.ref_episodes,
            progress=progress,
            **common,
        )
    if args.recipe == "antmaze":
        from sb3_adt.datasets.antmaze import make_antmaze_dataset

        return make_antmaze_dataset(
            maze=args.maze,
            n_steps=args.steps,
            episode_length=args.episode_length,
            action_noise=args.noise,
            n_ref_episodes=args.ref_episodes,
            progress=progress,
            **common,
        )
    if args.recipe == "kitchen":
        from sb3_adt.datasets import kitchen

        if args.structured:
            return kitchen.make_kitchen_structured_dataset(
                dataset_id=args.dataset_id or f"sb3_adt/kitchen-{args.variant}-structured-v0",
                n_episodes=args.episodes,
                episode_length=args.episode_length or kitchen.KITCHEN_MAX_EPISODE_STEPS[args.variant],
                seed=args.seed,
                variant=args.variant,
                overwrite=args.overwrite,
            )
        return kitchen.make_kitchen_dataset(
            variant=args.variant,
            n_episodes=args.episodes,
            action_noise=args.noise,
            n_ref_episodes=args.ref_episodes,
            progress=progress,
            **common,
        )
    if args.recipe == "mujoco":
        from sb3_adt.datasets.mujoco import make_mujoco_dataset

        return make_mujoco_dataset(
            env=args.env,
            level=args.level,
            n_episodes=args.episodes,
            policy=args.policy,
            expert_policy=args.expert_policy,
            replay=args.replay,
            algo=args.algo,
            deterministic=args.deterministic,
            action_noise=args.noise,
            max_episode_steps=args.max_episode_steps,
            ref_min_score=args.ref_min_score,
            ref_max_score=args.ref_max_score,
            n_ref_episodes=args.ref_episodes,
            behavior_dir=args.behavior_dir,
            train_target_return=args.train_target,
            progress=progress,
            **common,
        )
    if args.recipe == "stitch":
        from sb3_adt.datasets.stitch import make_stitch_dataset

        return make_stitch_dataset(n_episodes=args.episodes, action_noise=args.noise, **common)
    if args.recipe == "pendulum":
        if not _pendulum_available():
            raise FileNotFoundError("The pendulum recipe (sb3_adt.datasets.pendulum) is not available.")
        from sb3_adt.datasets.pendulum import make_pendulum_dataset

        kwargs = dict(common)
        if args.dataset_id is None:
            del kwargs["dataset_id"]  # let the recipe use its own default id
        if args.episodes is not None:
            kwargs["n_episodes"] = args.episodes
        return make_pendulum_dataset(
            controller=args.controller, max_noise=args.max_noise, torque_limit=args.torque_limit, **kwargs
        )
    raise ValueError(f"Unknown recipe {args.recipe!r}")  # pragma: no cover - argparse restricts the choices


def main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of ``python -m sb3_adt.datasets`` and of the ``sb3-adt-datasets`` console script.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: exit status: 0 on success, 2 when a dataset exists (without ``--overwrite``), an input is missing or
        the kitchen env cannot be made here
    """
    from sb3_adt.datasets.kitchen import KitchenEnvError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        dataset = run(args)
    except (FileExistsError, FileNotFoundError, KitchenEnvError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if dataset is not None:
        print(_describe(dataset))
        print(f"stored in {dataset.storage.data_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
