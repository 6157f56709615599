"""The embedded IQL critic of V-ADT: twin Q, expectile V, and the advantage weights of the low-level loss."""

from __future__ import annotations

import contextlib
import copy
import functools
import math
from collections.abc import Callable
from typing import Any

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

from sb3_adt.common.optim import make_optimizer
from sb3_adt.common.precision import compiled
from sb3_adt.common.samplers import TransitionBatch
from sb3_adt.common.validation import check_int, check_learning_rate, check_net_arch, check_range


def expectile_loss(diff: th.Tensor, tau: float) -> th.Tensor:
    """Asymmetric L2 loss ``|tau - 1(diff < 0)| * diff^2``: tau > 0.5 makes V an upper expectile of Q."""
    weight = th.where(diff < 0, 1.0 - tau, tau)
    return (weight * diff.pow(2)).mean()


def autocast_enabled(device_type: str) -> bool:
    """Whether autocast is on for ``device_type`` here (a caller's region included)."""
    return th.is_autocast_enabled(device_type)


def bf16_autocast(device: th.device, enabled: bool) -> contextlib.AbstractContextManager:
    """
    The context of a forward pass: bfloat16 autocast on ``device``'s type if ``enabled``; if not, autocast off, also
    inside a caller's autocast region.
    """
    if not enabled and not autocast_enabled(device.type):
        # Nothing to turn off, and entering th.autocast costs a share of a small fp32 step (docs/guide/speed.rst).
        return contextlib.nullcontext()
    return th.autocast(device_type=device.type, dtype=th.bfloat16, enabled=enabled)


def fp32_output(layer: Callable[[th.Tensor], th.Tensor], h: th.Tensor) -> th.Tensor:
    """
    ``layer(h)`` in fp32 even under autocast. The output layers of the critics and policies run this way: their
    outputs are the values and actions the losses and TD targets are computed from, and bf16 keeps 8 bits of
    mantissa (a value near 50 would be rounded to a multiple of 0.25, coarser than a scaled reward of 0.1). The
    layer is one narrow matmul, so the step keeps almost all of bf16's speed.
    """
    if not autocast_enabled(h.device.type):
        return layer(h)
    with th.autocast(device_type=h.device.type, enabled=False):
        return layer(h.float())


class MLP(nn.Sequential):
    """An ``nn.Sequential`` whose last layer runs in fp32 under autocast (see :func:`fp32_output`)."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        *hidden, output = self
        for layer in hidden:
            x = layer(x)
        return fp32_output(output, x)


def mlp(input_dim: int, output_dim: int, net_arch: list[int], layer_norm: bool = False) -> MLP:
    """ReLU MLP as SB3 builds it, or Linear-LayerNorm-GELU blocks with ``layer_norm``; fp32 output layer."""
    if not layer_norm:
        return MLP(*create_mlp(input_dim, output_dim, net_arch, nn.ReLU))
    layers: list[nn.Module] = []
    for size in net_arch:
        layers += [nn.Linear(input_dim, size), nn.LayerNorm(size), nn.GELU()]
        input_dim = size
    return MLP(*layers, nn.Linear(input_dim, output_dim))


class EnsembleMLP(nn.Module):
    """
    ``n_members`` independent MLPs on the same input, evaluated together: one batched matmul per layer
    (``torch.baddbmm`` over stacked weights) instead of one small matmul per member and layer.

    Each member is the MLP of :func:`mlp` (ReLU, or Linear-LayerNorm-GELU with ``layer_norm``), initialized as
    ``n_members`` such MLPs built one after the other would be. As there, the output layer runs in fp32 under
    autocast.

    :param n_members: number of MLPs
    :param input_dim: input dimension
    :param output_dim: output dimension of each member
    :param net_arch: hidden layers
    :param layer_norm: LayerNorm and GELU after each hidden layer instead of ReLU
    """

    def __init__(
        self, n_members: int, input_dim: int, output_dim: int, net_arch: list[int], layer_norm: bool = False
    ) -> None:
        super().__init__()
        self.n_members, self.layer_norm = n_members, layer_norm
        dims = [input_dim, *net_arch, output_dim]
        layers = list(zip(dims[:-1], dims[1:], strict=True))
        weights: list[list[th.Tensor]] = [[] for _ in layers]
        biases: list[list[th.Tensor]] = [[] for _ in layers]
        # nn.Linear's initialization, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn in the order in which building the
        # members one after the other with `mlp` draws it: a seed gives the same networks as separate MLPs.
        for _ in range(n_members):
            for j, (fan_in, fan_out) in enumerate(layers):
                bound = 1.0 / math.sqrt(fan_in)
                weights[j].append(th.empty(fan_out, fan_in).uniform_(-bound, bound).T)
                biases[j].append(th.empty(1, fan_out).uniform_(-bound, bound))
        self.weights = nn.ParameterList([nn.Parameter(th.stack(w)) for w in weights])
        self.biases = nn.ParameterList([nn.Parameter(th.stack(b)) for b in biases])
        if layer_norm:
            self.norm_weights = nn.ParameterList([nn.Parameter(th.ones(n_members, 1, d)) for d in net_arch])
            self.norm_biases = nn.ParameterList([nn.Parameter(th.zeros(n_members, 1, d)) for d in net_arch])

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args, **kwargs) -> None:
        # Models saved before the ensemble (sb3_adt <= 0.1.0 zips) hold one nn.Sequential `mlp` per member
        # (keys `<i>.<layer>.weight`): stack them into this layout so that those zips still load.
        stride = 3 if self.layer_norm else 2
        if f"{prefix}0.0.weight" in state_dict:
            for j in range(len(self.weights)):
                members = range(self.n_members)
                weights = [state_dict.pop(f"{prefix}{i}.{stride * j}.weight").T for i in members]
                biases = [state_dict.pop(f"{prefix}{i}.{stride * j}.bias")[None] for i in members]
                state_dict[f"{prefix}weights.{j}"] = th.stack(weights)
                state_dict[f"{prefix}biases.{j}"] = th.stack(biases)
                if self.layer_norm and j < len(self.weights) - 1:
                    for name, key in (("norm_weights", "weight"), ("norm_biases", "bias")):
                        norms = [state_dict.pop(f"{prefix}{i}.{stride * j + 1}.{key}")[None] for i in members]
                        state_dict[f"{prefix}{name}.{j}"] = th.stack(norms)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: th.Tensor) -> th.Tensor:
        """Outputs of every member for inputs ``x`` of shape (..., input_dim): (n_members, ..., output_dim)."""
        lead = x.shape[:-1]
        h = x.reshape(1, -1, x.shape[-1]).expand(self.n_members, -1, -1)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            if i == last:
                h = fp32_output(functools.partial(th.baddbmm, bias, batch2=weight), h)
                break
            h = th.baddbmm(bias, h, weight)
            if self.layer_norm:
                h = F.layer_norm(h, h.shape[-1:]) * self.norm_weights[i] + self.norm_biases[i]
                h = F.gelu(h)
            else:
                h = F.relu(h)
        return h.reshape(self.n_members, *lead, -1)


def compiled_losses(module: nn.Module, names: tuple[str, ...]) -> dict[str, Callable[..., Any]]:
    """The methods ``names`` of ``module`` (a critic's forward passes and losses), each compiled by
    :func:`~sb3_adt.common.precision.compiled`."""
    return {name: compiled(getattr(module, name)) for name in names}


@th.no_grad()
def soft_update(online: nn.Module, target: nn.Module, polyak: float) -> None:
    """Polyak averaging ``target <- (1 - polyak) * target + polyak * online``, one multi-tensor lerp for all."""
    th._foreach_lerp_(list(target.parameters()), list(online.parameters()), polyak)


class IQLCritic(nn.Module):
    """
    Implicit Q-learning critic (Kostrikov et al., 2022): the in-sample optimal values V*(s) and Q*(s, a).

    ``L_V = E[L2_tau(min_i Qbar_i(s, a) - V(s))]`` and ``L_Q = E[(r + gamma (1 - done) V(s') - Q_i(s, a))^2]``,
    with Polyak-averaged target Q networks. The twin Q is one :class:`EnsembleMLP` of two members (one batched
    matmul per layer for both), and ``train_step`` returns its logs as tensors, so that nothing waits for the
    device until they are logged.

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
        self.q_nets = EnsembleMLP(2, state_dim + action_dim, 1, net_arch)
        self.q_targets = copy.deepcopy(self.q_nets).requires_grad_(False)
        self.v_net = mlp(state_dim, 1, net_arch)
        self.q_optimizer = make_optimizer(th.optim.Adam, self.q_nets.parameters(), lr=learning_rate)
        self.v_optimizer = make_optimizer(th.optim.Adam, self.v_net.parameters(), lr=learning_rate)
        self._compiled: dict[str, Callable[..., Any]] | None = None

    def upgrade_q_optimizer_state(self, state: dict) -> dict:
        """
        The twin-Q Adam state of a zip saved before the ensemble (sb3_adt <= 0.1.0: per member and layer, a weight
        (out, in) and a bias), stacked into the ensemble's parameters; a current state is returned as it is.
        """
        n_members, n_layers = self.q_nets.n_members, len(self.q_nets.weights)
        (group,) = state["param_groups"]
        if len(group["params"]) != 2 * n_layers * n_members:
            return state
        old = [state["state"].get(i) for i in group["params"]]
        new_state = {}
        for j in range(n_layers):
            for new_index, offset, shape in ((j, 0, lambda t: t.T), (n_layers + j, 1, lambda t: t[None])):
                per_member = [old[m * 2 * n_layers + 2 * j + offset] for m in range(n_members)]
                if all(s is not None for s in per_member):
                    new_state[new_index] = {
                        key: value.clone() if key == "step" else th.stack([shape(s[key]) for s in per_member])
                        for key, value in per_member[0].items()
                    }
        return {"state": new_state, "param_groups": [{**group, "params": list(range(2 * n_layers))}]}

    def value(self, states: th.Tensor) -> th.Tensor:
        """V(s), shape (...,)."""
        return self.v_net(states).squeeze(-1)

    def q_value(self, states: th.Tensor, actions: th.Tensor, target: bool = True) -> th.Tensor:
        """min_i Q_i(s, a), from the target networks by default (as IQL's V loss and advantages use)."""
        nets = self.q_targets if target else self.q_nets
        q1, q2 = nets(th.cat([states, actions], dim=-1)).squeeze(-1)
        return th.min(q1, q2)

    def advantage(self, states: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """A(s, a) = Q(s, a) - V(s), on unscaled values."""
        return self.q_value(states, actions) - self.value(states)

    def set_compiled(self, enabled: bool) -> None:
        """
        Run the forward passes and losses of ``train_step`` as graphs compiled by ``torch.compile`` (inductor), or
        eagerly again. The optimizer steps and the target update stay eager; see :func:`compiled_losses`.

        :param enabled: compile (once, at the first step) or not
        """
        self._compiled = compiled_losses(self, ("_v_loss", "_q_loss")) if enabled else None

    def _v_loss(self, states: th.Tensor, actions: th.Tensor, bf16: bool) -> tuple[th.Tensor, th.Tensor]:
        """IQL's expectile loss of V towards the target twin Q, and V (detached)."""
        autocast = functools.partial(bf16_autocast, states.device, bf16)
        with th.no_grad(), autocast():
            target_q = self.q_value(states, actions).float()
        with autocast():
            v = self.value(states).float()
        return expectile_loss(target_q - v, self.tau), v.detach()

    def _q_loss(
        self,
        states: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        next_states: th.Tensor,
        terminals: th.Tensor,
        bf16: bool,
    ) -> th.Tensor:
        """The sum over the two Q heads of their mean squared TD errors towards ``r + gamma (1 - done) V(s')``."""
        autocast = functools.partial(bf16_autocast, states.device, bf16)
        with th.no_grad(), autocast():
            next_v = self.value(next_states).float()
        target = rewards + self.gamma * (1.0 - terminals) * next_v
        with autocast():
            q = self.q_nets(th.cat([states, actions], dim=-1)).squeeze(-1).float()
        return (q - target).pow(2).mean(-1).sum()

    def train_step(self, batch: TransitionBatch, bf16: bool = False) -> dict[str, th.Tensor]:
        """
        One gradient step of V then Q, then the target update; returns the losses (0-dim tensors).

        :param batch: transitions (normalized states, scaled actions and rewards)
        :param bf16: run the forward passes under bfloat16 autocast. The weights, the optimizer states, the output
            layers (:func:`fp32_output`), the TD targets and the losses stay fp32.
        """
        losses = self._compiled or {"_v_loss": self._v_loss, "_q_loss": self._q_loss}
        v_loss, v = losses["_v_loss"](batch.states, batch.actions, bf16)
        self.v_optimizer.zero_grad(set_to_none=True)
        v_loss.backward()
        self.v_optimizer.step()

        # Q's target takes V after its step, as in IQL.
        q_loss = losses["_q_loss"](batch.states, batch.actions, batch.rewards, batch.next_states, batch.terminals, bf16)
        self.q_optimizer.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_optimizer.step()
        soft_update(self.q_nets, self.q_targets, self.polyak)
        return {"v_loss": v_loss.detach(), "q_loss": q_loss.detach() / 2, "v_mean": v.mean()}
