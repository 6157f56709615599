"""
d3rlpy's IQL in the ``cpu`` grid without its remainder evaluation.

The kept d3rlpy IQL runs were evaluated at steps 6666, 13332, 19998 and 20000: ``total // n_evaluations`` left a
2-step chunk, so each run has a fourth evaluation that meets other reset states than the package's runs' last one,
and the averaged-over-evaluations score counted the last policy twice. (The peer now evaluates at the same
fractions of its budget as the package's runs, three times.) The kept files were repaired once
(``studies/repair_remainder_evaluations.py``: the first three evaluations, the one at step 19998 as the final
policy), the dropped evaluation kept beside them; this gives those cells with it and without it.

    python studies/d3rlpy_iql_remainder.py --minari-root benchmark_results/minari

The datasets are made by their recipes when missing (as the suite makes them), for their reference scores.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", default="benchmark_results/cpu/runs/d3rlpy-iql", help="the kept d3rlpy IQL runs")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())
    import minari

    from sb3_adt.benchmark.suites import SUITES, ensure_dataset

    def fmt(values: list[float]) -> str:
        return f"{np.mean(values):.1f} ± {np.std(values):.1f} ({' / '.join(f'{v:.1f}' for v in values)})"

    for folder in sorted(pathlib.Path(args.runs).iterdir()):
        runs = [json.loads(p.read_text()) for p in sorted(folder.glob("seed_*/result.json"))]
        dataset = ensure_dataset(SUITES["cpu"].datasets[folder.name])

        def norm(returns: list[float], dataset: minari.MinariDataset = dataset) -> np.ndarray:
            if dataset.storage.metadata.get("ref_min_score") is None:
                return np.asarray(returns)  # raw returns, as the table prints them
            return 100.0 * np.asarray(minari.get_normalized_score(dataset, np.asarray(returns, dtype=np.float64)))

        kept = [r for r in runs if "repaired" in r]
        with_it = [r["mean_returns"] + [r["repaired"]["dropped"]["mean_return"]] for r in kept]
        before_final = [float(norm(returns)[-1]) for returns in with_it]
        before_over = [float(np.mean(norm(returns))) for returns in with_it]
        after_final = [float(norm(r["mean_returns"])[-1]) for r in kept]
        after_over = [float(np.mean(norm(r["mean_returns"]))) for r in kept]
        print(f"{folder.name} ({len(kept)} runs): final {fmt(before_final)} -> {fmt(after_final)}; "
              f"over the evaluations {fmt(before_over)} -> {fmt(after_over)}")  # fmt: skip


if __name__ == "__main__":
    main()
