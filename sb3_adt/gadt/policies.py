"""G-ADT's policy: the HIQL high-level policy's subgoal as the prompt of the low-level transformer."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs

from sb3_adt.common.datasets import GOAL_KEYS, ROBOT_KEYS, check_state_keys, is_goal_space, state_space_dim
from sb3_adt.common.policies import HierarchicalTransformerPolicy
from sb3_adt.common.prompts import HighLevelPolicy, NoPrompt
from sb3_adt.critics.hiql import HIQLCritic
from sb3_adt.high_level import SubgoalPrompt


def check_goal_space(observation_space: spaces.Space, source: str = "The dataset") -> None:
    """Raise the error that explains why G-ADT needs goal dict observations, and what to use instead."""
    if not is_goal_space(observation_space):
        raise ValueError(
            f"{source} has observation space {observation_space}, but G-ADT needs goal dict observations with "
            f"keys {GOAL_KEYS} (a goal-conditioned Minari dataset such as PointMaze or AntMaze): its high-level "
            "policy proposes subgoals towards the desired_goal. For a dataset without goals use V-ADT "
            "(sb3_adt.VADT), which needs none."
        )
    achieved, desired = observation_space["achieved_goal"], observation_space["desired_goal"]
    if spaces.flatdim(achieved) != spaces.flatdim(desired):
        raise ValueError(
            f"achieved_goal {achieved.shape} and desired_goal {desired.shape} must live in the same goal space."
        )


class GADTPolicy(HierarchicalTransformerPolicy):
    """
    Hierarchical policy of G-ADT: the subgoal ``s + pi_h(s, desired_goal)`` from the embedded HIQL critic, and the
    causal transformer on ``[subgoal ; state]`` tokens.

    HIQL's value V(s, g) and high-level policy take the robot state s, ``[observation ; achieved_goal]`` (all the
    env says of the robot: AntMaze's x, y are only in ``achieved_goal``), and a goal-space point g. The subgoal of
    ``prompt_space="observation"`` is such a robot state, as in HIQL. The low-level transformer acts on
    ``[subgoal ; s]``, the paper's ``pi(a | s, subgoal)``: by default its state is the robot state alone, since the
    episode's ``desired_goal`` beside the subgoal lets it clone the data's own goal-reaching instead of following
    the subgoal; ``state_keys=("observation", "achieved_goal", "desired_goal")`` adds it. The state is normalized
    once with the dataset statistics, shared by the critic and the transformer, and the robot state comes first in
    it. Every goal-space point (the achieved goals of relabeling, the desired goal at prediction, the goal-space
    subgoal) is normalized with one set of statistics, those of the dataset's achieved goals. Not those of
    ``desired_goal``: a dataset with a single goal has a near-zero desired-goal spread, which would blow up every
    other goal.

    :param prompt_space: ``"observation"`` (subgoal tokens are observations, the paper) or ``"goal"`` (achieved-goal
        points, the Waypoint Transformer's choice)
    :param prompt: ``"subgoal"`` (G-ADT) or ``"none"`` (the no-prompt ablation, e.g. behavior cloning)
    :param state_keys: the state's goal dict parts (default ``ROBOT_KEYS``); the robot state is those other than
        ``desired_goal``
    :param kwargs: see :class:`~sb3_adt.common.policies.HierarchicalTransformerPolicy`
    """

    critic: HIQLCritic
    default_state_keys = ROBOT_KEYS
    # Buffers registered in __init__ (nn.Module's __getattr__ types them as ``Tensor | Module``).
    goal_mean: th.Tensor
    goal_std: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        *args: Any,
        prompt_space: str = "observation",
        prompt: str = "subgoal",
        state_keys: tuple[str, ...] | list[str] | None = None,
        **kwargs: Any,
    ) -> None:
        check_goal_space(observation_space, "The observation space")
        if prompt not in ("subgoal", "none"):
            raise ValueError(f"prompt must be 'subgoal' or 'none', got {prompt!r}")
        if prompt_space not in ("observation", "goal"):
            raise ValueError(f"prompt_space must be 'observation' or 'goal', got {prompt_space!r}")
        self.prompt_space, self.prompt = prompt_space, prompt
        state_keys = check_state_keys(self.default_state_keys if state_keys is None else state_keys)
        #: The parts of the robot state s of the critic and of ``prompt_space="observation"`` subgoals.
        self.robot_keys = tuple(key for key in state_keys if key != "desired_goal")
        self.observation_dim = state_space_dim(observation_space, self.robot_keys)
        self.goal_dim = spaces.flatdim(cast(spaces.Dict, observation_space)["desired_goal"])  # checked above
        kwargs["state_keys"] = state_keys
        super().__init__(observation_space, *args, **kwargs)
        self.register_buffer("goal_mean", th.zeros(self.goal_dim))
        self.register_buffer("goal_std", th.ones(self.goal_dim))
        self._arch.update(prompt_space=prompt_space, prompt=prompt)

    @property
    def subgoal_dim(self) -> int:
        return self.observation_dim if self.prompt_space == "observation" else self.goal_dim

    def make_critic(self, **critic_kwargs: Any) -> HIQLCritic:
        return HIQLCritic(self.observation_dim, self.goal_dim, self.subgoal_dim, **critic_kwargs)

    def make_high_level(self) -> HighLevelPolicy:
        if self.prompt == "none":
            return NoPrompt()
        return SubgoalPrompt(self.critic, self.observation_dim, self.goal_dim, self.prompt_space)

    def normalize_observation(self, observations: th.Tensor) -> th.Tensor:
        """Normalize robot states (raw ``robot_keys`` parts, (..., observation_dim)), the first part of the state."""
        d = self.observation_dim
        return (observations - self.state_mean[:d]) / self.state_std[:d]

    def set_goal_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.goal_mean.copy_(th.as_tensor(mean))
        self.goal_std.copy_(th.as_tensor(std))

    def normalize_goal(self, goals: th.Tensor) -> th.Tensor:
        """Normalize goal-space points (achieved or desired goals) with the statistics of the achieved goals."""
        return (goals - self.goal_mean) / self.goal_std

    def prompt_goal_point(self, prompts: th.Tensor) -> th.Tensor:
        """
        The goal-space point of subgoal prompts, normalized as goals: the prompt itself in the goal space, the
        ``achieved_goal`` part of the robot state in the observation space.
        """
        if self.prompt_space == "goal":
            return prompts
        if "achieved_goal" not in self.robot_keys:
            raise ValueError("The subgoal's goal point needs achieved_goal in the robot state (state_keys).")
        start = self.observation_dim - self.goal_dim  # achieved_goal ends the robot state
        raw = (
            prompts[..., start:] * self.state_std[start : self.observation_dim]
            + self.state_mean[start : self.observation_dim]
        )
        return self.normalize_goal(raw)

    def observation_prompt(self, obs: PyTorchObs, states: th.Tensor) -> th.Tensor:
        if self.prompt == "none":
            return self.high_level(states)
        obs_dict = cast(dict[str, th.Tensor], obs)  # a goal dict (check_goal_space)
        goals = self.normalize_goal(obs_dict["desired_goal"].flatten(1).float())
        achieved = self.normalize_goal(obs_dict["achieved_goal"].flatten(1).float())
        return self.high_level(states, goals=goals, achieved_goals=achieved)


TransformerPolicy = GADTPolicy
