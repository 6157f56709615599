"""
The high-level policies pi_h computed from a critic, above the critics that they wrap: V-ADT's value prompt and
G-ADT's subgoal prompt (section 3.2 of the paper). The interface, :class:`~sb3_adt.common.prompts.HighLevelPolicy`,
and the prompts that need no critic are in :mod:`sb3_adt.common.prompts`.
"""

from __future__ import annotations

from typing import cast

import torch as th

from sb3_adt.common.prompts import HighLevelPolicy
from sb3_adt.critics.hiql import HIQLCritic
from sb3_adt.critics.iql import IQLCritic


class ValuePrompt(HighLevelPolicy):
    """
    V-ADT's high-level policy: the in-sample optimal value, ``pi_h(s) = V(s) * scale`` (section 3.2.1).

    :param critic: the IQL critic whose V is the prompt
    :param scale: value prompt scale (paper: 0.001 for MuJoCo, 1.0 otherwise)
    :param train_prompt: ``"v"`` (the paper: V(s) in training and at prediction) or ``"q"`` (the authors' code:
        Q(s, a) in training, V(s) at prediction)
    """

    prompt_dim = 1

    def __init__(self, critic: IQLCritic, scale: float = 1.0, train_prompt: str = "v") -> None:
        super().__init__()
        if train_prompt not in ("v", "q"):
            raise ValueError(f"train_prompt must be 'v' (the paper) or 'q' (the authors' code), got {train_prompt!r}")
        self.critic, self.scale, self.train_prompt = critic, scale, train_prompt

    def relabel(self, states: th.Tensor, actions: th.Tensor, **extra: th.Tensor) -> th.Tensor:
        if self.train_prompt == "q":
            return (self.critic.q_value(states, actions) * self.scale).unsqueeze(-1)
        return self(states)

    def forward(self, states: th.Tensor) -> th.Tensor:
        return (self.critic.value(states) * self.scale).unsqueeze(-1)


class SubgoalPrompt(HighLevelPolicy):
    """
    G-ADT's high-level policy: the subgoal ``pi_h(s) = s + jump(s, g)`` from the embedded HIQL critic (3.2.2).

    The low-level transformer sees ``[subgoal ; state]`` tokens. In training the prompt of step t is the
    hindsight subgoal, the state ``way_steps`` ahead in the same episode; at prediction it is the current point
    plus the high-level policy's k-step jump towards the episode's ``desired_goal``, recomputed at every step
    (as HIQL does, which queries both of its levels at every step). States arrive normalized,
    ``[observation ; desired_goal]``.

    :param critic: the HIQL critic whose high-level policy gives the jump
    :param observation_dim: dimension of the observation part of the state
    :param prompt_space: ``"observation"`` (the subgoal is a whole observation, as in the paper and HIQL) or
        ``"goal"`` (the subgoal is an achieved-goal point, the Waypoint Transformer's choice)
    :param goal_dim: dimension of the goal space
    """

    def __init__(
        self, critic: HIQLCritic, observation_dim: int, goal_dim: int, prompt_space: str = "observation"
    ) -> None:
        super().__init__()
        if prompt_space not in ("observation", "goal"):
            raise ValueError(f"prompt_space must be 'observation' or 'goal', got {prompt_space!r}")
        self.critic, self.observation_dim, self.prompt_space = critic, observation_dim, prompt_space
        self.prompt_dim = observation_dim if prompt_space == "observation" else goal_dim

    def relabel(self, states: th.Tensor, actions: th.Tensor, **extra: th.Tensor) -> th.Tensor:
        """The training prompts are the hindsight subgoals themselves, passed as ``subgoals``."""
        return extra["subgoals"]

    def forward(
        self, states: th.Tensor, goals: th.Tensor | None = None, achieved_goals: th.Tensor | None = None
    ) -> th.Tensor:
        """
        :param states: normalized ``[observation ; desired_goal]``, (..., state_dim)
        :param goals: the desired goals, normalized as the critic's goals, (..., goal_dim)
        :param achieved_goals: the achieved goals, normalized as ``goals``; needed when ``prompt_space="goal"``
        :return: the subgoal prompt, (..., prompt_dim)
        """
        # The critic's goals are normalized with goal-space statistics, not those of the state's desired_goal part.
        if goals is None or (self.prompt_space == "goal" and achieved_goals is None):
            raise ValueError("The subgoal prompt needs the normalized desired goal (and, in the goal space, achieved).")
        observations = states[..., : self.observation_dim]
        # In the goal space, achieved_goals is not None (checked above).
        here = observations if self.prompt_space == "observation" else cast(th.Tensor, achieved_goals)
        return here + self.critic.subgoal_jump(observations, goals)
