"""
One-time repair of the kept results written before results named their folder relative to the repository: their
``log_dir`` held the absolute path of the machine they ran on. Each becomes the result's own folder, relative to the
repository's root (where the grids run from). Run once; a rerun changes nothing.

    python studies/repair_log_dirs.py
"""

from __future__ import annotations

import json
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    repaired = 0
    for path in sorted((ROOT / "benchmark_results").glob("**/result.json")):
        text = path.read_text()
        result = json.loads(text)
        if not os.path.isabs(result.get("log_dir", "")):
            continue
        result["log_dir"] = path.parent.relative_to(ROOT).as_posix()
        # The files' own layout (indent 1, as the runner writes them), so that the diff is the one line.
        path.write_text(json.dumps(result, indent=1))
        repaired += 1
    print(f"{repaired} kept result(s) now name their folder relative to the repository")


if __name__ == "__main__":
    main()
