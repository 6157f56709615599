"""
Rerun a kept benchmark run from the commit it records, and compare: a kept result is exact for the code that made
it, so the rerun's evaluations must equal the kept ones to every digit (same CPU kind, same library versions).

    python studies/reproduce.py benchmark_results/cpu-time/runs/vadt/stitch/seed_0/result.json --suite cpu-time \\
        [--minari-root benchmark_results/minari] [--keep]

The commit is checked out into a temporary git worktree, and the run is made there by that commit's own runner
(``python -m sb3_adt.benchmark --suite S --algos A --datasets D --seeds k+1 --no-ray``, so seeds 0..k run and seed k is
compared). A result that records no commit, or one made from a tree with uncommitted changes, cannot be reproduced
this way, and the script says so. Exit status: 0 when the evaluations match, 1 when they differ, 2 when the run
cannot be reproduced from its record.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def reproduce(result_path: Path, suite: str, minari_root: str | None, keep: bool = False) -> tuple[int, str]:
    """Rerun the kept run of ``result_path`` from its commit; returns the exit status and a line that says why."""
    kept = json.loads(result_path.read_text())
    provenance = kept.get("provenance") or {}
    commit = provenance.get("commit")
    if not commit:
        return 2, f"{result_path} records no commit: it was made before results recorded one"
    if not provenance.get("clean", False):
        return 2, f"{result_path} was made from a tree with uncommitted changes to {commit[:10]}: not reproducible"
    if kept.get("cpu_budget_s"):
        return 2, f"{result_path} ran under a CPU budget: the clock stops it, so a rerun is not exact by design"
    work = Path(tempfile.mkdtemp(prefix="reproduce_"))
    tree, out = work / "tree", work / "out"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), commit], check=True,
                   capture_output=True)  # fmt: skip
    try:
        command = [sys.executable, "-m", "sb3_adt.benchmark", "--suite", suite, "--algos", kept["algorithm"],
                   "--datasets", kept["dataset"], "--seeds", str(kept["seed"] + 1), "--out", str(out),
                   "--no-progress", "--no-ray"]  # fmt: skip
        if minari_root:
            command += ["--minari-root", os.path.abspath(minari_root)]
        # The commit's own package, not the one installed: its folder first on the path, for the workers too.
        env = {**os.environ, "PYTHONPATH": str(tree)}
        done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            return 1, f"the rerun failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
        again = json.loads((out / "runs" / kept["algorithm"] / kept["dataset"] / f"seed_{kept['seed']}" /
                            "result.json").read_text())  # fmt: skip
    finally:
        if not keep:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
    same = again["steps"] == kept["steps"] and again["mean_returns"] == kept["mean_returns"]
    same = same and again["final_returns"] == kept["final_returns"]
    if same:
        return 0, f"reproduced from {commit[:10]}: the same {len(kept['steps'])} evaluations, to every digit"
    return 1, f"differs from the kept run: {again['mean_returns']} against {kept['mean_returns']}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("result", type=Path, help="a kept result.json")
    parser.add_argument("--suite", required=True, help="the suite the run belongs to")
    parser.add_argument("--minari-root", default=None, help="Minari storage of the datasets (made if missing)")
    parser.add_argument("--keep", action="store_true", help="keep the worktree (printed) for inspection")
    args = parser.parse_args()
    status, line = reproduce(args.result, args.suite, args.minari_root, args.keep)
    print(line)
    return status


if __name__ == "__main__":
    sys.exit(main())
