"""
The AWR screen: one change at a time from V-ADT's defaults at the ``cpu`` suite's budget, against the suite's own
V-ADT, DT and IQL runs (G-ADT and HIQL on the mazes) on the same datasets and critics.

    python studies/probes.py --suite awr --out benchmark_results/awr --minari-root benchmark_results/minari \\
        --datasets hopper-medium-replay --algos vadt-notime vadt-ends
    python studies/awr_screen.py --minari-root benchmark_results/minari

Prints, per dataset, one row per algorithm and seed: the final normalized score, the score averaged over the run's
evaluations, the share of the final evaluation's episodes at 90 or above, and the loss weights' effective sample
share and clipped share (the run's diagnostics). The baseline rows (``cpu:``) are read from
``benchmark_results/cpu/runs``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import numpy as np


def normalized(dataset_id: str, returns: list[float]) -> np.ndarray:
    import minari

    dataset = minari.load_dataset(dataset_id)
    return 100.0 * np.asarray(minari.get_normalized_score(dataset, np.asarray(returns, dtype=np.float64)))


#: A final-evaluation episode at or above this normalized score counts as at the expert's level: on medium-expert
#: data a run's mean hides whether its policy is between the halves or at the expert on some resets and falls on others.
EXPERT = 90.0


def rows(folder: pathlib.Path, dataset: str, algorithms: list[str] | None, tag: str) -> list[str]:
    out = []
    for path in sorted(folder.glob(f"*/{dataset}/seed_*/result.json")):
        result = json.loads(path.read_text())
        if algorithms is not None and result["algorithm"] not in algorithms:
            continue
        if result.get("error"):
            out.append(f"| {tag}{result['algorithm']} | {result['seed']} | failed | | | | |")
            continue
        episodes = normalized(result["dataset_id"], result["final_returns"])
        final = float(np.mean(episodes))
        curve = normalized(result["dataset_id"], result["mean_returns"])
        diagnostics = result.get("diagnostics") or {}
        weights = diagnostics.get("weights") or {}
        # G-ADT's runs have no critic diagnostics on the dataset's rows: the ESS of its training weights stands in.
        ess_value = weights.get("ess", diagnostics.get("train_weights_ess"))
        ess = f"{ess_value:.3f}" if ess_value is not None else "-"
        clipped = f"{weights['clipped_frac']:.4f}" if "clipped_frac" in weights else "-"
        curve_text = " / ".join(f"{x:.1f}" for x in curve)
        out.append(
            f"| {tag}{result['algorithm']} | {result['seed']} | {final:.1f} | {float(np.mean(curve)):.1f} "
            f"({curve_text}) | {int(np.sum(episodes >= EXPERT))}/{episodes.size} | {ess} | {clipped} |"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--awr", default="benchmark_results/awr/runs", help="the screen's run folders")
    parser.add_argument("--cpu", default="benchmark_results/cpu/runs", help="the cpu suite's run folders")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suites' Minari storage")
    parser.add_argument("--datasets", nargs="+", default=None, help="default: every dataset of the screen")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())
    awr = pathlib.Path(args.awr)
    datasets = args.datasets or sorted({p.parent.parent.name for p in awr.glob("*/*/seed_*/result.json")})
    for dataset in datasets:
        print(f"\n### {dataset}\n")
        header = f"| algorithm | seed | final | over the evaluations (each) | final episodes at {EXPERT:.0f}+ |"
        print(header + " ESS | clipped |")
        print("|---|---|---|---|---|---|---|")
        for line in rows(
            pathlib.Path(args.cpu), dataset, ["vadt-start", "vadt", "dt", "iql", "gadt-start", "gadt", "hiql"], "cpu: "
        ):
            print(line)
        for line in rows(awr, dataset, None, ""):
            print(line)


if __name__ == "__main__":
    main()
