"""Command line of the benchmark runner: ``python -m sb3_adt.benchmark --help``."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path


def build_parser(prog: str = "python -m sb3_adt.benchmark") -> argparse.ArgumentParser:
    from sb3_adt.benchmark.suites import ALGORITHMS, SUITES

    suites = "; ".join(
        f"{name}: {len(s.datasets)} datasets, {s.steps} steps, {s.seeds} seed(s), {s.description}"
        for name, s in SUITES.items()
    )
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Run (algorithm, dataset, seed) grids with one budget through Ray; write the table and plots. "
        "A rerun skips the runs that have a result, so a grid continues over several sittings. "
        f"Suites: {suites}.",
    )
    parser.add_argument("--suite", choices=sorted(SUITES), default="smoke")
    parser.add_argument("--algos", nargs="+", default=None, help=f"default: the suite's; known: {sorted(ALGORITHMS)}")
    parser.add_argument("--datasets", nargs="+", default=None, help="dataset names of the suite (default: all)")
    parser.add_argument("--seeds", type=int, default=None, help="number of seeds (default: the suite's)")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="the first seed (--seeds 3 --first-seed 3: seeds 3, 4 and 5)")  # fmt: skip
    parser.add_argument("--out", default=None, help="output folder (default: benchmark_results/<suite>)")
    parser.add_argument(
        "--ray-address", default=None, help="a running Ray cluster ('auto' after `ray start --head`); default: local"
    )
    parser.add_argument("--no-ray", action="store_true", help="run one run after another in this process, without Ray")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all)")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads per run, each a CPU of its Ray node (default 1)"
    )
    parser.add_argument(
        "--gpus-per-run",
        type=float,
        default=0.0,
        help="GPUs each run reserves on its Ray node (Ray's num_gpus; 0.5 puts two runs on a GPU), the run then "
        "trains with device='cuda'; an error when no node has them (default 0: CPU)",
    )
    parser.add_argument(
        "--cpu-minutes",
        type=float,
        default=None,
        help="a CPU-time budget per run in place of the suite's (process CPU time of the flattening, the critic and "
        "the actor, not the evaluations; evaluated at 1/8, 1/4, 1/2 and 1 of it)",
    )
    parser.add_argument(
        "--minari-root", default=None, help="Minari storage of the benchmark's datasets (sets MINARI_DATASETS_PATH)"
    )
    parser.add_argument("--verbose", type=int, default=0, help="1: print every run's SB3 logger output")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--retry-failed", action="store_true", help="run again the runs whose result is a failure")
    parser.add_argument(
        "--report-only", action="store_true", help="run nothing: rebuild the report from the results on disk"
    )
    parser.add_argument("--results-md", default=None, help="also write a results page (markdown) at this path")
    parser.add_argument("--list", action="store_true", help="print the suites and algorithms and exit")
    return parser


def main(argv: Sequence[str] | None = None, prog: str = "python -m sb3_adt.benchmark") -> int:
    """
    Run the command line ``argv``.

    :param argv: the options (default: ``sys.argv[1:]``)
    :param prog: the command as the help and the results page name it (a study that registers its probes and
        forwards its options here gives its own, e.g. ``python studies/probes.py``)
    """
    args = build_parser(prog).parse_args(argv)
    if args.minari_root:
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(args.minari_root)
    from sb3_adt.benchmark.runner import run_benchmark
    from sb3_adt.benchmark.suites import ALGORITHMS, SUITES

    if args.list:
        for name, suite in SUITES.items():
            print(f"{name}: {suite.description}\n  datasets: {', '.join(suite.datasets)}\n"
                  f"  algorithms: {', '.join(suite.algorithms)}\n  steps {suite.steps}, critic steps "
                  f"{suite.critic_steps}, eval every {suite.eval_freq} x {suite.n_eval_episodes} episodes")  # fmt: skip
        for name, spec in ALGORITHMS.items():
            print(f"{name}: {spec.description}")
        return 0
    results = run_benchmark(
        args.suite, args.algos, args.datasets, args.seeds, args.out or os.path.join("benchmark_results", args.suite),
        ray_address=args.ray_address, num_cpus=args.num_cpus, threads=args.threads, verbose=args.verbose,
        progress=not args.no_progress, retry_failed=args.retry_failed, report_only=args.report_only,
        cpu_minutes=args.cpu_minutes, gpus_per_run=args.gpus_per_run, use_ray=not args.no_ray,
        first_seed=args.first_seed,
    )  # fmt: skip
    if args.results_md:
        from sb3_adt.benchmark.report import write_results_page

        command = f"{prog} " + " ".join(argv if argv is not None else sys.argv[1:])
        out = Path(args.out or os.path.join("benchmark_results", args.suite))
        write_results_page(out, Path(args.results_md), args.suite, command.replace(" --report-only", ""))
    failed = [r for r in results if r.error]
    for r in failed:
        print(f"[benchmark] {r.algorithm} on {r.dataset} seed {r.seed} failed:\n{r.error}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
