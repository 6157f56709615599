"""
Optional dependencies are checked before the work: each command without its extra says which extra it needs. The
libraries are made absent in a subprocess (``sys.modules[name] = None`` makes ``import name`` raise ImportError).
"""

import configparser
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def run_without(modules: list[str], code: str, tmp_path: pathlib.Path) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh Python where ``modules`` cannot be imported; stdout and stderr in order."""
    absent = "".join(f"sys.modules[{name!r}] = None; " for name in modules)
    return subprocess.run(
        [sys.executable, "-c", f"import sys; {absent}\n{code}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, timeout=600, cwd=tmp_path, env={**os.environ, "SB3_ADT_TEST_THREADS": "1"},
    )  # fmt: skip


def test_benchmark_without_matplotlib_says_so_first_and_writes_the_tables(tmp_path):
    out, page = tmp_path / "out", tmp_path / "RESULTS.md"
    code = (
        "from sb3_adt.benchmark.__main__ import main\n"
        f"sys.exit(main(['--suite', 'smoke', '--datasets', 'stitch', '--algos', 'dt', '--out', {str(out)!r}, "
        f"'--minari-root', {str(tmp_path / 'minari')!r}, '--results-md', {str(page)!r}]))"
    )
    proc = run_without(["matplotlib", "ray"], code, tmp_path)
    output = proc.stdout
    assert proc.returncode == 0, output[-4000:]
    assert "Traceback" not in output
    said = "[benchmark] matplotlib is not installed"
    assert said in output and "sb3_adt[plots]" in output
    # Said before the first run: the runner prints "N runs ..." before it trains anything.
    assert output.index(said) < output.index("[benchmark] 1 runs")
    for name in ("table.md", "results.json", "results.csv", "curves.csv", "diagnostics.md"):
        assert (out / name).is_file(), name
    assert not (out / "learning_curves.png").exists()
    assert json.loads((out / "results.json").read_text())[0]["error"] is None
    assert "sb3_adt[plots]" in page.read_text() and "![learning curves]" not in page.read_text()


def test_zoo_without_rl_zoo3_is_one_line_naming_the_extra(tmp_path):
    code = "from sb3_adt.zoo.launcher import main\nsys.exit(main(['train', '--algo', 'vadt', '--env', 'Pendulum-v1']))"
    proc = run_without(["rl_zoo3"], code, tmp_path)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stdout and "ModuleNotFoundError" not in proc.stdout
    # Only the last line is ours: where the legacy gym package is installed, importing SB3 prints gym's banner first.
    assert proc.stdout.strip().splitlines()[-1] == "python -m sb3_adt.zoo needs rl-zoo3: pip install 'sb3_adt[zoo]'"
    assert sum("rl-zoo3" in line or "rl_zoo3" in line for line in proc.stdout.splitlines()) == 1


def test_tensorboard_extra_does_not_pull_ray_and_extra_still_has_everything():
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    extras = {
        name: {line.strip() for line in value.splitlines() if line.strip()}
        for name, value in config["options.extras_require"].items()
    }
    assert extras["tensorboard"] == {"tensorboard"}
    assert not any(req.startswith("ray") for req in extras["tensorboard"] | extras["plots"] | extras["zoo"])
    assert extras["zoo"] == {"rl_zoo3"} and "matplotlib" in extras["plots"] and "ray[default]" in extras["benchmark"]
    # make install's `.[tests,extra,onnx]` keeps installing every optional package of the test suite.
    assert extras["tensorboard"] | extras["plots"] | extras["benchmark"] | extras["zoo"] <= extras["extra"]
