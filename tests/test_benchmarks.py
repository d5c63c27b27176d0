"""The benchmarks that README figures come from still run: the update benchmark's two revisions
timed in turns, and the compiled-loss comparison."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)  # fmt: skip


@pytest.mark.slow
def test_update_benchmark_times_two_revisions_in_turns():
    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("needs a git checkout (the baseline is extracted with git archive)")
    proc = _run("train_throughput.py", "--methods", "hama", "--hidden", "8", "--fills", "random", "--uavs", "4",
                "--baseline", "HEAD", "--repeats", "3", "--threads", "1", "--no-flops")  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = [line.split() for line in proc.stdout.splitlines() if line.startswith("hama ")]
    assert [row[6] for row in rows] == ["HEAD", "current"], proc.stdout
    before, after = rows
    assert len(before) == 14 and len(after) == 15  # only the current row has 'vs before'
    assert float(after[-1]) > 0 and float(after[8]) > 0  # the paired ratio, update ms
    if subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", "HEAD", "--", "src"]).returncode == 0:
        assert "from one seed: the same as HEAD's" in proc.stdout, proc.stdout  # the same code computes the same


@pytest.mark.slow
def test_compiled_losses_benchmark_compiles_and_compares_with_eager():
    proc = _run("compiled_losses.py", "--method", "ddpg", "--hidden", "8", "--fill", "random", "--repeats", "2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    assert "graphs" in lines[0] and lines[1].startswith("eager") and lines[2].startswith("compiled")
    assert float(lines[3].rsplit(" ", 1)[1]) > 0


def test_update_parts_benchmark_compares_each_part_with_the_form_it_replaced():
    proc = _run("update_parts.py", "--hidden", "8", "--uavs", "4", "--batch", "4", "--density", "0.5", "--repeats", "2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    forms = [line.split("ms")[0].rsplit(None, 1)[0].strip() for line in lines if line.startswith("  ")]
    assert forms == ["written out", "SDPA, boolean mask"] * 2 + ["fused", "foreach", "per tensor"], proc.stdout
    diffs = [float(line.rsplit(" ", 1)[1]) for line in lines if line.startswith("  ") and "diff" in line]
    assert max(diffs) < 1e-4, proc.stdout  # the same attention and the same Adam, up to rounding
