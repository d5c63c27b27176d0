"""The helper scripts under ``scripts/`` that README figures come from."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _trial(path: Path, method: str, seed: int, cfe: list[float], ret: list[float]) -> Path:
    path.mkdir(parents=True)
    row = {"method": method, "trained_uavs": 20, "eval_uavs": 20, "seed": seed, "per_episode": {"cfe": cfe, "return": ret}}
    (path / "result.json").write_text(json.dumps({"key": path.name, "rows": [row], "curve": []}))
    return path


def _compare(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "compare_trials.py"), *args],
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def test_compare_trials_pairs_seeds_and_says_which_group_is_ahead(tmp_path):
    a = [_trial(tmp_path / "a" / "trials" / f"m-s{s}", "ehcama", s, [0.3 + 0.01 * s] * 4, [300.0 + s] * 4) for s in (0, 1)]
    b = [_trial(tmp_path / "b" / "trials" / f"m-s{s}", "ehcama", s, [0.2] * 4, [400.0] * 4) for s in (0, 1, 2)]
    proc = _compare("--uavs", "20", *map(str, a), "--", *map(str, b))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("N = 20, seeds [0, 1]: A = ehcama (a), B = ehcama (b)")
    assert "seed means A 0.300, 0.310, B 0.200, 0.200" in lines[1] and "P(A > B) 1.00" in lines[1]
    assert "P(A > B) 0.00" in lines[2]  # A's return is lower on every episode


@pytest.mark.parametrize(("args", "message"), [
    ((), "then --, then group B's"),
    (("A", "--"), "after --"),
])  # fmt: skip
def test_compare_trials_refuses_missing_groups(tmp_path, args, message):
    proc = _compare(*[str(tmp_path / x) if x == "A" else x for x in args])
    assert proc.returncode != 0 and message in proc.stderr
