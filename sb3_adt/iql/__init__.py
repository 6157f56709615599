from sb3_adt.iql.iql import IQL
from sb3_adt.iql.policies import IQLPolicy, MlpActor, MlpPolicy

__all__ = ["IQL", "IQLPolicy", "MlpActor", "MlpPolicy"]
