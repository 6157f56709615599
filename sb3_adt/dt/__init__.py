from sb3_adt.dt.dt import DT
from sb3_adt.dt.policies import DTPolicy, TransformerPolicy

__all__ = ["DT", "DTPolicy", "TransformerPolicy"]
