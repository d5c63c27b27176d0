"""``ehcama check``: every result file against its schema, every trial's policy run again on
its recorded episodes; and a result file that is valid JSON but not a result is refused in one
line by every command that reads it."""

from __future__ import annotations

import json
import shutil

import pytest

from ehcama.cli import main
from ehcama.experiments import make_plan, run_experiment


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished smoke scalability grid (EHCAMA and SAC, one seed, N = 4), made once."""
    out = tmp_path_factory.mktemp("grid")
    plan = make_plan("scalability", "smoke", methods=("ehcama", "sac"), uavs=(4,), seeds=(0,))
    run_experiment(plan, out, backend="local", echo=lambda *_: None)
    return out


@pytest.fixture
def grid(finished, tmp_path):
    shutil.copytree(finished, tmp_path / "grid")
    return tmp_path / "grid"


def run(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def _trial(grid, method):
    return next((grid / "trials").glob(f"{method}-*"))


def test_a_fresh_grid_checks_exact(grid, capsys):
    code, out, _ = run(capsys, "check", str(grid))
    assert code == 0, out
    assert out.count("exact ") == 2 and "2 checked: 2 exact" in out
    assert "100 of 100" not in out and "episodes exact" in out


def test_a_number_that_moved_is_found(grid, capsys):
    trial = _trial(grid, "sac")
    evals = json.loads((trial / "evals" / "n4.json").read_text())
    evals["per_episode"]["cfe"] = [v + 0.5 for v in evals["per_episode"]["cfe"]]  # another policy's numbers
    (trial / "evals" / "n4.json").write_text(json.dumps(evals))
    result = json.loads((trial / "result.json").read_text())
    result["rows"][0]["per_episode"] = evals["per_episode"]
    (trial / "result.json").write_text(json.dumps(result))
    code, out, _ = run(capsys, "check", str(grid))
    assert code == 1
    assert f"differs       {trial.name}" in out and f"not passed: {trial.name}" in out


def test_a_trial_without_its_policy_is_listed_as_not_checkable(grid, capsys):
    trial = _trial(grid, "ehcama")
    (trial / "run" / "policy.pt").unlink()
    code, out, _ = run(capsys, "check", str(grid))
    assert code == 1 and f"no policy     {trial.name}" in out
    assert run(capsys, "check", str(grid), "--no-eval")[0] == 0  # its files are still valid


def test_a_result_lacking_a_field_is_one_line_naming_the_file_and_the_field(grid, capsys):
    trial = _trial(grid, "sac")
    path = trial / "result.json"
    path.write_text(json.dumps({"rows": [{"method": "ehcama", "seed": 0, "cfe": "NaN"}]}))
    before = {p: p.read_bytes() for p in grid.rglob("*") if p.is_file()}
    code, _, err = run(capsys, "experiment", "scalability", "--preset", "smoke", "--out", str(grid), "--methods",
                       "ehcama,sac", "--uavs", "4", "--seeds", "0", "--no-train")  # fmt: skip
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert str(path) in err and "'trained_uavs'" in err
    assert {p: p.read_bytes() for p in grid.rglob("*") if p.is_file()} == before  # refused as a whole: nothing written
    code, out, _ = run(capsys, "check", str(grid), "--no-eval")
    assert code == 1 and f"invalid       {trial.name}: {path}: rows[0] lacks the field 'trained_uavs'" in out
    assert code == 1 and "'NaN'" not in out  # the first problem is named, not every one


@pytest.mark.parametrize("bad, field", [({"cfe": "NaN"}, "'cfe' must be a number"), ({"eval_uavs": 4.5}, "'eval_uavs' must be a whole number")])
def test_a_field_of_the_wrong_type_is_named(grid, capsys, bad, field):
    trial = _trial(grid, "ehcama")
    result = json.loads((trial / "result.json").read_text())
    result["rows"][0].update(bad)
    (trial / "result.json").write_text(json.dumps(result))
    code, out, _ = run(capsys, "check", str(grid), "--no-eval")
    assert code == 1 and field in out


def test_bad_options_are_one_line(grid, capsys):
    assert run(capsys, "check", str(grid / "nowhere"))[0] == 2
    code, _, err = run(capsys, "check", str(grid), "--uavs", "four")
    assert code == 2 and "--uavs must be a comma-separated list of integers" in err
    code, _, err = run(capsys, "check", str(grid), "--tolerance", "-1")
    assert code == 2 and "--tolerance must be a number >= 0" in err
