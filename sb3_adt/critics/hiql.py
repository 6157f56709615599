"""The embedded HIQL critic of G-ADT: a goal-conditioned twin value and the high-level subgoal policy."""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable
from typing import Any

import torch as th
from torch import nn

from sb3_adt.common.losses import awr_weights
from sb3_adt.common.optim import make_optimizer
from sb3_adt.common.samplers import GoalBatch
from sb3_adt.common.validation import check_int, check_learning_rate, check_net_arch, check_positive, check_range
from sb3_adt.critics.iql import bf16_autocast, compiled_losses, mlp, soft_update


class GaussianSubgoalPolicy(nn.Module):
    """
    HIQL's high-level policy pi_h(. | s, g): a Gaussian over the k-step jump ``s_{t+k} - s_t``.

    There is no tanh squash, neither in training nor at prediction: the jump of normalized states is not bounded
    by 1 (the authors' G-ADT rebuilds this policy at prediction with a tanh it was not trained with). The standard
    deviation is state-independent, as in HIQL; prediction uses the mean.

    :param observation_dim: dimension of s (normalized)
    :param goal_dim: dimension of g (normalized)
    :param subgoal_dim: dimension of the jump (the prompt space)
    :param net_arch: hidden layers of the mean network
    :param log_std_bounds: clamp of the log standard deviation
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        subgoal_dim: int,
        net_arch: list[int],
        log_std_bounds: tuple[float, float] = (-5.0, 2.0),
    ) -> None:
        super().__init__()
        self.mean_net = mlp(observation_dim + goal_dim, subgoal_dim, net_arch, layer_norm=True)
        self.log_std = nn.Parameter(th.zeros(subgoal_dim))
        self.log_std_bounds = log_std_bounds

    def forward(self, observations: th.Tensor, goals: th.Tensor) -> th.Tensor:
        """The mean jump, (..., subgoal_dim)."""
        return self.mean_net(th.cat([observations, goals], dim=-1))

    def log_prob(self, observations: th.Tensor, goals: th.Tensor, jumps: th.Tensor) -> th.Tensor:
        """log pi_h(jump | s, g), (...,)."""
        std = self.log_std.clamp(*self.log_std_bounds).exp()
        return th.distributions.Normal(self(observations, goals), std).log_prob(jumps).sum(-1)


class HIQLCritic(nn.Module):
    """
    Hierarchical implicit Q-learning's value and high-level policy (Park et al., 2023), as G-ADT embeds them.

    The value is action-free and goal-conditioned: twin networks V_1, V_2 (s, g), each trained by expectile
    regression towards ``r + gamma * mask * Vbar_i(s', g)`` with Polyak-averaged targets Vbar. As in HIQL, the
    expectile weight of both heads follows the sign of the shared advantage ``r + gamma * mask * min_i Vbar_i(s', g)
    - mean_i Vbar_i(s, g)``, and V(s, g) is the mean of the two heads. The high-level policy is trained by
    advantage-weighted regression of the jump to its target with ``A = V(s_{t'}, g_h) - V(s_t, g_h)`` (g_h, t': see
    :class:`~sb3_adt.common.samplers.GoalSampler`) and weights
    ``min(exp(high_level_beta * A), weight_clip)``. ``train_step`` returns its logs as tensors (no wait for the
    device until they are logged).

    :param observation_dim: dimension of s (the observation, without the episode's goal), normalized
    :param goal_dim: dimension of g (the goal space), normalized
    :param subgoal_dim: dimension of the high-level policy's jump (the prompt space)
    :param net_arch: hidden layers of each value head (HIQL: 3 x 512, LayerNorm and GELU)
    :param high_level_net_arch: hidden layers of the high-level policy (LayerNorm and GELU)
    :param learning_rate: Adam learning rate of the value and the high-level policy
    :param gamma: discount factor
    :param expectile: expectile tau of the value (HIQL: 0.7)
    :param polyak: target update rate
    :param high_level_beta: inverse temperature of the high-level AWR (HIQL: 1.0 on AntMaze)
    :param weight_clip: upper bound of the high-level AWR weights
    """

    def __init__(
        self,
        observation_dim: int,
        goal_dim: int,
        subgoal_dim: int,
        net_arch: list[int] | None = None,
        high_level_net_arch: list[int] | None = None,
        learning_rate: float = 3e-4,
        gamma: float = 0.99,
        expectile: float = 0.7,
        polyak: float = 0.005,
        high_level_beta: float = 1.0,
        weight_clip: float = 100.0,
    ) -> None:
        super().__init__()
        for name, dim in (("observation_dim", observation_dim), ("goal_dim", goal_dim), ("subgoal_dim", subgoal_dim)):
            check_int(name, dim, 1)
        check_net_arch("net_arch", net_arch)
        check_net_arch("high_level_net_arch", high_level_net_arch)
        check_learning_rate("learning_rate", learning_rate)
        check_range("gamma", gamma, 0.0, 1.0, low_open=True)
        check_range("expectile", expectile, 0.0, 1.0, low_open=True, high_open=True)
        check_range("polyak", polyak, 0.0, 1.0, low_open=True)
        check_positive("high_level_beta", high_level_beta)
        check_positive("weight_clip", weight_clip)
        net_arch = [512, 512, 512] if net_arch is None else list(net_arch)
        high_level_net_arch = net_arch if high_level_net_arch is None else list(high_level_net_arch)
        self.gamma, self.expectile, self.polyak = gamma, expectile, polyak
        self.high_level_beta, self.weight_clip = high_level_beta, weight_clip
        # Two separate networks, not an EnsembleMLP: with LayerNorm the batched form was the slower on CPU, its
        # per-member LayerNorm affine being extra passes over the activations (docs/guide/speed.rst, "bfloat16").
        self.v_nets = nn.ModuleList([mlp(observation_dim + goal_dim, 1, net_arch, layer_norm=True) for _ in range(2)])
        self.v_targets = copy.deepcopy(self.v_nets).requires_grad_(False)
        self.high_level_policy = GaussianSubgoalPolicy(observation_dim, goal_dim, subgoal_dim, high_level_net_arch)
        self.value_optimizer = make_optimizer(th.optim.Adam, self.v_nets.parameters(), lr=learning_rate)
        self.high_level_optimizer = make_optimizer(th.optim.Adam, self.high_level_policy.parameters(), lr=learning_rate)
        self._compiled: dict[str, Callable[..., Any]] | None = None

    @staticmethod
    def _heads(nets: nn.ModuleList, observations: th.Tensor, goals: th.Tensor) -> th.Tensor:
        """Both heads V_1, V_2 (s, g), stacked: (2, ...)."""
        x = th.cat([observations, goals], dim=-1)
        return th.stack([nets[0](x), nets[1](x)]).squeeze(-1)

    def value(self, observations: th.Tensor, goals: th.Tensor, target: bool = False) -> th.Tensor:
        """V(s, g), the mean of the twin heads, (...,)."""
        v1, v2 = self._heads(self.v_targets if target else self.v_nets, observations, goals)
        return (v1 + v2) / 2

    def subgoal_jump(self, observations: th.Tensor, goals: th.Tensor) -> th.Tensor:
        """The high-level policy's k-step jump pi_h(s, g) (its mean), in the prompt space."""
        return self.high_level_policy(observations, goals)

    def set_compiled(self, enabled: bool) -> None:
        """
        Run the forward passes and losses of ``train_step`` as graphs compiled by ``torch.compile`` (inductor), or
        eagerly again; the optimizer steps and the target update stay eager (see
        :func:`~sb3_adt.critics.iql.compiled_losses`).

        :param enabled: compile (once, at the first step) or not
        """
        self._compiled = compiled_losses(self, ("_value_loss", "_high_level_loss")) if enabled else None

    def _value_loss(
        self,
        observations: th.Tensor,
        next_observations: th.Tensor,
        goals: th.Tensor,
        rewards: th.Tensor,
        masks: th.Tensor,
        bf16: bool,
    ) -> tuple[th.Tensor, th.Tensor]:
        """The sum over the twin heads of their expectile losses, and the first head's mean value (detached)."""
        autocast = functools.partial(bf16_autocast, observations.device, bf16)
        n = len(observations)
        with th.no_grad():
            with autocast():
                # s' and s through the target heads in one pass.
                both = self._heads(self.v_targets, th.cat([next_observations, observations]), th.cat([goals, goals]))
            next_v, here_v = both.float().split(n, dim=1)
            target_v = here_v.mean(0)
            discount = self.gamma * masks
            advantage = rewards + discount * next_v.min(0).values - target_v
            targets = rewards + discount * next_v
        # Both heads are weighted by the sign of the shared target advantage, not by their own error (HIQL).
        weight = th.where(advantage >= 0, self.expectile, 1.0 - self.expectile)
        with autocast():
            heads = self._heads(self.v_nets, observations, goals).float()
        # The sum over the two heads of their weighted mean squared errors.
        return (weight * (targets - heads).pow(2)).mean(-1).sum(), heads[0].detach().mean()

    def _high_level_loss(
        self,
        observations: th.Tensor,
        subgoal_observations: th.Tensor,
        high_goals: th.Tensor,
        subgoal_targets: th.Tensor,
        bf16: bool,
    ) -> tuple[th.Tensor, th.Tensor]:
        """The high-level policy's advantage-weighted log-likelihood loss, and its weights' mean."""
        autocast = functools.partial(bf16_autocast, observations.device, bf16)
        n = len(observations)
        with th.no_grad():
            with autocast():
                both = self._heads(
                    self.v_nets, th.cat([subgoal_observations, observations]), th.cat([high_goals, high_goals])
                )
            sub_v, here_v = both.float().split(n, dim=1)
            weights = awr_weights(sub_v.mean(0) - here_v.mean(0), self.high_level_beta, self.weight_clip)
        with autocast():
            log_prob = self.high_level_policy.log_prob(observations, high_goals, subgoal_targets)
        return -(weights * log_prob.float()).mean(), weights.mean()

    def train_step(self, batch: GoalBatch, bf16: bool = False) -> dict[str, th.Tensor]:
        """
        One gradient step of the value, the target update, then one step of the high-level policy.

        :param batch: goal-conditioned transitions with their k-step subgoals
        :param bf16: run the forward passes under bfloat16 autocast. The weights, the optimizer states, the output
            layers (:func:`~sb3_adt.critics.iql.fp32_output`), the targets, the AWR weights and the losses stay fp32.
        """
        losses = self._compiled or {"_value_loss": self._value_loss, "_high_level_loss": self._high_level_loss}
        value_loss, v_mean = losses["_value_loss"](
            batch.observations, batch.next_observations, batch.goals, batch.rewards, batch.masks, bf16
        )
        self.value_optimizer.zero_grad(set_to_none=True)
        value_loss.backward()
        self.value_optimizer.step()
        soft_update(self.v_nets, self.v_targets, self.polyak)

        # The high-level weights take the value after its step.
        high_goals = batch.goals if batch.high_goals is None else batch.high_goals
        high_level_loss, weight_mean = losses["_high_level_loss"](
            batch.observations, batch.subgoal_observations, high_goals, batch.subgoal_targets, bf16
        )
        self.high_level_optimizer.zero_grad(set_to_none=True)
        high_level_loss.backward()
        self.high_level_optimizer.step()
        return {
            "value_loss": value_loss.detach() / 2,
            "v_mean": v_mean,
            "high_level_loss": high_level_loss.detach(),
            "high_level_weight_mean": weight_mean,
        }
