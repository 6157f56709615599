"""
The documentation works as written: every page's Python examples run, in order, in a fresh process (with tiny
budgets, as the README's do in test_readme.py), and the Sphinx site builds with warnings as errors.
"""

import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "docs"))

from snippets import DOCS, SETUP, SetupUnavailable, code_blocks, pages, prose, python_code, python_pages  # noqa: E402

#: Budgets cut to seconds; everything else runs as the pages have it.
TINY = [
    (r"critic_steps=[\d_]+", "critic_steps=20"),
    (r"total_timesteps=[\d_]+", "total_timesteps=5"),
    (r"\.learn\([\d_]+(?=[,)])", ".learn(4"),
    (r"(?m)^(\s*)steps = [\d_]+$", r"\1steps = 4"),
    (r"n_steps=[\d_]+", "n_steps=3_000"),
    (r"n_eval_episodes=\d+", "n_eval_episodes=2"),
    (r"eval_freq=[\d_]+", "eval_freq=2"),
    (r"save_freq=[\d_]+", "save_freq=2"),
    (r"warmup_steps=[\d_]+", "warmup_steps=2"),
]

#: One torch thread, and the evaluation envs' episodes cut short; the pages' own code is otherwise unchanged.
PRELUDE = (
    "import torch; torch.set_num_threads(1)\n"
    "import gymnasium as _gym\n"
    "_make = _gym.make\n"
    "_gym.make = lambda *a, **k: _make(*a, **{'max_episode_steps': 10, **k})\n"
)

#: Languages of the code blocks: only ``python`` blocks are meant to run (and do, below).
LANGUAGES = {"python", "bash", "text", "bibtex"}


def test_code_blocks_have_known_languages():
    unknown = [
        (str(page.relative_to(DOCS)), language)
        for page in pages()
        for language, _ in code_blocks(page.read_text())
        if language not in LANGUAGES
    ]
    assert not unknown, f"code blocks that are neither run nor plain text: {unknown}"
    assert len(python_pages()) >= 10


@pytest.mark.parametrize("page", python_pages(), ids=lambda p: str(p.relative_to(DOCS)))
def test_page_examples_run_in_order(page, tmp_path):
    name = page.relative_to(DOCS).as_posix()
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    if name in SETUP:
        try:
            SETUP[name](cwd)
        except SetupUnavailable as missing:
            pytest.skip(str(missing))
    code = python_code(page)
    for pattern, replacement in TINY:
        code = re.sub(pattern, replacement, code)
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "minari"), "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-c", PRELUDE + code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert proc.returncode == 0, f"{name}:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"


def test_site_builds_without_warnings(tmp_path):
    pytest.importorskip("sphinx")
    pytest.importorskip("sphinx_rtd_theme")
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "-d", str(tmp_path / "doctrees"),
         str(DOCS), str(tmp_path / "html")],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, f"{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    assert (tmp_path / "html" / "index.html").is_file()


#: The run time a page states before its first example, in the one sentence that says what it is the time of,
#: measured by ``speed/doc_snippet_times.py``: "The examples of this page take about 4 min to run in order".
RUN_TIME = re.compile(r"The examples of this page take (about|under) \d+(\.\d+)? (s|min|h) to run in order")


def test_pages_that_train_state_how_long_their_examples_run():
    # Budgets differ by orders of magnitude between pages (seconds of critic to a quarter of an hour), and a
    # reader copying an example should know which before running it: once, above the first example.
    wrong = []
    for page in python_pages():
        text = page.read_text()
        if ".learn(" not in python_code(page):
            continue
        stated = list(RUN_TIME.finditer(" ".join(prose(text).split())))
        before_first = " ".join(text[: text.index(".. code-block:: python")].split())
        if len(stated) != 1 or not RUN_TIME.search(before_first):
            wrong.append(f"{page.relative_to(DOCS)} ({len(stated)} statements)")
    assert not wrong, f"pages whose examples train without one run time stated above the first: {wrong}"
