"""
How long each documentation page's Python examples take at the budgets the page gives (the test suite runs them
at tiny budgets, ``tests/test_docs.py``): the figures behind the run times the pages state.

Each page runs in a fresh process with one torch thread, in a temporary folder and Minari storage, as the docs test
runs it but unshortened. The figure is the process's CPU time (user + system), which on one thread is close to the
wall time of an otherwise idle core and, unlike wall time, does not grow when other work shares the machine.

With ``--fractions a b`` each page runs twice, with its gradient-step budgets (``critic_steps``, ``learn(n)``,
``total_timesteps``, ``steps = n``) cut to the fractions ``a`` and ``b`` and everything else (datasets,
evaluations) as written, and the full budget's time is extrapolated on the line through the two: the steps' cost is
linear in their number, the rest is the same in both runs. It takes ``a + b`` of the full run's time.

    python speed/doc_snippet_times.py                                  # every page, full budgets
    python speed/doc_snippet_times.py --fractions 0.05 0.1             # every page, extrapolated
    python speed/doc_snippet_times.py guide/quickstart.rst             # some pages
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import resource
import subprocess
import sys
import tempfile
import time

from sb3_adt.common.precision import cpu_model

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "docs"))

from snippets import DOCS, SETUP, SetupUnavailable, python_code, python_pages  # noqa: E402

PRELUDE = "import torch; torch.set_num_threads(1)\n"
#: The gradient-step budgets of the pages' examples, as ``--fractions`` scales them.
#: The warm-up and the callbacks' frequencies are scaled with them, so that they fall where they did relative to
#: each run (exact resume needs the warm-up's end, a checkpoint its frequency).
BUDGETS = [r"(critic_steps=)([\d_]+)", r"(total_timesteps=)([\d_]+)", r"(\.learn\()([\d_]+)(?=[,)])",
           r"(?m)(^\s*steps = )([\d_]+)$", r"(warmup_steps=)([\d_]+)", r"(save_freq=)([\d_]+)",
           r"(eval_freq=)([\d_]+)"]  # fmt: skip


def scale_budgets(code: str, fraction: float) -> str:
    """``code`` with every gradient-step budget multiplied by ``fraction`` (at least 2 steps; a warm-up at least 1)."""
    for pattern in BUDGETS:
        least = 2 if "steps" in pattern or "learn" in pattern else 1
        code = re.sub(pattern, lambda m, least=least: f"{m.group(1)}{max(least, round(int(m.group(2)) * fraction))}",
                      code)  # fmt: skip
    return code


def time_page(page: pathlib.Path, fraction: float = 1.0) -> tuple[float, float, int]:
    """(CPU seconds, wall seconds, return code) of one page's examples, run in order in a fresh process."""
    name = page.relative_to(DOCS).as_posix()
    code = python_code(page)
    if fraction != 1.0:
        code = scale_budgets(code, fraction)
    with tempfile.TemporaryDirectory() as tmp:
        cwd = pathlib.Path(tmp) / "cwd"
        cwd.mkdir()
        if name in SETUP:
            try:
                SETUP[name](cwd)
            except SetupUnavailable as missing:
                print(f"{name} skipped: {missing}", file=sys.stderr)
                return 0.0, 0.0, -1
        env = {**os.environ, "MINARI_DATASETS_PATH": str(pathlib.Path(tmp) / "minari"), "MPLBACKEND": "Agg",
               "OMP_NUM_THREADS": "1"}  # fmt: skip
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", PRELUDE + code], cwd=cwd, env=env, capture_output=True,
                              text=True)  # fmt: skip
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        print(f"{name} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return cpu, wall, proc.returncode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pages", nargs="*", help="pages relative to docs/ (default: every page with Python examples)")
    parser.add_argument(
        "--fractions",
        nargs=2,
        type=float,
        metavar=("A", "B"),
        help="run each page at these fractions of its step budgets and extrapolate to the full one",
    )
    args = parser.parse_args()
    pages = [DOCS / p for p in args.pages] if args.pages else python_pages()
    print(f"CPU: {cpu_model()}, 1 torch thread")
    if args.fractions is None:
        print("| page | CPU time | wall time |\n|---|---|---|")
    else:
        a, b = args.fractions
        print(f"| page | CPU time at {a:g} / {b:g} of the budget | full budget, extrapolated |\n|---|---|---|")
    for page in pages:
        name = page.relative_to(DOCS).as_posix()
        if args.fractions is None:
            cpu, wall, rc = time_page(page)
            status = "" if rc == 0 else f" (failed, rc {rc})"
            print(f"| {name} | {cpu / 60:.1f} min | {wall / 60:.1f} min{status} |", flush=True)
            continue
        (cpu_a, _, rc_a), (cpu_b, _, rc_b) = time_page(page, a), time_page(page, b)
        full = cpu_a + (cpu_b - cpu_a) / (b - a) * (1.0 - a)
        status = "" if rc_a == rc_b == 0 else " (failed)"
        print(f"| {name} | {cpu_a:.0f} s / {cpu_b:.0f} s | {full / 60:.1f} min{status} |", flush=True)


if __name__ == "__main__":
    main()
