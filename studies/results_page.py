"""
The generated part of RESULTS.md: the recommendation, the headline table at today's defaults, the reference scores,
the findings that quote a number, and the bar chart, all computed from the kept runs under ``benchmark_results/``.

    python studies/results_page.py           # rewrite the block between the markers of RESULTS.md, and the chart
    python studies/results_page.py --check   # exit 1 when RESULTS.md's block is not what the kept runs give

``tests/test_results_page.py`` runs the check, so that no number on the page can go stale. The normalization uses
``benchmark_results/references.json`` (each dataset's reference min and max, read from the datasets the recipes
made), so that the page recomputes without the datasets.
"""

from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "RESULTS.md"
CHART = ROOT / "docs" / "results" / "headline.png"
#: The per-row pictures of the cpu-time section, beside the headline's.
CPU_CURVES = "cpu_time_{dataset}.png"
REFERENCES = ROOT / "benchmark_results" / "references.json"
START, END = "<!-- generated: python studies/results_page.py -->", "<!-- /generated -->"

#: The training code: a run whose commit holds other trees here than HEAD ran other code than today's.
TRAINING_CODE = (
    "sb3_adt/common", "sb3_adt/critics", "sb3_adt/vadt", "sb3_adt/gadt", "sb3_adt/dt", "sb3_adt/iql", "sb3_adt/hiql",
    "sb3_adt/datasets", "sb3_adt/benchmark/training.py", "sb3_adt/benchmark/peers.py",
)  # fmt: skip


@dataclass(frozen=True)
class Column:
    """A column of the headline table: an algorithm at today's defaults, and where its kept runs are."""

    name: str
    folder: str  # benchmark_results/<folder>/runs/<algorithm>
    algorithm: str
    note: str = ""


#: Rows: the cpu suite's datasets. G-ADT and HIQL stand on the same critics (the awr-goal suite's HIQL, trained
#: with G-ADT's); the cpu suite's own `hiql` runs stand on older critics and are left out.
ROWS = {
    "hopper-medium-replay": "MuJoCo, medium-replay", "walker2d-medium-replay": "MuJoCo, medium-replay",
    "halfcheetah-medium-replay": "MuJoCo, medium-replay", "hopper-medium-expert": "MuJoCo, medium-expert",
    "walker2d-medium-expert": "MuJoCo, medium-expert", "stitch": "stitching", "pointmaze-medium": "goal-reaching",
    "pointmaze-large": "goal-reaching",
}  # fmt: skip
COLUMNS = (
    Column("V-ADT", "cpu", "vadt"),
    Column("DT", "cpu", "dt"),
    Column("IQL", "cpu", "iql"),
    Column("G-ADT", "cpu", "gadt"),
    Column("HIQL", "awr", "hiql"),
    Column("d3rlpy IQL", "cpu", "d3rlpy-iql", "its critic and actor trained together for the critic's 20k steps"),
    Column("d3rlpy DT", "cpu", "d3rlpy-dt"),
)
PEERS = ("d3rlpy IQL", "d3rlpy DT")
#: Where each reference score comes from (the recipes of sb3_adt.datasets).
REFERENCE_SOURCES = {
    "bench/hopper": "random policy / SB3 SAC expert (`hopper-expert-sac.zip`) on Hopper-v5",
    "bench/walker2d": "random policy / SB3 SAC expert (rl-zoo3's Walker2d agent) on Walker2d-v5",
    "bench/halfcheetah": "random policy / SB3 SAC expert (rl-zoo3's HalfCheetah agent) on HalfCheetah-v5",
    "bench/stitch": "random policy / the stitched path a -> b -> e (return 13) on sb3_adt/Stitch-v0",
    "bench/pointmaze": "random policy / the planning expert that made the data, on PointMaze-v3",
}


@functools.cache
def kept(folder: str) -> tuple[Any, ...]:
    """Every kept result of a grid (read once)."""
    from sb3_adt.benchmark.runner import load_results

    return tuple(load_results(ROOT / "benchmark_results" / folder))


def load(folder: str, algorithm: str, dataset: str) -> list[Any]:
    return [r for r in kept(folder) if r.algorithm == algorithm and r.dataset == dataset and r.error is None]


def normalize(returns: Any, reference: dict[str, float]) -> np.ndarray:
    return 100.0 * (np.asarray(returns, dtype=np.float64) - reference["min"]) / (reference["max"] - reference["min"])


def _tree(commit: str, path: str) -> str | None:
    done = subprocess.run(["git", "-C", str(ROOT), "rev-parse", f"{commit}:{path}"], capture_output=True, text=True)
    return done.stdout.strip() if done.returncode == 0 else None


def code_mark(runs: list[Any]) -> str:
    """'' when every run names a commit whose training code is today's; '†' otherwise (other or unrecorded)."""
    for run in runs:
        commit = (run.provenance or {}).get("commit")
        if not commit or not (run.provenance or {}).get("clean", False):
            return "†"
        if any(_tree(commit, path) != _tree("HEAD", path) for path in TRAINING_CODE):
            return "†"
    return ""


def run_minutes(run: Any, folder: str) -> float:
    """Wall minutes on one thread, the critic's pretraining included where the run loaded it from the cache."""
    seconds = float(run.wall_time_s)
    if run.critic_cached:
        # The run that trained the shared critic (IQL's for V-ADT and IQL, HIQL's for G-ADT and HIQL), in any grid.
        goal = run.algorithm.split("-")[0] in ("gadt", "hiql")
        trained = sorted(float(r.critic_time_s) for r in critic_trainers(run.dataset, run.seed, goal))
        seconds += trained[len(trained) // 2] if trained else 0.0
    return seconds / 60.0


def critic_trainers(dataset: str, seed: int, goal: bool) -> list[Any]:
    runs = [r for folder in ("cpu", "awr") for r in kept(folder)]
    return [r for r in runs if r.dataset == dataset and r.seed == seed and not r.critic_cached and r.error is None
            and r.critic_time_s > 0 and (r.algorithm.split("-")[0] in ("gadt", "hiql")) == goal
            and r.algorithm.split("-")[0] != "dt" and not r.algorithm.startswith("d3rlpy")]  # fmt: skip


def cell(column: Column, dataset: str, references: dict[str, Any]) -> dict[str, Any] | None:
    runs = load(column.folder, column.algorithm, dataset)
    if not runs:
        return None
    reference = references[runs[0].dataset_id]
    over = [float(np.mean(normalize(r.mean_returns, reference))) for r in runs]
    final = [float(np.mean(normalize(r.final_returns, reference))) for r in runs]
    minutes = [run_minutes(r, column.folder) for r in runs]
    return {"over": over, "final": final, "minutes": float(np.mean(minutes)), "seeds": len(runs),
            "mark": code_mark(runs)}  # fmt: skip


def _fmt(values: list[float]) -> str:
    return f"{np.mean(values):.1f} ± {np.std(values):.1f}"


def headline(references: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {dataset: {c.name: cell(c, dataset, references) for c in COLUMNS} for dataset in ROWS}


def best(table: dict[str, dict[str, Any]], rows: list[str], names: list[str]) -> tuple[str, float]:
    """The column with the highest mean (over the evaluations) over ``rows``, among ``names``, and that mean."""
    means = {}
    for name in names:
        cells = [table[row][name] for row in rows]
        if all(c is not None for c in cells):
            means[name] = float(np.mean([np.mean(c["over"]) for c in cells]))
    winner = max(means, key=means.__getitem__)
    return winner, means[winner]


def generate() -> tuple[str, dict[str, dict[str, Any]]]:
    references = json.loads(REFERENCES.read_text())
    table = headline(references)
    names = [c.name for c in COLUMNS]
    own = [n for n in names if n not in PEERS]
    lines = [START, "", "## Which algorithm for your data", ""]
    lines += [
        "At the `cpu` suite's budget (a CPU's afternoon: 20k critic steps, 3k actor steps at batch 64, the paper's "
        "architecture, 3 seeds), scored by the mean of each run's evaluations (steadier than its last one) and "
        "averaged over the rows of each kind; minutes are wall minutes of one run on one thread, its critic "
        "included, two runs at a time on a 2-core AMD EPYC (Zen 5).",
        "",
        "| your data looks like | best here | its score | minutes per run | best of sb3_adt | its score | "
        "minutes per run |",
        "|---|---|---|---|---|---|---|",
    ]
    for kind in dict.fromkeys(ROWS.values()):
        rows = [row for row, k in ROWS.items() if k == kind]
        winner, score = best(table, rows, names)
        mine, my_score = best(table, rows, own)
        minutes = {name: np.mean([table[row][name]["minutes"] for row in rows]) for name in (winner, mine)}
        lines.append(f"| {kind} ({', '.join(rows)}) | {winner} | {score:.1f} | {minutes[winner]:.0f} | {mine} | "
                     f"{my_score:.1f} | {minutes[mine]:.0f} |")  # fmt: skip
    lines += ["", "## Headline: today's defaults", ""]
    lines += [
        "Normalized score (100 = the dataset's reference max, 0 = its reference min; see below), mean of each run's "
        "evaluations (every 1,000 actor steps), mean ± std over seeds; then the last evaluation alone, and the "
        "minutes per run. G-ADT and HIQL stand on the same critics. `†`: the cell's runs do not record a commit "
        "whose training code is today's (every run made before provenance recorded commits; see \"Which code made "
        'a run").',
        "",
        "| dataset | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for dataset in ROWS:
        cells = [table[dataset][n] for n in names]
        lines.append(f"| {dataset} | " + " | ".join("-" if c is None else _fmt(c["over"]) + c["mark"]
                                                    for c in cells) + " |")  # fmt: skip
    lines += ["", "The last evaluation of each run alone (it swings by up to 27 points between evaluations):", ""]
    lines += ["| dataset | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for dataset in ROWS:
        cells = [table[dataset][n] for n in names]
        lines.append(f"| {dataset} | " + " | ".join("-" if c is None else _fmt(c["final"]) for c in cells) + " |")
    lines += ["", "Minutes per run (wall, one thread, the critic included):", ""]
    lines += ["| dataset | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for dataset in ROWS:
        cells = [table[dataset][n] for n in names]
        lines.append(f"| {dataset} | " + " | ".join("-" if c is None else f"{c['minutes']:.0f}" for c in cells)
                     + " |")  # fmt: skip
    lines += ["", "![headline](docs/results/headline.png)", ""]
    lines += step_costs()
    lines += cpu_time_table(references)
    lines += ["## Reference scores", ""]
    lines += ["| dataset id | reference min | reference max | min / max from |", "|---|---|---|---|"]
    for dataset_id, reference in sorted(references.items()):
        source = next(v for k, v in REFERENCE_SOURCES.items() if dataset_id.startswith(k))
        lines.append(f"| `{dataset_id}` | {reference['min']:.2f} | {reference['max']:.2f} | {source} |")
    lines += [
        "",
        "The MuJoCo references are those of our own SB3 SAC experts, not D4RL's: the same return reads about 1.28x "
        "higher on halfcheetah and 1.18x on walker2d than on D4RL's scale, so a score here is not a D4RL score.",
        "",
        "## Findings",
        "",
        "Each on the headline's scores (the mean over the evaluations, 3 seeds), computed from the kept runs:",
        "",
        *findings(table),
        "",
        END,
    ]
    return "\n".join(lines), table


def step_costs() -> list[str]:
    """What a step of each lever's setting costs (``speed/bench_cpu_levers.py --json``, kept beside the grid)."""
    path = ROOT / "benchmark_results" / "cpu-time" / "step_costs.json"
    if not path.exists():
        return []
    kept = json.loads(path.read_text())
    machine = kept["machine"]
    lines = [
        "## What a CPU-minute buys",
        "",
        f"CPU milliseconds per gradient step (median of interleaved steps, `time.process_time`), one thread of the "
        f"{machine['cpu']} that ran the grids ({', '.join(machine['bf16_cpu_flags']) or 'no bf16 units'}; "
        f"{machine['vector_flags']}; load average {machine['load_average'][0]:.1f} while measured), torch "
        f"{machine['torch']}: `python speed/bench_cpu_levers.py --json benchmark_results/cpu-time/step_costs.json`.",
        "",
        "| setting | CPU ms per step | against its group's first | steps in 15 CPU-minutes |",
        "|---|---|---|---|",
    ]
    for row in kept["rows"]:
        lines.append(f"| {row['setting']} | {row['cpu_ms']:.1f} | {row['ratio']:.2f} | "
                     f"{row['steps_per_15_cpu_min']:,} |")  # fmt: skip
    return [*lines, ""]


def cpu_time_table(references: dict[str, Any]) -> list[str]:
    """The kept runs of the ``cpu-time`` suite so far: the score at each quarter point of the budget, per algorithm."""
    from sb3_adt.benchmark.budget import scores_at_points
    from sb3_adt.benchmark.runner import load_results

    folder = ROOT / "benchmark_results" / "cpu-time"
    runs = [r for r in load_results(folder) if r.error is None] if folder.exists() else []
    if not runs:
        return []
    lines = [
        "## At equal CPU time (the `cpu-time` suite, kept runs so far)",
        "",
        "Normalized score at 1/8, 1/4, 1/2 and all of the 15 CPU-minutes of each run (mean over its seeds, which are "
        "counted), the steps the actor took in them, and where the critic's pretraining ended:",
        "",
        "| dataset | algorithm | seeds | at 1.9 / 3.75 / 7.5 / 15 CPU-min | actor steps | critic steps (CPU-min) |",
        "|---|---|---|---|---|---|",
    ]
    for dataset in dict.fromkeys(r.dataset for r in sorted(runs, key=lambda r: list(ROWS).index(r.dataset))):
        for algorithm in sorted({r.algorithm for r in runs if r.dataset == dataset}):
            mine = [r for r in runs if r.dataset == dataset and r.algorithm == algorithm]
            reference = references[mine[0].dataset_id]
            points = np.asarray([scores_at_points(list(normalize(r.mean_returns, reference)), r.eval_points, 4)
                                 for r in mine], dtype=np.float64)  # fmt: skip
            at = " / ".join(f"{v:.1f}" for v in points.mean(0))
            steps = int(np.mean([r.steps[-1] for r in mine]))
            critic = "-"
            if mine[0].critic_steps is not None:
                critic_minutes = np.mean([r.critic_cpu_s for r in mine]) / 60
                critic = f"{int(np.mean([r.critic_steps for r in mine])):,} ({critic_minutes:.1f})"
            lines.append(f"| {dataset} | {algorithm} | {len(mine)} | {at} | {steps:,} | {critic} |")
    lines += ["", *screen_table(references)]
    lines += ["Score against CPU-minutes, a picture per row (the mean over the seeds, its min-max band):", ""]
    for dataset in dict.fromkeys(r.dataset for r in sorted(runs, key=lambda r: list(ROWS).index(r.dataset))):
        lines.append(f"![{dataset} at equal CPU time](docs/results/{CPU_CURVES.format(dataset=dataset)})")
    return [*lines, ""]


def screen_table(references: dict[str, Any]) -> list[str]:
    """
    The screen of issue 43's rule, from the kept ``cpu-time`` runs of seeds 0-2: each lever against the algorithm whose
    default it changes (``vadt-small`` against ``vadt``), row by row, at the end of the budget. A row loses when the
    lever's mean is below the default's by more than the larger of the two seeds' standard deviations; a lever is
    adoptable only with its three screen seeds and the default's on every row, and no row lost.
    """
    folder = ROOT / "benchmark_results" / "cpu-time"
    runs = [r for r in kept("cpu-time") if r.error is None and r.seed in (0, 1, 2)] if folder.exists() else []
    final: dict[tuple[str, str], list[float]] = {}
    for r in runs:
        final.setdefault((r.algorithm, r.dataset), []).append(
            float(np.mean(normalize(r.final_returns, references[r.dataset_id])))
        )
    algorithms = {a for a, _ in final}
    levers = sorted(a for a in algorithms if "-" in a and not a.startswith("d3rlpy") and a.split("-")[0] in algorithms)
    if not levers:
        return []
    lines = ["The screen (seeds 0-2, the score at 15 CPU-minutes): each lever against the default it changes. A row "
             "loses when the lever's mean is below the default's by more than the larger of the two seeds' std; a "
             "lever is adopted only with three seeds of both on every row of its kind and no row lost.", "",
             "| lever | dataset | default: mean ± std (seeds) | lever: mean ± std (seeds) | difference | verdict |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for lever in levers:
        base = lever.split("-")[0]
        for dataset in sorted({d for a, d in final if a == lever}, key=list(ROWS).index):
            mine, theirs = final[(lever, dataset)], final.get((base, dataset), [])
            if not theirs:
                continue
            gap = float(np.mean(mine) - np.mean(theirs))
            verdict = "loses" if gap < -max(np.std(mine), np.std(theirs)) else "level or ahead"
            if min(len(mine), len(theirs)) < 3:
                verdict = f"open ({verdict} so far)"
            lines.append(f"| {lever} | {dataset} | {_fmt(theirs)} ({len(theirs)}) | {_fmt(mine)} ({len(mine)}) | "
                         f"{gap:+.1f} | {verdict} |")  # fmt: skip
    return [*lines, ""]


def draw_cpu_curves(references: dict[str, Any]) -> None:
    """The per-row pictures of the ``cpu-time`` section (:func:`sb3_adt.plots.plot_cpu_curves`), normalized."""
    import dataclasses

    from sb3_adt.benchmark.runner import load_results
    from sb3_adt.plots import plot_cpu_curves

    folder = ROOT / "benchmark_results" / "cpu-time"
    runs = [r for r in load_results(folder) if r.error is None] if folder.exists() else []
    rows = [{**dataclasses.asdict(r), "normalized": list(normalize(r.mean_returns, references[r.dataset_id]))}
            for r in runs]  # fmt: skip
    for dataset in {r["dataset"] for r in rows}:
        path = CHART.parent / CPU_CURVES.format(dataset=dataset)
        fig = plot_cpu_curves(rows, dataset, path, title=f"{dataset}: normalized score at equal CPU time")
        fig.clf()


def findings(table: dict[str, dict[str, Any]]) -> list[str]:
    def m(dataset: str, name: str) -> float:
        return float(np.mean(table[dataset][name]["over"]))

    mujoco = [r for r, k in ROWS.items() if k.startswith("MuJoCo")]
    above_iql = [r for r in mujoco if m(r, "V-ADT") >= m(r, "IQL")]
    above_dt = [r for r in mujoco if m(r, "V-ADT") >= m(r, "DT")]
    above_d3 = [r for r in mujoco if m(r, "V-ADT") >= m(r, "d3rlpy IQL")]
    dt_vs_d3 = [r for r in [*mujoco, "stitch"] if m(r, "DT") >= m(r, "d3rlpy DT")]
    return [
        f"- V-ADT is at or above the package's IQL on {len(above_iql)} of the {len(mujoco)} MuJoCo rows, at or "
        f"above its DT on {len(above_dt)} ({', '.join(above_dt) or 'none'}) and at or above d3rlpy's IQL on "
        f"{len(above_d3)} ({', '.join(above_d3) or 'none'}).",
        f"- Stitching: V-ADT {m('stitch', 'V-ADT'):.1f} against DT {m('stitch', 'DT'):.1f} (d3rlpy's DT "
        f"{m('stitch', 'd3rlpy DT'):.1f}): V-ADT stitches, DT does not, as the paper says.",
        f"- Goal-reaching: G-ADT {m('pointmaze-medium', 'G-ADT'):.1f} against HIQL "
        f"{m('pointmaze-medium', 'HIQL'):.1f} on the medium maze and {m('pointmaze-large', 'G-ADT'):.1f} against "
        f"{m('pointmaze-large', 'HIQL'):.1f} on the large one, on the same critics; V-ADT, DT and IQL stay under "
        f"{max(m(r, n) for r in ('pointmaze-medium', 'pointmaze-large') for n in ('V-ADT', 'DT', 'IQL')):.0f}.",
        f"- sb3_adt's DT is at or above d3rlpy's DT on {len(dt_vs_d3)} of the 6 rows without goals "
        f"(not on {', '.join(r for r in [*mujoco, 'stitch'] if r not in dt_vs_d3) or 'none'}).",
        f"- Hopper medium-expert is where the choice matters most: DT {m('hopper-medium-expert', 'DT'):.1f} and "
        f"d3rlpy's IQL {m('hopper-medium-expert', 'd3rlpy IQL'):.1f} against V-ADT "
        f"{m('hopper-medium-expert', 'V-ADT'):.1f} and the package's IQL {m('hopper-medium-expert', 'IQL'):.1f} at "
        "this budget (its actor gets 3k steps of 64, d3rlpy's 20k of 256: \"The actor's budget\").",
    ]


def draw(table: dict[str, dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [c.name for c in COLUMNS]
    fig, ax = plt.subplots(figsize=(12, 4.2))
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        xs, ys, es = [], [], []
        for j, dataset in enumerate(ROWS):
            c = table[dataset][name]
            if c is not None:
                xs.append(j + (i - len(names) / 2 + 0.5) * width)
                ys.append(np.mean(c["over"]))
                es.append(np.std(c["over"]))
        ax.bar(xs, ys, width, yerr=es, label=name, capsize=2)
    ax.set_xticks(range(len(ROWS)), [d.replace("-medium", "\nmedium") for d in ROWS], fontsize=8)
    ax.set_ylabel("normalized score (mean over the evaluations)")
    ax.set_title("Today's defaults at the cpu suite's budget (3 seeds, ± std)")
    ax.legend(fontsize=7, ncol=len(names))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    CHART.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(CHART, dpi=100)
    plt.close(fig)


def current_block(text: str) -> str:
    if START not in text or END not in text:
        raise ValueError(f"{PAGE} has no generated block ({START} ... {END})")
    return START + text.split(START, 1)[1].split(END, 1)[0] + END


def record_references(minari_root: str) -> None:
    """Write each local dataset's reference min and max (Minari's metadata, set by its recipe) to REFERENCES."""
    import os

    os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(minari_root)
    import minari

    references = json.loads(REFERENCES.read_text()) if REFERENCES.exists() else {}
    for dataset_id in minari.list_local_datasets():
        metadata = minari.load_dataset(dataset_id).storage.metadata
        if metadata.get("ref_min_score") is not None and dataset_id.startswith("bench/"):
            references[dataset_id] = {"min": float(metadata["ref_min_score"]), "max": float(metadata["ref_max_score"])}
    REFERENCES.write_text(json.dumps(dict(sorted(references.items())), indent=1) + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="compare RESULTS.md's block with the kept runs' only")
    parser.add_argument("--references", metavar="MINARI_ROOT", default=None,
                        help="first record the reference scores of the datasets in this Minari storage")  # fmt: skip
    args = parser.parse_args()
    if args.references:
        record_references(args.references)
    block, table = generate()
    text = PAGE.read_text()
    if args.check:
        same = current_block(text) == block
        print("RESULTS.md's generated block matches the kept runs" if same else "RESULTS.md's block is stale")
        return 0 if same else 1
    PAGE.write_text(text.replace(current_block(text), block) if START in text else block + "\n" + text)
    draw(table)
    draw_cpu_curves(json.loads(REFERENCES.read_text()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
