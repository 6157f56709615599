"""
What Ray costs the benchmark per run: the ``smoke`` suite's grid (6 runs) through the command line, in turn without
Ray (the runs one after another in the runner's process, as where Ray is not installed) and through a local Ray
instance of one CPU (the same runs one after another, each in a Ray worker). Each sitting gets a fresh output folder;
the datasets are made once beforehand in a temporary Minari storage. The figure is on the cluster page of the
guide (docs/guide/cluster.rst).

    python speed/ray_overhead.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: The command line's main with ``import ray`` failing, as where Ray is not installed.
NO_RAY = (
    "import sys; sys.modules['ray'] = None\nfrom sb3_adt.benchmark.__main__ import main\nsys.exit(main(sys.argv[1:]))"
)


def sitting(ray: bool, out: Path, env: dict[str, str]) -> tuple[float, float]:
    """Wall seconds of one sitting of the smoke grid, and the sum of its runs' own ``wall_time_s``."""
    args = ["--suite", "smoke", "--out", str(out), "--no-progress"]
    argv = [sys.executable, "-m", "sb3_adt.benchmark", *args, "--num-cpus", "1"] if ray else [
        sys.executable, "-c", NO_RAY, *args]  # fmt: skip
    start = time.perf_counter()
    subprocess.run(argv, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - start
    return wall, sum(r["wall_time_s"] for r in json.loads((out / "results.json").read_text()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from sb3_adt.benchmark.training import cpu_model

    root = Path(tempfile.mkdtemp(prefix="ray-overhead-"))
    env = {**os.environ, "MINARI_DATASETS_PATH": str(root / "minari"), "RAY_DEDUP_LOGS": "0"}
    sitting(False, root / "warm-up", env)  # makes the datasets
    times: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    load = os.getloadavg()[0]
    for i in range(args.repeats):
        for ray in (False, True):  # alternated, so that both meet the same load
            times[ray].append(sitting(ray, root / f"{'ray' if ray else 'noray'}-{i}", env))
    n_runs = len(json.loads((root / "warm-up" / "results.json").read_text()))
    print(f"{cpu_model()}, {os.cpu_count()} CPUs, load average {load:.1f} before and {os.getloadavg()[0]:.1f} "
          f"after; {n_runs} runs per sitting, {args.repeats} sittings each, medians:")  # fmt: skip
    for ray, label in ((False, "without Ray"), (True, "local Ray, 1 CPU")):
        wall = statistics.median(w for w, _ in times[ray])
        runs = statistics.median(r for _, r in times[ray])
        print(f"  {label}: {wall:.1f} s a sitting, {runs:.1f} s inside the runs")
    extra = statistics.median(w for w, _ in times[True]) - statistics.median(w for w, _ in times[False])
    print(f"Ray's cost: {extra:.1f} s a sitting, {extra / n_runs:.2f} s per run")


if __name__ == "__main__":
    main()
