"""HIQL's policy: the embedded HIQL critic and high-level subgoal policy, and an MLP low-level policy."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule

from sb3_adt.gadt.policies import GADTPolicy
from sb3_adt.iql.policies import MLP_ACTOR_FIXED, MarkovPredict, install_mlp_actor


class HIQLPolicy(MarkovPredict, GADTPolicy):
    """
    HIQL as a configuration of G-ADT's policy: the same goal-conditioned value and high-level policy (the subgoal
    ``pi_h(s, g)``, queried at every step as HIQL does), and a Markov MLP low-level policy ``pi_l(a | s, subgoal)``
    instead of the transformer.

    :param observation_space: goal dict observation space
    :param action_space: Box action space
    :param lr_schedule: learning rate schedule of the low-level policy
    :param net_arch: hidden layers of the low-level policy (HIQL: [256, 256])
    :param weight_decay: weight decay of its optimizer
    :param optimizer_class: its optimizer (HIQL: Adam)
    :param kwargs: see :class:`~sb3_adt.gadt.policies.GADTPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        weight_decay: float = 0.0,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        **kwargs: Any,
    ) -> None:
        kwargs.update(MLP_ACTOR_FIXED)
        super().__init__(
            observation_space, action_space, lr_schedule, weight_decay=weight_decay, optimizer_class=optimizer_class,
            **kwargs,
        )  # fmt: skip
        install_mlp_actor(self, net_arch, lr_schedule, optimizer_class, weight_decay)


MultiInputPolicy = HIQLPolicy
