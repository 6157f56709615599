"""RESULTS.md's generated block is what the kept runs give: no number on the page can go stale."""

from pathlib import Path

from helpers import load_study

ROOT = Path(__file__).resolve().parents[1]


def _page_module():
    return load_study("results_page")


def test_the_generated_block_of_results_md_recomputes_from_the_kept_runs():
    page = _page_module()
    block, table = page.generate()
    assert page.current_block((ROOT / "RESULTS.md").read_text()) == block, (
        "RESULTS.md's generated block differs from the kept runs: run `python studies/results_page.py`"
    )
    # Every cell of the headline stands on kept runs of 3 seeds or more.
    cells = [c for row in table.values() for c in row.values() if c is not None]
    assert cells and all(c["seeds"] >= 3 for c in cells)


def test_the_page_opens_with_the_recommendation_and_stays_short():
    text = (ROOT / "RESULTS.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 260
    assert next(i for i, line in enumerate(lines) if line.startswith("## Which algorithm for your data")) < 20


def test_no_kept_result_names_a_folder_of_the_machine_it_ran_on():
    import json

    def strings(value):
        if isinstance(value, str):
            yield value
        elif isinstance(value, dict):
            for item in value.values():
                yield from strings(item)
        elif isinstance(value, list):
            for item in value:
                yield from strings(item)

    absolute = [
        str(path.relative_to(ROOT))
        for path in (ROOT / "benchmark_results").glob("**/result.json")
        if any(s.startswith("/") for s in strings(json.loads(path.read_text())))
    ]
    assert not absolute, f"kept results with absolute paths (python studies/repair_log_dirs.py): {absolute[:5]}"
