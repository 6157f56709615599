"""
A run's compute budget in CPU time: the ``cpu-time`` suite gives every algorithm the same CPU seconds and lets
each spend them as its settings say (critic pretraining, then the actor; or both jointly for d3rlpy's IQL).

The clock is the process's CPU time (:func:`time.process_time`), not the wall clock, so that a box busy with other
work does not change what a run gets. It counts the dataset's flattening, the critic's pretraining and the actor's
training; evaluations are left out (:meth:`CPUClock.paused`), since they are the benchmark's cost, not the
algorithm's. Runs are evaluated when the clock passes fixed fractions of the budget, so that the curves of all
algorithms are drawn at the same CPU seconds whatever their step rates.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback


class CPUClock:
    """
    The CPU seconds a run has spent on training.

    :param budget_s: the run's budget (CPU seconds)
    :param fractions: the fractions of the budget at which it is evaluated (increasing, the last 1)
    :param charged_s: CPU seconds spent before this clock started and counted against the budget (the dataset's
        flattening in the driver, a cached critic's pretraining, the earlier sittings of a resumed run)
    """

    def __init__(self, budget_s: float, fractions: tuple[float, ...], charged_s: float = 0.0) -> None:
        if budget_s <= 0:
            raise ValueError(f"A CPU budget must be positive, got {budget_s} s")
        if list(fractions) != sorted(fractions) or not fractions or fractions[-1] != 1.0 or fractions[0] <= 0:
            raise ValueError(f"The evaluation fractions must increase in (0, 1] and end at 1, got {fractions}")
        self.budget_s = float(budget_s)
        self.fractions = tuple(float(f) for f in fractions)
        self.charged_s = float(charged_s)
        self._start = time.process_time()
        self._paused_s = 0.0
        #: One (spent CPU seconds, points passed) per evaluation made so far.
        self.evaluations: list[tuple[float, int]] = []

    def spent(self) -> float:
        """CPU seconds spent on training so far (the charged ones included, the paused ones not)."""
        return time.process_time() - self._start - self._paused_s + self.charged_s

    def charge(self, seconds: float) -> None:
        """Count ``seconds`` spent elsewhere (a cached critic's pretraining) against the budget."""
        self.charged_s += float(seconds)

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Leave what runs inside (an evaluation) out of the spent time."""
        before = time.process_time()
        try:
            yield
        finally:
            self._paused_s += time.process_time() - before

    def points(self) -> list[float]:
        """The CPU seconds at which the run is evaluated."""
        return [f * self.budget_s for f in self.fractions]

    def exhausted(self) -> bool:
        return self.spent() >= self.budget_s

    def due(self) -> bool:
        """Whether a point has passed since the last evaluation."""
        return self.passed() > (self.evaluations[-1][1] if self.evaluations else 0)

    def passed(self) -> int:
        spent = self.spent()
        return sum(spent >= p for p in self.points())

    def evaluate(self, evaluate: Callable[[], Any]) -> None:
        """Run ``evaluate`` with the clock paused, and note the seconds and points it stands for."""
        spent, passed = self.spent(), self.passed()
        with self.paused():
            evaluate()
        self.evaluations.append((spent, passed))


class CPUBudgetCallback(BaseCallback):
    """
    Evaluate each time the clock passes one of its points, and stop training at the budget. Several points passed
    at once (during the critic's pretraining) get one evaluation, at the first step the actor takes after them.

    :param clock: the run's clock
    :param evaluate: runs one evaluation (its CPU time is left out of the clock)
    """

    def __init__(self, clock: CPUClock, evaluate: Callable[[], Any]) -> None:
        super().__init__()
        self.clock = clock
        self.evaluate = evaluate

    def _on_step(self) -> bool:
        if self.clock.due():
            self.clock.evaluate(self.evaluate)
        return not self.clock.exhausted()


def scores_at_points(scores: list[Any], eval_points: list[int], n_points: int) -> list[Any]:
    """
    A run's score at each point of its budget: the evaluation that stands for it (one evaluation stands for every
    point passed since the one before, see :class:`CPUBudgetCallback`), or None where the run has none yet.

    :param scores: one score per evaluation
    :param eval_points: the points passed at each evaluation (``RunResult.eval_points``)
    :param n_points: the budget's number of points
    """
    at: list[Any] = [None] * n_points
    previous = 0
    for score, passed in zip(scores, eval_points, strict=False):
        for point in range(previous, min(passed, n_points)):
            at[point] = score
        previous = passed
    return at
