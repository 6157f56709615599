from sb3_adt.hiql.hiql import HIQL
from sb3_adt.hiql.policies import HIQLPolicy, MultiInputPolicy

__all__ = ["HIQL", "HIQLPolicy", "MultiInputPolicy"]
