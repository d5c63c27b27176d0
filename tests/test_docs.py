"""The documentation works: every code block of the pages runs, and the site builds.

Which code blocks run (the rule for ``docs/**/*.md`` and ``README.md``)
-----------------------------------------------------------------------

- A fenced block whose info string is exactly ``python`` or ``bash`` runs. Any other fence
  (``text``, ``console``, ``json``, ``toml``, a MyST directive such as ``{toctree}``) is shown
  and never run.
- A ``python`` or ``bash`` block whose first line is a comment starting with ``# not run`` is
  shown and not run, e.g. ``# not run by the tests: trains for 11 to 29 minutes``. The comment
  is the visible note: readers see it on GitHub and on the site. The tests still check that
  such a block parses (``compile`` for python, ``bash -n`` for bash). Mark a block so when it
  installs packages, trains for more than a few seconds (use ``--preset smoke`` where a short
  run shows the same thing), needs a cluster, a GPU or the files of this repository, or writes
  into the repository.
- The blocks of one file run in order and share their state: the python blocks run in one
  namespace, and every block, python or bash, in the same fresh working directory. So a bash
  block's ``ehcama train --preset smoke --out runs/smoke`` can be read by a later block of the
  page, python or bash.
- A bash block runs as one script under ``bash -euo pipefail``, with this environment's
  ``ehcama`` and ``python`` first on ``PATH``, and fails the page when it exits non-zero or runs
  for more than ``BASH_TIMEOUT_S``. Python blocks run in the test's process; the method
  registry and the learners are restored after each page, so a page may ``register()`` a
  method to show how.

Pages with a bash block are marked slow (they start ``ehcama`` processes); the Sphinx build is
slow too. The generated results page (``docs/results/**``) is output, not written by hand, so its
blocks are not run.

Why Sybil rather than pytest-markdown-docs: the pages are mostly command lines, and Sybil lets a
project give a block language its own evaluator (here: bash through a subprocess) and its own
skip rule, shares one namespace between the blocks of a page, and reports a failure at the
page's line. pytest-markdown-docs runs python fences only.

Why run the bash blocks rather than skip them: ``ehcama`` is used from the command line, and the
commands on the pages are what users copy; running them is what keeps their options, paths and
outputs true.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

sybil = pytest.importorskip("sybil")

from sybil import Document, Example  # noqa: E402
from sybil.evaluators.python import PythonEvaluator  # noqa: E402
from sybil.parsers.markdown.lexers import FencedCodeBlockLexer  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
RUN = ("python", "bash")
NOT_RUN = re.compile(r"\A[ \t]*#[ \t]*not run\b")
INCLUDED_FROM_ROOT = ("CHANGELOG.md",)
"""Files outside docs/ that pages include (``docs/changelog.md``)."""
BASH_TIMEOUT_S = 420
"""The most one bash block may take (a page's blocks share pytest-timeout's 900 s)."""


def pages() -> list[Path]:
    """The hand-written pages: docs/**/*.md but the generated results and build output, and the
    README."""
    skip = {"results", "_build", "benchmarks"}
    found = [p for p in DOCS.rglob("*.md") if not skip & set(p.relative_to(DOCS).parts[:-1])]
    return sorted(found) + [ROOT / "README.md"]


def run_bash(example: Example) -> str | None:
    """Run a bash block in the page's working directory; a failure is the output's tail."""
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env.setdefault("MPLBACKEND", "Agg")
    try:
        done = subprocess.run(["bash", "-euo", "pipefail", "-c", str(example.parsed)], cwd=example.namespace["__workdir__"],
                              env=env, capture_output=True, text=True, timeout=BASH_TIMEOUT_S, stdin=subprocess.DEVNULL)  # fmt: skip
    except subprocess.TimeoutExpired:
        return f"the block ran for more than {BASH_TIMEOUT_S} s (mark it '# not run' or make it shorter)"
    if done.returncode != 0:
        tail = (done.stdout + done.stderr)[-4000:]
        return f"exit code {done.returncode}:\n{tail}"
    return None


def check_syntax(example: Example) -> str | None:
    """A block marked '# not run' is not run, but it must still parse."""
    source = str(example.parsed)
    if example.region.lexemes["language"] == "python":
        try:
            compile(source, example.path, "exec")
        except SyntaxError as exc:
            return f"a '# not run' python block does not parse: {exc}"
        return None
    done = subprocess.run(["bash", "-n"], input=source, capture_output=True, text=True)
    return f"a '# not run' bash block does not parse: {done.stderr}" if done.returncode else None


_python = PythonEvaluator()


def code_blocks(document: Document):
    """Sybil parser: the page's python and bash fences, each with the evaluator of the rule."""
    lexer = FencedCodeBlockLexer(
        language=r"[^\n]*", mapping={"language": "language", "source": "source"}
    )
    for region in lexer(document):
        language = region.lexemes["language"].strip()
        if language not in RUN:
            continue
        source = region.lexemes["source"]
        region.lexemes["language"] = language
        region.parsed = source
        if NOT_RUN.match(str(source)):
            region.evaluator = check_syntax
        else:
            region.evaluator = _python if language == "python" else run_bash
        yield region


def runnable(page: Path) -> set[str]:
    """The languages of the blocks of ``page`` that run."""
    document = Document.parse(str(page), code_blocks)
    return {
        example.region.lexemes["language"]
        for example in document
        if example.region.evaluator is not check_syntax
    }


def _param(page: Path):
    marks = [pytest.mark.slow] if "bash" in runnable(page) else []
    return pytest.param(page, id=str(page.relative_to(ROOT)), marks=marks)


@pytest.fixture
def registry():
    """The method registry and the learners as they were: a page may register a method (and a
    learner) to show how."""
    from ehcama.algos import LEARNERS, METHODS

    methods, learners = dict(METHODS), dict(LEARNERS)
    yield
    for table, before in ((METHODS, methods), (LEARNERS, learners)):
        table.clear()
        table.update(before)


@pytest.mark.parametrize("page", [_param(p) for p in pages()])
def test_the_code_blocks_of_a_page_run(page: Path, tmp_path, monkeypatch, registry):
    document = Document.parse(str(page), code_blocks)
    document.namespace["__workdir__"] = tmp_path
    monkeypatch.chdir(tmp_path)
    for example in document:
        example.evaluate()


def test_the_rule_finds_the_blocks_it_names(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "```python\nx = 1\n```\n\n```bash\n# not run by the tests: slow\nehcama train\n```\n\n"
        "```text\nnot code\n```\n\n````{code-block} python\nignored = True\n````\n\n```python\nassert x == 1\n```\n"
    )
    document = Document.parse(str(page), code_blocks)
    found = [
        (e.region.lexemes["language"], e.region.evaluator is check_syntax, e.line) for e in document
    ]
    assert found == [("python", False, 1), ("bash", True, 5), ("python", False, 18)]
    document.namespace["__workdir__"] = tmp_path
    for example in document:
        example.evaluate()  # the second python block sees the first one's x
    broken = tmp_path / "broken.md"
    broken.write_text("```bash\n# not run\nif then fi (\n```\n")
    (example,) = Document.parse(str(broken), code_blocks)
    with pytest.raises(AssertionError, match="does not parse"):
        example.evaluate()


@pytest.mark.slow
def test_the_site_builds_with_warnings_fatal(tmp_path):
    """``sphinx-build -W --keep-going -b html docs ...`` on a copy of docs/, so that the build's
    generated API stubs never land in the checkout."""
    for module in ("sphinx", "myst_parser", "furo"):
        pytest.importorskip(module)
    source = tmp_path / "docs"
    shutil.copytree(DOCS, source, ignore=shutil.ignore_patterns("_build", "_autosummary"))
    for name in INCLUDED_FROM_ROOT:
        shutil.copy2(ROOT / name, tmp_path / name)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]),
    }
    done = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-d", str(tmp_path / "doctrees"), str(source),
         str(tmp_path / "html")],
        capture_output=True, text=True, timeout=800, env=env,
    )  # fmt: skip
    assert done.returncode == 0, (done.stdout + done.stderr)[-6000:]
    assert (tmp_path / "html" / "index.html").is_file()
