"""
Does the way segments are drawn starve an episode's first steps? A probe on the ``cpu`` suite's datasets.

sb3_adt's ``SegmentSampler`` draws an episode in proportion to its length and a segment's *start* uniformly in it,
padding after the episode's end. So step j < K of an episode lies in only j + 1 of the K segments that cover a
middle step: step 0 gets a K-th of a middle step's loss, and the timestep embeddings of the first K steps get
little gradient. d3rlpy's DecisionTransformer draws a segment's *end* uniformly over the transitions instead, so
every step but the episode's last K - 1 lies in K segments. This trains the suite's DT (or V-ADT, on the suite's
cached critic) with ends drawn uniformly, everything else as in the suite, and writes its result beside the
suite's. With no key-padding mask in the transformer, a segment cut by the episode's start is taken from step 0
and padded after its end (masked, no loss), which the causal mask makes equivalent to left padding.

    python benchmarks/segment_ends.py --dataset walker2d-medium-expert --seeds 0 2 --out benchmark_results/probes

``--sampling starts --io-init torch`` keeps the suite's sampler and gives the input embeddings and the action head
PyTorch's default initialization instead (d3rlpy's DT initializes only its inner layers at N(0, 0.02)).

Each finished (algorithm, seed) is written at once to ``<out>/runs/<algo>[-ends][-ioinit]/<dataset>/seed_<s>/``
and skipped by a rerun. Set ``SB3_ADT_BEHAVIOR_DIR`` as for the suite.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch as th


def sample_ends(self, batch_size: int):  # type: ignore[no-untyped-def]
    """``SegmentSampler.sample`` with the segment's last step drawn uniformly over the transitions."""
    from sb3_adt.common.samplers import SegmentBatch

    episodes = self._episode_cdf.searchsorted(self.rng.random(batch_size), side="right")
    lengths = self.episode_lengths[episodes]
    ends = (self.rng.random(batch_size) * lengths).astype(np.int64)
    starts = np.maximum(ends - self.context_len + 1, 0)
    positions = starts[:, None] + self._offsets[None, :]
    valid = positions <= ends[:, None]
    rows = self.episode_starts[episodes][:, None] + np.minimum(positions, ends[:, None])
    idx = th.as_tensor(rows, device=self.device)
    masks = th.as_tensor(valid, dtype=th.float32, device=self.device)
    return SegmentBatch(
        states=self.states[idx] * masks[..., None],
        actions=self.actions[idx] * masks[..., None],
        prompts=self.prompts[idx] * masks[..., None],
        weights=self.weights[idx] * masks,
        timesteps=self.timesteps[idx] * masks.long(),
        masks=masks,
        indices=rows,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="walker2d-medium-expert", help="a dataset of the cpu suite")
    parser.add_argument("--algos", nargs="+", default=["dt"], choices=["dt", "vadt"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--out", default="benchmark_results/probes", help="where the probe's runs go")
    parser.add_argument("--suite-out", default="benchmark_results/cpu", help="the suite's output (critic cache)")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    parser.add_argument("--sampling", choices=["ends", "starts"], default="ends", help="starts: the suite's sampler")
    parser.add_argument(
        "--io-init", choices=["sb3_adt", "torch"], default="sb3_adt",
        help="torch: the input embeddings and the action head keep PyTorch's default init (as d3rlpy's DT does)",
    )  # fmt: skip
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_root).resolve())

    from sb3_adt.benchmark.runner import run_dir, write_result
    from sb3_adt.benchmark.suites import SUITES, load_offline_data
    from sb3_adt.benchmark.training import train_and_evaluate
    from sb3_adt.common.samplers import SegmentSampler

    label = "" if args.sampling == "starts" else "-ends"
    if args.sampling == "ends":
        SegmentSampler.sample = sample_ends  # type: ignore[method-assign]
    if args.io_init == "torch":
        label += "-ioinit"
        from sb3_adt.common.transformer import CausalTransformer

        original_init = CausalTransformer.__init__

        def init_io_default(self, *a, **k):  # type: ignore[no-untyped-def]
            original_init(self, *a, **k)
            for name in ("embed_prompt", "embed_state", "embed_action", "action_head"):
                if hasattr(self, name):
                    getattr(self, name).reset_parameters()

        CausalTransformer.__init__ = init_io_default  # type: ignore[method-assign]
    suite = SUITES["cpu"]
    data, eval_spec, refs = load_offline_data(suite.datasets[args.dataset])
    critic_dir = str((Path(args.suite_out) / "critics").resolve())
    for algo in args.algos:
        for seed in args.seeds:
            directory = run_dir(Path(args.out), f"{algo}{label}", args.dataset, seed)
            if (directory / "result.json").exists():
                print(f"{algo}{label} seed {seed}: done already ({directory})")
                continue
            directory.mkdir(parents=True, exist_ok=True)
            result = train_and_evaluate(
                algo, args.dataset, seed, suite, data, eval_spec, refs, str(directory), critic_dir=critic_dir
            )
            result.algorithm = f"{algo}{label}"
            write_result(result, directory)
            summary = {k: getattr(result, k) for k in ("mean_returns", "final_normalized", "wall_time_s", "error")}
            print(f"{algo}{label} seed {seed}: {json.dumps(summary, default=str)}", flush=True)


if __name__ == "__main__":
    main()
