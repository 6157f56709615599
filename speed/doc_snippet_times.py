"""
How long each documentation page's Python examples take at the budgets the page gives (the test suite runs them
at tiny budgets, ``tests/test_docs.py``): the figures behind the run times the pages state.

Each page runs in a fresh process with one torch thread, in a temporary folder and Minari storage, as the docs test
runs it but unshortened. The figure is the process's CPU time (user + system), which on one thread is close to the
wall time of an otherwise idle core and, unlike wall time, does not grow when other work shares the machine.

    python speed/doc_snippet_times.py                      # every page
    python speed/doc_snippet_times.py guide/quickstart.rst # some pages
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import resource
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from test_docs import DOCS, SETUP, code_blocks, python_pages  # noqa: E402

PRELUDE = "import torch; torch.set_num_threads(1)\n"


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or "unknown"
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    model = fields.get("Model name", "unknown").strip()
    return f"{model} (family {fields.get('CPU family', '?').strip()} model {fields.get('Model', '?').strip()})"


def time_page(page: pathlib.Path) -> tuple[float, float, int]:
    """(CPU seconds, wall seconds, return code) of one page's examples, run in order in a fresh process."""
    name = page.relative_to(DOCS).as_posix()
    code = "\n".join(body for language, body in code_blocks(page.read_text()) if language == "python")
    with tempfile.TemporaryDirectory() as tmp:
        cwd = pathlib.Path(tmp) / "cwd"
        cwd.mkdir()
        if name in SETUP:
            SETUP[name](cwd)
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
    args = parser.parse_args()
    pages = [DOCS / p for p in args.pages] if args.pages else python_pages()
    print(f"CPU: {cpu_model()}, 1 torch thread")
    print("| page | CPU time | wall time |\n|---|---|---|")
    for page in pages:
        cpu, wall, rc = time_page(page)
        status = "" if rc == 0 else f" (failed, rc {rc})"
        print(f"| {page.relative_to(DOCS).as_posix()} | {cpu / 60:.1f} min | {wall / 60:.1f} min{status} |", flush=True)


if __name__ == "__main__":
    main()
