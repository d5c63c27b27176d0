"""``ehcama report``: the committed results pages are what the committed trials give (no number
can drift from its file), and the verdict rule says what it states."""

from __future__ import annotations

from pathlib import Path

import pytest

from ehcama.cli import main
from ehcama.experiments.report import BEGIN, END, Claim, Comparison, render, replace_block, verdict

ROOT = Path(__file__).resolve().parent.parent
COMMITTED = {"docs/results/converged": {"absolute": "docs/results/converged-absolute",
                                        "sac-12800": "docs/results/converged-sac-wall"}}
"""The committed reports and the directories each compares EHCAMA with (docs/results.md gives the command)."""


@pytest.mark.slow
@pytest.mark.parametrize("directory", COMMITTED)
def test_the_committed_pages_are_regenerated_exactly(directory, monkeypatch):
    """Regenerate report.md (and the README's block, from the converged grid) from the committed
    trials and reference evaluations: any difference fails, with the command that mends it."""
    monkeypatch.chdir(ROOT)
    readme = Path("README.md") if directory == "docs/results/converged" else None
    compare = {name: Path(d) for name, d in COMMITTED[directory].items()}
    for path, text in render(Path(directory), readme, compare=compare).items():
        assert path.read_text() == text, f"{path} is out of date: run the command of docs/results.md"


def _c(low: float, high: float, point: float | None = None) -> Comparison:
    p = (low + high) / 2 if point is None else point
    return Comparison("a", "b", "cfe", 20, (p, low, high), (5, 5), True, 20, 20)


def test_the_verdict_rule():
    assert verdict([_c(0.6, 0.9), _c(0.51, 1.0)]) == "agrees"  # every interval wholly above 0.5
    assert verdict([_c(0.6, 0.9), _c(0.3, 0.8)]) == "cannot tell"  # one holds 0.5
    assert verdict([_c(0.6, 0.9), _c(0.3, 0.8), _c(0.0, 0.4)]) == "disagrees"  # one wholly below
    assert verdict([_c(0.5, 0.9)]) == "cannot tell"  # touching 0.5 is not wholly above it
    assert verdict([]) == "not measured"
    claim = Claim("t", "s", [("N = 20", [_c(0.6, 0.9)]), ("N = 50", [_c(0.2, 0.7)])])
    assert claim.verdict == "cannot tell" and claim.part_verdicts() == [("N = 20", "agrees"), ("N = 50", "cannot tell")]


def test_the_readme_block_is_replaced_between_its_markers():
    text = f"head\n{BEGIN}\nold\n{END}\ntail\n"
    assert replace_block(text, "new\n", Path("R.md")) == f"head\n{BEGIN}\nnew\n{END}\ntail\n"
    for bad in ("no markers\n", f"{END}\n{BEGIN}\n", f"{BEGIN}\n{BEGIN}\n{END}\n"):
        with pytest.raises(ValueError, match="must hold the two marker lines once each"):
            replace_block(bad, "x", Path("R.md"))


def test_report_refuses_a_directory_without_records(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "holds no experiment record" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nowhere")]) == 2
