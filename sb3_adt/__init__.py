"""sb3_adt: the Autotuned Decision Transformer for Stable-Baselines3 and Minari."""

import sb3_adt.datasets  # noqa: F401  (registers the sb3_adt/Stitch-v0 env with Gymnasium)
from sb3_adt.common.datasets import DatasetNotFoundError, OfflineData
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.dt import DT
from sb3_adt.fqe import FQE
from sb3_adt.gadt import GADT
from sb3_adt.hiql import HIQL
from sb3_adt.iql import IQL
from sb3_adt.vadt import VADT
from sb3_adt.version import __version__

__all__ = [
    "VADT",
    "GADT",
    "DT",
    "IQL",
    "HIQL",
    "FQE",
    "OfflineAlgorithm",
    "OfflineData",
    "DatasetNotFoundError",
    "__version__",
]
