"""
Local dataset recipes: reproducible Minari datasets for PointMaze, MuJoCo and a tiny stitching task.

Minari's reference datasets cannot be downloaded everywhere; these recipes make faithful local equivalents
with Minari's own API (hdf5 storage, real env specs, reference scores). Command line:
``python -m sb3_adt.datasets --help``.

Importing this package registers the ``sb3_adt/Stitch-v0`` environment with Gymnasium.
"""

from typing import Any

from sb3_adt.datasets._writer import DatasetExistsError
from sb3_adt.datasets.mujoco import make_mujoco_dataset, train_behavior_policy
from sb3_adt.datasets.pointmaze import MazePlanner, WaypointController, make_pointmaze_dataset
from sb3_adt.datasets.stitch import STITCH_ENV_ID, StitchEnv, make_stitch_dataset, register_stitch_env, stitched_policy

register_stitch_env()


def __getattr__(name: str) -> Any:
    # The Pendulum recipe is a module of its own, loaded on first use.
    if name == "make_pendulum_dataset":
        from sb3_adt.datasets.pendulum import make_pendulum_dataset

        return make_pendulum_dataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "STITCH_ENV_ID",
    "DatasetExistsError",
    "MazePlanner",
    "StitchEnv",
    "WaypointController",
    "make_mujoco_dataset",
    "make_pendulum_dataset",
    "make_pointmaze_dataset",
    "make_stitch_dataset",
    "register_stitch_env",
    "stitched_policy",
    "train_behavior_policy",
]
