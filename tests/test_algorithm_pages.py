"""
The algorithm pages (docs/modules) say what SB3's pages say: a "Can I use?" table of spaces whose ticks are what the
package's space checks accept, the paper and the authors' code, and a Results section that points at RESULTS.md.
"""

import pathlib
import re

import numpy as np
import pytest
from gymnasium import spaces

from sb3_adt.common.validation import check_spaces
from sb3_adt.gadt.policies import check_goal_space

MODULES = pathlib.Path(__file__).resolve().parent.parent / "docs" / "modules"
PAGES = {"vadt": False, "dt": False, "iql": False, "gadt": True, "hiql": True}  # page -> needs goal dicts
BOX = spaces.Box(-1.0, 1.0, (3,), np.float32)
GOAL = spaces.Box(-5.0, 5.0, (2,), np.float64)
SPACES = {
    "Box": BOX,
    "Discrete": spaces.Discrete(3),
    "MultiDiscrete": spaces.MultiDiscrete([2, 3]),
    "MultiBinary": spaces.MultiBinary(3),
    "Dict": spaces.Dict({"observation": BOX, "achieved_goal": GOAL, "desired_goal": GOAL}),
}
TICK, CROSS = "✔️", "❌"


def can_i_use(text: str) -> dict[str, tuple[str, str]]:
    """The rows of the page's "Can I use?" simple table: space -> (action mark, observation mark)."""
    section = text.split("Can I use?\n----------\n", 1)[1].split("\n-------", 1)[0]
    rows = re.search(r"^=+ =+ =+\nSpace\s+Action\s+Observation\n=+ =+ =+\n(.*?)\n=+ =+ =+$", section, re.M | re.S)
    assert rows, "no space table in the Can I use? section"
    table = {}
    for line in rows.group(1).splitlines():
        space, action, observation = line.split()
        table[space] = (action, observation)
    return table


def accepts(check, *args) -> bool:
    try:
        check(*args)
    except ValueError:
        return False
    return True


@pytest.mark.parametrize("page", list(PAGES))
def test_can_i_use_table_is_what_the_checks_accept(page):
    table = can_i_use((MODULES / f"{page}.rst").read_text())
    assert set(table) == set(SPACES)
    for name, space in SPACES.items():
        action, observation = table[name]
        assert action in (TICK, CROSS) and observation in (TICK, CROSS)
        # Each kind of space on its own side, the other side a space the package takes.
        assert (action == TICK) == accepts(check_spaces, SPACES["Dict"] if PAGES[page] else BOX, space, "test")
        observed = accepts(check_spaces, space, BOX, "test") and (
            not PAGES[page] or accepts(check_goal_space, space, "test")
        )
        assert (observation == TICK) == observed, (page, name)


@pytest.mark.parametrize("page", list(PAGES))
def test_pages_link_the_paper_and_the_code_and_point_at_the_results(page):
    text = (MODULES / f"{page}.rst").read_text()
    assert "https://arxiv.org/abs/2311.00267" in text and "Ma et al., ICML 2024" in text
    assert "https://github.com/mamengyiyi/Autotuned-Decision-Transformer" in text
    results = re.search(r"^Results[^\n]*\n-+\n(.*?)(?=^\S[^\n]*\n-+\n)", text, re.M | re.S)
    assert results and "RESULTS.md" in results.group(1)
    assert ".. image::" not in results.group(1) and ".. figure::" not in results.group(1)
