"""
The examples take ``--help`` (argparse), which returns at once without training, and state how long they run; and
sb3_adt/Stitch-v0 declares the render mode that SB3's make_vec_env asks for, so that making it does not warn.
"""

import pathlib
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

ROOT = pathlib.Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
#: How a run time is stated: "about 3 minutes", "2-4 min", "40 s", "seconds".
RUN_TIME = re.compile(r"\b(about|under|within)?\s*\d+(\.\d+)?(\s*-\s*\d+)?\s*(s|seconds?|min|minutes?|h|hours?)\b")


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda p: p.name)
def test_example_help_states_its_run_time_and_trains_nothing(example, tmp_path):
    proc = subprocess.run([sys.executable, str(example), "--help"], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("usage:"), proc.stdout[:500]
    assert RUN_TIME.search(proc.stdout), f"{example.name} --help does not say how long it runs:\n{proc.stdout}"
    assert not list(tmp_path.iterdir()), "--help wrote files: it ran the example"


def test_stitch_env_declares_the_render_mode_make_vec_env_asks_for():
    import sb3_adt.datasets  # noqa: F401  (registers sb3_adt/Stitch-v0)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's "not in the possible render_modes" warning becomes an error
        env = make_vec_env("sb3_adt/Stitch-v0", n_envs=2, seed=0)
    env.reset()
    first = env.get_images()
    env.step(np.tile([1.0, -1.0], (2, 1)).astype(np.float32))
    second = env.get_images()
    assert first[0].shape == (96, 96, 3) and first[0].dtype == np.uint8
    assert not np.array_equal(first[0], second[0])  # the point moved, and so did its picture
    env.close()
