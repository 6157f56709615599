"""The benchmark's outputs: results (JSON, CSV), the table of normalized scores (markdown) and learning curves."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np


def normalized_scores(dataset_id: str, returns: np.ndarray) -> np.ndarray | None:
    """``100 * minari.get_normalized_score``, or None when the dataset carries no reference scores."""
    import minari

    try:
        dataset = minari.load_dataset(dataset_id)
        return 100.0 * np.asarray(minari.get_normalized_score(dataset, np.asarray(returns, dtype=np.float64)))
    except (ValueError, FileNotFoundError, KeyError):
        return None


def _fmt(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{np.mean(values):.1f} ± {np.std(values):.1f}"


def _score(result: Any) -> float | None:
    return result.final_normalized if result.final_normalized is not None else None


def write_report(results: list[Any], out: Path, suite: str, dataset_ids: dict[str, str], wall_time: float) -> None:
    """
    Fill the normalized scores, then write ``results.json``, ``results.csv``, ``curves.csv``, ``table.md`` and
    ``learning_curves.png`` under ``out``.

    :param results: the runs' :class:`~sb3_adt.benchmark.runner.RunResult`
    :param out: output folder
    :param suite: suite name, for the titles
    :param dataset_ids: dataset name -> Minari id (for the reference scores)
    :param wall_time: wall time of the grid, for the table's footer
    """
    out = Path(out)
    for result in results:
        if result.error:
            continue
        curve = normalized_scores(result.dataset_id, np.asarray(result.mean_returns))
        if curve is not None:
            result.normalized = [float(x) for x in curve]
            result.final_normalized = float(np.mean(normalized_scores(result.dataset_id, result.final_returns)))
    results = sorted(results, key=lambda r: (r.dataset, r.algorithm, r.seed))
    (out / "results.json").write_text(json.dumps([asdict(r) for r in results], indent=1))
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["algorithm", "dataset", "dataset_id", "seed", "final_return", "final_normalized",
                         "wall_time_s", "error"])  # fmt: skip
        for r in results:
            writer.writerow([r.algorithm, r.dataset, r.dataset_id, r.seed, r.final_return, r.final_normalized,
                             round(r.wall_time_s, 1), (r.error or "").splitlines()[-1] if r.error else ""])  # fmt: skip
    with open(out / "curves.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["algorithm", "dataset", "seed", "step", "mean_return", "normalized"])
        for r in results:
            for i, step in enumerate(r.steps):
                norm = r.normalized[i] if i < len(r.normalized) else None
                writer.writerow([r.algorithm, r.dataset, r.seed, step, r.mean_returns[i], norm])
    (out / "table.md").write_text(markdown_table(results, suite, wall_time))
    plot_curves(results, out / "learning_curves.png", suite)


def markdown_table(results: list[Any], suite: str, wall_time: float | None = None) -> str:
    """Datasets as rows, algorithms as columns: final normalized score, mean ± std over seeds (raw return if none)."""
    algorithms = sorted({r.algorithm for r in results}, key=_algorithm_order)
    datasets = sorted({r.dataset for r in results})
    cells: dict[tuple[str, str], list[float]] = defaultdict(list)
    raw: dict[tuple[str, str], bool] = {}
    failed: dict[tuple[str, str], int] = defaultdict(int)
    for r in results:
        key = (r.dataset, r.algorithm)
        if r.error:
            failed[key] += 1
        elif r.final_normalized is not None:
            cells[key].append(r.final_normalized)
        elif not math.isnan(r.final_return):
            cells[key].append(r.final_return)
            raw[key] = True
    seeds = sorted({r.seed for r in results})
    lines = [
        f"Suite `{suite}`: normalized score (100 = the dataset's reference max, 0 = its reference min) of the final "
        f"policy, mean ± std over {len(seeds)} seed(s); `*` marks raw returns (no reference scores).",
        "",
        "| dataset | " + " | ".join(algorithms) + " |",
        "|---|" + "---|" * len(algorithms),
    ]
    for dataset in datasets:
        row = []
        for algorithm in algorithms:
            key = (dataset, algorithm)
            text = _fmt(cells.get(key, []))
            if raw.get(key):
                text += " *"
            if failed.get(key):
                text += f" ({failed[key]} failed)"
            row.append(text)
        lines.append(f"| {dataset} | " + " | ".join(row) + " |")
    if wall_time is not None:
        lines += ["", f"{len(results)} runs in {wall_time:.0f} s."]
    return "\n".join(lines) + "\n"


_ORDER = ["vadt", "gadt", "dt", "iql", "hiql", "vadt-noprompt", "vadt-regression", "vadt-3tokens"]


def _algorithm_order(name: str) -> tuple[int, str]:
    return (_ORDER.index(name) if name in _ORDER else len(_ORDER), name)


def plot_curves(results: list[Any], path: Path, suite: str) -> None:
    """One panel per dataset, one curve per algorithm: mean over seeds, shaded ± std, against gradient steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = sorted({r.dataset for r in results})
    n = max(1, len(datasets))
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
    for ax, dataset in zip(axes.flat, datasets, strict=False):
        runs = [r for r in results if r.dataset == dataset and not r.error and r.steps]
        use_norm = all(r.normalized for r in runs)
        for algorithm in sorted({r.algorithm for r in runs}, key=_algorithm_order):
            curves = [(r.steps, r.normalized if use_norm else r.mean_returns) for r in runs if r.algorithm == algorithm]
            length = min(len(c[0]) for c in curves)
            steps = np.asarray(curves[0][0][:length])
            values = np.asarray([c[1][:length] for c in curves], dtype=np.float64)
            mean, std = values.mean(0), values.std(0)
            (line,) = ax.plot(steps, mean, marker="o", markersize=3, label=algorithm)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_title(dataset)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalized score" if use_norm else "return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(datasets) :]:
        ax.axis("off")
    fig.suptitle(f"sb3_adt benchmark: suite {suite}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
