"""
Speed of the V-ADT actor at the paper's configuration (d 128, 3 layers, 1 head, context 20, batch 256):
transformer gradient steps per second, and the segment sampler's milliseconds per batch.

The reference is ``nn.TransformerEncoder`` (pre-LN, causal mask) on the same tokens, timed in the same process
one after the other, so the printed ratio holds on a noisy shared machine.

    python benchmarks/bench_actor.py [--steps 20] [--threads 2] [--batch-size 256]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch as th
from torch import nn


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


class EncoderReference(nn.Module):
    """The same 2-tokens-per-step model on torch's stock nn.TransformerEncoder."""

    def __init__(self, in_dim: int, act_dim: int, d: int, layers: int, k: int) -> None:
        super().__init__()
        self.embed_state, self.embed_action = nn.Linear(in_dim, d), nn.Linear(act_dim, d)
        self.embed_timestep = nn.Embedding(1000, d)
        layer = nn.TransformerEncoderLayer(d, 1, 4 * d, 0.1, activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers)
        self.head = nn.Linear(d, act_dim)
        self.register_buffer("mask", nn.Transformer.generate_square_subsequent_mask(2 * k))

    def forward(self, prompts, states, actions, timesteps):
        b, t = states.shape[:2]
        time_emb = self.embed_timestep(timesteps)
        x = th.stack([self.embed_state(th.cat([prompts, states], -1)) + time_emb,
                      self.embed_action(actions) + time_emb], 2).reshape(b, 2 * t, -1)  # fmt: skip
        return th.tanh(self.head(self.encoder(x, mask=self.mask, is_causal=True)[:, 0::2]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20, help="timed gradient steps per model")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--context-len", type=int, default=20)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="sb3_adt-bench-"))

    from sb3_adt import VADT
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    dataset = make_pendulum_dataset("bench/pendulum-mixed-v0", n_episodes=100, seed=0, overwrite=True)
    model = VADT(dataset=dataset, batch_size=args.batch_size, context_len=args.context_len, critic_steps=200,
                 warmup_steps=10, seed=0)  # fmt: skip
    model.learn(1)  # pretrains the critic and relabels the dataset
    sampler = model._segment_sampler
    sample_ms = 1000 * median_time(lambda: sampler.sample(args.batch_size), 50)
    step_s = median_time(model.train_step, args.steps)
    model.bf16 = True
    bf16_s = median_time(model.train_step, args.steps)
    model.bf16 = False

    policy = model.policy
    ref = EncoderReference(policy.state_dim + 1, policy.action_dim, 128, 3, args.context_len)
    opt = th.optim.AdamW(ref.parameters(), lr=1e-4)

    def ref_step() -> None:
        batch = sampler.sample(args.batch_size)
        pred = ref(batch.prompts, batch.states, batch.actions, batch.timesteps)
        loss = ((pred - batch.actions) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    ref_s = median_time(ref_step, args.steps)
    print(f"configuration: d_model 128, 3 layers, 1 head, context {args.context_len}, batch {args.batch_size}, "
          f"{args.threads} threads, torch {th.__version__}")  # fmt: skip
    print(f"segment sampler: {sample_ms:.2f} ms per batch (median of 50)")
    print(f"V-ADT actor: {1000 * step_s:.0f} ms per gradient step = {1 / step_s:.2f} steps/s (median of {args.steps})")
    print(f"V-ADT actor, bf16=True: {1000 * bf16_s:.0f} ms per gradient step = {1 / bf16_s:.2f} steps/s "
          f"({step_s / bf16_s:.2f}x fp32)")  # fmt: skip
    print(f"reference nn.TransformerEncoder: {1000 * ref_s:.0f} ms per step; speed-up {ref_s / step_s:.2f}x (fp32)")


if __name__ == "__main__":
    main()
