"""
The benchmark on a Ray cluster (``--ray-address``): what each run asks of a node, the check that some node can
give it, the record of where each run ran, and which errors of ``ray.get`` mean that a run was lost with its worker
or its node, so that the runner submits it again instead of counting it as failed.

A run lost that way goes on from the checkpoint of its last evaluation when the run folders are on a disk that
every node reaches (``--out`` on a shared folder); see the cluster page of the guide (``docs/guide/cluster.rst``).
"""

from __future__ import annotations

import datetime
import json
import os
import socket
from dataclasses import replace
from pathlib import Path
from typing import Any

#: How many times the runner submits again a run lost with its worker or node before it records the run as failed.
LOST_RUN_RETRIES = 3

#: Each start of a run appends a line to this file in the run's folder: when, on which node, which process.
ATTEMPTS_FILE = "attempts.jsonl"


def run_resources(threads: int, gpus_per_run: float) -> dict[str, float]:
    """
    What one run reserves on a node: one CPU per torch thread, and ``gpus_per_run`` GPUs (Ray's ``num_gpus``; a
    fraction such as 0.5 puts two runs on one GPU).

    :param threads: torch threads of a run
    :param gpus_per_run: GPUs of a run (0: none, the run trains on CPU)
    """
    if threads < 1:
        raise ValueError(f"threads={threads}: a run needs at least one torch thread (--threads 1 or more).")
    if gpus_per_run < 0:
        raise ValueError(f"gpus_per_run={gpus_per_run} is negative: give 0 (CPU) or the GPUs of one run, e.g. 1.")
    return {"num_cpus": float(threads), "num_gpus": float(gpus_per_run)}


def remote_options(threads: int, gpus_per_run: float) -> dict[str, Any]:
    """
    The options of the runs' remote function: their resources, and no retry by Ray itself. The runner submits a
    lost run again on its own (:func:`is_lost`), so that it can say which run was lost, count the losses and record
    a run lost too often as failed instead of stopping the grid. A run's own Python errors are caught inside the
    run and kept in its result, so ``retry_exceptions`` stays off: a deterministic error would only repeat.

    :param threads: torch threads of a run
    :param gpus_per_run: GPUs of a run
    """
    return {**run_resources(threads, gpus_per_run), "max_retries": 0, "retry_exceptions": False}


def check_resources(nodes: list[dict[str, Any]], threads: int, gpus_per_run: float) -> None:
    """
    Raise a clear error when no live node of the cluster has the CPUs and GPUs one run asks for (Ray would
    otherwise wait for such a node forever).

    :param nodes: ``ray.nodes()``
    :param threads: torch threads of a run (one CPU each)
    :param gpus_per_run: GPUs of a run
    """
    need = run_resources(threads, gpus_per_run)
    alive = [node["Resources"] for node in nodes if node.get("Alive")]
    if any(r.get("CPU", 0) >= need["num_cpus"] and r.get("GPU", 0) >= need["num_gpus"] for r in alive):
        return
    have = ", ".join(f"{r.get('CPU', 0):g} CPU / {r.get('GPU', 0):g} GPU" for r in alive) or "none"
    if need["num_gpus"] > 0 and not any(r.get("GPU", 0) >= need["num_gpus"] for r in alive):
        raise ValueError(
            f"--gpus-per-run {gpus_per_run:g} asks each run for {gpus_per_run:g} GPU(s), but no node of the Ray "
            f"cluster has that many (its nodes: {have}). Start the nodes that have GPUs with `ray start ... "
            "--num-gpus N` (Ray counts the GPUs that CUDA sees by itself), or leave --gpus-per-run out to train on "
            "CPUs."
        )
    raise ValueError(
        f"Each run reserves {threads} CPU(s) (one per torch thread, --threads {threads})"
        + (f" and {gpus_per_run:g} GPU(s)" if gpus_per_run else "")
        + f", but no node of the Ray cluster has that much (its nodes: {have}). Lower --threads, or give the nodes "
        "more CPUs (`ray start --num-cpus N`, or --num-cpus for the local instance)."
    )


def on_gpu(suite: Any) -> Any:
    """The suite with ``device="cuda"`` for every run (a run's checkpoint from a CPU sitting is then not resumed)."""
    return replace(suite, common={**suite.common, "device": "cuda"})


def check_local_gpu() -> None:
    """Without Ray the runs train in this process: ``--gpus-per-run`` then needs a CUDA device here."""
    import torch as th

    if not th.cuda.is_available():
        raise ValueError(
            "--gpus-per-run asks for a GPU, but torch sees no CUDA device on this machine (and without Ray the runs "
            "train in this process). Leave --gpus-per-run out, or run on a machine or Ray cluster with GPUs."
        )


def node_info() -> dict[str, str]:
    """
    Where this process runs: the host name, and inside a Ray worker the Ray node's id and IP address (two Ray
    nodes on one machine share the host name, not the node id).
    """
    info = {"hostname": socket.gethostname()}
    try:
        import ray
    except ImportError:
        return info
    if ray.is_initialized():
        info["node_id"] = ray.get_runtime_context().get_node_id()
        info["node_ip"] = ray.util.get_node_ip_address()
    return info


def record_attempt(run_dir: str | os.PathLike) -> dict[str, Any]:
    """Append this start of a run (date, node, process id) to its :data:`ATTEMPTS_FILE`, and return the line."""
    directory = Path(run_dir)
    directory.mkdir(parents=True, exist_ok=True)
    line = {
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "pid": os.getpid(),
        **node_info(),
    }
    with open(directory / ATTEMPTS_FILE, "a") as f:
        f.write(json.dumps(line) + "\n")
    return line


def read_attempts(run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The starts of a run recorded by :func:`record_attempt`, first first (empty when it never started)."""
    path = Path(run_dir) / ATTEMPTS_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def is_lost(error: BaseException) -> bool:
    """
    Whether ``ray.get`` raised because the run's worker process or its node died (killed, out of memory, the
    machine gone), not because the run failed: such a run is submitted again.
    """
    from ray import exceptions

    lost = (exceptions.WorkerCrashedError, exceptions.NodeDiedError, exceptions.OutOfMemoryError)
    # A result lost with the object store of a dead node; not the driver's own objects (OwnerDiedError).
    return isinstance(error, lost) or (
        isinstance(error, exceptions.ObjectLostError) and not isinstance(error, exceptions.OwnerDiedError)
    )


def node_alive(node_id: str) -> bool:
    """
    Whether the Ray node ``node_id`` is alive, asked of the cluster this process is connected to (True where this
    process is not connected to one: nothing says it died). A lock left by a run on a node that died is stale.
    """
    try:
        import ray
    except ImportError:
        return True
    if not ray.is_initialized():
        return True
    return any(node["NodeID"] == node_id and node["Alive"] for node in ray.nodes())
