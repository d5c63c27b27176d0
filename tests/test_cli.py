"""The ``ehcama`` command: outputs, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

from PIL import Image

from ehcama.cli import main


def run(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_evaluate_reference_policy_json(capsys):
    code, out, _ = run(capsys, "evaluate", "--policy", "heuristic", "--uavs", "8", "--episodes", "4", "--seed", "3", "--json")
    assert code == 0
    data = json.loads(out)
    for key in ("coverage", "fairness", "energy", "cfe", "return"):
        low, high = data["ci95"][key]
        assert low <= data[key] <= high
    # same seed, same numbers
    assert json.loads(run(capsys, "evaluate", "--policy", "heuristic", "--uavs", "8", "--episodes", "4", "--seed", "3", "--json")[1]) == data


def test_evaluate_table_lists_every_metric(capsys):
    code, out, _ = run(capsys, "evaluate", "--policy", "hover", "--uavs", "5", "--episodes", "2")
    assert code == 0
    for key in ("coverage", "fairness", "energy", "cfe", "return", "95% interval"):
        assert key in out


def test_heuristic_beats_random_and_hover_on_cfe(capsys):
    cfe = {}
    for policy in ("random", "hover", "heuristic"):
        out = run(capsys, "evaluate", "--policy", policy, "--episodes", "16", "--json")[1]
        cfe[policy] = json.loads(out)["cfe"]
    assert cfe["heuristic"] > 1.5 * max(cfe["random"], cfe["hover"]), cfe


def test_render_writes_gif_and_png(capsys, tmp_path):
    out = tmp_path / "ep.gif"
    code, text, _ = run(capsys, "render", "--policy", "heuristic", "--uavs", "6", "--out", str(out))
    assert code == 0 and "101 frames" in text
    with Image.open(out) as gif:
        assert gif.n_frames > 50
    assert (tmp_path / "ep.png").is_file()


def test_console_script_exit_code(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ehcama.cli", "evaluate", "--policy", "hover", "--uavs", "-3"],
        capture_output=True, text=True, cwd=tmp_path, check=False,
    )  # fmt: skip
    assert proc.returncode == 2 and proc.stderr.strip() == "ehcama: error: --uavs must be an integer >= 1, got -3"


def test_train_evaluate_render_a_smoke_run(capsys, tmp_path):
    run_dir = tmp_path / "run"
    code, out, _ = run(capsys, "train", "--preset", "smoke", "--episodes", "8", "--out", str(run_dir), "--no-progress", "--device", "cpu")
    assert code == 0 and "ehcama (mean action)" in out and "heuristic" in out
    code, out, _ = run(capsys, "evaluate", str(run_dir), "--uavs", "40", "--episodes", "2", "--json")
    assert code == 0 and set(json.loads(out)) >= {"coverage", "cfe", "return", "ci95"}
    code, out, _ = run(capsys, "render", str(run_dir), "--uavs", "7", "--out", str(tmp_path / "t.gif"))
    assert code == 0 and (tmp_path / "t.gif").is_file()
    code, _, err = run(capsys, "train", "--preset", "smoke", "--out", str(run_dir))
    assert code == 2 and "already holds a run" in err
    code, _, err = run(capsys, "evaluate", str(run_dir), "--policy", "hover")
    assert code == 2 and "not both" in err
