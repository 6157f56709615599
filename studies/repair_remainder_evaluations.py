"""
A one-time repair of the kept d3rlpy IQL runs of the ``cpu`` grid, run once (its output is committed); a second run
finds nothing to repair.

Those runs were evaluated at steps 6666, 13332, 19998 and 20000: ``total // n_evaluations`` left a 2-step chunk,
so each has a fourth evaluation that met other reset states than the package's runs' last one, and an
over-the-evaluations score counted its last policy twice (the peers now evaluate at the package's fractions of the
budget). The runner used to drop that evaluation from every result it loaded; this drops it from the files
instead: the evaluation at 19998 becomes the final one (its episodes' returns were not kept, their mean was:
``final_returns`` is that mean, and a mean of normalized returns is the normalized mean). The dropped evaluation is
kept under ``"repaired"`` in the same file, so that ``studies/d3rlpy_iql_remainder.py`` still gives the cells
with and without it.

    python studies/repair_remainder_evaluations.py             # rewrite the files
    python studies/repair_remainder_evaluations.py --dry-run   # list them only
"""

from __future__ import annotations

import argparse
import json
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def has_remainder_evaluation(result: dict) -> bool:
    """Whether a result's last evaluation closes a chunk under half the evaluation interval long."""
    steps = result.get("steps") or []
    if len(steps) < 3 or len(result.get("mean_returns") or []) != len(steps):
        return False
    return steps[-1] - steps[-2] < 0.5 * (steps[-2] - steps[-3])


def repaired(result: dict) -> dict:
    """``result`` without its remainder evaluation, the one before it taken as the final one."""
    dropped = {
        "step": result["steps"][-1],
        "mean_return": result["mean_returns"][-1],
        "final_return": result["final_return"],
        "final_returns": result["final_returns"],
        "normalized": result["normalized"][-1] if result.get("normalized") else None,
        "final_normalized": result.get("final_normalized"),
    }
    out = dict(result)
    out["steps"], out["mean_returns"] = result["steps"][:-1], result["mean_returns"][:-1]
    out["normalized"] = result["normalized"][:-1] if result.get("normalized") else result.get("normalized", [])
    out["final_return"] = out["mean_returns"][-1]
    out["final_returns"] = [out["final_return"]]
    out["final_normalized"] = out["normalized"][-1] if out["normalized"] else None
    out["repaired"] = {
        "what": "the evaluation closing a 2-step remainder chunk was dropped (studies/repair_remainder_evaluations.py);"
        " the one before it is the final one, its episodes' mean as final_returns",
        "dropped": dropped,
    }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", default=str(ROOT / "benchmark_results"), help="the kept grids' folder")
    parser.add_argument("--dry-run", action="store_true", help="list the files, write nothing")
    args = parser.parse_args()
    paths = sorted(pathlib.Path(args.results).glob("**/runs/*/*/seed_*/result.json"))
    found = 0
    for path in paths:
        result = json.loads(path.read_text())
        if not has_remainder_evaluation(result):
            continue
        found += 1
        print(f"{path}: steps {result['steps']} -> {result['steps'][:-1]}")
        if not args.dry_run:
            tmp = path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(repaired(result), indent=1))
            tmp.replace(path)
    print(f"{found} of {len(paths)} results {'to repair' if args.dry_run else 'repaired'}")


if __name__ == "__main__":
    main()
