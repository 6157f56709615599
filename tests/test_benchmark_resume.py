"""The benchmark over several sittings: finished runs are skipped, failed ones retried on request, critics shared,
the report marks what is missing; the critic diagnostics; d3rlpy's peers on the same rows."""

import json
import socket

import numpy as np
import pytest
import torch as th

from sb3_adt.benchmark.critic_cache import _take_lock, critic_key
from sb3_adt.benchmark.diagnostics import critic_diagnostics, discounted_returns
from sb3_adt.benchmark.report import markdown_table
from sb3_adt.benchmark.runner import load_results, run_benchmark, run_dir
from sb3_adt.benchmark.suites import SUITES
from sb3_adt.benchmark.training import RunResult


@pytest.fixture
def smoke_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path


def _run(out, **kwargs):
    return run_benchmark("smoke", ["vadt", "iql"], ["stitch"], seeds=1, out=out, progress=False, **kwargs)


def test_a_rerun_skips_finished_runs_and_retries_failed_ones_on_request(smoke_root, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # in-process: the runs' timings and files are this process's
    out = smoke_root / "out"
    first = _run(out)
    assert sorted(r.algorithm for r in first) == ["iql", "vadt"] and all(r.error is None for r in first)
    vadt_file = run_dir(out, "vadt", "stitch", 0) / "result.json"
    stamp = vadt_file.stat().st_mtime_ns

    # A second sitting runs nothing: the results on disk are the grid's.
    again = _run(out)
    assert vadt_file.stat().st_mtime_ns == stamp
    assert {(r.algorithm, r.final_return) for r in again} == {(r.algorithm, r.final_return) for r in first}

    # A failed run stays failed on a rerun, and runs again with retry_failed.
    failed = json.loads(vadt_file.read_text()) | {"error": "Traceback: interrupted"}
    vadt_file.write_text(json.dumps(failed))
    assert [r.error for r in _run(out) if r.algorithm == "vadt"] == ["Traceback: interrupted"]
    retried = _run(out, retry_failed=True)
    assert [r.error for r in retried if r.algorithm == "vadt"] == [None]
    assert vadt_file.stat().st_mtime_ns != stamp


def test_a_grid_kept_from_other_data_is_refused_and_left_as_it_was(smoke_root, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)
    out = smoke_root / "out"
    (first,) = run_benchmark("smoke", ["iql"], ["stitch"], seeds=1, out=out, progress=False)
    assert len(first.dataset_fingerprint) == 16
    # The kept result came from another dataset (e.g. a recipe changed since the sitting that trained it); the
    # missing seed must not run beside it on the new data.
    kept = run_dir(out, "iql", "stitch", 0) / "result.json"
    other = json.loads(kept.read_text()) | {"dataset_fingerprint": "0" * 16}
    kept.write_text(json.dumps(other))
    with pytest.raises(ValueError, match="other data than the dataset made now.*iql/stitch/seed_0.*new --out"):
        run_benchmark("smoke", ["iql"], ["stitch"], seeds=2, out=out, progress=False)
    assert json.loads(kept.read_text()) == other
    assert not run_dir(out, "iql", "stitch", 1).exists()


def test_a_confirmation_runs_the_seeds_the_screen_never_saw(smoke_root, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)
    out = smoke_root / "out"
    screen = run_benchmark("smoke", ["iql"], ["stitch"], seeds=1, out=out, progress=False)
    confirm = run_benchmark("smoke", ["iql"], ["stitch"], seeds=2, first_seed=3, out=out, progress=False)
    assert [r.seed for r in screen] == [0] and sorted(r.seed for r in confirm) == [3, 4]
    assert sorted(p.name for p in (out / "runs" / "iql" / "stitch").iterdir()) == ["seed_0", "seed_3", "seed_4"]
    for seed in (3, 4):
        assert json.loads((run_dir(out, "iql", "stitch", seed) / "result.json").read_text())["seed"] == seed
    with pytest.raises(ValueError, match="first_seed must be a whole number of at least 0"):
        run_benchmark("smoke", ["iql"], ["stitch"], seeds=1, first_seed=-1, out=out, progress=False)


def test_the_data_fingerprint_is_the_same_for_the_same_recipe_and_changes_with_the_data(tmp_path, monkeypatch):
    from sb3_adt.benchmark.suites import load_offline_data

    spec = SUITES["smoke"].datasets["stitch"]
    prints = []
    for root in ("a", "b"):  # made twice, in two Minari storages, as two sittings on fresh machines do
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / root))
        data = load_offline_data(spec)[0]
        prints.append(data.fingerprint())
    assert prints[0] == prints[1]
    data.rewards[7] += 1.0
    assert data.fingerprint() != prints[0]


def test_iql_takes_the_critic_that_vadt_trained_on_the_same_data_and_seed(smoke_root, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)
    out = smoke_root / "out"
    results = {r.algorithm: r for r in _run(out)}
    assert not results["vadt"].critic_cached and results["iql"].critic_cached
    (cached,) = list((out / "critics").glob("*.pt"))
    state = th.load(cached, weights_only=True)
    weights = state["policy"]
    assert any(k.startswith("critic.q_nets") for k in weights) and "state_mean" in "".join(weights)
    assert set(state["optimizers"]) == {"policy.critic.q_optimizer", "policy.critic.v_optimizer"}
    # Another critic setting is another critic.
    from sb3_adt import IQL, VADT
    from sb3_adt.benchmark.suites import load_offline_data

    data, _, _ = load_offline_data(SUITES["smoke"].datasets["stitch"])
    a, b = VADT(dataset=data, expectile=0.7), IQL(dataset=data, expectile=0.7)
    c = VADT(dataset=data, expectile=0.9)
    assert critic_key(a, "d", 0) == critic_key(b, "d", 0) != critic_key(c, "d", 0) != critic_key(a, "d", 1)


def test_a_cached_critic_is_not_reused_on_other_data_under_the_same_id(smoke_root):
    from sb3_adt import VADT
    from sb3_adt.benchmark.suites import load_offline_data

    data, _, _ = load_offline_data(SUITES["smoke"].datasets["stitch"])
    before = critic_key(VADT(dataset=data), data.dataset_id, 0)
    data.rewards[7] += 1.0  # the dataset made again, e.g. under a newer MuJoCo, keeps its id
    assert critic_key(VADT(dataset=data), data.dataset_id, 0) != before


def test_the_report_marks_missing_runs_and_rebuilds_from_disk(smoke_root, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)
    out = smoke_root / "out"
    _run(out)
    (run_dir(out, "iql", "stitch", 0) / "result.json").unlink()
    results = _run(out, report_only=True)
    assert [r.algorithm for r in results] == ["vadt"]
    table = (out / "table.md").read_text()
    assert "(1 missing)" in table and "1 run(s) of the grid have no result yet" in table
    # A rebuild ran nothing, so its footer gives the finished runs' own time, not a sitting's.
    hours = results[0].wall_time_s / 3600
    assert f"1 run(s) with a result, {hours:.1f} h of run time in all." in table and "sitting" not in table
    assert len(load_results(out)) == 1


def test_markdown_table_gives_the_papers_numbers_beside_the_rows():
    results = [RunResult("vadt", "hopper-medium-replay", "x", 0, final_normalized=50.0, final_return=1.0)]
    table = markdown_table(results, "cpu", missing=[("dt", "hopper-medium-replay", 0)],
                           paper={"hopper-medium-replay": {"vadt": 83.5, "dt": 43.3}})  # fmt: skip
    assert "paper, D4RL (not comparable; AntMaze's for PointMaze)" in table and "vadt 83.5 · dt 43.3" in table
    assert "| hopper-medium-replay | 50.0 | - (1 missing) |" in table


def test_the_evaluations_table_averages_each_run_over_its_evaluations():
    results = [RunResult("vadt", "hopper-medium-replay", "x", seed, final_normalized=final, final_return=1.0,
                         normalized=curve) for seed, final, curve in [(0, 8.0, [20.0, 30.0, 10.0]),
                                                                      (1, 30.0, [30.0, 30.0, 30.0])]]  # fmt: skip
    assert "| hopper-medium-replay | 19.0 ± 11.0 |" in markdown_table(results, "cpu")
    table = markdown_table(results, "cpu", over_evaluations=True)
    assert "| hopper-medium-replay | 25.0 ± 5.0 |" in table and "averaged over the run" in table
    assert "with a result" not in table  # the footer is the final table's


def test_a_lock_left_by_a_dead_process_is_taken_over(tmp_path):
    lock = tmp_path / "critic.lock"
    assert _take_lock(lock)
    assert not _take_lock(lock)  # held by this live process
    lock.write_text(f"{socket.gethostname()} 999999999")  # a pid that does not run
    assert not _take_lock(lock) and not lock.exists()
    assert _take_lock(lock)


def test_discounted_returns_restart_at_every_episode():
    class Data:
        episode_starts = np.array([0, 3])
        episode_lengths = np.array([3, 2])

    g = discounted_returns(Data(), np.array([1.0, 0.0, 2.0, 5.0, 1.0]), 0.5)
    np.testing.assert_allclose(g, [1.5, 1.0, 2.0, 5.5, 1.0])


def test_critic_diagnostics_see_a_trained_critic_follow_the_returns(smoke_root):
    """After pretraining, V on Pendulum data correlates with the Monte Carlo returns; before, it does not."""
    from sb3_adt import VADT
    from sb3_adt.benchmark.suites import load_offline_data

    # Time-limit episodes of 200 steps: gamma 0.9 leaves the rows more than 30 steps before their end to compare.
    data, _, _ = load_offline_data(SUITES["smoke"].datasets["pendulum"])
    model = VADT(dataset=data, critic_steps=1500, critic_batch_size=256, gamma=0.9, reward_scale=0.1, seed=0,
                 value_prompt_scale=0.1, policy_kwargs=dict(d_model=16, n_layers=1))  # fmt: skip
    before = critic_diagnostics(model)
    model.pretrain_critic()
    after = critic_diagnostics(model)
    assert after["v_vs_mc"]["corr"] > 0.8 > abs(before["v_vs_mc"]["corr"])
    assert 0.0 < after["weights"]["ess"] <= 1.0 and after["prompt"]["scale"] == 0.1
    assert after["rows"] == data.n_steps and after["mc_rows"] == data.n_steps - 30 * data.n_episodes
    # No prompt column for a model that feeds none.
    from sb3_adt import IQL

    assert "prompt" not in critic_diagnostics(IQL(dataset=data, policy_kwargs=dict(net_arch=[16])))
    assert "prompt" not in critic_diagnostics(VADT(dataset=data, prompt="none", policy_kwargs=dict(d_model=16)))


def test_actor_fit_falls_as_the_actor_trains_and_is_the_plain_error_for_dt(smoke_root):
    from sb3_adt import DT, VADT
    from sb3_adt.benchmark.diagnostics import actor_fit
    from sb3_adt.benchmark.suites import load_offline_data

    data, _, _ = load_offline_data(SUITES["smoke"].datasets["pendulum"])
    arch = dict(d_model=16, n_layers=1)
    vadt = VADT(dataset=data, critic_steps=200, critic_batch_size=64, context_len=5, batch_size=32, seed=0,
                policy_kwargs=arch).learn(1)  # fmt: skip
    with pytest.raises(ValueError, match="after learn"):
        actor_fit(VADT(dataset=data, policy_kwargs=arch))
    state = vadt._segment_sampler.get_rng_state()
    early = actor_fit(vadt, n_batches=20)
    assert vadt._segment_sampler.get_rng_state() == state  # the training draws are not advanced
    assert actor_fit(vadt, n_batches=20) == early  # the same draws every time
    vadt.learn(1000, reset_num_timesteps=False)
    late = actor_fit(vadt, n_batches=20)
    # Pendulum's mixed actions leave much error no policy removes; 1000 steps still take off more than 15%.
    assert late["weighted_mse"] < 0.85 * early["weighted_mse"] and late["mse"] < 0.85 * early["mse"]
    # V-ADT weighs the steps: its weighted error is not its plain error. DT weighs every step 1.
    assert late["weighted_mse"] != pytest.approx(late["mse"])
    dt = DT(dataset=data, context_len=5, batch_size=32, seed=0, policy_kwargs=arch).learn(20)
    fit = actor_fit(dt, n_batches=20)
    assert fit["weighted_mse"] == pytest.approx(fit["mse"]) == pytest.approx(fit["top_decile_mse"])


def test_d3rlpy_peers_train_on_the_same_rows(smoke_root):
    d3rlpy = pytest.importorskip("d3rlpy")
    from sb3_adt.benchmark.peers import mdp_dataset
    from sb3_adt.benchmark.suites import load_offline_data

    data, _, _ = load_offline_data(SUITES["smoke"].datasets["stitch"])
    dataset = mdp_dataset(d3rlpy, data)
    assert len(dataset.episodes) == data.n_episodes
    # Every row is there; d3rlpy samples no transition from the last row of a truncated episode (no next state).
    assert [len(ep.observations) for ep in dataset.episodes] == list(data.episode_lengths)
    first = dataset.episodes[0]
    np.testing.assert_allclose(first.observations[: data.episode_lengths[0]], data.states[: data.episode_lengths[0]])
    np.testing.assert_allclose(first.actions, data.actions[: data.episode_lengths[0]])


def test_peers_without_d3rlpy_say_how_to_install_it(smoke_root, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "d3rlpy", None)
    monkeypatch.setattr("sb3_adt.benchmark.runner.peers_available", lambda: False)
    with pytest.raises(ImportError, match="make bench-deps"):
        run_benchmark("smoke", ["d3rlpy-iql"], ["stitch"], seeds=1, out=smoke_root / "out", progress=False)


def test_the_results_page_keeps_the_notes_written_below_its_marker(smoke_root, monkeypatch):
    import sys

    from sb3_adt.benchmark.report import NOTES_MARKER, write_results_page

    monkeypatch.setitem(sys.modules, "ray", None)
    out = smoke_root / "out"
    _run(out)
    page = smoke_root / "RESULTS.md"
    write_results_page(out, page, "smoke", "python -m sb3_adt.benchmark --suite smoke")
    text = page.read_text()
    assert "| stitch |" in text and "python -m sb3_adt.benchmark --suite smoke" in text and "torch" in text
    assert (smoke_root / "docs" / "results" / "smoke_learning_curves.png").stat().st_size > 1000
    page.write_text(text + "\nV-ADT is ahead here because of X.\n")
    write_results_page(out, page, "smoke", "python -m sb3_adt.benchmark --suite smoke")
    assert page.read_text().split(NOTES_MARKER, 1)[1].strip() == "V-ADT is ahead here because of X."
