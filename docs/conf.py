"""Sphinx configuration of the ehcama documentation (MyST Markdown pages and autodoc).

Build: ``sphinx-build -W --keep-going -b html docs docs/_build/html`` (tests/test_docs.py runs
the same build). ``docs/`` also holds the experiments' result files (``docs/results/**``) and
benchmark outputs; only the pages listed in ``include_patterns`` are sources, so none of those
files is read as a page except the generated results page ``results/converged/report.md``.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# the source tree, for a build from a checkout that was not installed (an installed ehcama wins
# only if it is the same tree; autodoc reads the docstrings of whatever it imports)
sys.path.insert(0, str(ROOT / "src"))
# importing ehcama sets THP_MEM_ALLOC_ENABLE for torch; the docs build has no use for it
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "0")

from ehcama import __version__  # noqa: E402

project = "ehcama"
author = "the ehcama authors"
copyright = "the ehcama authors"  # noqa: A001 - Sphinx's name for it
version = release = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

# Only these files are pages; everything else under docs/ (results, benchmark outputs, figures)
# is data that the pages link to or show.
include_patterns = [
    "index.md",
    "getting-started.md",
    "method.md",
    "performance.md",
    "performance-log.md",
    "development.md",
    "changelog.md",
    "guide/*.md",
    "howto/*.md",
    "api/*.md",
    "api/_autosummary/*.rst",
    "results.md",
    "results/converged/report.md",
]
exclude_patterns = ["_build"]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"

myst_enable_extensions = ["amsmath", "dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

autosummary_generate = True
# members defined in each module only: the packages re-export their modules' names in __all__,
# which would document each class twice (and make every cross-reference to it ambiguous)
autodoc_default_options = {"members": True, "show-inheritance": True, "ignore-module-all": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_class_signature = "separated"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True

# The optional adapters' libraries (``ehcama[benchmarl]``, ``ehcama[ray]``): mocked only where
# they are not installed, so that the API pages build from the ``docs`` extra alone.
autodoc_mock_imports = [
    name
    for name in ("ray", "benchmarl", "torchrl", "tensordict", "pettingzoo")
    if importlib.util.find_spec(name) is None
]

html_theme = "furo"
html_title = f"ehcama {release}"
html_static_path: list[str] = []

