"""
Gradient steps per second of the embedded critics, against their previous implementation in the same process.

IQL (V-ADT, the IQL baseline): Hopper's dims (11 / 3), V and twin Q of [256, 256], batch 256. HIQL (G-ADT): PointMaze's
dims (4 + 2 goal), value heads and high-level policy of [512, 512, 512] with LayerNorm, batch 256. The reference
is the previous code: two separate MLPs, per-parameter Adam, SB3's ``polyak_update`` and ``.item()`` every step.

    python speed/bench_critic.py [--steps 200] [--threads 1] [--batch-size 256]
"""

from __future__ import annotations

import argparse
import copy
import time

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.utils import polyak_update
from torch import nn

from sb3_adt.common.losses import awr_weights
from sb3_adt.common.samplers import GoalBatch, TransitionBatch
from sb3_adt.critics.hiql import GaussianSubgoalPolicy, HIQLCritic
from sb3_adt.critics.iql import IQLCritic, expectile_loss, mlp


class ReferenceIQL(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, net_arch: list[int]) -> None:
        super().__init__()
        self.q_nets = nn.ModuleList([mlp(state_dim + action_dim, 1, net_arch) for _ in range(2)])
        self.q_targets = copy.deepcopy(self.q_nets).requires_grad_(False)
        self.v_net = mlp(state_dim, 1, net_arch)
        self.q_optimizer = th.optim.Adam(self.q_nets.parameters(), lr=3e-4)
        self.v_optimizer = th.optim.Adam(self.v_net.parameters(), lr=3e-4)

    def train_step(self, batch: TransitionBatch) -> dict[str, float]:
        sa = th.cat([batch.states, batch.actions], dim=-1)
        with th.no_grad():
            target_q = th.min(self.q_targets[0](sa), self.q_targets[1](sa)).squeeze(-1)
        v = self.v_net(batch.states).squeeze(-1)
        v_loss = expectile_loss(target_q - v, 0.7)
        self.v_optimizer.zero_grad()
        v_loss.backward()
        self.v_optimizer.step()
        with th.no_grad():
            target = batch.rewards + 0.99 * (1.0 - batch.terminals) * self.v_net(batch.next_states).squeeze(-1)
        q_loss = sum(F.mse_loss(q(sa).squeeze(-1), target) for q in self.q_nets)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        polyak_update(self.q_nets.parameters(), self.q_targets.parameters(), 0.005)
        return {"v_loss": v_loss.item(), "q_loss": q_loss.item() / 2, "v_mean": v.mean().item()}


class ReferenceHIQL(nn.Module):
    def __init__(self, obs_dim: int, goal_dim: int, net_arch: list[int]) -> None:
        super().__init__()
        self.v_nets = nn.ModuleList([mlp(obs_dim + goal_dim, 1, net_arch, layer_norm=True) for _ in range(2)])
        self.v_targets = copy.deepcopy(self.v_nets).requires_grad_(False)
        self.high_level_policy = GaussianSubgoalPolicy(obs_dim, goal_dim, obs_dim, net_arch)
        self.value_optimizer = th.optim.Adam(self.v_nets.parameters(), lr=3e-4)
        self.high_level_optimizer = th.optim.Adam(self.high_level_policy.parameters(), lr=3e-4)

    def heads(self, nets: nn.ModuleList, obs: th.Tensor, goals: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        x = th.cat([obs, goals], dim=-1)
        return nets[0](x).squeeze(-1), nets[1](x).squeeze(-1)

    def train_step(self, batch: GoalBatch) -> dict[str, float]:
        with th.no_grad():
            n1, n2 = self.heads(self.v_targets, batch.next_observations, batch.goals)
            t1, t2 = self.heads(self.v_targets, batch.observations, batch.goals)
            discount = 0.99 * batch.masks
            advantage = batch.rewards + discount * th.min(n1, n2) - (t1 + t2) / 2
            targets = (batch.rewards + discount * n1, batch.rewards + discount * n2)
        weight = th.where(advantage >= 0, 0.7, 0.3)
        heads = self.heads(self.v_nets, batch.observations, batch.goals)
        value_loss = sum((weight * (t - v).pow(2)).mean() for t, v in zip(targets, heads, strict=True))
        self.value_optimizer.zero_grad()
        value_loss.backward()
        self.value_optimizer.step()
        polyak_update(self.v_nets.parameters(), self.v_targets.parameters(), 0.005)
        with th.no_grad():
            s1, s2 = self.heads(self.v_nets, batch.subgoal_observations, batch.goals)
            h1, h2 = self.heads(self.v_nets, batch.observations, batch.goals)
            weights = awr_weights((s1 + s2) / 2 - (h1 + h2) / 2, 1.0, 100.0)
        log_prob = self.high_level_policy.log_prob(batch.observations, batch.goals, batch.subgoal_targets)
        high_level_loss = -(weights * log_prob).mean()
        self.high_level_optimizer.zero_grad()
        high_level_loss.backward()
        self.high_level_optimizer.step()
        return {"value_loss": value_loss.item() / 2, "high_level_loss": high_level_loss.item()}


def steps_per_second(step, make_batch, steps: int) -> float:
    batches = [make_batch() for _ in range(8)]
    for i in range(10):  # warm-up
        step(batches[i % 8])
    start = time.perf_counter()
    for i in range(steps):
        step(batches[i % 8])
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="timed gradient steps per critic and round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds (the best of each is printed)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch-size", type=int, default=256)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(0)
    b = args.batch_size
    rnd = th.randn

    def iql_batch() -> TransitionBatch:
        return TransitionBatch(rnd(b, 11), rnd(b, 3).tanh(), rnd(b), rnd(b, 11), (th.rand(b) < 0.01).float())

    def hiql_batch() -> GoalBatch:
        success = (th.rand(b) < 0.1).float()
        return GoalBatch(rnd(b, 4), rnd(b, 4), rnd(b, 2), success - 1, 1 - success, rnd(b, 4), rnd(b, 4))

    cases = {
        "IQL critic": (IQLCritic(11, 3, [256, 256]), ReferenceIQL(11, 3, [256, 256]), iql_batch),
        "HIQL critic": (HIQLCritic(4, 2, 4, [512, 512, 512]), ReferenceHIQL(4, 2, [512, 512, 512]), hiql_batch),
    }
    print(f"batch {b}, {args.threads} thread(s), torch {th.__version__}, {args.steps} steps x {args.rounds} rounds")
    for name, (critic, reference, make_batch) in cases.items():
        ours, ref = [], []
        for _ in range(args.rounds):
            ours.append(steps_per_second(critic.train_step, make_batch, args.steps))
            ref.append(steps_per_second(reference.train_step, make_batch, args.steps))
        ratios = ", ".join(f"{o / r:.2f}" for o, r in zip(ours, ref, strict=True))
        print(f"{name}: {max(ours):.1f} steps/s; previous implementation {max(ref):.1f} steps/s; "
              f"speed-up {max(ours) / max(ref):.2f}x (per round: {ratios})")  # fmt: skip


if __name__ == "__main__":
    main()
