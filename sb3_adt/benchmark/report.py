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

from sb3_adt.plots import algorithm_order as _algorithm_order

#: The table's column of the paper's scores: other data and budget, and on PointMaze the paper's AntMaze of the same
#: maze size (the paper has no PointMaze).
PAPER_COLUMN = "paper, D4RL (not comparable; AntMaze's for PointMaze)"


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


def write_report(
    results: list[Any],
    out: Path,
    suite: str,
    suite_spec: Any = None,
    wall_time: float | None = None,
    missing: list[tuple[str, str, int]] | None = None,
) -> None:
    """
    Fill the normalized scores, then write ``results.json``, ``results.csv``, ``curves.csv``, ``table.md``,
    ``diagnostics.md`` and ``learning_curves.png`` under ``out`` (the PNG only with matplotlib, the ``plots``
    extra).

    :param results: the runs' :class:`~sb3_adt.benchmark.training.RunResult`
    :param out: output folder
    :param suite: suite name, for the titles
    :param suite_spec: the :class:`~sb3_adt.benchmark.suites.Suite` (for the paper's numbers), or None
    :param wall_time: wall time of this invocation of the runner, for the table's footer
    :param missing: the (algorithm, dataset, seed) of the grid without a result yet
    """
    out = Path(out)
    for result in results:
        if result.error:
            continue
        curve = normalized_scores(result.dataset_id, np.asarray(result.mean_returns))
        if curve is not None:
            result.normalized = [float(x) for x in curve]
            final = normalized_scores(result.dataset_id, np.asarray(result.final_returns))
            result.final_normalized = None if final is None else float(np.mean(final))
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
    paper = {name: spec.paper for name, spec in suite_spec.datasets.items()} if suite_spec is not None else {}
    (out / "table.md").write_text(markdown_table(results, suite, wall_time, missing=missing, paper=paper))
    (out / "table_evaluations.md").write_text(markdown_table(results, suite, missing=missing, over_evaluations=True))
    (out / "diagnostics.md").write_text(diagnostics_table(results))
    # Without matplotlib the tables above are the report; the runner said so before its first run.
    if plotting_available():
        plot_curves(results, out / "learning_curves.png", suite)
        plot_cpu_time(results, out, suite)


def markdown_table(
    results: list[Any],
    suite: str,
    wall_time: float | None = None,
    missing: list[tuple[str, str, int]] | None = None,
    paper: dict[str, dict[str, float]] | None = None,
    over_evaluations: bool = False,
) -> str:
    """
    Datasets as rows, algorithms as columns: final normalized score, mean ± std over seeds (raw return if none),
    with the runs still missing counted in their cell, and the paper's scores on the D4RL dataset of the same
    name in a last column, for orientation.

    :param over_evaluations: score each run by the mean over all of its evaluations instead of its final policy.
        At small budgets a final policy can jump between behaviours from one evaluation to the next (a hopper
        that falls early or hops on), so this is the steadier figure; the final one stays the headline.
    """
    missing = missing or []
    paper = {k: v for k, v in (paper or {}).items() if v}
    lacking: dict[tuple[str, str], int] = defaultdict(int)
    for algorithm, dataset, _ in missing:
        lacking[(dataset, algorithm)] += 1
    algorithms = sorted({r.algorithm for r in results} | {a for a, _, _ in missing}, key=_algorithm_order)
    datasets = sorted({r.dataset for r in results} | {d for _, d, _ in missing})
    cells: dict[tuple[str, str], list[float]] = defaultdict(list)
    raw: dict[tuple[str, str], bool] = {}
    failed: dict[tuple[str, str], int] = defaultdict(int)
    for r in results:
        key = (r.dataset, r.algorithm)
        if r.error:
            failed[key] += 1
        elif over_evaluations and r.normalized:
            cells[key].append(float(np.mean(r.normalized)))
        elif over_evaluations and r.mean_returns:
            cells[key].append(float(np.mean(r.mean_returns)))
            raw[key] = True
        elif r.final_normalized is not None:
            cells[key].append(r.final_normalized)
        elif not math.isnan(r.final_return):
            cells[key].append(r.final_return)
            raw[key] = True
    seeds = sorted({r.seed for r in results})
    lines = [
        f"Suite `{suite}`: normalized score (100 = the dataset's reference max, 0 = its reference min) of "
        + ("each run's evaluations, averaged over the run" if over_evaluations else "the final policy")
        + f", mean ± std over {len(seeds)} seed(s); `*` marks raw returns (no reference scores).",
        "",
        "| dataset | " + " | ".join(algorithms) + (f" | {PAPER_COLUMN} |" if paper else " |"),
        "|---|" + "---|" * (len(algorithms) + bool(paper)),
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
            if lacking.get(key):
                text += f" ({lacking[key]} missing)"
            row.append(text)
        if paper:
            row.append(" · ".join(f"{a} {v:.1f}" for a, v in paper.get(dataset, {}).items()) or "-")
        lines.append(f"| {dataset} | " + " | ".join(row) + " |")
    if over_evaluations:
        return "\n".join(lines) + "\n"
    if missing:
        lines += ["", f"{len(missing)} run(s) of the grid have no result yet; the same command continues them."]
    if results:
        hours = sum(r.wall_time_s for r in results) / 3600
        footer = f"{len(results)} run(s) with a result, {hours:.1f} h of run time in all"
        lines += ["", footer + ("." if wall_time is None else f"; this invocation took {wall_time:.0f} s.")]
    return "\n".join(lines) + "\n"


def diagnostics_table(results: list[Any]) -> str:
    """
    Per (dataset, algorithm) with an IQL critic, means over seeds: V against the Monte Carlo returns (correlation,
    mean gap), the advantage's spread scaled by beta, the AWR weights' effective sample share and clipped share,
    the value prompt's spread, and the actor's weighted squared error on its own training segments
    (:func:`~sb3_adt.benchmark.diagnostics.actor_fit`).
    """
    rows: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        if not r.error and r.diagnostics.get("weights"):
            rows[(r.dataset, r.algorithm)].append(r.diagnostics)
    lines = [
        "| dataset | algorithm | corr(V, MC) | mean V - MC | std(beta A) | weights' ESS | clipped "
        "| prompt mean ± std | actor's weighted MSE |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def mean(items: list[dict[str, Any]], *path: str) -> float:
        values: list[float] = []
        for item in items:
            for key in path:
                item = item.get(key, {}) if isinstance(item, dict) else {}
            if isinstance(item, (int, float)):
                values.append(float(item))
        return float(np.mean(values)) if values else float("nan")

    def cell(items: list[dict[str, Any]], digits: int, *path: str) -> str:
        # "-", not "nan", where no run has the number: e.g. no row for V against the Monte Carlo returns when
        # every episode ends by truncation within the diagnostics' horizon (the stitch task).
        value = mean(items, *path)
        return "-" if np.isnan(value) else f"{value:.{digits}f}"

    for (dataset, algorithm), items in sorted(rows.items(), key=lambda kv: (kv[0][0], _algorithm_order(kv[0][1]))):
        prompt = "-"
        if any("prompt" in d for d in items):
            prompt = f"{mean(items, 'prompt', 'mean'):.3f} ± {mean(items, 'prompt', 'std'):.3f}"
        numbers = [
            cell(items, 2, "v_vs_mc", "corr"), cell(items, 2, "v_vs_mc", "v_minus_mc_mean"),
            cell(items, 2, "beta_advantage_std"), cell(items, 3, "weights", "ess"),
            cell(items, 4, "weights", "clipped_frac"), prompt, cell(items, 3, "actor_fit", "weighted_mse"),
        ]  # fmt: skip
        lines.append(f"| {dataset} | {algorithm} | " + " | ".join(numbers) + " |")
    return "\n".join(lines) + "\n"


#: What the benchmark says when matplotlib is missing, before its first run.
PLOTS_MISSING = (
    "[benchmark] matplotlib is not installed: the tables and results are written without learning_curves.png "
    "(pip install 'sb3_adt[plots]' draws it)"
)


def plotting_available() -> bool:
    """Whether matplotlib imports, so that the report can draw ``learning_curves.png`` (the ``plots`` extra)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def plot_curves(results: list[Any], path: Path, suite: str) -> None:
    """One panel per dataset, one curve per algorithm: :func:`sb3_adt.plots.plot_learning_curves`."""
    import matplotlib.pyplot as plt

    from sb3_adt.plots import plot_learning_curves

    plt.close(plot_learning_curves(results, path, title=f"sb3_adt benchmark: suite {suite}"))


def plot_cpu_time(results: list[Any], out: Path, suite: str) -> None:
    """For the runs under a CPU budget: ``cpu_curves_<dataset>.png``, score against CPU-minutes, one per dataset."""
    import matplotlib.pyplot as plt

    from sb3_adt.plots import plot_cpu_curves

    timed = [r for r in results if getattr(r, "cpu_budget_s", None) and not r.error]
    for dataset in sorted({r.dataset for r in timed}):
        plt.close(plot_cpu_curves(timed, dataset, out / f"cpu_curves_{dataset}.png",
                                  title=f"{dataset} (suite {suite})"))  # fmt: skip


def write_results_page(out: Path, page: Path, suite: str, command: str) -> None:
    """
    A results page (markdown) from a grid's report under ``out``: the command, the date, the machine and the
    package versions, the table of scores, the critic diagnostics and the learning curves (copied beside the page
    as a small PNG).

    :param out: the grid's output folder (with ``table.md``, ``diagnostics.md``, ``learning_curves.png``)
    :param page: the markdown file to write
    :param suite: suite name
    :param command: the command that produced (and continues) the grid

    Two parts of an existing page are written by hand and kept: the findings between ``<!-- findings -->`` and
    ``<!-- /findings -->`` (placed right after the title, so that the page opens with what the results say), and
    everything after the line ``<!-- notes -->`` (the analysis).
    """
    import datetime
    import os
    import platform
    import shutil
    from importlib.metadata import PackageNotFoundError, version

    out, page = Path(out), Path(page)
    # A page this function did not write (RESULTS.md, which studies/results_page.py makes) is never overwritten.
    if page.exists() and not page.read_text().startswith(f"# Results: the `{suite}` suite"):
        raise ValueError(
            f"{page} exists and is not a results page of the '{suite}' suite written by --results-md; nothing was "
            "written. Pass another path (the report's own page is rebuilt from the runs on disk at any time)."
        )
    figure = page.parent / "docs" / "results" / f"{suite}_learning_curves.png"
    drawn = plotting_available() and (out / "learning_curves.png").is_file()
    if drawn:
        figure.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / "learning_curves.png", figure)
    versions = []
    for package in ("sb3_adt", "torch", "stable_baselines3", "gymnasium", "gymnasium_robotics", "mujoco", "minari",
                    "d3rlpy"):  # fmt: skip
        try:
            versions.append(f"{package} {version(package)}")
        except PackageNotFoundError:
            versions.append(f"{package} (not installed)")
    cpu = platform.processor() or platform.machine()
    # Only above the notes, so that a marker quoted in the notes is not copied up.
    above_notes = page.read_text().partition(NOTES_MARKER)[0] if page.exists() else ""
    kept = above_notes.partition(FINDINGS_START)[2]
    findings = [FINDINGS_START + kept.partition(FINDINGS_END)[0] + FINDINGS_END, ""] if FINDINGS_END in kept else []
    text = [
        f"# Results: the `{suite}` suite",
        "",
        *findings,
        "## How the grid was run",
        "",
        f"- Command: `{command}` (rerun it to continue the grid: finished runs are skipped)",
        f"- Date: {datetime.date.today().isoformat()}",
        f"- Machine: {platform.system()} {platform.release()}, {cpu}, {os.cpu_count()} CPUs, one torch thread per run",
        f"- Versions: {', '.join(versions)}",
        "",
        "## Scores",
        "",
        (out / "table.md").read_text(),
        "The same runs, each scored by the mean over all of its evaluations (every `eval_freq` actor steps and "
        "the last): steadier than one final evaluation when a policy still jumps between behaviours.",
        "",
        (out / "table_evaluations.md").read_text(),
        "## Critic diagnostics",
        "",
        "Means over seeds, on the dataset's own rows: see `sb3_adt.benchmark.diagnostics` for what each column is. "
        "`-`: no row to measure it on (V against the Monte Carlo returns needs episodes that terminate or run "
        "on for 3 / (1 - gamma) steps before a truncation).",
        "",
        (out / "diagnostics.md").read_text(),
        "## Learning curves",
        "",
        f"![learning curves]({figure.relative_to(page.parent).as_posix()})"
        if drawn
        else "Not drawn: matplotlib was not installed (pip install 'sb3_adt[plots]' draws them).",
        "",
    ]
    notes = NOTES_MARKER + "\n"
    if page.exists() and NOTES_MARKER in page.read_text():
        notes = NOTES_MARKER + page.read_text().split(NOTES_MARKER, 1)[1]
    page.write_text("\n".join(text) + "\n" + notes)


#: The line of a results page after which the text written by hand survives a regeneration.
NOTES_MARKER = "<!-- notes -->"
#: The lines between which a results page's findings, written by hand, survive a regeneration.
FINDINGS_START, FINDINGS_END = "<!-- findings -->", "<!-- /findings -->"
