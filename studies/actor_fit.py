"""
How well does a saved actor fit an episode's first steps, against its middle, with and without its loss weights?

The AWR transformers (V-ADT, G-ADT) are trained on ``min(exp(beta * A), clip)``-weighted squared errors, DT on
unweighted ones. For each saved model of a run folder this prints, teacher-forced on the dataset (the model in eval
mode, the prompts and weights that its own relabeling gives, segments that start at the episode's first step as
evaluation's do):

- the unweighted mean squared action error (actions in [-1, 1]) on the episodes' steps 0-19 and 100-119;
- the same weighted by the model's loss weights (``sum w e / sum w``), the quantity its loss minimizes;
- the weights' effective sample share (Kish) on each range.

    python studies/actor_fit.py --dataset hopper-medium-replay benchmark_results/awr/runs/vadt-notime

Each argument is an algorithm's run folder (``<out>/runs/<algo>``); its ``<dataset>/seed_*/model.zip`` are read
with the class that ``result.json`` names.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import numpy as np
import probes  # studies/probes.py: run as a script, this folder is on the path
import torch as th

#: Step ranges of an episode, each read from a segment that starts at an episode's first step (or at step 100).
RANGES = {"t=0-19": (0, 20), "t=100-119": (100, 120)}


def range_fit(model, sampler, lo: int, hi: int) -> tuple[float, float, float]:  # type: ignore[no-untyped-def]
    """Unweighted and weighted squared action error, and the weights' effective share, on steps [lo, hi)."""
    from sb3_adt.common.losses import effective_sample_share

    keep = np.flatnonzero(sampler.episode_lengths >= hi)
    if len(keep) == 0:
        return float("nan"), float("nan"), float("nan")
    rows = th.as_tensor(sampler.episode_starts[keep][:, None] + np.arange(lo, hi)[None, :])
    with th.no_grad():
        pred = model.policy.transformer(
            sampler.prompts[rows], sampler.states[rows], sampler.actions[rows], sampler.timesteps[rows]
        )
    errors = (pred - sampler.actions[rows]).pow(2).mean(-1)
    weights = sampler.weights[rows]
    weighted = float((errors * weights).sum() / weights.sum())
    return float(errors.mean()), weighted, effective_sample_share(weights.flatten())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="algorithm run folders, e.g. benchmark_results/awr/runs/vadt-notime")
    parser.add_argument("--dataset", default="hopper-medium-replay", help="a dataset of the cpu suite")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())
    th.set_num_threads(1)

    from stable_baselines3.common.logger import configure

    from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, import_object, load_offline_data

    probes.register()  # the runs of the AWR screen are the studies' probes

    data, _, _ = load_offline_data(SUITES["cpu"].datasets[args.dataset])
    print("run, seed: " + ", ".join(f"{r} mse / weighted mse / ess" for r in RANGES))
    for run in args.runs:
        for path in sorted(pathlib.Path(run, args.dataset).glob("seed_*/model.zip")):
            algorithm = json.loads((path.parent / "result.json").read_text())["algorithm"]
            model = import_object(ALGORITHMS[algorithm].path).load(path, dataset=data, device="cpu")
            model.set_logger(configure(None, [""]))
            sampler = model._make_segment_sampler()
            model.policy.set_training_mode(False)
            cells = []
            for lo, hi in RANGES.values():
                mse, weighted, ess = range_fit(model, sampler, lo, hi)
                cells.append(f"{mse:.4f} / {weighted:.4f} / {ess:.2f}")
            print(f"{algorithm}, {path.parent.name}: {', '.join(cells)}", flush=True)


if __name__ == "__main__":
    main()
