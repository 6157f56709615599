"""A run's budget in CPU time: the clock leaves evaluations out, the critic takes its share, a cached critic's
seconds are charged to the run that loads it, and a grid refuses to mix budgets."""

import time
from dataclasses import replace

import pytest

from sb3_adt.benchmark.budget import CPUClock
from sb3_adt.benchmark.runner import run_benchmark
from sb3_adt.benchmark.suites import SUITES


def _busy(seconds: float) -> None:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_the_clock_counts_cpu_time_and_leaves_paused_work_out():
    clock = CPUClock(10.0, (0.5, 1.0), charged_s=1.0)
    _busy(0.2)
    with clock.paused():
        _busy(0.3)
    spent = clock.spent()
    assert 1.2 <= spent < 1.2 + 0.1  # the charged second and the busy 0.2 s, not the paused 0.3 s
    clock.charge(4.0)
    assert clock.passed() == 1 and clock.due() and not clock.exhausted()
    clock.evaluate(lambda: _busy(0.2))
    assert not clock.due() and clock.evaluations[0][1] == 1
    assert clock.spent() < 5.2 + 0.1  # the evaluation was off the clock


@pytest.mark.parametrize("fractions", [(0.5,), (0.5, 0.25, 1.0), (0.0, 1.0)])
def test_the_clock_refuses_fractions_that_do_not_end_at_the_budget(fractions):
    with pytest.raises(ValueError, match="fractions"):
        CPUClock(10.0, fractions)


@pytest.mark.slow
def test_a_grid_under_a_cpu_budget_spends_it_and_shares_the_critic(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    # Seconds, not minutes, and most of them for the critic, so that it takes more than its first step.
    monkeypatch.setitem(SUITES, "smoke-cpu", replace(SUITES["smoke"], cpu_minutes=0.07, critic_share=0.6))
    out = tmp_path / "out"
    budget = 60 * 0.07
    results = run_benchmark("smoke-cpu", ["vadt", "iql", "dt"], ["pendulum"], seeds=1, out=out, progress=False,
                            num_cpus=1)  # fmt: skip
    by_name = {r.algorithm: r for r in results}
    assert all(r.error is None for r in results), [r.error for r in results]
    for r in results:
        assert r.cpu_budget_s == budget
        assert r.cpu_s == sorted(r.cpu_s) and len(r.cpu_s) == len(r.steps) == len(r.eval_points)
        # Stopped at the first step past the budget, evaluated at each quarter point or at the first step after it.
        assert budget <= r.cpu_s[-1] < budget + 1.0
        assert r.eval_points[-1] == 4 and r.eval_points == sorted(r.eval_points)
        assert r.steps == sorted(r.steps)
    vadt, iql, dt = by_name["vadt"], by_name["iql"], by_name["dt"]
    # The critic pretrained until a quarter of the budget, and IQL, on the same critic, paid for it.
    assert not vadt.critic_cached and iql.critic_cached
    assert vadt.critic_steps == iql.critic_steps and vadt.critic_steps > 1
    assert iql.critic_cpu_s == pytest.approx(vadt.critic_cpu_s, rel=0.05)
    assert vadt.cpu_s[0] >= 0.6 * budget
    # DT has no critic: its whole budget trains the transformer, and it takes more steps than V-ADT.
    assert dt.critic_steps is None and dt.steps[-1] > vadt.steps[-1]
    with pytest.raises(ValueError, match="another budget"):
        run_benchmark("smoke-cpu", ["vadt", "iql", "dt"], ["pendulum"], seeds=2, out=out, progress=False, num_cpus=1,
                      cpu_minutes=0.1)  # fmt: skip
