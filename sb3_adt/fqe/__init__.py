"""Off-policy evaluation: fitted Q evaluation of any sb3_adt model, and checkpoint selection from data."""

from sb3_adt.fqe.callbacks import CheckpointScore, FQECheckpointCallback, load_model, rank_checkpoints
from sb3_adt.fqe.fqe import FQE, QNetwork

__all__ = ["FQE", "QNetwork", "FQECheckpointCallback", "CheckpointScore", "load_model", "rank_checkpoints"]
