from sb3_adt.vadt.policies import TransformerPolicy, VADTPolicy
from sb3_adt.vadt.vadt import VADT

__all__ = ["VADT", "VADTPolicy", "TransformerPolicy"]
