"""IQL's policy: the embedded IQL critic and a Markov MLP actor in place of the transformer."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_adt.common.context import TransformerContext
from sb3_adt.common.datasets import is_goal_space
from sb3_adt.common.optim import make_optimizer
from sb3_adt.common.policies import HierarchicalTransformerPolicy
from sb3_adt.common.validation import check_net_arch
from sb3_adt.critics.iql import mlp
from sb3_adt.vadt.policies import VADTPolicy


class MlpActor(nn.Module):
    """
    A Markov actor with the transformer's call signature: each step's action from its own ``[prompt ; state]``,
    ignoring the context (past actions and timesteps), through ``tanh``.

    :param state_dim: dimension of s_t
    :param prompt_dim: dimension of p_t (0 for IQL)
    :param action_dim: dimension of a_t
    :param net_arch: hidden layers
    """

    def __init__(self, state_dim: int, prompt_dim: int, action_dim: int, net_arch: list[int]) -> None:
        super().__init__()
        self.net = mlp(prompt_dim + state_dim, action_dim, net_arch)

    def forward(self, prompts: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor) -> th.Tensor:
        return th.tanh(self.net(th.cat([prompts, states], dim=-1)))

    def predict_last(
        self, prompts: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor, positions: np.ndarray
    ) -> th.Tensor:
        """The action of row ``i`` at window position ``positions[i]`` (the transformer's inference signature)."""
        return self.predict_at(prompts, states, actions, timesteps, th.as_tensor(positions, device=states.device))

    def predict_at(
        self, prompts: th.Tensor, states: th.Tensor, actions: th.Tensor, timesteps: th.Tensor, positions: th.Tensor
    ) -> th.Tensor:
        """:meth:`predict_last` with ``positions`` a tensor (the transformer's traceable signature)."""
        at = positions[:, None, None]
        step = th.cat([prompts.gather(1, at.expand(-1, 1, prompts.shape[-1])),
                       states.gather(1, at.expand(-1, 1, states.shape[-1]))], dim=-1)[:, 0]  # fmt: skip
        return th.tanh(self.net(step))


def install_mlp_actor(
    policy: VADTPolicy | Any,
    net_arch: list[int] | None,
    lr_schedule: Schedule,
    optimizer_class: type[th.optim.Optimizer],
    weight_decay: float,
) -> None:
    """
    Replace a hierarchical policy's transformer by an :class:`MlpActor` on ``[prompt ; state]``, with an optimizer
    of its own (the critic baselines IQL and HIQL are the ADT policies with this low level and a context of 1).

    :param policy: a built :class:`~sb3_adt.common.policies.HierarchicalTransformerPolicy`
    :param net_arch: hidden layers of the actor (default [256, 256], as IQL and HIQL)
    :param lr_schedule: learning rate schedule
    :param optimizer_class: optimizer class
    :param weight_decay: weight decay of the optimizer
    """
    check_net_arch("net_arch", net_arch)
    policy.net_arch = [256, 256] if net_arch is None else list(net_arch)
    policy.transformer = MlpActor(policy.state_dim, policy.high_level.prompt_dim, policy.action_dim, policy.net_arch)
    policy.optimizer = make_optimizer(
        optimizer_class, policy.transformer.parameters(), lr=lr_schedule(1), weight_decay=weight_decay
    )
    policy._arch.update(net_arch=policy.net_arch)
    for key in ("d_model", "n_layers", "n_heads", "context_len", "tokens_per_step", "dropout"):
        policy._arch.pop(key, None)


#: The transformer arguments a policy with an MLP actor fixes (a minimal transformer is built, then replaced).
MLP_ACTOR_FIXED = dict(context_len=1, n_layers=1, d_model=8, n_heads=1)


class MarkovPredict(HierarchicalTransformerPolicy):
    """
    ``predict`` of a policy with a one-step MLP actor, as SB3's MLP policies have it: the action depends on the
    observation alone, and the state is None in and out (nothing of the past enters the actor or its prompt).
    """

    def predict(  # type: ignore[override]  # the state is None, not a TransformerContext
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, None]:
        """
        The actions for the observations, as :meth:`HierarchicalTransformerPolicy.predict` with a context of one
        step; non-finite observations are refused as there.

        :param observation: one observation or a batch from a VecEnv (dicts for goal envs)
        :param state: ignored (None, as SB3's MLP policies return)
        :param episode_start: ignored (no context to clear)
        :param deterministic: unused, the actor is deterministic
        :param rewards: ignored (no prompt reads them)
        :return: the actions and None
        """
        space = self.observation_space
        first: Any = observation.get("observation") if isinstance(observation, dict) else observation
        shape = (space["observation"] if is_goal_space(space) else space).shape or ()
        # Bad shapes and keys are refused by the call below, which also counts the envs.
        n = len(first) if isinstance(first, np.ndarray | list) and np.ndim(first) > len(shape) else 1
        # A full one-step context takes predict's traced path; the actor reads only the step's own token.
        actions, _ = super().predict(observation, self._full_context(n), None, deterministic)
        return actions, None

    def _full_context(self, n_envs: int) -> TransformerContext:
        contexts = self.__dict__.setdefault("_full_contexts", {})
        key = (n_envs, str(self.device))
        if key not in contexts:
            empty = self.initial_context(n_envs)
            ones = np.ones(n_envs, dtype=np.int64)
            contexts[key] = TransformerContext(self.context_owner, empty.window, empty.window_timesteps, ones, ones)
        return contexts[key]


class IQLPolicy(MarkovPredict, VADTPolicy):
    """
    IQL as a configuration of the hierarchical policy: no prompt, a context of one step, and an MLP actor as the
    low-level policy (the framework calls the low level ``transformer``; here it is :class:`MlpActor`).

    :param observation_space: observation space
    :param action_space: Box action space
    :param lr_schedule: learning rate schedule of the actor
    :param net_arch: hidden layers of the actor (IQL: [256, 256])
    :param weight_decay: weight decay of the actor's optimizer
    :param optimizer_class: optimizer of the actor (IQL: Adam)
    :param kwargs: see :class:`~sb3_adt.vadt.policies.VADTPolicy` (``prompt`` is always ``"none"``)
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
        kwargs.update(prompt="none", **MLP_ACTOR_FIXED)
        super().__init__(
            observation_space, action_space, lr_schedule, weight_decay=weight_decay, optimizer_class=optimizer_class,
            **kwargs,
        )  # fmt: skip
        install_mlp_actor(self, net_arch, lr_schedule, optimizer_class, weight_decay)
        self._arch.pop("prompt", None)


MlpPolicy = IQLPolicy
