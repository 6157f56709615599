"""
The benchmark runner: :func:`run_benchmark` runs a suite's grid of (algorithm, dataset, seed) in parallel through Ray
(a local instance, or a cluster at ``ray_address``), one :func:`~sb3_adt.benchmark.training.train_and_evaluate` per
run, and writes the report.

A grid may take longer than one sitting. Each finished run is written to ``runs/<algorithm>/<dataset>/seed_<k>/
result.json`` as soon as it ends, and the same command run again skips the runs that have a result (failed ones too,
unless ``retry_failed``), so the grid continues where it stopped. The report is rebuilt from every result on disk and
marks what is missing. Within a run, :mod:`sb3_adt.benchmark.checkpoint` keeps the state of its last evaluation,
so that a run stopped mid-way goes on from there.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, algorithm_applies, load_offline_data
from sb3_adt.benchmark.training import RunResult, build_kwargs, run_provenance, train_and_evaluate

__all__ = ["RunResult", "build_kwargs", "load_results", "run_benchmark", "train_and_evaluate"]

RESULT_FILE = "result.json"


def run_dir(out: Path, algorithm: str, dataset: str, seed: int) -> Path:
    """Where one run writes its logs and its ``result.json``."""
    return out / "runs" / algorithm / dataset / f"seed_{seed}"


def write_result(result: RunResult, directory: Path) -> None:
    """Write a run's result as soon as it ends (to a temporary name first, so that no half file is ever read)."""
    directory.mkdir(parents=True, exist_ok=True)
    if not result.provenance:
        result.provenance = run_provenance()
    tmp = directory / f"{RESULT_FILE}.tmp"
    tmp.write_text(json.dumps(asdict(result), indent=1))
    os.replace(tmp, directory / RESULT_FILE)


def load_results(out: str | os.PathLike) -> list[RunResult]:
    """Every run result written under ``out`` (by this or earlier sittings)."""
    known = {f.name for f in fields(RunResult)}
    results = []
    for path in sorted(Path(out).glob(f"runs/*/*/seed_*/{RESULT_FILE}")):
        raw = json.loads(path.read_text())
        results.append(drop_remainder_evaluation(RunResult(**{k: v for k, v in raw.items() if k in known})))
    return results


def drop_remainder_evaluation(result: RunResult) -> RunResult:
    """
    ``result`` without an evaluation that closes a chunk under half the evaluation interval long, the one before
    it taken as the final one. The d3rlpy IQL runs kept from before the peers evaluated at the package's fractions
    of the budget were evaluated at steps 6666, 13332, 19998 and 20000 (``total // n`` left a 2-step chunk): their
    last policy was counted twice over the evaluations, and met other reset states than the other runs' last.
    """
    steps = result.steps
    if len(steps) < 3 or len(result.mean_returns) != len(steps):
        return result
    if steps[-1] - steps[-2] >= 0.5 * (steps[-2] - steps[-3]):
        return result
    result.steps, result.mean_returns = steps[:-1], result.mean_returns[:-1]
    result.normalized = result.normalized[:-1] if result.normalized else result.normalized
    # The episodes of the kept evaluation are not in result.json, their mean is: a mean of normalized returns is
    # the normalized mean.
    result.final_return = result.mean_returns[-1]
    result.final_returns = [result.final_return]
    return result


def peers_available() -> bool:
    """Whether d3rlpy (the peers' library) can be imported."""
    import importlib.util

    return importlib.util.find_spec("d3rlpy") is not None


def _run_task(*args: Any, **kwargs: Any) -> RunResult:
    try:
        result = train_and_evaluate(*args, **kwargs)
    except Exception as error:  # a failed run is reported in the results, it does not stop the grid
        import traceback

        algorithm, dataset_name, seed = args[:3]
        suite = args[3]
        result = RunResult(algorithm, dataset_name, suite.datasets[dataset_name].dataset_id, seed, log_dir=args[7])
        result.error = "".join(traceback.format_exception(error))[-2000:]
    # Written by the worker as soon as it ends, so that a grid stopped later keeps it (on a cluster without a
    # shared disk the driver writes it again where the report reads it).
    write_result(result, Path(args[7]))
    return result


def run_benchmark(
    suite_name: str = "smoke",
    algorithms: list[str] | None = None,
    datasets: list[str] | None = None,
    seeds: int | None = None,
    out: str | os.PathLike = "benchmark_results",
    ray_address: str | None = None,
    num_cpus: int | None = None,
    threads: int = 1,
    verbose: int = 0,
    progress: bool = True,
    retry_failed: bool = False,
    report_only: bool = False,
) -> list[RunResult]:
    """
    Run every (algorithm, dataset, seed) of a suite with the same budget through Ray, then write
    ``results.json``, ``results.csv``, ``curves.csv``, ``table.md`` and ``learning_curves.png`` under ``out``.
    Without matplotlib (the ``plots`` extra) it says so before the first run and writes everything but the PNG.

    Datasets are made with the recipes in the current Minari storage (``MINARI_DATASETS_PATH``) by this process,
    flattened once, and shipped to the workers through Ray's object store, so a cluster needs no shared disk.
    Without Ray installed (it comes with the ``benchmark`` extra) the runs go one after another in this process.

    Runs that already have a result under ``out`` are skipped, so that the same call continues an interrupted
    grid; the report covers every result on disk and lists the runs still missing. The d3rlpy peers of a suite
    run only when d3rlpy is installed (unless named in ``algorithms``, where their absence is an error).

    :param suite_name: ``"smoke"``, ``"quick"``, ``"cpu"`` or ``"paper"``
    :param algorithms: algorithm names (default: the suite's)
    :param datasets: dataset names of the suite (default: all)
    :param seeds: number of seeds, 0..seeds-1 (default: the suite's)
    :param out: output folder
    :param ray_address: address of a running Ray cluster (``"auto"`` for the local ``ray start --head``); None
        starts a local instance
    :param num_cpus: CPUs of the local Ray instance (default: all); each run takes one
    :param threads: torch threads per run
    :param verbose: 1 prints each run's SB3 logger output (forwarded by Ray)
    :param progress: show a progress bar and a line per finished run
    :param retry_failed: run again the runs whose result is a failure
    :param report_only: run nothing, rebuild the report from the results on disk
    :return: the results of the grid found on disk after running (finished now or earlier)
    """
    ray: Any
    try:
        import ray
    except ImportError:
        if ray_address is not None:
            raise ImportError(
                f"ray_address={ray_address!r} needs Ray: pip install 'ray[default]' (or sb3_adt's extra)."
            ) from None
        ray = None

    from sb3_adt.benchmark.report import PLOTS_MISSING, plotting_available, write_report

    suite = SUITES[suite_name]
    algorithms = list(algorithms or suite.algorithms)
    unknown = [a for a in algorithms if a not in ALGORITHMS]
    if unknown:
        raise ValueError(f"Unknown algorithms {unknown}; known: {sorted(ALGORITHMS)}")
    names = list(datasets or suite.datasets)
    missing = [d for d in names if d not in suite.datasets]
    if missing:
        raise ValueError(f"Suite '{suite_name}' has no datasets {missing}; it has {sorted(suite.datasets)}")
    if not peers_available():
        named = [a for a in algorithms if ALGORITHMS[a].peer]
        if named and algorithms != list(suite.algorithms):
            from sb3_adt.benchmark.peers import import_d3rlpy

            import_d3rlpy()  # raises the error that says how to install it
        skipped_peers = named
        algorithms = [a for a in algorithms if not ALGORITHMS[a].peer]
    else:
        skipped_peers = []
    # Optional imports are checked before the first run, not after hours of training.
    if not plotting_available():
        print(PLOTS_MISSING, file=sys.stderr, flush=True)
    n_seeds = suite.seeds if seeds is None else seeds
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    grid = [
        (algorithm, name, seed)
        for name in names
        # Critic owners first (V-ADT before IQL, G-ADT before HIQL), so that the later ones find the shared critic.
        for algorithm in sorted(algorithms, key=_schedule_order)
        if algorithm_applies(algorithm, suite.datasets[name]) and not (
            ALGORITHMS[algorithm].peer and suite.datasets[name].goal)
        for seed in range(n_seeds)
    ]  # fmt: skip
    on_disk = {(r.algorithm, r.dataset, r.seed): r for r in load_results(out)}
    jobs = [key for key in grid if key not in on_disk or (retry_failed and on_disk[key].error is not None)]
    if report_only:
        jobs = []
    total = len(jobs)
    if progress:
        done = sum(key in on_disk and on_disk[key].error is None for key in grid)
        print(f"[benchmark] suite '{suite_name}': {len(grid)} runs in the grid, {done} with a result under "
              f"{out.resolve()}, {total} to run now", flush=True)  # fmt: skip
        if skipped_peers:
            print(f"[benchmark] d3rlpy is not installed: {skipped_peers} left out (make bench-deps)", flush=True)

    loaded: dict[str, tuple[Any, Any, tuple[float, float] | None]] = {}
    for name in sorted({name for _, name, _ in jobs}, key=names.index):
        if progress:
            print(f"[benchmark] dataset {name}: {suite.datasets[name].dataset_id}", flush=True)
        loaded[name] = load_offline_data(suite.datasets[name])
    _check_same_data(on_disk.values(), {name: value[0].fingerprint() for name, value in loaded.items()}, out)

    critic_dir = str((out / "critics").resolve())
    if jobs and ray is not None and not ray.is_initialized():
        if ray_address is not None:
            ray.init(address=ray_address, log_to_driver=verbose > 0 or progress)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=verbose > 0)
    bar = None
    if progress and jobs:
        from tqdm.auto import tqdm

        if ray is None:
            where = "one after another in this process (Ray is not installed; with `pip install 'ray[default]'` "
            where += "they run in parallel)"
        else:
            where = f"on Ray ({ray.cluster_resources().get('CPU', 0):.0f} CPUs)"
        print(f"[benchmark] {total} runs {where}", flush=True)
        bar = tqdm(total=total, desc="runs", unit="run")
    results: list[RunResult] = []
    start = time.time()

    def finished(result: RunResult) -> None:
        results.append(result)
        write_result(result, run_dir(out, result.algorithm, result.dataset, result.seed))
        if bar is not None:
            status = "FAILED" if result.error else f"return {result.final_return:.2f}"
            bar.write(f"[benchmark] {len(results)}/{total} {result.algorithm} on {result.dataset} seed "
                      f"{result.seed}: {status} ({result.wall_time_s:.0f} s)")  # fmt: skip
            bar.update(1)

    def task_args(algorithm: str, name: str, seed: int) -> tuple[Any, ...]:
        return (algorithm, name, seed, suite, *loaded[name], str(run_dir(out, algorithm, name, seed).resolve()))

    if ray is None:
        import torch as th

        # torch's thread count is process-wide: the runs set it, and the caller gets its own back.
        caller_threads = th.get_num_threads()
        try:
            for algorithm, name, seed in jobs:
                finished(_run_task(*task_args(algorithm, name, seed), threads=threads, verbose=verbose,
                                   critic_dir=critic_dir))  # fmt: skip
        finally:
            th.set_num_threads(caller_threads)
    elif jobs:
        remote = ray.remote(num_cpus=1)(_run_task)
        refs_in_store = {name: ray.put(value[0]) for name, value in loaded.items()}
        pending = {}
        for algorithm, name, seed in jobs:
            args = list(task_args(algorithm, name, seed))
            args[4] = refs_in_store[name]
            pending[remote.remote(*args, threads=threads, verbose=verbose, critic_dir=critic_dir)] = (
                algorithm, name, seed)  # fmt: skip
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for task in ready:
                pending.pop(task)
                finished(ray.get(task))
    if bar is not None:
        bar.close()
    in_grid = set(grid)
    all_results = [r for r in load_results(out) if (r.algorithm, r.dataset, r.seed) in in_grid]
    have = {(r.algorithm, r.dataset, r.seed) for r in all_results}
    missing_runs = [key for key in grid if key not in have]
    # A rebuild ran nothing: its footer gives the runs' own time only.
    wall_time = None if report_only else time.time() - start
    write_report(all_results, out, suite_name, suite, wall_time, missing=missing_runs)
    if progress:
        print((out / "table.md").read_text(), flush=True)
    return all_results


def _check_same_data(results: Any, fingerprints: dict[str, str], out: Path) -> None:
    """
    Refuse to continue a grid whose kept results were trained on other data than the dataset made now (another
    recipe, another library version): the table would mix the two silently. Results written before runs carried a
    fingerprint are taken as they are.
    """
    other = sorted(
        f"{r.algorithm}/{r.dataset}/seed_{r.seed}"
        for r in results
        if r.dataset in fingerprints and r.dataset_fingerprint and r.dataset_fingerprint != fingerprints[r.dataset]
    )
    if other:
        raise ValueError(
            f"{len(other)} result(s) under {out} were trained on other data than the dataset made now "
            f"({', '.join(other[:5])}{', ...' if len(other) > 5 else ''}): its recipe or a library changed. Give "
            "this grid a new --out folder, or move those runs away; nothing was run or overwritten."
        )


# Within a dataset: the critics' owners first, the critics' other users last, so that those find the critic trained.
_FIRST, _LAST = ("vadt", "vadt-start", "gadt", "gadt-start"), ("iql", "hiql")


def _schedule_order(algorithm: str) -> int:
    return 0 if algorithm in _FIRST else 2 if algorithm in _LAST else 1


def results_to_json(results: list[RunResult]) -> str:
    return json.dumps([asdict(r) for r in results], indent=1)
