"""The criterion that chose the ``converged`` budget (``ehcama curves``)."""

from __future__ import annotations

import json

import pytest

from ehcama.cli import main
from ehcama.experiments.levelling import levelled_at, read_curves, summarize


def test_a_curve_levels_off_where_its_evaluations_agree_to_the_end():
    # scale 100: a spread of at most 5; the level must hold for 3 evaluations from k on
    assert levelled_at([0, 40, 80, 98, 100, 101, 99, 100], 100.0) == 5  # [98, 100, 101, 99, 100]
    assert levelled_at([0, 40, 80, 98, 100, 101, 99], 100.0) is None  # not confirmed: too near the end
    assert levelled_at([0, 40, 80, 120, 160], 100.0) is None  # still rising
    # a plateau on the way up does not count: the curve must stay levelled to its end
    assert levelled_at([0, 50, 51, 50, 90, 130, 131, 130, 131, 130], 100.0) == 7
    # nor a slow steady rise: every window of three is within 5, the band to the end is not
    assert levelled_at([0, 40, 80, 100, 102, 104, 106, 108, 110, 112, 114], 100.0) is None
    assert levelled_at([5, 6, 4, 5, 6], 100.0) == 2  # flat from the start (a method that never learns)
    assert levelled_at([5, 6], 100.0) is None  # fewer evaluations than the window
    with pytest.raises(ValueError, match="scale"):
        levelled_at([1, 2, 3], 0.0)


def _run(root, method, seed, returns, every=100, lr=0.001):
    run = root / f"{method}-s{seed}-lr{lr}"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"method": method, "seed": seed, "episodes": 600, "lr": lr, "env": {"num_uavs": 20}}}))
    lines = ["episode,timeslot,mode,coverage,fairness,energy,cfe,return"]
    (run / "metrics.csv").write_text("episode,wall\n" + "".join(f"{i * every},{i * 10.0}\n" for i in range(1, len(returns) + 1)))
    for i, r in enumerate(returns, 1):
        lines += [f"{i * every},0,mean,0,0,0,{r / 1000},{r}", f"{i * every},0,sample,0,0,0,0,-999"]
    (run / "eval.csv").write_text("\n".join(lines) + "\n")
    refs = {"random": {"return": {"mean": 0.0}}, "heuristic": {"return": {"mean": 200.0}}}
    (run / "eval.json").write_text(json.dumps({"results": refs}))


def test_seed_means_over_runs_and_the_cli(tmp_path, capsys):
    _run(tmp_path / "runs", "ehcama", 0, [0, 100, 200, 300, 300, 302, 300, 301])
    _run(tmp_path / "runs", "ehcama", 1, [0, 100, 200, 296, 300, 298, 300, 299, 999])  # one more evaluation than seed 0
    _run(tmp_path / "runs", "sac", 0, [0, 50, 100, 150, 200, 250])
    rows, refs = read_curves([tmp_path / "runs"])
    assert refs == {20: {"random": 0.0, "heuristic": 200.0}}
    by = {s["method"]: s for s in summarize(rows, refs)}
    assert by["ehcama"]["episodes"] == [100 * i for i in range(1, 9)]  # the episodes every seed reached
    assert by["ehcama"]["return"][3] == 298.0 and by["ehcama"]["levelled_at"] == 600  # 400 to 800 within 0.05 * 200
    assert by["sac"]["levelled_at"] is None
    assert by["ehcama"]["wall"][-1] == 80.0  # the training wall time at the evaluation, from metrics.csv
    out = tmp_path / "budget"
    assert main(["curves", str(tmp_path / "runs"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| ehcama | 20 | 600 | 0,1 | 600 | 100: 0, 200: 100" in text
    assert "| sac | 20 | 600 | 0 | not within the curve |" in text
    assert out.with_suffix(".md").read_text() in text and out.with_suffix(".png").stat().st_size > 0
    # a run of the same method and seed with another setting is its own curve, named by that setting
    _run(tmp_path / "runs", "sac", 0, [0, 50, 100, 100, 100, 100], lr=0.01)
    rows, refs = read_curves([tmp_path / "runs"])
    labels = sorted(s["label"] for s in summarize(rows, refs) if s["method"] == "sac")
    assert labels == ["sac (lr=0.001)", "sac (lr=0.01)"]
    (tmp_path / "runs" / "sac-s0-lr0.01" / "eval.csv").write_text("episode,return\n1,2\n")
    assert main(["curves", str(tmp_path / "runs")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["curves", str(tmp_path / "nothing")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main(["curves", str(tmp_path / "runs"), "--tolerance", "0"]) == 2
    assert "--tolerance must be a number > 0" in capsys.readouterr().err
