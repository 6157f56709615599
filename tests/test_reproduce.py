"""A kept run is reproduced, to every digit, from the commit its result records (studies/reproduce.py)."""

import json

import pytest

from sb3_adt.benchmark.runner import run_benchmark

from helpers import load_study


def _reproduce_module():
    return load_study("reproduce")


@pytest.mark.slow
def test_a_kept_run_is_reproduced_from_its_commit_and_a_changed_one_is_caught(tmp_path, monkeypatch):
    minari = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari))
    out = tmp_path / "out"
    run_benchmark("smoke", ["iql"], ["stitch"], seeds=1, out=out, progress=False, use_ray=False)
    path = out / "runs" / "iql" / "stitch" / "seed_0" / "result.json"
    kept = json.loads(path.read_text())
    assert kept["provenance"]["commit"]
    if not kept["provenance"]["clean"]:
        pytest.skip("the checkout has uncommitted changes to sb3_adt/: a run made from it names no commit's code")
    reproduce = _reproduce_module().reproduce
    status, line = reproduce(path, "smoke", str(minari))
    assert status == 0, line
    # A kept return one ulp off is not the run the commit makes.
    kept["mean_returns"][-1] = kept["mean_returns"][-1] + abs(kept["mean_returns"][-1]) * 1e-15 + 1e-300
    path.write_text(json.dumps(kept))
    status, line = reproduce(path, "smoke", str(minari))
    assert status == 1 and "differs" in line
    # A result without a commit cannot be reproduced from its record, and says so.
    kept["provenance"].pop("commit")
    path.write_text(json.dumps(kept))
    assert reproduce(path, "smoke", str(minari))[0] == 2
