"""
The benchmark runner: ``python -m sb3_adt.benchmark --suite {smoke,quick,cpu,cpu-time,paper} --algos ... --seeds N``.

Every (algorithm, dataset, seed) of a suite gets the same budget of gradient steps, is logged through SB3's
logger and evaluated periodically; the grid runs in parallel through Ray and ends with a table of normalized
scores (``table.md``; ``table_evaluations.md`` scores each run by the mean of its evaluations), results
(``results.json``, ``results.csv``, ``curves.csv``) and ``learning_curves.png``.
"""

from sb3_adt.benchmark.runner import RunResult, run_benchmark, train_and_evaluate
from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, AlgorithmSpec, DatasetSpec, Suite

__all__ = [
    "ALGORITHMS",
    "SUITES",
    "AlgorithmSpec",
    "DatasetSpec",
    "RunResult",
    "Suite",
    "run_benchmark",
    "train_and_evaluate",
]
