"""sb3_adt: the Autotuned Decision Transformer for Stable-Baselines3 and Minari."""

from sb3_adt.common.datasets import DatasetNotFoundError, OfflineData
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.vadt import VADT
from sb3_adt.version import __version__

__all__ = ["VADT", "OfflineAlgorithm", "OfflineData", "DatasetNotFoundError", "__version__"]
