"""
The study probes of ``studies/probes.py``: the package ships none of them, ``register()`` adds them and their suites,
each probe is one change from the settings it names, and the runner schedules the critics' owners first.
"""

import importlib.util
import pathlib

import pytest
from test_benchmark import assert_arguments_accepted

from sb3_adt.benchmark.runner import _schedule_order
from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, algorithm_applies
from sb3_adt.benchmark.training import build_kwargs

STUDY = pathlib.Path(__file__).resolve().parent.parent / "studies" / "probes.py"


def load_study():
    spec = importlib.util.spec_from_file_location("studies_probes", STUDY)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def probes():
    """The study's module, registered for the test and taken out again after it."""
    algorithms, suites = dict(ALGORITHMS), dict(SUITES)
    module = load_study()
    module.register()
    yield module
    ALGORITHMS.clear()
    ALGORITHMS.update(algorithms)
    SUITES.clear()
    SUITES.update(suites)


def test_the_package_ships_no_probe_and_register_adds_them_and_their_suites():
    module = load_study()
    assert not set(module.PROBES) & set(ALGORITHMS)
    assert not {"probes", "awr", "awr-goal", "awr-markov"} & set(SUITES)
    # Every algorithm of every packaged suite is the package's own.
    assert all(name in ALGORITHMS for suite in SUITES.values() for name in suite.algorithms)
    assert not set(module.CPU_KEPT) & set(SUITES["cpu"].algorithms)
    algorithms, suites = dict(ALGORITHMS), dict(SUITES)
    try:
        module.register()
        assert set(module.PROBES) <= set(ALGORITHMS)
        assert all(name in ALGORITHMS for suite in SUITES.values() for name in suite.algorithms)
        # The cpu suite reports its kept rows beside the defaults', in the study's process only.
        assert SUITES["cpu"].algorithms == suites["cpu"].algorithms + module.CPU_KEPT
        module.register()  # twice is once
        assert SUITES["cpu"].algorithms == suites["cpu"].algorithms + module.CPU_KEPT
    finally:
        ALGORITHMS.clear()
        ALGORITHMS.update(algorithms)
        SUITES.clear()
        SUITES.update(suites)


def test_every_probe_gets_arguments_its_class_accepts(probes):
    for name, spec in probes.PROBES.items():
        assert_arguments_accepted(name, spec)


def test_the_critics_owners_run_before_their_other_users_probes_included(probes):
    names = ["iql-b256", "hiql", "dt-ends", "vadt-markov", "iql", "gadt-start", "d3rlpy-iql", "vadt", "vadt-start"]
    ordered = sorted(names, key=_schedule_order)
    owners, users = ordered[:4], ordered[-3:]
    assert set(owners) == {"vadt-markov", "gadt-start", "vadt", "vadt-start"}
    assert set(users) == {"iql-b256", "hiql", "iql"}


def test_the_probes_suite_is_the_cpu_budget_with_a_longer_critic_and_its_probes_change_one_setting(probes):
    cpu, suite = SUITES["cpu"], SUITES["probes"]
    assert suite.critic_steps == 60_000 and cpu.critic_steps == 20_000
    assert (suite.steps, suite.common, suite.transformer) == (cpu.steps, cpu.common, cpu.transformer)
    dataset = suite.datasets["hopper-medium-replay"]
    assert dataset == cpu.datasets["hopper-medium-replay"]
    base = build_kwargs(suite, "vadt", dataset, 0)
    assert build_kwargs(suite, "vadt-context1", dataset, 0) == {**base, "context_len": 1}
    # The AWR screen's probes change one setting of V-ADT's defaults of when it began: segment starts drawn.
    start = build_kwargs(suite, "vadt-start", dataset, 0)
    assert start == {**base, "segment_anchor": "start"}
    assert build_kwargs(suite, "vadt-ends", dataset, 0) == {**start, "segment_anchor": "end"}
    assert build_kwargs(suite, "vadt-qprompt", dataset, 0) == {**start, "train_prompt": "q"}
    notime = build_kwargs(suite, "vadt-notime", dataset, 0)
    assert notime == {**start, "policy_kwargs": {**base["policy_kwargs"], "timestep_embedding": False}}
    assert build_kwargs(cpu, "dt-ends", dataset, 0) == {**build_kwargs(cpu, "dt", dataset, 0), "segment_anchor": "end"}


def test_the_goal_probes_change_one_setting_of_gadt_and_run_on_goal_datasets_only(probes):
    goal, cpu = SUITES["awr-goal"], SUITES["cpu"]
    assert (goal.steps, goal.critic_steps, goal.common, goal.transformer) == (
        cpu.steps, cpu.critic_steps, cpu.common, cpu.transformer)  # fmt: skip
    maze = goal.datasets["pointmaze-medium"]
    assert maze == cpu.datasets["pointmaze-medium"]
    # One change each from G-ADT's defaults of when the screen ran, drawn starts with the past actions (gadt-start;
    # ends without past actions are today's default).
    base = build_kwargs(goal, "gadt", maze, 0)
    start = build_kwargs(goal, "gadt-start", maze, 0)
    assert start == {**base, "segment_anchor": "start", "context_actions": True}
    assert build_kwargs(goal, "gadt-ends", maze, 0) == {**start, "segment_anchor": "end"}
    notime = {**base["policy_kwargs"], "timestep_embedding": False}
    assert build_kwargs(goal, "gadt-notime", maze, 0) == {**start, "policy_kwargs": notime}
    # The past actions are G-ADT's own argument, never a policy_kwargs key too.
    assert build_kwargs(goal, "gadt-noactions", maze, 0) == {**start, "context_actions": False}
    # The probe that became the default is the default spelled out (context_actions=False, drawn ends).
    spelled = build_kwargs(goal, "gadt-noactions-ends", maze, 0)
    assert spelled == {**base, "segment_anchor": "end", "context_actions": False}
    assert "context_actions" not in base and "segment_anchor" not in base
    assert not any("context_actions" in spec.policy_kwargs for spec in ALGORITHMS.values())
    # A goal probe on a dataset without goals would fail inside G-ADT's constructor: the grid leaves it out.
    hopper = cpu.datasets["hopper-medium-replay"]
    assert not any(algorithm_applies(name, hopper) for name in ("gadt", "gadt-ends", "hiql"))
    assert algorithm_applies("gadt-ends", maze) and algorithm_applies("vadt-b256", hopper)


def test_the_markov_probes_change_one_part_of_the_markov_transformer_and_iql_is_evaluated_at_its_steps(probes):
    markov = SUITES["awr-markov"]
    dataset = markov.datasets["hopper-medium-expert"]
    assert dataset == SUITES["cpu"].datasets["hopper-medium-expert"]
    base = build_kwargs(markov, "vadt-markov", dataset, 0)
    assert (base["context_len"], base["batch_size"], base["learning_rate"]) == (1, 256, 3e-4)
    policy = base["policy_kwargs"]
    settings = (policy["timestep_embedding"], policy["prompt"], policy["dropout"], policy["n_layers"])
    assert settings == (False, "none", 0.0, 3)
    for probe, change in (
        ("vadt-markov-nonorm", {"embedding_norm": False}),
        ("vadt-markov-nowd", {"weight_decay": 0.0}),
        ("vadt-markov-1layer", {"n_layers": 1}),
        ("vadt-markov-d256", {"d_model": 256}),
    ):
        assert build_kwargs(markov, probe, dataset, 0) == {**base, "policy_kwargs": {**policy, **change}}
    assert build_kwargs(markov, "vadt-markov-lr1e-4", dataset, 0) == {**base, "learning_rate": 1e-4}
    # The MLP reference shares the batch, the steps and the evaluations, so each evaluation meets the same resets.
    iql = build_kwargs(markov, "iql-b256", dataset, 0)
    assert iql["batch_size"] == 256 and iql == {**build_kwargs(markov, "iql", dataset, 0), "batch_size": 256}
    assert set(markov.algorithms) >= {"vadt-markov", "vadt-markov-nonorm", "iql-b256"}


def test_a_probe_runs_through_the_benchmark_command_of_the_study(probes, tmp_path, monkeypatch):
    # The study's command line is the benchmark's: a probe of it trains and writes its result like any algorithm.
    import sys

    from sb3_adt.benchmark.__main__ import main
    from sb3_adt.benchmark.runner import load_results

    monkeypatch.setitem(sys.modules, "ray", None)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    out = tmp_path / "out"
    argv = ["--suite", "smoke", "--datasets", "stitch", "--algos", "vadt-start", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    (result,) = load_results(out)
    assert (result.algorithm, result.error) == ("vadt-start", None) and result.steps[-1] == SUITES["smoke"].steps
