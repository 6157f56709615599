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
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any

from sb3_adt.benchmark import cluster
from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, algorithm_applies, ensure_dataset, load_offline_data
from sb3_adt.benchmark.training import RunResult, build_kwargs, run_provenance, train_and_evaluate

__all__ = ["RunResult", "build_kwargs", "load_results", "run_benchmark", "train_and_evaluate"]

RESULT_FILE = "result.json"


def run_dir(out: Path, algorithm: str, dataset: str, seed: int) -> Path:
    """Where one run writes its logs and its ``result.json``."""
    return out / "runs" / algorithm / dataset / f"seed_{seed}"


def write_result(result: RunResult, directory: Path) -> None:
    """Write a run's result as soon as it ends (to a temporary name first, so that no half file is ever read)."""
    directory.mkdir(parents=True, exist_ok=True)
    # Relative to the folder the grid runs from (the repository's root for the kept grids), so that a kept result
    # names no folder of the machine it ran on.
    if os.path.isabs(result.log_dir) and Path(result.log_dir).is_relative_to(Path.cwd()):
        result.log_dir = os.path.relpath(result.log_dir)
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
        results.append(RunResult(**{k: v for k, v in raw.items() if k in known}))
    return results


def peers_available() -> bool:
    """Whether d3rlpy (the peers' library) can be imported."""
    import importlib.util

    return importlib.util.find_spec("d3rlpy") is not None


def _run_task(*args: Any, **kwargs: Any) -> RunResult:
    # Each start says where it ran: a run lost with its node and submitted again has two lines.
    attempt = cluster.record_attempt(args[7])
    try:
        result = train_and_evaluate(*args, **kwargs)
    except Exception as error:  # a failed run is reported in the results, it does not stop the grid
        import traceback

        algorithm, dataset_name, seed = args[:3]
        suite = args[3]
        result = RunResult(algorithm, dataset_name, suite.datasets[dataset_name].dataset_id, seed, log_dir=args[7])
        result.error = "".join(traceback.format_exception(error))[-2000:]
    result.provenance = {**run_provenance(), "node": {k: v for k, v in attempt.items() if k != "started"}}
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
    cpu_minutes: float | None = None,
    gpus_per_run: float = 0.0,
    lost_retries: int = cluster.LOST_RUN_RETRIES,
    use_ray: bool = True,
    first_seed: int = 0,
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
    :param seeds: number of seeds, ``first_seed`` to ``first_seed + seeds - 1`` (default: the suite's number)
    :param out: output folder
    :param ray_address: address of a running Ray cluster (``"auto"`` for the local ``ray start --head``); None
        starts a local instance
    :param num_cpus: CPUs of the local Ray instance (default: all); each run takes one
    :param threads: torch threads per run; each run reserves as many CPUs of its Ray node
    :param verbose: 1 prints each run's SB3 logger output (forwarded by Ray)
    :param progress: show a progress bar and a line per finished run
    :param retry_failed: run again the runs whose result is a failure
    :param report_only: run nothing, rebuild the report from the results on disk
    :param cpu_minutes: give every run this many CPU-minutes (:mod:`sb3_adt.benchmark.budget`) in place of the
        suite's budget (None: the suite's own, steps for most suites, 15 CPU-minutes for ``cpu-time``)
    :param gpus_per_run: GPUs each run reserves (Ray's ``num_gpus``), which then trains with ``device="cuda"``;
        an error when no node has them. 0: the runs train on CPU
    :param lost_retries: how many times a run lost with its Ray worker or node (killed, out of memory, the machine
        gone) is submitted again, going on from its last checkpoint, before it is recorded as failed
    :param use_ray: False runs the grid one run after another in this process, as without Ray installed (a small
        grid, or a machine too busy for Ray's start-up)
    :param first_seed: the first seed: a screen on seeds 0-2 then its confirmation on seeds 3-5, which the screen
        never saw, are ``seeds=3`` and ``seeds=3, first_seed=3``
    :return: the results of the grid found on disk after running (finished now or earlier)
    """
    ray: Any = None
    if not use_ray and (ray_address is not None or gpus_per_run):
        raise ValueError("use_ray=False (--no-ray) runs in this process: it takes no ray_address or gpus_per_run")
    try:
        if use_ray:
            import ray
    except ImportError:
        if ray_address is not None:
            raise ImportError(
                f"ray_address={ray_address!r} needs Ray: pip install 'ray[default]' (or sb3_adt's extra)."
            ) from None

    from sb3_adt.benchmark.report import PLOTS_MISSING, plotting_available, write_report

    suite = SUITES[suite_name]
    if cpu_minutes is not None:
        if cpu_minutes <= 0:
            raise ValueError(f"cpu_minutes must be positive, got {cpu_minutes}")
        suite = replace(suite, cpu_minutes=float(cpu_minutes))
    algorithms = list(algorithms or suite.algorithms)
    unknown = [a for a in algorithms if a not in ALGORITHMS]
    if unknown:
        raise ValueError(
            f"Unknown algorithms {unknown}; known: {sorted(ALGORITHMS)}. The repository's study probes (vadt-start, "
            "vadt-notime, ...) are registered by their script: python studies/probes.py takes this command's options."
        )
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
    if isinstance(first_seed, bool) or not isinstance(first_seed, int) or first_seed < 0:
        raise ValueError(f"first_seed must be a whole number of at least 0, got {first_seed!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    grid = [
        (algorithm, name, seed)
        for name in names
        # Critic owners first (V-ADT before IQL, G-ADT before HIQL), so that the later ones find the shared critic.
        for algorithm in sorted(algorithms, key=_schedule_order)
        if algorithm_applies(algorithm, suite.datasets[name]) and not (
            ALGORITHMS[algorithm].peer and suite.datasets[name].goal)
        for seed in range(first_seed, first_seed + n_seeds)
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

    _check_same_budget(on_disk.values(), suite, out)
    # Ray before the datasets, so that a cluster that cannot take the runs says so before any work.
    if gpus_per_run:
        suite = cluster.on_gpu(suite)
    if jobs and ray is None:
        cluster.run_resources(threads, gpus_per_run)  # the arguments' own errors
        if gpus_per_run:
            cluster.check_local_gpu()
    if jobs and ray is not None and not ray.is_initialized():
        if ray_address is not None:
            ray.init(address=ray_address, log_to_driver=verbose > 0 or progress)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=verbose > 0)
    if jobs and ray is not None:
        cluster.check_resources(ray.nodes(), threads, gpus_per_run)
    loaded: dict[str, tuple[Any, Any, tuple[float, float] | None]] = {}
    # The CPU seconds of each dataset's reading and flattening, which a run under a CPU budget is charged.
    flatten_cpu: dict[str, float] = {}
    for name in sorted({name for _, name, _ in jobs}, key=names.index):
        if progress:
            print(f"[benchmark] dataset {name}: {suite.datasets[name].dataset_id}", flush=True)
        ensure_dataset(suite.datasets[name])  # made once by its recipe: not the algorithms' cost
        before = time.process_time()
        loaded[name] = load_offline_data(suite.datasets[name])
        flatten_cpu[name] = time.process_time() - before
    _check_same_data(on_disk.values(), {name: value[0].fingerprint() for name, value in loaded.items()}, out)

    critic_dir = str((out / "critics").resolve())
    bar = None
    if progress and jobs:
        from tqdm.auto import tqdm

        if ray is None:
            where = "one after another in this process (Ray is not installed; with `pip install 'ray[default]'` "
            where += "they run in parallel)"
        else:
            resources = ray.cluster_resources()
            alive = sum(node["Alive"] for node in ray.nodes())
            where = f"on Ray ({resources.get('CPU', 0):.0f} CPUs, {alive} node(s)"
            where += f", {resources.get('GPU', 0):g} GPUs)" if gpus_per_run else ")"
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
                                   critic_dir=critic_dir, charged_cpu_s=flatten_cpu[name],
                                   spec=ALGORITHMS[algorithm]))  # fmt: skip
        finally:
            th.set_num_threads(caller_threads)
    elif jobs:
        remote = ray.remote(**cluster.remote_options(threads, gpus_per_run))(_run_task)
        refs_in_store = {name: ray.put(value[0]) for name, value in loaded.items()}

        def submit(algorithm: str, name: str, seed: int) -> Any:
            args = list(task_args(algorithm, name, seed))
            args[4] = refs_in_store[name]
            # The spec travels with the run, so that a study's probes, registered in this process, run anywhere.
            return remote.remote(*args, threads=threads, verbose=verbose, critic_dir=critic_dir,
                                 charged_cpu_s=flatten_cpu[name], spec=ALGORITHMS[algorithm])  # fmt: skip

        pending = {submit(*key): key for key in jobs}
        losses: dict[tuple[str, str, int], int] = {}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for task in ready:
                key = pending.pop(task)
                try:
                    result = ray.get(task)
                except Exception as error:
                    if not cluster.is_lost(error):
                        raise
                    losses[key] = losses.get(key, 0) + 1
                    lost = f"{key[0]} on {key[1]} seed {key[2]} was lost with its node or worker"
                    lost += f" ({type(error).__name__})"
                    if losses[key] <= lost_retries:
                        # Not a failed run: it goes on from its last checkpoint wherever Ray places it now.
                        print(f"[benchmark] {lost}: submitted again ({losses[key]}/{lost_retries})", flush=True)
                        pending[submit(*key)] = key
                        continue
                    result = RunResult(key[0], key[1], suite.datasets[key[1]].dataset_id, key[2],
                                       log_dir=str(run_dir(out, *key).resolve()))  # fmt: skip
                    result.error = f"{lost} {losses[key]} times: {error}"[-2000:]
                finished(result)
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


def _check_same_budget(results: Any, suite: Any, out: Path) -> None:
    """Refuse to continue a grid whose kept results ran under another CPU budget (or none): a table would mix them."""
    budget = None if suite.cpu_minutes is None else 60.0 * suite.cpu_minutes
    other = sorted(f"{r.algorithm}/{r.dataset}/seed_{r.seed}" for r in results
                   if r.error is None and r.cpu_budget_s != budget)  # fmt: skip
    if other:
        have = "no CPU budget" if budget is None else f"a CPU budget of {suite.cpu_minutes:g} minutes"
        raise ValueError(
            f"{len(other)} result(s) under {out} ran under another budget than the {have} asked for now "
            f"({', '.join(other[:5])}{', ...' if len(other) > 5 else ''}). Give this grid a new --out folder; "
            "nothing was run or overwritten."
        )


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
# By family (the name before its first "-"), so that a study's variants, vadt-... or iql-..., are placed alike.
_FIRST, _LAST = ("vadt", "gadt"), ("iql", "hiql")


def _schedule_order(algorithm: str) -> int:
    family = algorithm.split("-")[0]
    return 0 if family in _FIRST else 2 if family in _LAST else 1


def results_to_json(results: list[RunResult]) -> str:
    return json.dumps([asdict(r) for r in results], indent=1)
