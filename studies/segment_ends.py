"""
Does the way segments are drawn starve an episode's first steps? A probe on the ``cpu`` suite's datasets.

sb3_adt's ``SegmentSampler`` draws an episode in proportion to its length and a segment's *start* uniformly in it,
padding after the episode's end. So step j < K of an episode lies in only j + 1 of the K segments that cover a
middle step: step 0 gets a K-th of a middle step's loss, and the timestep embeddings of the first K steps get
little gradient. d3rlpy's DecisionTransformer draws a segment's *end* uniformly over the transitions instead, so
every step but the episode's last K - 1 lies in K segments. This trains the suite's DT (or V-ADT, on the suite's
cached critic) with ends drawn uniformly, everything else as in the suite, and writes its result beside the
suite's: the algorithms' ``segment_anchor="end"`` (``dt-ends`` of ``studies/probes.py``). A segment cut by the
episode's start is taken from step 0 and padded after its end (masked, no loss), which the causal mask makes
equivalent to d3rlpy's left padding.

    python studies/segment_ends.py --dataset walker2d-medium-expert --seeds 0 2 --out benchmark_results/probes

``--sampling starts --io-init torch`` keeps the suite's sampler and gives the input embeddings and the action head
PyTorch's default initialization instead (d3rlpy's DT initializes only its inner layers at N(0, 0.02)).
``--loss d3rlpy`` takes d3rlpy's DT loss: the squared error summed over the action's dimensions (not averaged)
and divided by every step of the batch, padding included (not by the real steps). Under Adam a constant factor
changes nothing by itself, but the gradient is clipped to a norm of 0.25 before Adam sees it, so a loss
``action_dim`` times larger is clipped more often. Every run writes the transformer's gradient norms before
clipping (``grad_norms.json``: quantiles and the share of steps clipped).

Each finished (algorithm, seed) is written at once to
``<out>/runs/<algo>[-ends][-ioinit][-d3loss]/<dataset>/seed_<s>/`` and skipped by a rerun. Set
``SB3_ADT_BEHAVIOR_DIR`` as for the suite.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch as th


def d3rlpy_regression(pred: th.Tensor, target: th.Tensor, weights: th.Tensor, masks: th.Tensor) -> th.Tensor:
    """d3rlpy's DT loss with sb3_adt's weights: summed over action dims, averaged over all B x K steps."""
    per_step = (pred - target).pow(2).sum(-1)
    return (per_step * weights * masks).sum() / masks.numel()


def record_grad_norms(norms: list[float]) -> None:
    """Wrap ``clip_grad_norm_`` so that each call's total norm (before clipping) is appended to ``norms``."""
    original = th.nn.utils.clip_grad_norm_

    def clip_and_record(*args, **kwargs):  # type: ignore[no-untyped-def]
        total = original(*args, **kwargs)
        norms.append(float(total))
        return total

    th.nn.utils.clip_grad_norm_ = clip_and_record  # type: ignore[assignment]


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
    parser.add_argument(
        "--loss", choices=["sb3_adt", "d3rlpy"], default="sb3_adt",
        help="d3rlpy: summed over action dims and divided by all B x K steps, padding included",
    )  # fmt: skip
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_root).resolve())

    from sb3_adt.benchmark.runner import run_dir, write_result
    from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, load_offline_data
    from sb3_adt.benchmark.training import train_and_evaluate

    label = "" if args.sampling == "starts" else "-ends"
    for algo in args.algos:
        spec = ALGORITHMS[algo]
        ALGORITHMS.setdefault(f"{algo}-ends", replace(spec, kwargs={**spec.kwargs, "segment_anchor": "end"}))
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
    if args.loss == "d3rlpy":
        label += "-d3loss"
        import sb3_adt.common.offline_algorithm as offline_algorithm

        offline_algorithm.weighted_regression = d3rlpy_regression  # type: ignore[assignment]
    norms: list[float] = []
    record_grad_norms(norms)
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
            norms.clear()
            result = train_and_evaluate(
                f"{algo}-ends" if args.sampling == "ends" else algo,
                args.dataset,
                seed,
                suite,
                data,
                eval_spec,
                refs,
                str(directory),
                critic_dir=critic_dir,
            )
            result.algorithm = f"{algo}{label}"
            write_result(result, directory)
            if norms:
                quantiles = np.quantile(norms, [0.1, 0.5, 0.9]).round(4).tolist()
                clipped = float(np.mean(np.asarray(norms) > 0.25))
                stats = {"steps": len(norms), "quantiles_10_50_90": quantiles, "share_clipped_at_0.25": clipped}
                (directory / "grad_norms.json").write_text(json.dumps(stats, indent=1))
                print(f"{algo}{label} seed {seed}: gradient norms {stats}", flush=True)
            summary = {k: getattr(result, k) for k in ("mean_returns", "final_normalized", "wall_time_s", "error")}
            print(f"{algo}{label} seed {seed}: {json.dumps(summary, default=str)}", flush=True)


if __name__ == "__main__":
    main()
