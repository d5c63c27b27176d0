"""The helper scripts under ``scripts/`` that README figures come from."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _trial(path: Path, method: str, seed: int, cfe: list[float], ret: list[float]) -> Path:
    path.mkdir(parents=True)
    # a whole result row (result.json's schema), its other metrics constant
    per_episode = {"coverage": [0.5] * len(cfe), "fairness": [0.5] * len(cfe), "energy": [0.5] * len(cfe), "cfe": cfe, "return": ret}
    row = {"method": method, "trained_uavs": 20, "eval_uavs": 20, "seed": seed, **{m: sum(v) / len(v) for m, v in per_episode.items()},
           "train_episodes": 16, "train_wall_s": 1.0, "eval_episodes": len(cfe), "eval_wall_s": 0.1, "per_episode": per_episode}  # fmt: skip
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


def _restore(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "restore_policies.py"), *args],
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def test_restore_policies_takes_the_policy_of_a_retrained_copy_only_when_it_is_the_same_run(tmp_path):
    from ehcama.experiments.plan import make_plan
    from ehcama.experiments.trial import execute_trial, is_finished

    spec = make_plan("scalability", "smoke", methods=("ehcama",), uavs=(4,)).trials[0]
    kept, copy = tmp_path / "out" / "trials" / spec.key, tmp_path / "scratch" / "trials" / spec.key
    execute_trial(spec, kept)
    # as a trial finished before runs wrote policy.pt, whose checkpoints are gone
    (kept / "run" / "policy.pt").unlink()
    shutil.rmtree(kept / "run" / "checkpoints")
    wider = make_plan("transfer", "smoke", methods=("ehcama",), uavs=(4,), large=(6,)).trials[0]
    assert wider.key == spec.key
    with pytest.raises(ValueError, match="holds no trained policy"):
        execute_trial(wider, kept)
    # a copy that is not the same run (one logged loss changed) gives nothing
    execute_trial(spec, copy)
    metrics = (copy / "run" / "metrics.csv").read_text().splitlines()
    header, row = metrics[0].split(","), metrics[2].split(",")
    row[header.index("loss_critic")] = "1.5"
    (copy / "run" / "metrics.csv").write_text("\n".join([*metrics[:2], ",".join(row), *metrics[3:]]) + "\n")
    proc = _restore(str(tmp_path / "scratch"), str(tmp_path / "out"))
    assert proc.returncode == 1 and f"{spec.key}: NOT restored, the copy differs in run/metrics.csv row 2" in proc.stdout
    assert not (kept / "run" / "policy.pt").exists()
    # a retrain of the same trial is the same run (one thread): its policy is taken
    shutil.rmtree(copy)
    execute_trial(spec, copy)
    proc = _restore(str(tmp_path / "scratch"), str(tmp_path / "out"))
    assert proc.returncode == 0 and f"{spec.key}: policy.pt restored" in proc.stdout, proc.stdout + proc.stderr
    assert (kept / "run" / "policy.pt").read_bytes() == (copy / "run" / "policy.pt").read_bytes()
    assert execute_trial(wider, kept)["rows"][1]["eval_uavs"] == 6 and is_finished(wider, kept)
    # nothing left to restore; a directory that is no experiment's is refused in one line
    assert _restore(str(tmp_path / "scratch"), str(tmp_path / "out")).stdout == ""
    proc = _restore(str(tmp_path / "nowhere"), str(tmp_path / "out"))
    assert proc.returncode == 1 and proc.stderr.strip().endswith("has no trials/ directory (give an experiment's --out)")


@pytest.mark.skipif(shutil.which("git") is None or shutil.which("flock") is None, reason="needs git and flock(1)")
def test_commit_trials_commits_finished_trials_and_leaves_held_and_running_ones(tmp_path):
    from ehcama.locks import DirectoryLock

    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "commit_trials.sh", repo / "scripts")
    for args in (["init", "-q"], ["config", "user.email", "t@example.org"], ["config", "user.name", "t"]):
        subprocess.run(["git", *args], cwd=repo, check=True, timeout=60)
    trials = repo / "docs" / "results" / "x" / "trials"
    free = _trial(trials / "a-n20-s0", "a", 0, [0.1], [1.0])
    busy = _trial(trials / "b-n20-s0", "b", 0, [0.2], [2.0])
    (trials / "c-n20-s0" / "run").mkdir(parents=True)  # still training: no result.json yet
    (trials / "c-n20-s0" / "run" / "metrics.csv").write_text("episode\n1\n")
    (trials.parent / "scalability.md").write_text("table\n")

    def commit() -> set[str]:
        done = subprocess.run(["bash", str(repo / "scripts" / "commit_trials.sh"), str(trials.parent)],
                              cwd=repo, capture_output=True, text=True, timeout=120)  # fmt: skip
        assert done.returncode == 0, done.stderr
        listed = subprocess.run(["git", "ls-files"], cwd=repo, capture_output=True, text=True, check=True, timeout=60)
        return set(listed.stdout.split())

    # a pre-commit hook sees whether the trial being committed is still locked against writers
    hook = repo / ".git" / "hooks" / "pre-commit"
    hook.write_text(f"#!/bin/sh\nflock -n '{free}/.lock' true && echo free >> '{tmp_path}/hook' || echo held >> '{tmp_path}/hook'\n")
    hook.chmod(0o755)
    (free / ".lock").touch()
    prefix = "docs/results/x/"
    with DirectoryLock(busy, "trial directory").acquire():  # being evaluated at more N by another process
        files = commit()
    assert (tmp_path / "hook").read_text() == "held\n"  # no experiment could write it during the commit
    assert prefix + "trials/a-n20-s0/result.json" in files and prefix + "scalability.md" in files
    assert not any(f.startswith((prefix + "trials/b-n20-s0/", prefix + "trials/c-n20-s0/")) for f in files)
    files = commit()  # the lock is free now: its trial lands, the running one still does not
    assert prefix + "trials/b-n20-s0/result.json" in files
    assert not any(f.startswith(prefix + "trials/c-n20-s0/") for f in files)
    # the result files rewritten after their trial was committed (the driver, a --no-train) land alone
    (trials.parent / "scalability.md").write_text("table with b\n")
    files = commit()
    shown = subprocess.run(["git", "show", "HEAD:" + prefix + "scalability.md"], cwd=repo, capture_output=True, text=True, check=True, timeout=60)
    assert shown.stdout == "table with b\n" and not any(f.startswith(prefix + "trials/c-n20-s0/") for f in files)
    commit()  # nothing changed: no commit
    log = subprocess.run(["git", "log", "--format=%s"], cwd=repo, capture_output=True, text=True, check=True, timeout=60)
    assert log.stdout.split("\n")[:3] == ["x grid: result files rewritten", "x grid: finished trials b-n20-s0",
                                           "x grid: finished trials a-n20-s0"]  # fmt: skip


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_commit_trials_in_flight_commits_running_trials_with_a_portable_checkpoint(tmp_path, interrupt_after_checkpoint):
    import os
    from dataclasses import replace

    from ehcama.config import preset
    from ehcama.io import load_checkpoint

    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "commit_trials.sh", repo / "scripts")
    for args in (["init", "-q"], ["config", "user.email", "t@example.org"], ["config", "user.name", "t"]):
        subprocess.run(["git", *args], cwd=repo, check=True, timeout=60)
    (repo / ".gitignore").write_text("/docs/results/*/trials/*/run/checkpoints/\n")
    trials = repo / "docs" / "results" / "x" / "trials"
    _trial(trials / "a-n20-s0", "a", 0, [0.1], [1.0])
    (trials / "b-n20-s0").mkdir()
    (trials / "b-n20-s0" / "spec.json").write_text("{}\n")
    cfg = replace(preset("smoke"), device="cpu", episodes=12, checkpoint_every=4, eval_every=4, final_eval_episodes=2)
    interrupt_after_checkpoint(cfg, trials / "b-n20-s0" / "run", 1)  # in flight, at 4 episodes
    (trials / "c-n20-s0" / "run").mkdir(parents=True)  # trained, its evaluations at more N not done: no result.json
    for name in ("config.json", "eval.json", "policy.pt"):
        (trials / "c-n20-s0" / "run" / name).write_text("{}\n")

    def commit(ehcama: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["bash", str(repo / "scripts" / "commit_trials.sh"), str(trials.parent), "--in-flight"],
                              cwd=repo, capture_output=True, text=True, timeout=300, env={**os.environ, "EHCAMA": ehcama})  # fmt: skip

    # `ehcama checkpoint` failing: the finished trials still land, the exit status says what did not
    proc = commit("false")
    assert proc.returncode == 1 and "the trials in flight are not committed" in proc.stderr and "committed a-n20-s0" in proc.stdout
    proc = commit(f"{sys.executable} -m ehcama.cli")
    assert proc.returncode == 0, proc.stderr
    assert "committed in flight: b-n20-s0 c-n20-s0" in proc.stdout, proc.stdout
    listed = subprocess.run(["git", "ls-files"], cwd=repo, capture_output=True, text=True, check=True, timeout=60).stdout.split()
    flying = "docs/results/x/trials/b-n20-s0/"
    assert {flying + f for f in ("spec.json", "run/config.json", "run/metrics.csv", "run/eval.csv", "run/train.log", "run/portable.pt")} <= set(listed)
    assert not any("checkpoints" in f for f in listed) and "docs/results/x/trials/a-n20-s0/result.json" in listed
    assert {"docs/results/x/trials/c-n20-s0/run/eval.json", "docs/results/x/trials/c-n20-s0/run/policy.pt"} <= set(listed)
    proc = commit(f"{sys.executable} -m ehcama.cli")  # nothing changed since: no commit, no failure
    assert proc.returncode == 0 and "committed" not in proc.stdout, (proc.stdout, proc.stderr)
    assert load_checkpoint(trials / "b-n20-s0" / "run" / "portable.pt")["counters"]["episodes"] == 4
    bad = subprocess.run(["bash", str(repo / "scripts" / "commit_trials.sh"), str(trials.parent), "--in-flight", "x"],
                         cwd=repo, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and bad.stderr.startswith("usage: ")


def test_actor_drift_says_how_far_an_actor_moved_between_checkpoints(tmp_path, interrupt_after_checkpoint):
    from dataclasses import replace

    from ehcama.config import preset
    from ehcama.train import Trainer

    def drift(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, str(ROOT / "scripts" / "actor_drift.py"), *args],
                              capture_output=True, text=True, timeout=300)  # fmt: skip

    cfg = replace(preset("smoke"), device="cpu", episodes=12, checkpoint_every=4, eval_every=0, final_eval_episodes=2)
    run = tmp_path / "run"
    interrupt_after_checkpoint(cfg, run, 2)  # stopped right after its checkpoint at 8 episodes
    snapshot = tmp_path / "actor-8.pt"
    done = drift(str(run), "--save", str(snapshot))
    assert done.returncode == 0 and "the actor at 8 episodes saved" in done.stdout, done.stderr
    same = drift(str(run), str(snapshot))
    assert same.returncode == 0 and "8 -> 8 episodes" in same.stdout and "largest change of a parameter 0," in same.stdout
    n = int(same.stdout.split(" tensors unchanged")[0].split(", ")[-1].split(" of ")[1])
    assert f"{n} of {n} tensors unchanged" in same.stdout
    Trainer(cfg, run, progress=False).train(resume=True)  # to 12 episodes: the actor moves
    moved = drift(str(run), str(snapshot))
    assert moved.returncode == 0 and "8 -> 12 episodes" in moved.stdout and f"0 of {n} tensors unchanged" in moved.stdout
    for where, args, message in ((run, [str(snapshot), "--save", str(snapshot)], "give a SNAPSHOT to compare with, or --save"),
                                 (tmp_path / "trials", [str(snapshot)], "has no checkpoints/last.pt"),
                                 (run, [str(run / "config.json")], "is not a snapshot of this script")):  # fmt: skip
        bad = drift(str(where), *args)
        assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr
