"""The high-level policies pi_h: each one turns a state into the prompt p_t of the low-level transformer."""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn

from sb3_adt.critics.hiql import HIQLCritic
from sb3_adt.critics.iql import IQLCritic


class HighLevelPolicy(nn.Module):
    """
    A prompt source. ``relabel`` gives the prompts that label the dataset's steps for training,
    ``forward`` the prompt for the current state at prediction.
    """

    prompt_dim: int = 0

    def relabel(self, states: th.Tensor, actions: th.Tensor, **extra: th.Tensor) -> th.Tensor:
        """Training prompts for dataset steps, (N, prompt_dim)."""
        return self(states)

    def forward(self, states: th.Tensor) -> th.Tensor:
        """Prompt for each (normalized) state at prediction, (n, prompt_dim)."""
        raise NotImplementedError


class NoPrompt(HighLevelPolicy):
    """No prompt: the transformer sees states and actions only (the paper's "no prompt" ablation)."""

    prompt_dim = 0

    def forward(self, states: th.Tensor) -> th.Tensor:
        return states.new_zeros(*states.shape[:-1], 0)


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


class ReturnToGoPrompt(HighLevelPolicy):
    """
    DT's prompt, the return-to-go ``R_t * scale`` (section 2.2 of the paper): in training the dataset's
    undiscounted return from step ``t`` to the episode end; at prediction the user's ``target_return`` at the
    first step, then decremented by every reward received (so :meth:`HierarchicalTransformerPolicy.predict
    <sb3_adt.common.policies.HierarchicalTransformerPolicy.predict>` needs ``rewards``; ``uses_rewards`` says so).

    :param target_return: the desired return of an episode, in reward units (unscaled); a buffer, so that a
        changed target is saved with the model
    :param scale: return scale (0.001 for MuJoCo, as in DT and CORL)
    """

    prompt_dim = 1
    uses_rewards = True

    def __init__(self, target_return: float, scale: float = 1.0) -> None:
        super().__init__()
        self.scale = scale
        self.register_buffer("target_return", th.tensor(float(target_return)))

    def relabel(self, states: th.Tensor, actions: th.Tensor, **extra: th.Tensor) -> th.Tensor:
        if "returns_to_go" not in extra:
            raise ValueError("ReturnToGoPrompt.relabel needs returns_to_go=... (the dataset's returns-to-go)")
        return (extra["returns_to_go"] * self.scale).unsqueeze(-1).to(states.dtype)

    def forward(self, states: th.Tensor) -> th.Tensor:
        """The first prompt of an episode, ``target_return * scale``."""
        return (self.target_return * self.scale).to(states.dtype).expand(*states.shape[:-1], 1).clone()

    def decrement(self, previous: th.Tensor | np.ndarray, rewards: th.Tensor | np.ndarray) -> th.Tensor:
        """
        The next prompt, ``previous - rewards * scale``, on the device of ``previous``.

        :param previous: the previous prompts, (n, 1)
        :param rewards: the rewards received since, (n,)
        """
        previous = th.as_tensor(previous, dtype=th.float32)
        rewards = th.as_tensor(rewards, dtype=th.float32, device=previous.device)
        return previous - self.scale * rewards.reshape(-1, 1)


class SubgoalPrompt(HighLevelPolicy):
    """
    G-ADT's high-level policy: the subgoal ``pi_h(s) = s + jump(s, g)`` from the embedded HIQL critic (3.2.2).

    The low-level transformer sees ``[subgoal ; state]`` tokens. In training the prompt of step t is the
    hindsight subgoal, the state ``way_steps`` ahead in the same episode; at prediction it is the current point
    plus the high-level policy's k-step jump towards the episode's ``desired_goal``, recomputed at every step
    (HIQL queries both levels at every step, pitfall 5). States arrive normalized, ``[observation ; desired_goal]``.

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
        here = observations if self.prompt_space == "observation" else achieved_goals
        return here + self.critic.subgoal_jump(observations, goals)
