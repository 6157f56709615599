"""The training benchmark: its reference DT is a causal model, and a tiny run reports every figure."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch as th

SCRIPT = Path(__file__).resolve().parents[1] / "speed" / "bench_training.py"
TINY = [
    "--quick", "--d-model", "16", "--n-layers", "1", "--context-len", "4", "--batch-size", "8",
    "--critic-batch-size", "16", "--critic-net-arch", "16", "--hiql-batch-size", "16", "--hiql-net-arch", "16",
    "--dataset-steps", "3000", "--flatten-steps", "3000", "--predict-calls", "5", "--skip-compile",
]  # fmt: skip
ROWS = {
    "sb3_adt V-ADT actor step, fp32 (train_step)",
    "sb3_adt V-ADT actor step, bf16=True",
    "sb3_adt V-ADT actor step, compile=True",
    "sb3_adt V-ADT actor step, compile=True, bf16=True",
    "sb3_adt IQL critic update, compile=True",
    "sb3_adt HIQL critic update, compile=True",
    "sb3_adt HIQL critic update, compile=True, bf16=True",
    "reference CORL-style DT step (nn.MultiheadAttention, 3 tokens)",
    "d3rlpy DecisionTransformer update",
    "reference CORL-style DT step, vs the bf16 actor",
    "d3rlpy DecisionTransformer update, vs the bf16 actor",
    "d3rlpy trajectory sampling, per batch",
    "segment sampler, per batch",
    "sb3_adt IQL critic update (V-ADT pretraining)",
    "sb3_adt IQL critic update, bf16=True",
    "sb3_adt IQL baseline update (critic + actor)",
    "sb3_adt IQL baseline update, bf16=True",
    "d3rlpy IQL update (critic + actor)",
    "d3rlpy transition sampling, per batch",
    "sb3_adt HIQL critic update (G-ADT pretraining)",
    "sb3_adt HIQL critic update, bf16=True",
    "predict, 1 env, full context",
    "predict, 16 envs, full context",
    "onnxruntime OnnxPolicy.predict, 1 env, full context",
    "onnxruntime OnnxPolicy.predict, 16 envs, full context",
    "flatten 3,000-step Minari dataset (OfflineData.from_minari)",
}


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_training", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    # dataclasses look their module up in sys.modules while the script runs.
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_reference_dt_is_causal_and_reads_the_state_token(bench):
    th.manual_seed(0)
    model = bench.ReferenceDT(state_dim=3, action_dim=2, d_model=16, n_layers=2, n_heads=2, context_len=5,
                              max_timestep=50).eval()  # fmt: skip
    returns, states, actions = th.randn(2, 5, 1), th.randn(2, 5, 3), th.randn(2, 5, 2)
    timesteps, masks = th.arange(5).repeat(2, 1), th.ones(2, 5)
    with th.no_grad():
        base = model(returns, states, actions, timesteps, masks)
        # a_2 and everything after it may not reach the predictions of steps 0..2.
        later = actions.clone()
        later[:, 2:] += 1.0
        after = model(returns, states, later, timesteps, masks)
        moved_state = states.clone()
        moved_state[:, 2] += 1.0
        by_state = model(returns, moved_state, actions, timesteps, masks)
    assert base.shape == (2, 5, 2)
    assert th.allclose(base[:, :3], after[:, :3], atol=1e-6)
    assert not th.allclose(base[:, 3:], after[:, 3:])
    assert th.allclose(base[:, :2], by_state[:, :2], atol=1e-6)
    assert not th.allclose(base[:, 2], by_state[:, 2])


def test_reference_dt_right_padding_stays_finite_and_invisible(bench):
    th.manual_seed(0)
    model = bench.ReferenceDT(3, 2, 16, 1, 1, 4, 50).eval()
    returns, states, actions = th.randn(1, 4, 1), th.randn(1, 4, 3), th.randn(1, 4, 2)
    timesteps, masks = th.arange(4)[None], th.tensor([[1.0, 1.0, 0.0, 0.0]])
    with th.no_grad():
        out = model(returns, states, actions, timesteps, masks)
        padded = states.clone()
        padded[:, 2:] = 100.0
        moved = model(returns, padded, actions, timesteps, masks)
    assert th.isfinite(out).all()
    assert th.allclose(out[:, :2], moved[:, :2], atol=1e-6)


def test_verdicts_follow_their_rules_on_made_up_timings(bench):
    """The pass/fail rules themselves: a speedup at or above its target passes, a time at or above its limit fails."""
    slow, fast = bench.Figure("slow", 9.0, "ms"), bench.Figure("fast", 3.0, "ms")
    row = bench.Figure("row", 3.0, "ms")
    bench.speedup(row, slow, fast, 3.0, ">= 3x")
    assert (row.ratio, row.passed, row.target) == (3.0, True, ">= 3x")
    bench.speedup(row, slow, bench.Figure("fast", 3.1, "ms"), 3.0, ">= 3x")
    assert row.ratio == pytest.approx(9.0 / 3.1) and row.passed is False
    # A reference that was not measured gives no verdict, and says why.
    missing = bench.Figure("row", 3.0, "ms")
    bench.speedup(missing, bench.Figure("d3rlpy", None, "ms", note="d3rlpy not installed"), fast, 2.0, ">= 2x")
    assert (missing.ratio, missing.passed, missing.note) == (None, None, "d3rlpy not installed")
    quick, limit, late = bench.Figure("a", 0.99, "ms"), bench.Figure("b", 1.0, "ms"), bench.Figure("c", 1.5, "ms")
    for figure in (quick, limit, late):
        bench.below(figure, 1.0)
    assert [quick.passed, limit.passed, late.passed] == [True, False, False]
    assert late.ratio == pytest.approx(1.5) and late.target == "< 1 ms"
    table = bench.format_table([quick, late, missing]).splitlines()
    assert table[2].endswith("pass") and table[3].endswith("FAIL") and table[4].endswith("d3rlpy not installed")


def test_tiny_run_without_d3rlpy_reports_every_figure(bench, tmp_path, monkeypatch, capsys):
    # A None entry makes `import d3rlpy` fail as on a machine without it.
    monkeypatch.setitem(sys.modules, "d3rlpy", None)
    out = tmp_path / "training.json"
    bench.main([*TINY, "--json", str(out)])
    printed = capsys.readouterr().out
    report = json.loads(out.read_text())
    figures = {f["name"]: f for f in report["figures"]}
    assert set(figures) == ROWS
    for name, figure in figures.items():
        if name.startswith("d3rlpy"):
            assert figure["value"] is None and figure["note"] == "d3rlpy not installed"
        elif "compile=True" in name:
            assert figure["value"] is None and figure["note"] == "compile skipped (--skip-compile)"
        else:
            assert figure["value"] > 0, name
    # Comparisons with d3rlpy are not judged without it; those with the CORL-style reference are.
    assert figures["sb3_adt IQL critic update (V-ADT pretraining)"]["passed"] is None
    assert isinstance(figures["reference CORL-style DT step (nn.MultiheadAttention, 3 tokens)"]["ratio"], float)
    assert isinstance(figures["reference CORL-style DT step, vs the bf16 actor"]["passed"], bool)
    assert figures["segment sampler, per batch"]["ratio_unit"] == "% of actor step"
    assert figures["sb3_adt HIQL critic update, bf16=True"]["ratio_unit"] == "x fp32"
    assert "d3rlpy not installed" in printed and "pass/fail" in printed
    # Every verdict follows its rule from the run's own timings.
    actor = figures["sb3_adt V-ADT actor step, fp32 (train_step)"]["value"]
    bf16 = figures["sb3_adt V-ADT actor step, bf16=True"]["value"]
    corl = figures["reference CORL-style DT step (nn.MultiheadAttention, 3 tokens)"]
    assert corl["ratio"] == pytest.approx(corl["value"] / actor) and corl["passed"] == (corl["ratio"] >= 3.0)
    against_bf16 = figures["reference CORL-style DT step, vs the bf16 actor"]
    assert against_bf16["ratio"] == pytest.approx(corl["value"] / bf16)
    assert against_bf16["passed"] == (against_bf16["ratio"] >= 3.0)
    sampler = figures["segment sampler, per batch"]
    assert sampler["ratio"] == pytest.approx(100 * sampler["value"] / actor)
    assert sampler["passed"] == (sampler["ratio"] < 2.0)
    for name, limit in [("predict, 1 env, full context", 1.0), ("predict, 16 envs, full context", 3.0),
                        ("flatten 3,000-step Minari dataset (OfflineData.from_minari)", 5.0)]:  # fmt: skip
        assert figures[name]["passed"] == (figures[name]["value"] < limit), name
    assert report["machine"]["torch"] == th.__version__
    assert report["config"]["hiql_net_arch"] == [16]


def test_tiny_run_with_d3rlpy_times_its_updates(bench, tmp_path):
    pytest.importorskip("d3rlpy")
    out = tmp_path / "training.json"
    bench.main([*TINY, "--json", str(out)])
    figures = {f["name"]: f for f in json.loads(out.read_text())["figures"]}
    for name in ("d3rlpy DecisionTransformer update", "d3rlpy IQL update (critic + actor)"):
        assert figures[name]["value"] > 0
    assert isinstance(figures["d3rlpy DecisionTransformer update"]["passed"], bool)
    assert isinstance(figures["d3rlpy DecisionTransformer update, vs the bf16 actor"]["passed"], bool)
    assert isinstance(figures["sb3_adt IQL baseline update (critic + actor)"]["ratio"], float)
    bf16 = figures["sb3_adt IQL critic update, bf16=True"]
    assert isinstance(bf16["passed"], bool) and bf16["note"].endswith("x fp32"), bf16
