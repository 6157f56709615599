"""
The levers of issue 43 at equal CPU time: one change each from today's defaults, run in the ``cpu-time`` suite's grid
(15 CPU-minutes per run, the same rows, critics and evaluations), so that each lever's column stands beside the
defaults' in ``benchmark_results/cpu-time``.

The probes are registered here, in the driver, not in the package: the runner sends each run its algorithm's spec,
so they run on any worker. The command line is the benchmark's, with the probes added to its algorithms::

    python studies/cpu_time_levers.py --out benchmark_results/cpu-time --minari-root benchmark_results/minari \\
        --algos vadt-small dt-small --seeds 3

What each lever costs per step on this kind of CPU: ``python speed/bench_cpu_levers.py``.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from typing import Any

from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, AlgorithmSpec

#: The transformer of the smaller shape: a tenth of the cpu suite's step (speed/bench_cpu_levers.py).
SMALL = {"d_model": 64, "n_layers": 2}


def _lever(base: str, description: str, kwargs: dict[str, Any] | None = None, **changes: Any) -> AlgorithmSpec:
    spec = ALGORITHMS[base]
    return replace(spec, kwargs={**spec.kwargs, **(kwargs or {})}, description=description, **changes)


LEVERS: dict[str, AlgorithmSpec] = {
    # Segments drawn by their AWR weight mass (the importance-corrected loss): V-ADT's and IQL's actors alike.
    "vadt-weighted": _lever("vadt", "lever: segments drawn by their AWR weight mass", {"segment_sampling": "weighted"}),
    "iql-weighted": _lever("iql", "lever: transitions drawn by their AWR weight", {"segment_sampling": "weighted"}),
    # The split of the budget between the critic and the actor (the defaults give the critic a quarter).
    "vadt-critic10": _lever("vadt", "lever: the critic pretrains for a tenth of the budget", critic_share=0.1),
    "vadt-critic50": _lever("vadt", "lever: the critic pretrains for half of the budget", critic_share=0.5),
    "iql-critic10": _lever("iql", "lever: the critic pretrains for a tenth of the budget", critic_share=0.1),
    "iql-critic50": _lever("iql", "lever: the critic pretrains for half of the budget", critic_share=0.5),
    # bf16 autocast where the CPU has bf16 units.
    "vadt-bf16": _lever("vadt", "lever: bf16='auto'", {"bf16": "auto"}),
    "dt-bf16": _lever("dt", "lever: bf16='auto'", {"bf16": "auto"}),
    "iql-bf16": _lever("iql", "lever: bf16='auto'", {"bf16": "auto"}),
    # The transformer's size and context: d_model 64, 2 blocks, context 5 against the paper's 128 / 3 / 20.
    "vadt-small": _lever("vadt", "lever: d_model 64, 2 blocks, context 5", {"context_len": 5}, policy_kwargs=SMALL),
    "dt-small": _lever("dt", "lever: d_model 64, 2 blocks, context 5", {"context_len": 5}, policy_kwargs=SMALL),
    # The small transformer acting on the current step alone: does the history it sees at the stitch task's shared
    # middle point (after a, where the data went on to c) keep it from stitching?
    "vadt-small-ctx1": _lever(
        "vadt", "lever: d_model 64, 2 blocks, context 1", {"context_len": 1}, policy_kwargs=SMALL
    ),
    # ... and without gradient clipping, as IQL's MLP actor trains on the same critic: is the clipping (every step the
    # same length, so a row's share of it is its weight over its batch's) what keeps it from stitching?
    "vadt-small-ctx1-noclip": _lever(
        "vadt",
        "lever: d_model 64, 2 blocks, context 1, no gradient clipping",
        {"context_len": 1, "max_grad_norm": float("inf")},
        policy_kwargs=SMALL,
    ),
    # ... and without its prompt: at the stitch task's branch point b the prompt V(s) decides the branch (a failing
    # episode arrives with V(s) 35-40, a succeeding one with 59-61, and V + 10 at that one step sends a failing
    # episode to e), so does the transformer stitch as IQL's MLP actor does once the prompt is gone?
    "vadt-small-ctx1-noprompt": _lever(
        "vadt",
        "lever: d_model 64, 2 blocks, context 1, no prompt",
        {"context_len": 1},
        policy_kwargs={**SMALL, "prompt": "none"},
    ),
    "gadt-small": _lever("gadt", "lever: d_model 64, 2 blocks, context 5", {"context_len": 5}, policy_kwargs=SMALL),
    # The batch and the learning rate at equal time.
    "vadt-b256": _lever("vadt", "lever: batch 256 and learning rate 4e-4", {"batch_size": 256, "learning_rate": 4e-4}),
    # Segment starts and ends mixed at even odds: drawn ends' gain on walker2d with both ends of every episode trained
    # (the stitch task's episodes are no longer than the context, where drawn ends lost to starts).
    "vadt-mixed": _lever("vadt", "lever: segment starts and ends mixed", {"segment_anchor": "mixed"}),
    "vadt-mixed-weighted": _lever(
        "vadt",
        "lever: starts and ends mixed, segments drawn by their AWR weight mass",
        {"segment_anchor": "mixed", "segment_sampling": "weighted"},
    ),
    # G-ADT and HIQL on one critic: its share and its batch.
    "gadt-critic50": _lever("gadt", "lever: the HIQL critic pretrains for half of the budget", critic_share=0.5),
    "hiql-critic50": _lever("hiql", "lever: the HIQL critic pretrains for half of the budget", critic_share=0.5),
}


def register() -> None:
    """Add the probes to the benchmark's algorithms (in this process: the runner sends each run its spec)."""
    ALGORITHMS.update(LEVERS)
    SUITES["cpu-time-levers"] = replace(SUITES["cpu-time"], algorithms=tuple(LEVERS))


if __name__ == "__main__":
    register()
    from sb3_adt.benchmark.__main__ import main

    argv = sys.argv[1:]
    if "--suite" not in argv:
        argv = ["--suite", "cpu-time-levers", *argv]
    sys.exit(main(argv))
