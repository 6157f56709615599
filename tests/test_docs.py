"""
The documentation works as written: every page's Python examples run, in order, in a fresh process (with tiny
budgets, as the README's do in test_readme.py), and the Sphinx site builds with warnings as errors.
"""

import dataclasses
import json
import os
import pathlib
import re
import subprocess
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"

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

_DIRECTIVE = re.compile(r"^(\s*)\.\. code-block::\s*(\S*)\s*$")


def code_blocks(text: str) -> list[tuple[str, str]]:
    """The ``.. code-block::`` directives of a reStructuredText page: (language, dedented body), in order."""
    lines = text.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        match = _DIRECTIVE.match(lines[i])
        i += 1
        if not match:
            continue
        indent = len(match.group(1))
        while i < len(lines) and re.match(r"^\s+:[\w-]+:", lines[i]):  # the directive's options
            i += 1
        body = []
        while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > indent):
            body.append(lines[i])
            i += 1
        blocks.append((match.group(2), textwrap.dedent("\n".join(body)).strip("\n") + "\n"))
    return blocks


def prose(text: str) -> str:
    """A page without its code blocks (the directive and its indented body)."""
    kept, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        match = _DIRECTIVE.match(lines[i])
        if not match:
            kept.append(lines[i])
            i += 1
            continue
        indent, i = len(match.group(1)), i + 1
        while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > indent):
            i += 1
    return "\n".join(kept)


def pages() -> list[pathlib.Path]:
    return sorted(p for p in DOCS.rglob("*.rst") if "_build" not in p.parts)


def python_pages() -> list[pathlib.Path]:
    return [p for p in pages() if any(language == "python" for language, _ in code_blocks(p.read_text()))]


def behavior_dir() -> pathlib.Path | None:
    """The folder of the MuJoCo behavior files (SB3 policies, the Hopper replay buffer), if this machine has one."""
    candidates = [os.environ.get("SB3_ADT_BEHAVIOR_DIR"), ROOT.parent / "shared" / "behavior", "/work/shared/behavior"]
    for candidate in candidates:
        if candidate and (pathlib.Path(candidate) / "hopper-medium-replay.npz").is_file():
            return pathlib.Path(candidate)
    return None


def setup_pictures(cwd: pathlib.Path) -> None:
    """The pictures page reads a behavior folder (Hopper medium-replay) and a benchmark output folder."""
    source = behavior_dir()
    if source is None:
        pytest.skip("no MuJoCo behavior files (hopper-medium-replay.npz) on this machine")
    (cwd / "behavior").symlink_to(source, target_is_directory=True)
    from sb3_adt.benchmark.training import RunResult

    runs = [
        RunResult(algorithm, dataset, f"bench/{dataset}-v0", seed, steps=[1000, 2000, 3000],
                  mean_returns=[10.0 * seed + i for i in range(3)], normalized=[20.0 + seed + i for i in range(3)])
        for algorithm in ("vadt", "iql") for dataset in ("stitch", "pointmaze-medium") for seed in range(2)
    ]  # fmt: skip
    out = cwd / "benchmark_results" / "cpu"
    out.mkdir(parents=True)
    (out / "results.json").write_text(json.dumps([dataclasses.asdict(run) for run in runs]))


SETUP = {"guide/pictures.rst": setup_pictures}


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
        SETUP[name](cwd)
    code = "\n".join(body for language, body in code_blocks(page.read_text()) if language == "python")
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


#: A stated run time: "about 3 min", "under 40 s", "about 1.5 h" (measured by ``speed/doc_snippet_times.py``).
RUN_TIME = re.compile(r"\b(about|under) \d+(\.\d+)? (s|min|h)\b")


def test_pages_that_train_state_how_long_their_examples_run():
    # Budgets differ by orders of magnitude between pages (seconds of critic to a quarter of an hour), and a
    # reader copying an example should know which before running it.
    silent = []
    for page in python_pages():
        text = page.read_text()
        code = "\n".join(body for language, body in code_blocks(text) if language == "python")
        if ".learn(" in code and not RUN_TIME.search(prose(text)):
            silent.append(str(page.relative_to(DOCS)))
    assert not silent, f"pages whose examples train without a stated run time: {silent}"
