"""Sphinx configuration of the sb3_adt documentation (``python -m sphinx -W -b html docs docs/_build/html``)."""

import os
import sys

# The package is imported from the checkout the docs live in, whether or not it is installed.
sys.path.insert(0, os.path.abspath(".."))

from sb3_adt.version import __version__  # noqa: E402

project = "sb3_adt"
author = "sb3_adt contributors"
copyright = "2024-2026, sb3_adt contributors"
version = __version__
release = __version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "sphinx.ext.mathjax",
]

# Type hints go into the parameter descriptions (the docstrings use Sphinx's ``:param:`` fields).
autodoc_typehints = "description"
autodoc_member_order = "bysource"
autodoc_default_options = {"show-inheritance": True}
autoclass_content = "class"
nitpicky = False

templates_path = []
exclude_patterns = ["_build"]
source_suffix = {".rst": "restructuredtext"}
root_doc = "index"
pygments_style = "sphinx"

html_theme = "sphinx_rtd_theme"
html_static_path = ["_static"]
html_title = f"sb3_adt {release}"
html_theme_options = {"navigation_depth": 3}
