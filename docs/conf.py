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


# Docstring markup fixed at build time, in modules that are not edited from the docs side: each
# entry is (module, the text as written, the text rendered), matched exactly (across lines too).
# Narrow on purpose: one module, one exact string, so that any other markup problem still fails
# the build, and an entry whose text has changed since is a no-op.
DOCSTRING_FIXES = {
    # an inline literal followed by "(" is not closed for docutils
    "ehcama.experiments.results": [
        ("``ablation_curves.csv``(ablation only)", "``ablation_curves.csv`` (ablation only)")
    ],
    # a one-line entry after a definition-list item ends the list without a blank line
    "ehcama.experiments.report": [("\n``report_profile.png`` ", "\n\n``report_profile.png`` ")],
}


def _fix_docstring(app, what, name, obj, options, lines):  # noqa: ARG001 - Sphinx's signature
    fixes = DOCSTRING_FIXES.get(name)
    if not fixes:
        return
    text = "\n".join(lines)
    for old, new in fixes:
        text = text.replace(old, new)
    lines[:] = text.split("\n")


def setup(app):
    app.connect("autodoc-process-docstring", _fix_docstring)
