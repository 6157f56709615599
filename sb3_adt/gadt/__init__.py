from sb3_adt.gadt.gadt import GADT
from sb3_adt.gadt.policies import GADTPolicy, TransformerPolicy

__all__ = ["GADT", "GADTPolicy", "TransformerPolicy"]
