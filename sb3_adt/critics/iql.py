"""The embedded IQL critic of V-ADT: twin Q, expectile V, and the advantage weights of the low-level loss."""

from __future__ import annotations

import copy

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.utils import polyak_update
from torch import nn

from sb3_adt.common.samplers import TransitionBatch
from sb3_adt.common.validation import check_int, check_learning_rate, check_net_arch, check_range


def expectile_loss(diff: th.Tensor, tau: float) -> th.Tensor:
    """Asymmetric L2 loss ``|tau - 1(diff < 0)| * diff^2``: tau > 0.5 makes V an upper expectile of Q."""
    weight = th.where(diff < 0, 1.0 - tau, tau)
    return (weight * diff.pow(2)).mean()


def mlp(input_dim: int, output_dim: int, net_arch: list[int], layer_norm: bool = False) -> nn.Sequential:
    if not layer_norm:
        return nn.Sequential(*create_mlp(input_dim, output_dim, net_arch, nn.ReLU))
    layers: list[nn.Module] = []
    for size in net_arch:
        layers += [nn.Linear(input_dim, size), nn.LayerNorm(size), nn.GELU()]
        input_dim = size
    return nn.Sequential(*layers, nn.Linear(input_dim, output_dim))


class IQLCritic(nn.Module):
    """
    Implicit Q-learning critic (Kostrikov et al., 2022): the in-sample optimal values V*(s) and Q*(s, a).

    ``L_V = E[L2_tau(min_i Qbar_i(s, a) - V(s))]`` and ``L_Q = E[(r + gamma (1 - done) V(s') - Q_i(s, a))^2]``,
    with Polyak-averaged target Q networks.

    :param state_dim: dimension of the (normalized) state
    :param action_dim: dimension of the action (scaled to [-1, 1])
    :param net_arch: hidden layers of V and of each Q
    :param learning_rate: Adam learning rate of V and Q
    :param gamma: discount factor
    :param tau: expectile (0.7 for MuJoCo, 0.9 for AntMaze in IQL)
    :param polyak: target update rate
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        net_arch: list[int] | None = None,
        learning_rate: float = 3e-4,
        gamma: float = 0.99,
        tau: float = 0.7,
        polyak: float = 0.005,
    ) -> None:
        super().__init__()
        check_int("state_dim", state_dim, 1)
        check_int("action_dim", action_dim, 1)
        check_net_arch("net_arch", net_arch)
        check_learning_rate("learning_rate", learning_rate)
        check_range("gamma", gamma, 0.0, 1.0, low_open=True)
        check_range("tau", tau, 0.0, 1.0, low_open=True, high_open=True)
        check_range("polyak", polyak, 0.0, 1.0, low_open=True)
        net_arch = [256, 256] if net_arch is None else net_arch
        self.gamma, self.tau, self.polyak = gamma, tau, polyak
        self.q_nets = nn.ModuleList([mlp(state_dim + action_dim, 1, net_arch) for _ in range(2)])
        self.q_targets = copy.deepcopy(self.q_nets).requires_grad_(False)
        self.v_net = mlp(state_dim, 1, net_arch)
        self.q_optimizer = th.optim.Adam(self.q_nets.parameters(), lr=learning_rate)
        self.v_optimizer = th.optim.Adam(self.v_net.parameters(), lr=learning_rate)

    def value(self, states: th.Tensor) -> th.Tensor:
        """V(s), shape (...,)."""
        return self.v_net(states).squeeze(-1)

    def q_value(self, states: th.Tensor, actions: th.Tensor, target: bool = True) -> th.Tensor:
        """min_i Q_i(s, a), from the target networks by default (as IQL's V loss and advantages use)."""
        sa = th.cat([states, actions], dim=-1)
        nets = self.q_targets if target else self.q_nets
        return th.min(nets[0](sa), nets[1](sa)).squeeze(-1)

    def advantage(self, states: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """A(s, a) = Q(s, a) - V(s), on unscaled values."""
        return self.q_value(states, actions) - self.value(states)

    def train_step(self, batch: TransitionBatch) -> dict[str, float]:
        """One gradient step of V then Q, then the target update; returns the losses."""
        with th.no_grad():
            target_q = self.q_value(batch.states, batch.actions)
        v = self.value(batch.states)
        v_loss = expectile_loss(target_q - v, self.tau)
        self.v_optimizer.zero_grad()
        v_loss.backward()
        self.v_optimizer.step()

        with th.no_grad():
            target = batch.rewards + self.gamma * (1.0 - batch.terminals) * self.value(batch.next_states)
        sa = th.cat([batch.states, batch.actions], dim=-1)
        q_loss = sum(F.mse_loss(q(sa).squeeze(-1), target) for q in self.q_nets)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        polyak_update(self.q_nets.parameters(), self.q_targets.parameters(), self.polyak)
        return {"v_loss": v_loss.item(), "q_loss": q_loss.item() / 2, "v_mean": v.mean().item()}
