"""
rl-zoo3 integration: ``python -m sb3_adt.zoo train|enjoy [rl-zoo3 arguments]``.

rl-zoo3 has no plugin API; its ``ALGOS`` dict is the documented way to add algorithms, so
:func:`register_algorithms` adds ``vadt``, ``dt``, ``iql`` (and ``gadt``, ``hiql`` when present) to it and the
command runs rl-zoo3's own ``train`` or ``enjoy`` script. Offline algorithms read their data from the
``dataset`` hyperparameter of the YAML file (a Minari id); the env rl-zoo3 creates from ``--env`` is only used
for the periodic evaluation and its spaces must match the dataset's. ``n_timesteps`` counts gradient steps.
"""

from sb3_adt.zoo.launcher import ZOO_CONFIGS, default_config, main, register_algorithms

__all__ = ["ZOO_CONFIGS", "default_config", "main", "register_algorithms"]
