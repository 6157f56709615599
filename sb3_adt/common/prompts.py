"""
The high-level policies pi_h: each one turns a state into the prompt p_t of the low-level transformer. Here the
interface and the prompts that need no critic (none, and DT's return-to-go); those computed from a critic,
V-ADT's value and G-ADT's subgoal, sit above the critics in :mod:`sb3_adt.high_level`.
"""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn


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
    target_return: th.Tensor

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
