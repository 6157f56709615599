"""A benchmark run stopped between two evaluations goes on from its last one, and ends as an uninterrupted run."""

import json
import sys
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_adt.benchmark import checkpoint
from sb3_adt.benchmark.runner import run_benchmark, run_dir


class Killed(BaseException):
    """Stands for the end of a sitting: not an Exception, so the runner does not record it as a failed run."""


@pytest.fixture
def in_process(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setitem(sys.modules, "ray", None)
    return tmp_path


def _run(out, algorithm):
    # Pendulum: every reset draws the start angle, so the evaluation env's generator must be restored too.
    (result,) = run_benchmark("smoke", [algorithm], ["pendulum"], seeds=1, out=out, progress=False)
    return result


def _weights(out, algorithm):
    from sb3_adt.benchmark.suites import ALGORITHMS, import_object

    model = import_object(ALGORITHMS[algorithm].path).load(run_dir(out, algorithm, "pendulum", 0) / "model.zip")
    return model.policy.state_dict()


def _interrupt_after_first_checkpoint(monkeypatch):
    save = checkpoint.RunCheckpoint.save

    def save_then_stop(self):
        save(self)
        raise Killed

    monkeypatch.setattr(checkpoint.RunCheckpoint, "save", save_then_stop)


@pytest.mark.parametrize("algorithm", ["vadt", "dt"])
def test_a_run_stopped_after_an_evaluation_resumes_there_and_ends_as_an_uninterrupted_run(
    in_process, monkeypatch, algorithm
):
    reference = _run(in_process / "reference", algorithm)
    assert reference.resumed_at == []
    assert not (run_dir(in_process / "reference", algorithm, "pendulum", 0) / "checkpoint").exists()

    out = in_process / "stopped"
    with monkeypatch.context() as patch:
        _interrupt_after_first_checkpoint(patch)
        with pytest.raises(Killed):
            _run(out, algorithm)
    folder = run_dir(out, algorithm, "pendulum", 0)
    assert not (folder / "result.json").exists()
    state = json.loads((folder / "checkpoint" / "state.json").read_text())
    assert state["num_timesteps"] == 20 and state["evaluations_timesteps"] == [20]

    resumed = _run(out, algorithm)
    assert resumed.resumed_at == [20]
    assert resumed.steps == reference.steps == [20, 40]
    assert resumed.final_returns == reference.final_returns
    assert resumed.mean_returns == reference.mean_returns
    assert resumed.diagnostics == reference.diagnostics
    ours, theirs = _weights(out, algorithm), _weights(in_process / "reference", algorithm)
    assert ours.keys() == theirs.keys() and all(th.equal(ours[k], theirs[k]) for k in ours)
    # The finished run keeps no checkpoint, and the second sitting's logs did not overwrite the first one's.
    assert not (folder / "checkpoint").exists()
    assert (folder / "progress.csv").exists() and (folder / "resumed_at_20" / "progress.csv").exists()


def test_a_checkpoint_written_with_other_settings_is_not_resumed(in_process, monkeypatch):
    out = in_process / "out"
    with monkeypatch.context() as patch:
        _interrupt_after_first_checkpoint(patch)
        with pytest.raises(Killed):
            _run(out, "dt")
    state_file = run_dir(out, "dt", "pendulum", 0) / "checkpoint" / "state.json"
    state = json.loads(state_file.read_text())
    state["key"]["steps"] = 4000  # as if the suite's budget had changed since
    state_file.write_text(json.dumps(state))
    assert _run(out, "dt").resumed_at == []


def test_the_env_generators_round_trip_through_the_checkpoint_state():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    for env_id in ("Pendulum-v1", "PointMaze_Medium-v3"):
        a, b = gym.make(env_id), gym.make(env_id)
        a.reset(seed=3)
        a.reset()
        states = json.loads(json.dumps(checkpoint.env_rng_states(a)))
        # PointMaze holds the point robot's env beside its own: two generators.
        assert len(states) == (2 if "Maze" in env_id else 1)
        b.reset(seed=99)
        checkpoint.set_env_rng_states(b, states)
        obs_a, obs_b = a.reset()[0], b.reset()[0]
        flat_a = np.concatenate([np.ravel(v) for v in (obs_a.values() if isinstance(obs_a, dict) else [obs_a])])
        flat_b = np.concatenate([np.ravel(v) for v in (obs_b.values() if isinstance(obs_b, dict) else [obs_b])])
        assert np.array_equal(flat_a, flat_b)


@pytest.mark.parametrize("algorithm", ["d3rlpy-iql", "d3rlpy-dt"])
def test_a_d3rlpy_peer_run_stopped_after_an_evaluation_resumes_there_and_ends_as_an_uninterrupted_run(
    in_process, monkeypatch, algorithm
):
    pytest.importorskip("d3rlpy")
    reference = _run(in_process / "reference", algorithm)
    out = in_process / "stopped"
    save = checkpoint.PeerCheckpoint.save

    def save_then_stop(self, *args):
        save(self, *args)
        raise Killed

    with monkeypatch.context() as patch:
        patch.setattr(checkpoint.PeerCheckpoint, "save", save_then_stop)
        with pytest.raises(Killed):
            _run(out, algorithm)
    folder = run_dir(out, algorithm, "pendulum", 0)
    first = json.loads((folder / "checkpoint" / "state.json").read_text())["steps"]
    assert len(first) == 1 and not (folder / "result.json").exists()

    resumed = _run(out, algorithm)
    assert resumed.resumed_at == first and reference.resumed_at == []
    assert resumed.steps == reference.steps and len(resumed.steps) == 2
    assert resumed.final_returns == reference.final_returns
    assert resumed.mean_returns == reference.mean_returns
    assert not (folder / "checkpoint").exists()


@pytest.mark.parametrize("algorithm", ["vadt", "gadt"])
def test_a_critic_pretraining_stopped_part_way_goes_on_and_ends_with_the_uninterrupted_critic(
    in_process, monkeypatch, algorithm
):
    from sb3_adt.benchmark import critic_cache, training
    from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, import_object, load_offline_data

    suite = SUITES["smoke"]
    spec = suite.datasets["stitch"]
    if algorithm == "gadt":  # the HIQL critic and high-level policy, on a small PointMaze with the cpu suite's settings
        umaze = {"maze": "umaze", "n_steps": 3000, "episode_length": 150}
        spec = replace(SUITES["cpu"].datasets["pointmaze-medium"], dataset_id="test/pm-umaze-v0", recipe_kwargs=umaze)
    data, _, _ = load_offline_data(spec)
    kwargs = training.build_kwargs(suite, algorithm, spec, 0)

    def model():
        return import_object(ALGORITHMS[algorithm].path)(dataset=data, **kwargs)

    reference = model()
    assert not critic_cache.pretrain_or_load_critic(reference, in_process / "reference", "d", 0)

    save, calls = critic_cache._save_partial_critic, []

    def save_then_stop(*args):
        save(*args)
        calls.append(args[0]._critic_num_timesteps)
        if len(calls) == 2:
            raise Killed

    stopped = model()
    with monkeypatch.context() as patch:
        patch.setattr(critic_cache, "_save_partial_critic", save_then_stop)
        with pytest.raises(Killed):
            critic_cache.pretrain_or_load_critic(stopped, in_process / "stopped", "d", 0)
    assert calls == [3, 6] and not stopped.critic_pretrained
    (partial,) = (in_process / "stopped").glob("*.partial.pt")

    # A new process: a new model, the lock of the dead run taken over, the partial critic continued from step 6.
    resumed = model()
    assert not critic_cache.pretrain_or_load_critic(resumed, in_process / "stopped", "d", 0)
    assert resumed._critic_num_timesteps == reference._critic_num_timesteps == suite.critic_steps
    assert not partial.exists()
    ours, theirs = resumed.policy.state_dict(), reference.policy.state_dict()
    assert all(th.equal(ours[k], theirs[k]) for k in ours)
    # The critic only: its partial save leaves the low level untouched, so the actor starts as a fresh one.
    assert any(not k.startswith(("critic.", "state_", "goal_")) for k in ours)


@pytest.mark.parametrize("algorithm", ["vadt", "iql"])
def test_a_cached_critic_comes_with_its_optimizers(in_process, algorithm):
    """A run that loads the cache fine-tunes from the Adam moments of the run that pretrained the critic."""
    from stable_baselines3.common.save_util import recursive_getattr

    from sb3_adt.benchmark import critic_cache, training
    from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, import_object, load_offline_data

    suite = SUITES["smoke"]
    spec = suite.datasets["stitch"]
    data, _, _ = load_offline_data(spec)
    kwargs = training.build_kwargs(suite, algorithm, spec, 0)

    def model():
        return import_object(ALGORITHMS[algorithm].path)(dataset=data, **kwargs)

    trained, loaded = model(), model()
    assert not critic_cache.pretrain_or_load_critic(trained, in_process / "cache", "d", 0)
    assert critic_cache.pretrain_or_load_critic(loaded, in_process / "cache", "d", 0)
    names = trained._critic_optimizer_names()
    assert names
    for name in names:
        ours, theirs = recursive_getattr(loaded, name).state_dict(), recursive_getattr(trained, name).state_dict()
        assert ours["state"], f"{name} holds no Adam moments"
        assert ours["state"].keys() == theirs["state"].keys()
        for key, moments in theirs["state"].items():
            assert all(th.equal(ours["state"][key][k], v) for k, v in moments.items() if isinstance(v, th.Tensor))

    # An older cache file (weights alone) still loads, with fresh optimizers.
    (path,) = (in_process / "cache").glob("*.pt")
    th.save(th.load(path, weights_only=True)["policy"], path)
    older = model()
    assert critic_cache.pretrain_or_load_critic(older, in_process / "cache", "d", 0)
    assert not recursive_getattr(older, names[0]).state_dict()["state"]
    ours, theirs = older.policy.state_dict(), trained.policy.state_dict()
    assert all(th.equal(ours[k], theirs[k]) for k in ours if k.startswith("critic."))


def test_a_timed_critic_without_its_cpu_record_is_refused_and_kept(in_process):
    """A run under a CPU budget is charged the cached critic's CPU time; without its record it cannot be."""
    from sb3_adt.benchmark import critic_cache, training
    from sb3_adt.benchmark.budget import CPUClock
    from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, import_object, load_offline_data

    suite = SUITES["smoke"]
    spec = suite.datasets["stitch"]
    data, _, _ = load_offline_data(spec)
    kwargs = training.build_kwargs(suite, "iql", spec, 0)

    def run() -> bool:
        model = import_object(ALGORITHMS["iql"].path)(dataset=data, **kwargs)
        return critic_cache.pretrain_or_load_critic(model, in_process / "cache", "d", 0, CPUClock(10.0, (1.0,)), 0.2)

    assert not run()
    assert run()  # charged from the record beside it
    (record,) = (in_process / "cache").glob("*.json")
    (path,) = (in_process / "cache").glob("*.pt")
    record.unlink()
    kept = path.read_bytes()
    with pytest.raises(ValueError, match=r"no record of the CPU time.*put that file back.*or delete"):
        run()
    assert path.read_bytes() == kept and not list((in_process / "cache").glob("*.lock"))
