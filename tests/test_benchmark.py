"""The benchmark runner: the smoke suite end to end through Ray, the table, and V-ADT against DT on stitching."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import torch as th

from sb3_adt.benchmark.report import diagnostics_table, markdown_table
from sb3_adt.benchmark.runner import RunResult, build_kwargs
from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, algorithm_applies, import_object


def assert_arguments_accepted(name, spec):
    """Every argument a suite gives algorithm ``name`` is a constructor argument of its class (or a base's)."""
    import inspect

    cls = import_object(spec.path)
    accepted = set()
    for klass in cls.__mro__:
        if "__init__" in klass.__dict__:
            accepted |= set(inspect.signature(klass.__init__).parameters)
    for suite in SUITES.values():
        for dataset in suite.datasets.values():
            if algorithm_applies(name, dataset):
                unknown = set(build_kwargs(suite, name, dataset, 0)) - accepted
                assert not unknown, (name, unknown)


def test_every_algorithm_gets_arguments_its_class_accepts():
    for name, spec in ALGORITHMS.items():
        if not spec.peer:  # a peer is a function of sb3_adt.benchmark.peers, given the settings as a dict
            assert_arguments_accepted(name, spec)


def test_markdown_table_mean_and_std_over_seeds():
    results = [RunResult("vadt", "stitch", "x", s, final_normalized=v, final_return=v) for s, v in enumerate([80, 90])]
    results.append(RunResult("dt", "stitch", "x", 0, final_normalized=None, final_return=-3.0))
    results.append(RunResult("iql", "stitch", "x", 0, error="boom"))
    table = markdown_table(results, "test")
    assert "| dataset | vadt | dt | iql |" in table
    assert "85.0 ± 5.0" in table and "-3.0 *" in table and "(1 failed)" in table


def test_no_kept_result_has_an_evaluation_closing_a_remainder_chunk():
    """
    Evaluated at 6666, 13332, 19998 and 20000 (``total // n`` left a 2-step chunk), a run counts its last policy twice
    over its evaluations, on other reset states than the other runs' last: the kept d3rlpy IQL runs were repaired
    once (studies/repair_remainder_evaluations.py), and no kept result may have such an evaluation.
    """
    root = pathlib.Path(__file__).resolve().parent.parent / "benchmark_results"
    paths = sorted(root.glob("**/runs/*/*/seed_*/result.json"))
    assert len(paths) > 100  # the kept grids are there
    remainders = []
    for path in paths:
        result = json.loads(path.read_text())
        steps = result["steps"]
        if len(steps) >= 3 and steps[-1] - steps[-2] < 0.5 * (steps[-2] - steps[-3]):
            remainders.append(f"{path.relative_to(root)}: {steps}")
        if "repaired" in result:  # the evaluation at 19998 is the final one
            assert result["final_returns"] == [result["mean_returns"][-1]] == [result["final_return"]], path
    assert not remainders, "\n".join(remainders)


def test_diagnostics_table_marks_a_number_without_rows_instead_of_printing_nan():
    # The stitch task's episodes all end by truncation within 3 / (1 - gamma) steps: no row has a Monte Carlo
    # return to compare V with, so the run's diagnostics have no v_vs_mc.
    short = {"weights": {"ess": 0.03, "clipped_frac": 0.01}, "beta_advantage_std": 12.0}
    full = {**short, "v_vs_mc": {"corr": 0.8, "v_minus_mc_mean": -2.5}, "actor_fit": {"weighted_mse": 0.1}}
    results = [
        RunResult("vadt", "stitch", "x", 0, diagnostics=short),
        RunResult("vadt", "hopper", "y", 0, diagnostics=full),
    ]
    rows = {line.split(" | ")[0]: line for line in diagnostics_table(results).splitlines()}
    assert "nan" not in rows["| stitch"]
    assert rows["| stitch"] == "| stitch | vadt | - | - | 12.00 | 0.030 | 0.0100 | - | - |"
    assert rows["| hopper"] == "| hopper | vadt | 0.80 | -2.50 | 12.00 | 0.030 | 0.0100 | - | 0.100 |"


def test_the_results_page_keeps_its_findings_right_after_the_title(tmp_path):
    from sb3_adt.benchmark.report import FINDINGS_END, FINDINGS_START, NOTES_MARKER, write_results_page

    # The grid's report files, written by the report's own functions from two runs.
    out = tmp_path / "out"
    out.mkdir()
    results = [RunResult("vadt", "stitch", "x", s, final_normalized=v, final_return=v) for s, v in enumerate([80, 90])]
    (out / "table.md").write_text(markdown_table(results, "smoke"))
    (out / "table_evaluations.md").write_text(markdown_table(results, "smoke", over_evaluations=True))
    (out / "diagnostics.md").write_text(diagnostics_table(results))
    page = tmp_path / "RESULTS.md"
    write_results_page(out, page, "smoke", "python -m sb3_adt.benchmark --suite smoke")
    assert FINDINGS_START not in page.read_text()  # a new page has no findings to keep
    findings = f"{FINDINGS_START}\n## What the results say\n\nV-ADT leads on stitch.\n{FINDINGS_END}"
    title, rest = page.read_text().split("\n", 1)
    page.write_text(f"{title}\n\n{findings}\n{rest}\nWhy: the value prompt.\n")
    for _ in range(2):  # a regeneration keeps them, and does not copy them twice
        write_results_page(out, page, "smoke", "python -m sb3_adt.benchmark --suite smoke")
        text = page.read_text()
        assert text.startswith(f"# Results: the `smoke` suite\n\n{findings}\n")
        assert text.count(FINDINGS_START) == 1 and text.index(findings) < text.index("## Scores") < text.index("85.0")
        assert text.split(NOTES_MARKER, 1)[1].strip() == "Why: the value prompt."


def test_smoke_suite_writes_table_plots_and_results(tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "SB3_ADT_TEST_THREADS": "1", "RAY_DEDUP_LOGS": "0"}
    proc = subprocess.run(
        [sys.executable, "-m", "sb3_adt.benchmark", "--suite", "smoke", "--out", str(out), "--num-cpus", "2",
         "--minari-root", str(tmp_path / "minari")],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in ("table.md", "learning_curves.png", "results.json", "results.csv", "curves.csv"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())
    suite = SUITES["smoke"]
    assert len(results) == len(suite.datasets) * len(suite.algorithms)
    for r in results:
        assert r["error"] is None and r["final_normalized"] is not None
        assert r["steps"][-1] == suite.steps and len(r["steps"]) == suite.steps // suite.eval_freq
        assert (out / "runs" / r["algorithm"] / r["dataset"] / "seed_0" / "progress.csv").is_file()
        kept = json.loads((out / "runs" / r["algorithm"] / r["dataset"] / "seed_0" / "result.json").read_text())
        # The kept file says when and on what it was made, since the results page no longer does.
        assert kept["provenance"]["versions"]["torch"] == th.__version__
        assert kept["provenance"]["cpu"] and kept["provenance"]["date"][:4].isdigit()
        assert len(kept["provenance"]["load_average"]) == 3
    table = (out / "table.md").read_text()
    assert all(f"| {d} |" in table for d in suite.datasets)
    assert "[benchmark] 6/6" in proc.stdout + proc.stderr  # progress lines


@pytest.mark.slow
def test_vadt_beats_dt_on_the_stitching_task(tmp_path):
    """The paper's central claim on the stitching task: V-ADT clearly above DT (the quick suite's budget)."""
    from sb3_adt.benchmark.runner import run_benchmark

    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "minari")
    results = run_benchmark("quick", ["vadt", "dt"], ["stitch"], seeds=2, out=tmp_path / "out", num_cpus=2,
                            progress=False)  # fmt: skip
    scores = {a: np.mean([r.final_normalized for r in results if r.algorithm == a]) for a in ("vadt", "dt")}
    assert scores["vadt"] > scores["dt"] + 20, scores


def test_without_ray_the_runs_go_one_after_another_in_process(tmp_path):
    """Ray comes with the `extra` install; without it the benchmark runs in-process and says how to parallelize."""
    out = tmp_path / "out"
    code = (
        "import sys; sys.modules['ray'] = None  # as if Ray were not installed: `import ray` raises ImportError\n"
        "from sb3_adt.benchmark.__main__ import main\n"
        f"sys.exit(main(['--suite', 'smoke', '--datasets', 'stitch', '--out', {str(out)!r}, "
        f"'--minari-root', {str(tmp_path / 'minari')!r}]))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "SB3_ADT_TEST_THREADS": "1"})  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "one after another in this process (Ray is not installed" in proc.stdout
    results = json.loads((out / "results.json").read_text())
    assert len(results) == len(SUITES["smoke"].algorithms) and all(r["error"] is None for r in results)


def test_the_results_page_refuses_to_overwrite_a_page_it_did_not_write(tmp_path):
    from sb3_adt.benchmark.report import write_results_page

    page = tmp_path / "RESULTS.md"
    page.write_text("# Results: which algorithm for your data\n\nA page written by hand.\n")
    with pytest.raises(ValueError, match="not a results page"):
        write_results_page(tmp_path, page, "cpu", "python -m sb3_adt.benchmark --suite cpu")
    assert page.read_text() == "# Results: which algorithm for your data\n\nA page written by hand.\n"
