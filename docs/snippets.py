"""
The documentation's pages and their code blocks, as ``tests/test_docs.py`` runs them and
``speed/doc_snippet_times.py`` times them (neither imports the other).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import textwrap
from collections.abc import Callable

DOCS = pathlib.Path(__file__).resolve().parent
ROOT = DOCS.parent

_DIRECTIVE = re.compile(r"^(\s*)\.\. code-block::\s*(\S*)\s*$")


class SetupUnavailable(RuntimeError):
    """What a page's examples read is not on this machine (the MuJoCo behavior files)."""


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


def python_code(page: pathlib.Path) -> str:
    """A page's Python examples, in order, as one script."""
    return "\n".join(body for language, body in code_blocks(page.read_text()) if language == "python")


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
        raise SetupUnavailable("no MuJoCo behavior files (hopper-medium-replay.npz) on this machine")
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


#: What a page's examples need in their folder before they run, by page (relative to docs/).
SETUP: dict[str, Callable[[pathlib.Path], None]] = {"guide/pictures.rst": setup_pictures}
