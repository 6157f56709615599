"""A study's probe, registered in the driver only, runs on Ray's workers: the runner sends each run its spec."""

import dataclasses

import pytest

from sb3_adt.benchmark.runner import run_benchmark
from sb3_adt.benchmark.suites import ALGORITHMS


@pytest.mark.slow
def test_a_probe_registered_in_the_driver_runs_on_a_ray_worker(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    probe = dataclasses.replace(ALGORITHMS["iql"], kwargs={"batch_size": 8}, description="a probe of this test")
    monkeypatch.setitem(ALGORITHMS, "iql-test-probe", probe)
    (result,) = run_benchmark("smoke", ["iql-test-probe"], ["stitch"], seeds=1, out=tmp_path / "out", progress=False,
                              num_cpus=1)  # fmt: skip
    assert result.error is None, result.error
    assert result.algorithm == "iql-test-probe" and result.steps
