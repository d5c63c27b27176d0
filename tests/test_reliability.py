"""Runs that survive faults and bad input: resume after SIGKILL, safe checkpoints, validation."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import types
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch

from ehcama.agent import POLICY_FILE
from ehcama.algos import METHODS
from ehcama.cli import main
from ehcama.config import preset
from ehcama.errors import NonFiniteError
from ehcama.io import CHECKPOINT_FORMAT, load_checkpoint, save_checkpoint
from ehcama.machine import cpu_model
from ehcama.train import Trainer

SMOKE_ARGS = ["--preset", "smoke", "--episodes", "24", "--device", "cpu", "--no-progress",
              "--set", "checkpoint_every=4", "--set", "eval_every=8", "--set", "final_eval_episodes=4"]  # fmt: skip


def rows(path: Path) -> list[dict[str, str]]:
    with open(path) as handle:
        return [{k: v for k, v in r.items() if k != "wall"} for r in csv.DictReader(handle)]


def results(run: Path) -> dict:
    return json.loads((run / "eval.json").read_text())["results"]


def run_cli(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> Path:
    """An uninterrupted smoke run that the interrupted ones must reproduce."""
    run = tmp_path_factory.mktemp("reference") / "run"
    assert main(["train", *SMOKE_ARGS, "--out", str(run)]) == 0
    return run


def test_sigkill_then_resume_ends_like_an_uninterrupted_run(tmp_path, capsys, reference_run):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehcama.cli", "train", *SMOKE_ARGS, "--out", str(run)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    checkpoint = run / "checkpoints" / "last.pt"
    deadline = time.monotonic() + 120
    episodes = 0
    while time.monotonic() < deadline and proc.poll() is None:
        if checkpoint.is_file():
            episodes = load_checkpoint(checkpoint)["counters"]["episodes"]
            if episodes >= 4:
                break
        time.sleep(0.02)
    assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read().decode()[-500:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 4 <= episodes < 24 and not (run / "eval.json").exists()
    code, out, err = run_cli(capsys, "train", "--resume", str(run), "--no-progress")
    assert code == 0, err
    assert results(run) == results(reference_run)
    assert rows(run / "metrics.csv") == rows(reference_run / "metrics.csv")
    assert rows(run / "eval.csv") == rows(reference_run / "eval.csv")
    # a finished run resumes to its result without training again
    assert run_cli(capsys, "train", "--resume", str(run))[0] == 0
    # the start and the resume each name the machine they ran on (the same seed gives the same
    # numbers only on the same kind of processor)
    where = f"on {cpu_model()} ({torch.backends.cpu.get_cpu_capability()}), 1 thread"  # threads=0: one
    log = (run / "train.log").read_text().splitlines()
    assert [line for line in log if " INFO training " in line][0].endswith(where)
    assert [line for line in log if " INFO resumed " in line][0].endswith(where)


def test_a_run_records_the_machine_it_started_on(reference_run):
    machine = json.loads((reference_run / "config.json").read_text())["machine"]
    assert machine["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert machine["cpu"] == cpu_model() and machine["cpu"] and machine["logical_cpus"] == os.cpu_count()
    assert machine["threads"] == 1 and "gpu" not in machine  # a CPU run with the default threads=0: one
    assert 1 <= machine["usable_cpus"] <= machine["logical_cpus"]


_AARCH64_CPUINFO = """processor\t: 0
BogoMIPS\t: 243.75
Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics
CPU implementer\t: 0x41
CPU architecture: 8
CPU variant\t: 0x3
CPU part\t: 0xd0c
CPU revision\t: 1

processor\t: 1
CPU implementer\t: 0x41
CPU part\t: 0xd0c
"""


def test_the_processor_is_named_on_x86_aarch64_macos_and_windows(monkeypatch):
    from ehcama import machine

    x86 = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Processor\n\nprocessor\t: 1\nmodel name\t: other\n"
    assert machine.cpu_model_from_cpuinfo(x86) == "Intel(R) Xeon(R) Processor"
    # aarch64 has no model name: the names come from lscpu, else the numbers are kept
    lscpu = "Architecture:          aarch64\nVendor ID:             ARM\nModel name:            Neoverse-N1\nModel:                 1\n"
    assert machine.cpu_model_from_cpuinfo(_AARCH64_CPUINFO, lscpu=lscpu) == "ARM Neoverse-N1"
    assert machine.cpu_model_from_cpuinfo(_AARCH64_CPUINFO, lscpu=None) == "implementer 0x41 part 0xd0c"
    assert machine.cpu_model_from_cpuinfo(_AARCH64_CPUINFO, lscpu="Model name: -\n") == "implementer 0x41 part 0xd0c"
    assert machine.cpu_model_from_cpuinfo("") is None
    big_little = "Vendor ID: ARM\nModel name: Cortex-A55\nBIOS Model name: x\nVendor ID: ARM\nModel name: Cortex-A76\n"
    assert machine.cpu_model_from_cpuinfo(_AARCH64_CPUINFO, lscpu=big_little) == "ARM Cortex-A55 + Cortex-A76"

    def named(system: str, run: Any, cpuinfo: str = "", processor: str = "") -> str:
        monkeypatch.setattr(machine.platform, "system", lambda: system)
        monkeypatch.setattr(machine.platform, "processor", lambda: processor)
        monkeypatch.setattr(machine, "_run", run)
        monkeypatch.setattr("builtins.open", lambda *a, **k: io.StringIO(cpuinfo))
        machine.cpu_model.cache_clear()
        try:
            return machine.cpu_model()
        finally:
            monkeypatch.undo()
            machine.cpu_model.cache_clear()

    # Linux: /proc/cpuinfo; on aarch64 the names come from lscpu, which x86 never needs
    assert named("Linux", lambda argv: pytest.fail(f"ran {argv}"), cpuinfo=x86) == "Intel(R) Xeon(R) Processor"
    assert named("Linux", lambda argv: lscpu if argv == ["lscpu"] else None, cpuinfo=_AARCH64_CPUINFO) == "ARM Neoverse-N1"
    assert named("Linux", lambda argv: None, cpuinfo=_AARCH64_CPUINFO) == "implementer 0x41 part 0xd0c"
    # macOS asks sysctl; Windows reads the registry; where nothing answers, the platform's words
    assert named("Darwin", lambda argv: "Apple M2 Pro\n" if argv[0] == "sysctl" else None) == "Apple M2 Pro"
    assert named("Darwin", lambda argv: None, processor="arm") == "arm"
    registry = types.SimpleNamespace(HKEY_LOCAL_MACHINE=0, OpenKey=lambda *a: contextlib.nullcontext("key"),
                                     QueryValueEx=lambda key, name: (" AMD Ryzen 7 7840U \n", 1))  # fmt: skip
    monkeypatch.setitem(sys.modules, "winreg", registry)
    assert named("Windows", lambda argv: None, processor="Intel64 Family 6") == "AMD Ryzen 7 7840U"

    def no_key(*args: Any) -> None:
        raise OSError("no such key")

    monkeypatch.setitem(sys.modules, "winreg", types.SimpleNamespace(HKEY_LOCAL_MACHINE=0, OpenKey=no_key))
    assert named("Windows", lambda argv: None, processor="Intel64 Family 6") == "Intel64 Family 6"


def test_resume_in_process_from_every_checkpoint_is_exact(tmp_path, interrupt_after_checkpoint):
    cfg = replace(preset("smoke"), device="cpu", episodes=16, checkpoint_every=4, eval_every=8, final_eval_episodes=4)
    full = tmp_path / "full"
    Trainer(cfg, full, progress=False).train()
    part = tmp_path / "part"
    interrupt_after_checkpoint(cfg, part, 2)  # killed right after the checkpoint at 8 episodes
    Trainer(cfg, part, progress=False).train(resume=True)
    assert results(part) == results(full)
    assert rows(part / "metrics.csv") == rows(full / "metrics.csv")


def test_logs_replaced_under_a_running_trainer_still_get_every_row(tmp_path):
    """As ``git stash`` then ``git stash pop`` of a trial's committed logs while its grid runs:
    each file is replaced by a copy (a new inode) twice; the rows written after land in it."""
    cfg = replace(preset("smoke"), device="cpu", episodes=16, checkpoint_every=4, eval_every=4, final_eval_episodes=4)
    full = tmp_path / "full"
    Trainer(cfg, full, progress=False).train()
    run = tmp_path / "run"
    trainer = Trainer(cfg, run, progress=False)
    original, checkpoints = trainer.checkpoint, []

    def checkpoint_then_replace_the_logs() -> None:
        original()
        checkpoints.append(1)
        if len(checkpoints) == 2:  # a run part-way, with rows and log lines written
            for name in ("metrics.csv", "eval.csv", "train.log"):
                path = run / name
                for _ in range(2):
                    copy = path.with_suffix(".tmp")
                    shutil.copy(path, copy)
                    os.replace(copy, path)

    trainer.checkpoint = checkpoint_then_replace_the_logs  # type: ignore[method-assign]
    trainer.train()
    assert len(checkpoints) >= 3
    for name in ("metrics.csv", "eval.csv"):
        assert rows(run / name) == rows(full / name) and len(rows(run / name)) >= 4
    lines = (run / "train.log").read_text().splitlines()
    assert len(lines) == len((full / "train.log").read_text().splitlines()) and "final evaluation" in lines[-1]


def test_resume_without_the_replay_continues_and_says_so(tmp_path, caplog):
    cfg = replace(preset("smoke"), device="cpu", episodes=12, checkpoint_every=4, checkpoint_replay=False, final_eval_episodes=2)
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    original = trainer.checkpoint

    def die_after_first() -> None:
        original()
        raise KeyboardInterrupt

    trainer.checkpoint = die_after_first  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["buffer"] is None
    result = Trainer(cfg, tmp_path / "run", progress=False).train(resume=True)
    assert result["train_episodes"] == 12
    assert "not an exact resume" in caplog.text


def test_a_portable_checkpoint_continues_a_run_on_a_machine_without_its_checkpoints(tmp_path, capsys, caplog, interrupt_after_checkpoint):
    cfg = replace(preset("smoke"), device="cpu", episodes=16, checkpoint_every=4, eval_every=4, final_eval_episodes=2)
    run = tmp_path / "run"
    interrupt_after_checkpoint(cfg, run, 2)
    code, out, err = run_cli(capsys, "checkpoint", str(run))
    assert code == 0 and err == "" and out.startswith(f"wrote {run / 'portable.pt'} (8 episodes, "), out
    portable, last = load_checkpoint(run / "portable.pt"), load_checkpoint(run / "checkpoints" / "last.pt")
    assert portable["buffer"] is None and last["buffer"] is not None
    assert (run / "portable.pt").stat().st_size < (run / "checkpoints" / "last.pt").stat().st_size / 2
    assert torch.equal(portable["rng"]["torch"], last["rng"]["torch"]) and portable["counters"] == last["counters"]

    # another machine: the small files and portable.pt, with a metrics row cut short by the copy
    moved = tmp_path / "elsewhere" / "run"
    moved.mkdir(parents=True)
    for name in ("config.json", "metrics.csv", "eval.csv", "train.log", "portable.pt"):
        shutil.copy(run / name, moved / name)
    with open(moved / "metrics.csv", "a") as handle:
        handle.write("1")
    before = rows(moved / "metrics.csv")[:-1]
    # it evaluates there as the run's last checkpoint does here
    evaluations = [run_cli(capsys, "evaluate", str(where), "--episodes", "2", "--json") for where in (run, moved)]
    assert evaluations[0][0] == 0 and evaluations[0] == evaluations[1], evaluations
    caplog.clear()
    result = Trainer(cfg, moved, progress=False).train(resume=True)
    assert result["train_episodes"] == 16 and result["replay_refilled_at"] == [8]
    assert json.loads((moved / "eval.json").read_text())["replay_refilled_at"] == [8]
    assert "from portable.pt (in the run directory)" in caplog.text and "not an exact resume" in caplog.text
    assert not (moved / "portable.pt").exists() and (moved / POLICY_FILE).is_file()  # finished: superseded
    after = rows(moved / "metrics.csv")
    assert after[: len(before)] == before and all(None not in r.values() for r in after)  # the cut row dropped
    episodes = [int(r["episode"]) for r in after]
    assert episodes == sorted(set(episodes)) and episodes[-1] == 16


def test_a_checkpoint_of_the_other_kind_of_device_continues_with_generators_seeded_from_it(tmp_path, capsys, caplog, interrupt_after_checkpoint):
    # A run moved between a CPU and a CUDA machine: its generators' states do not fit the other
    # device's generators. Simulated here on the CPU with the states CUDA writes (a Philox seed
    # and offset, 16 bytes), as the run's checkpoint would hold them after training on a GPU.
    cfg = replace(preset("smoke"), device="cpu", episodes=12, checkpoint_every=4, eval_every=4, final_eval_episodes=2)
    run = tmp_path / "run"
    interrupt_after_checkpoint(cfg, run, 2)
    last = run / "checkpoints" / "last.pt"
    payload = load_checkpoint(last)
    assert payload["rng"]["device"] == "cpu" and payload["rng"]["act"].numel() == torch.Generator().get_state().numel()
    payload["rng"].update(device="cuda", act=torch.arange(16, dtype=torch.uint8), sample=torch.arange(16, 32, dtype=torch.uint8))
    save_checkpoint(last, payload)
    copies = [tmp_path / "a", tmp_path / "b"]
    for copy in copies:
        shutil.copytree(run, copy)
    caplog.clear()
    results = [Trainer(cfg, copy, progress=False).train(resume=True) for copy in copies]
    assert all(r["train_episodes"] == 12 and r["device_changed_at"] == [8] for r in results)
    assert json.loads((copies[0] / "eval.json").read_text())["device_changed_at"] == [8]
    assert "checkpoint written on cuda, resumed on cpu" in caplog.text and "not an exact resume" in caplog.text
    # the same checkpoint continues the same way on the CPU, and other states another way
    def training_rows(run_dir: Path) -> list[dict[str, str]]:
        return [{k: v for k, v in r.items() if k != "wall"} for r in rows(run_dir / "metrics.csv")]

    assert results[0]["results"] == results[1]["results"] and training_rows(copies[0]) == training_rows(copies[1])
    other = tmp_path / "c"
    shutil.copytree(run, other)
    payload["rng"]["sample"] = torch.arange(32, 48, dtype=torch.uint8)
    save_checkpoint(other / "checkpoints" / "last.pt", payload)
    Trainer(cfg, other, progress=False).train(resume=True)
    assert training_rows(other)[:2] == training_rows(copies[0])[:2] and training_rows(other) != training_rows(copies[0])
    # states that fit no device, or not the device they name, are refused in one line, and nothing is changed
    for act, device in ((torch.zeros(7, dtype=torch.uint8), "cuda"), (torch.arange(16, dtype=torch.uint8), "cpu")):
        payload["rng"].update(act=act, sample=act.clone(), device=device)
        save_checkpoint(last, payload)
        before = last.read_bytes()
        code, out, err = run_cli(capsys, "train", "--resume", str(run))
        assert code == 2 and err.startswith("ehcama: error: ") and err.count("\n") == 1, err
        assert "does not match this run" in err and "fit neither this cpu nor the other kind" in err and last.read_bytes() == before


def test_a_run_moves_to_a_device_this_machine_has_with_resume_and_device(tmp_path, capsys, interrupt_after_checkpoint):
    # A run started with device="cuda" and continued on a machine without CUDA: a plain resume is
    # refused in one line that says how to go on; `--device cpu` continues it there, as the run
    # it is, and config.json says so from then on.
    cfg = replace(preset("smoke"), device="cpu", episodes=12, checkpoint_every=4, eval_every=4, final_eval_episodes=2)
    whole, run = tmp_path / "whole", tmp_path / "run"
    Trainer(cfg, whole, progress=False).train()
    interrupt_after_checkpoint(cfg, run, 2)
    config_path, last = run / "config.json", run / "checkpoints" / "last.pt"
    written = json.loads(config_path.read_text())
    written["config"]["device"] = "cuda"  # as a GPU machine wrote them (its generator states aside: above)
    config_path.write_text(json.dumps(written))
    payload = load_checkpoint(last)
    payload["config"]["device"] = "cuda"
    save_checkpoint(last, payload)

    def files(root: Path = run) -> dict[Path, bytes]:
        return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name not in ("train.log", ".lock")}

    before = files()
    refusals = [("--device", "tpu"), ("--device", "cuda:x"), ("--device", "meta"), ("--device", "mps")]
    if not torch.cuda.is_available():
        refusals += [(), ("--device", "cuda")]
    for extra in refusals:
        code, _, err = run_cli(capsys, "train", "--resume", str(run), *extra)
        assert code == 2 and err.startswith("ehcama: error: ") and err.count("\n") == 1, err
        assert files() == before
        if extra == ():  # a plain resume says how to go on
            assert "runs on device 'cuda'" in err and f"`ehcama train --resume {run} --device cpu`" in err, err
    code, _, err = run_cli(capsys, "train", "--resume", str(run), "--device", "cpu", "--no-progress")
    assert code == 0, err
    assert json.loads(config_path.read_text()) == {**written, "config": {**written["config"], "device": "cpu"}}
    assert "device of the run set to 'cpu' (was 'cuda') in config.json" in (run / "train.log").read_text()
    # the same device kind, so an exact resume: the run is the one trained without a stop
    assert results(run) == results(whole)
    assert all(rows(run / name) == rows(whole / name) for name in ("metrics.csv", "eval.csv"))
    # other fields than the device still have to match the checkpoint's
    payload["config"]["lr"] = payload["config"]["lr"] * 2
    other = tmp_path / "other"
    interrupt_after_checkpoint(cfg, other, 1)
    save_checkpoint(other / "checkpoints" / "last.pt", payload)
    before = files(other)
    code, _, err = run_cli(capsys, "train", "--resume", str(other), "--device", "auto")
    assert code == 2 and "was written with a different config" in err, err
    assert files(other) == before  # config.json too: the device is written only once the checkpoint has loaded


def test_a_resume_takes_the_checkpoint_that_is_further_on(tmp_path, capsys, caplog, interrupt_after_checkpoint):
    cfg = replace(preset("smoke"), device="cpu", episodes=16, checkpoint_every=4, eval_every=4, final_eval_episodes=2)
    run, last = tmp_path / "run", tmp_path / "run" / "checkpoints" / "last.pt"
    interrupt_after_checkpoint(cfg, run, 1)
    stale = tmp_path / "last-at-4.pt"
    shutil.copy(last, stale)
    assert run_cli(capsys, "checkpoint", str(run))[0] == 0
    interrupt_after_checkpoint(cfg, run, 1, resume=True)  # one more checkpoint: last.pt is now ahead of portable.pt
    exact = tmp_path / "exact"
    shutil.copytree(run, exact)
    caplog.clear()
    result = Trainer(cfg, exact, progress=False).train(resume=True)
    assert "replay_refilled_at" not in result and "not an exact resume" not in caplog.text
    assert "resumed ehcama at 8 episodes from checkpoints/last.pt" in caplog.text

    # portable.pt brought from a machine that trained further, beside this machine's older last.pt
    code, out, _ = run_cli(capsys, "checkpoint", str(run))
    assert code == 0 and "(8 episodes, " in out
    shutil.copy(stale, last)
    code, out, _ = run_cli(capsys, "checkpoint", str(run))  # never replaced by the older state
    assert code == 0 and out.startswith(f"kept {run / 'portable.pt'} (8 episodes, ") and "as far on as checkpoints/last.pt" in out
    assert load_checkpoint(run / "portable.pt")["counters"]["episodes"] == 8
    caplog.clear()
    result = Trainer(cfg, run, progress=False).train(resume=True)
    assert "resumed ehcama at 8 episodes from portable.pt" in caplog.text and result["replay_refilled_at"] == [8]
    # the refilled replay waits for a warm-up (smoke: 100 timeslots, the 4 episodes after 8) before updates
    updates = {int(r["episode"]): int(r["updates"]) for r in rows(run / "metrics.csv")}
    assert updates[12] == updates[8] < updates[16], updates


def test_ehcama_checkpoint_refuses_what_it_cannot_write_in_one_line(tmp_path, capsys, reference_run):
    code, _, err = run_cli(capsys, "checkpoint", str(reference_run))
    assert code == 2 and err == f"ehcama: error: {reference_run} has finished: its policy.pt and checkpoints/last.pt are what it leaves\n"
    code, _, err = run_cli(capsys, "checkpoint", str(tmp_path))
    assert code == 2 and err.count("\n") == 1 and "is not a run, trial or experiment directory" in err
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    shutil.copy(reference_run / "config.json", fresh / "config.json")
    code, _, err = run_cli(capsys, "checkpoint", str(fresh))
    assert code == 2 and err.count("\n") == 1 and "has no checkpoint yet" in err
    # an experiment directory: each unfinished trial, the others named and skipped
    experiment = tmp_path / "experiment"
    for name, source in (("done", reference_run), ("fresh", fresh)):
        shutil.copytree(source, experiment / "trials" / name / "run")
    code, out, err = run_cli(capsys, "checkpoint", str(experiment))
    assert code == 0 and err == "" and not list(experiment.rglob("portable.pt")), out
    assert out.splitlines() == [f"skipped: {experiment / 'trials' / 'fresh' / 'run'} has no checkpoint yet (checkpoints/last.pt): nothing to write",
                                "skipped 1 finished trial"]  # fmt: skip


# ---------------------------------------------------------------------------- one writer
def files(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def test_a_run_in_use_refuses_a_second_writer_and_can_still_be_evaluated(tmp_path, capsys, reference_run):
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "ehcama.cli", "train", *SMOKE_ARGS, "--out", str(run)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    checkpoint = run / "checkpoints" / "last.pt"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not checkpoint.is_file():
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGSTOP)  # holds still (and holds its lock) while it is checked
    try:
        assert proc.poll() is None, f"the run ended too early: {proc.stderr.read().decode()[-500:]}"
        before = files(run)
        code, _, err = run_cli(capsys, "train", "--resume", str(run), "--no-progress")
        assert code == 2 and err.startswith("ehcama: error: ") and err.count("\n") == 1, err
        assert f"run directory {run} is in use by process {proc.pid} on host " in err and "nothing was changed" in err
        assert files(run) == before  # the refused writer changed nothing
        code, out, err = run_cli(capsys, "evaluate", str(run), "--episodes", "2", "--json")  # readers need no lock
        assert code == 0 and json.loads(out)["cfe"] >= 0, err
        assert files(run) == before
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    assert proc.wait(timeout=300) == 0, proc.stderr.read().decode()[-500:]
    assert results(run) == results(reference_run)  # the run in use went on undisturbed
    assert rows(run / "metrics.csv") == rows(reference_run / "metrics.csv")


def test_a_lock_lives_exactly_as_long_as_its_process(tmp_path):
    from ehcama.locks import DirectoryInUse, DirectoryLock

    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from ehcama.locks import DirectoryLock; "
         f"lock = DirectoryLock({str(tmp_path)!r}).acquire(); print('locked', flush=True); time.sleep(120)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        start = time.monotonic()
        with pytest.raises(DirectoryInUse, match=f"is in use by process {holder.pid} on host "):
            DirectoryLock(tmp_path, "run directory").acquire(wait=0.5)
        assert time.monotonic() - start >= 0.5  # it waited as long as asked
    finally:
        holder.kill()  # SIGKILL: no chance to clean up
        holder.wait()
    lock = DirectoryLock(tmp_path, "run directory").acquire()  # free at once: never a stale lock
    assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    with pytest.raises(DirectoryInUse, match=f"process {os.getpid()}"):  # another writer in this process too
        DirectoryLock(tmp_path).acquire()
    lock.release()
    assert (tmp_path / ".lock").read_text() == ""  # released: no holder named
    DirectoryLock(tmp_path).acquire().release()


def test_a_second_experiment_driver_is_refused_and_changes_nothing(tmp_path, capsys):
    from ehcama.experiments.runner import experiment_lock

    out = tmp_path / "exp"
    args = ["experiment", "scalability", "--preset", "smoke", "--methods", "sac", "--uavs", "4", "--seeds", "0",
            "--backend", "local", "--out", str(out)]  # fmt: skip
    with experiment_lock(out):  # the first driver
        before = files(out)
        code, _, err = run_cli(capsys, *args)
        assert files(out) == before and not list((out / "trials").iterdir())
    assert code == 2 and err.startswith("ehcama: error: ") and err.count("\n") == 1, err
    assert f"experiment directory {out} is in use by process {os.getpid()}" in err and "another `ehcama experiment`" in err


def test_a_trial_held_elsewhere_is_waited_for_and_never_written_twice(tmp_path):
    import threading

    from ehcama.experiments.trial import read_result, store_result, trial_lock
    from ehcama.locks import DirectoryInUse

    row = {"method": "sac", "trained_uavs": 4, "eval_uavs": 4, "seed": 0, "coverage": 0.5, "fairness": 0.5, "energy": 0.5,
           "cfe": 0.5, "return": 1.0, "train_episodes": 16, "train_wall_s": 1.0, "eval_episodes": 4, "eval_wall_s": 0.1}  # fmt: skip
    result = {"key": "k", "rows": [row], "curve": []}
    held = trial_lock(tmp_path, wait=0)  # e.g. a worker of a killed driver, still finishing
    with pytest.raises(DirectoryInUse, match="trial directory .* is in use by process"):
        store_result(tmp_path, result, wait=0.3)
    assert read_result(tmp_path) is None  # refused: nothing written
    threading.Timer(0.5, held.release).start()
    start = time.monotonic()
    store_result(tmp_path, result, wait=30)  # waits for the holder, then writes
    assert time.monotonic() - start >= 0.4 and read_result(tmp_path)["rows"] == result["rows"]


# ---------------------------------------------------------------------------- checkpoints
class Hostile:
    """Unpickling this would create a file: a stand-in for arbitrary code execution."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_a_hostile_pickle_in_a_checkpoint_never_runs(tmp_path, capsys, reference_run):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "learner": Hostile(str(marker))}, path)
    with pytest.raises(ValueError, match="holds pickled objects, refused"):
        load_checkpoint(path)
    assert not marker.exists()
    # the same through the command line, in a copy of a real run directory
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text((reference_run / "config.json").read_text())
    (run / "checkpoints" / "last.pt").write_bytes(path.read_bytes())
    code, _, err = run_cli(capsys, "evaluate", str(run), "--episodes", "1")
    assert code == 2 and "holds pickled objects" in err and err.count("\n") == 1
    assert not marker.exists()


def _copy_run(src: Path, dst: Path) -> Path:
    (dst / "checkpoints").mkdir(parents=True)
    (dst / "config.json").write_text((src / "config.json").read_text())
    (dst / "checkpoints" / "last.pt").write_bytes((src / "checkpoints" / "last.pt").read_bytes())
    return dst


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("truncate", "is truncated or corrupt"),
        ("garbage", "is truncated or corrupt"),
        ("empty", "is truncated or corrupt"),
        ("missing", "does not exist"),
        ("version", "incompatible with"),
        ("config", "different config"),
        ("not-json", "is not valid JSON"),
        ("foreign", "is not an ehcama-checkpoint-1 file"),
    ],
)
def test_damaged_run_directories_give_one_line_errors(tmp_path, capsys, reference_run, damage, message):
    run = _copy_run(reference_run, tmp_path / "run")
    ckpt = run / "checkpoints" / "last.pt"
    data = ckpt.read_bytes()
    config = json.loads((run / "config.json").read_text())
    if damage == "truncate":
        ckpt.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        ckpt.write_bytes(b"\x00\x01not a checkpoint" * 100)
    elif damage == "empty":
        ckpt.write_bytes(b"")
    elif damage == "missing":
        ckpt.unlink()
    elif damage == "version":
        config["version"] = "99.0.0"
        (run / "config.json").write_text(json.dumps(config))
    elif damage == "config":
        config["config"]["lr"] = 0.5
        (run / "config.json").write_text(json.dumps(config))
    elif damage == "not-json":
        (run / "config.json").write_text("{ half")
    elif damage == "foreign":
        torch.save({"weights": torch.zeros(3)}, ckpt)
    for args in (["evaluate", str(run), "--episodes", "1"], ["train", "--resume", str(run)]):
        code, out, err = run_cli(capsys, *args)
        if damage == "missing" and args[0] == "train":
            continue  # resuming a run killed before its first checkpoint starts it over
        assert code == 2, (args, err)
        assert err.startswith("ehcama: error: ") and err.count("\n") == 1 and message in err, err
        assert "Traceback" not in out + err


# ---------------------------------------------------------------------------- faults
def test_a_finished_run_keeps_its_policy_without_its_checkpoints(tmp_path, capsys, reference_run):
    # policy.pt (the actor alone) evaluates the run exactly as its last checkpoint does, at its
    # own N and at another, once the checkpoints are gone (a grid's committed trials)
    assert (reference_run / POLICY_FILE).stat().st_size < (reference_run / "checkpoints" / "last.pt").stat().st_size / 4
    run = tmp_path / "run"
    shutil.copytree(reference_run, run)
    evaluations = [["evaluate", str(run), "--episodes", "3", "--json"], ["evaluate", str(run), "--episodes", "2", "--uavs", "7", "--json"]]
    with_checkpoint = [run_cli(capsys, *args) for args in evaluations]
    shutil.rmtree(run / "checkpoints")
    assert [run_cli(capsys, *args) for args in evaluations] == with_checkpoint
    assert all(code == 0 for code, _, _ in with_checkpoint)
    # a run finished before runs wrote policy.pt gains it from its checkpoint when resumed
    old = tmp_path / "old"
    shutil.copytree(reference_run, old)
    (old / POLICY_FILE).unlink()
    assert main(["train", "--resume", str(old)]) == 0
    capsys.readouterr()
    assert torch.equal(*(load_checkpoint(d / POLICY_FILE)["actor"]["head.mu.weight"] for d in (old, reference_run)))
    # a checkpoint of another attempt (not the final one) is never taken for the finished policy
    stale = load_checkpoint(reference_run / "checkpoints" / "last.pt")
    stale["counters"]["episodes"] = 8
    (run / "checkpoints").mkdir()
    torch.save(stale, run / "checkpoints" / "last.pt")
    assert [run_cli(capsys, *args) for args in evaluations] == with_checkpoint  # policy.pt, not the stale checkpoint
    (run / POLICY_FILE).rename(run / "kept.pt")
    code, _, err = run_cli(capsys, "evaluate", str(run), "--episodes", "1")
    assert code == 2 and "checkpoints/last.pt is at 8 episodes but the run finished at 24" in err
    assert main(["train", "--resume", str(run)]) == 0 and not (run / POLICY_FILE).exists()  # not exported; result stands
    capsys.readouterr()
    shutil.rmtree(run / "checkpoints")
    # neither file: one line
    code, _, err = run_cli(capsys, "evaluate", str(run), "--episodes", "1")
    assert code == 2 and "holds no trained policy" in err and err.count("\n") == 1
    # a policy.pt of another config is refused
    shutil.copytree(reference_run, other := tmp_path / "other")
    shutil.rmtree(other / "checkpoints")
    config = json.loads((other / "config.json").read_text())
    config["config"]["lr"] = 0.5
    (other / "config.json").write_text(json.dumps(config))
    code, _, err = run_cli(capsys, "evaluate", str(other), "--episodes", "1")
    assert code == 2 and f"{POLICY_FILE} was written with a different config" in err


def test_a_non_finite_loss_stops_cleanly_with_the_last_good_checkpoint(tmp_path, monkeypatch):
    cfg = replace(preset("smoke"), device="cpu", episodes=16, checkpoint_every=4, final_eval_episodes=2)
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    real_losses = trainer.learner.losses
    calls = []

    def poisoned(batch, generator):
        losses, stats = real_losses(batch, generator)
        calls.append(1)
        if len(calls) > 15:
            losses["critic"] = losses["critic"] * float("nan")
        return losses, stats

    monkeypatch.setattr(trainer.learner, "losses", poisoned)
    with pytest.raises(NonFiniteError, match="loss 'critic' became nan"):
        trainer.train()
    payload = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert 4 <= payload["counters"]["episodes"] < 16
    for tensor in payload["learner"].values():
        assert torch.isfinite(tensor).all()


def test_non_finite_parameters_are_never_checkpointed(tmp_path):
    cfg = replace(preset("smoke"), device="cpu", episodes=8, final_eval_episodes=2)
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    trainer._prepare_dir(resume=False)
    trainer.start_collection()
    with torch.no_grad():
        next(trainer.learner.actor.parameters()).fill_(float("inf"))
    with pytest.raises(NonFiniteError, match="parameter 'actor.*is not finite"):
        trainer.checkpoint()
    assert not (tmp_path / "run" / "checkpoints" / "last.pt").exists()


def test_a_full_disk_is_reported_before_training(tmp_path, capsys, monkeypatch):
    import shutil

    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=1024))
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--out", str(tmp_path / "run"), "--device", "cpu")
    assert code == 2 and "not enough free space" in err and err.count("\n") == 1


def test_a_failing_checkpoint_write_keeps_the_last_good_one(tmp_path, capsys, monkeypatch):
    import errno

    import ehcama.io

    real_save = torch.save
    calls = []

    def flaky_save(obj, f, *args, **kwargs):
        calls.append(1)
        if len(calls) >= 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(ehcama.io.torch, "save", flaky_save)
    run = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--episodes", "16", "--set", "checkpoint_every=4",
                           "--device", "cpu", "--out", str(run), "--no-progress")  # fmt: skip
    assert code == 2 and "No space left on device" in err and "--resume" in err and err.count("\n") == 1
    monkeypatch.setattr(ehcama.io.torch, "save", real_save)
    assert load_checkpoint(run / "checkpoints" / "last.pt")["counters"]["episodes"] == 4
    assert not [p for p in (run / "checkpoints").iterdir() if p.name != "last.pt"]  # no temp file left


def test_an_unwritable_output_directory_is_reported(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--out", str(blocker / "run"), "--device", "cpu")
    assert code == 2 and "cannot write the run directory" in err


# ---------------------------------------------------------------------------- bad input
BAD_CLI = [
    (["train", "--uavs", "0"], "--uavs must be an integer >= 1, got 0"),
    (["train", "--uavs", "x"], "'x' is not a valid integer"),
    (["train", "--seed", "-1"], "--seed must be an integer >= 0"),
    (["train", "--episodes", "0"], "--episodes must be an integer >= 1"),
    (["train", "--preset", "fast"], "--preset must be one of paper, quick, converged, smoke"),
    (["train", "--method", "ppo"], "method must be one of"),
    (["train", "--device", "gpu0"], "device must be 'auto', 'cpu', 'cuda' or 'cuda:K'"),
    (["train", "--set", "=3"], "--set expects KEY=VALUE"),
    (["train", "--set", "lr=0"], "TrainConfig.lr must be a finite number > 0"),
    (["train", "--set", "lr=fast"], "TrainConfig.lr must be a finite number > 0"),
    (["train", "--set", "gamma=1.5"], "TrainConfig.gamma must be <= 1"),
    (["train", "--set", "tau=-0.1"], "TrainConfig.tau must be a finite number > 0"),
    (["train", "--set", "batch_size=0"], "TrainConfig.batch_size must be an integer >= 1"),
    (["train", "--set", "hidden=30", "--set", "heads=4"], "hidden (30) must be divisible by heads (4)"),
    (["train", "--set", "hidden_dtype=int8"], "TrainConfig.hidden_dtype must be one of"),
    (["train", "--set", "buffer_capacity=10"], "must hold at least one episode per environment"),
    (["train", "--set", "adaptive_alpha=yes"], "TrainConfig.adaptive_alpha must be true or false"),
    (["train", "--set", "alpha=-1"], "TrainConfig.alpha must be a finite number >= 0"),
    (["train", "--set", "num_envs=0"], "TrainConfig.num_envs must be an integer >= 1"),
    (["train", "--set", "learning_rate=1e-3"], "unknown TrainConfig field(s) learning_rate; accepted:"),
    (["train", "--set", "env.boundary=wrap"], "ReconConfig.boundary must be one of 'clip', 'free'"),
    (["train", "--set", "env.area=0"], "ReconConfig.area must be a finite number > 0"),
    (["train", "--set", "env.num_pois=-5"], "ReconConfig.num_pois must be an integer >= 1"),
    (["train", "--set", "env.share_scope=all"], "ReconConfig.share_scope must be one of 'group', 'neighbours'"),
    (["train", "--set", "env.speed=3"], "unknown ReconConfig field(s) speed"),
    (["train", "--resume", "nowhere"], "is not a run directory (no config.json)"),
    (["train", "--resume", "nowhere", "--uavs", "5"], "--resume continues a run with its own config; drop --uavs"),
    (["evaluate", "--policy", "hover", "--uavs", "-3"], "--uavs must be an integer >= 1, got -3"),
    (["evaluate", "--policy", "hover", "--episodes", "0"], "--episodes must be an integer >= 1"),
    (["evaluate"], "give a run directory or --policy"),
    (["evaluate", "no-such-run"], "is not a run directory"),
    (["evaluate", "--policy", "hover", "--seed", "-2"], "--seed must be an integer >= 0"),
    (["evaluate", "--policy", "hover", "--threads", "-1"], "--threads must be an integer >= 0"),
    (["evaluate", "--policy", "hover", "--pois", "0"], "--pois must be an integer >= 1"),
    (["evaluate", "--policy", "greedy"], "--policy must be one of random, hover, heuristic"),
    (["render", "--policy", "hover", "--fps", "0"], "--fps must be an integer >= 1"),
    (["render", "--policy", "hover", "--uavs", "0"], "--uavs must be an integer >= 1"),
    (["render", "--policy", "hover", "--out", "frames.png"], "--out must end in .gif"),
    (["render", "--policy", "hover", "--out", "no/such/dir/x.gif"], "does not exist"),
    # configs that could not do what they say: refused before any run directory is made
    (["train", "--preset", "smoke", "--set", "batch_size=100000"],
     "TrainConfig.batch_size (100000) is larger than the replay: buffer_capacity 400 holds at most 396"),
    (["train", "--preset", "smoke", "--set", "buffer_capacity=1000", "--set", "batch_size=350", "--set", "warmup_timeslots=0"],
     "TrainConfig.batch_size (350) is more than the replay ever holds in this run (300 sampleable timeslots"),
    (["train", "--preset", "smoke", "--set", "warmup_timeslots=301"],
     "TrainConfig.warmup_timeslots (301) is longer than the whole run: 300 timeslots"),
    (["train", "--preset", "smoke", "--set", "updates_per_timeslot=0.001"],
     "TrainConfig.updates_per_timeslot (0.001) with warmup_timeslots 100 and batch_size 16 makes no update"),
    (["train", "--preset", "smoke", "--episodes", "4", "--set", "eval_every=8"], "TrainConfig.eval_every (8) is longer than the run (episodes 4)"),
    (["train", "--preset", "smoke", "--set", "checkpoint_every=13"],
     "TrainConfig.checkpoint_every (13) is longer than the run (episodes 12): no periodic checkpoint"),
    (["train", "--preset", "smoke", "--method", "variant-b", "--set", "rollout_length=76"],
     "TrainConfig.rollout_length (76) is longer than the run: each environment collects 75 timeslots"),
    (["train", "--preset", "quick", "--set", "buffer_capacity=1600", "--set", "batch_size=1590"],
     "TrainConfig.batch_size (1590) is larger than the replay: buffer_capacity 1600 holds at most 1584"),
]


@pytest.mark.parametrize(("args", "message"), BAD_CLI, ids=[" ".join(a) for a, _ in BAD_CLI])
def test_bad_command_line_input(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(capsys, *args)
    assert code == 2, err
    assert err.startswith("ehcama: error: ") and err.count("\n") == 1, err
    assert message in err, err
    assert not (tmp_path / "runs").exists(), "a rejected command must not leave a run directory"


BAD_CONFIG_FILES = [
    ("{ nope", "is not valid JSON"),
    ("[1, 2]", "must hold a JSON object of TrainConfig fields, got list"),
    ('{"env": 3}', "'env' must be an object of ReconConfig fields"),
    ('{"gamma": "high"}', "TrainConfig.gamma must be a finite number"),
    ('{"env": {"comm_range": -1}}', "ReconConfig.comm_range must be a finite number > 0"),
    ('{"optimizer": "sgd"}', "unknown TrainConfig field(s) optimizer"),
]


@pytest.mark.parametrize(("text", "message"), BAD_CONFIG_FILES)
def test_bad_config_files(tmp_path, capsys, text, message):
    path = tmp_path / "cfg.json"
    path.write_text(text)
    code, _, err = run_cli(capsys, "train", "--config", str(path), "--out", str(tmp_path / "run"))
    assert code == 2 and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "run").exists()


def test_a_good_config_file_is_applied(tmp_path, capsys):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"episodes": 8, "device": "cpu", "gif": False, "final_eval_episodes": 2,
                                "env": {"num_pois": 30}}))  # fmt: skip
    code, _, err = run_cli(capsys, "train", "--preset", "smoke", "--config", str(path), "--out", str(tmp_path / "run"), "--no-progress")
    assert code == 0, err
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert saved["episodes"] == 8 and saved["env"]["num_pois"] == 30


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(METHODS))
def test_the_same_seed_gives_the_same_run_in_another_process(tmp_path, capsys, method):
    args = ["train", "--method", method, *SMOKE_ARGS, "--episodes", "8", "--seed", "3"]
    here, there = tmp_path / "here", tmp_path / "there"
    assert main([*args, "--out", str(here)]) == 0
    capsys.readouterr()
    proc = subprocess.run([sys.executable, "-m", "ehcama.cli", *args, "--out", str(there)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert results(there) == results(here)
    assert rows(there / "metrics.csv") == rows(here / "metrics.csv")
    if "THP_MEM_ALLOC_ENABLE" not in os.environ:  # this process imported torch first, the other ehcama:
        # the same run with torch's tensors on huge pages there and not here
        machine = [json.loads((run / "config.json").read_text())["machine"]["thp_mem_alloc"] for run in (here, there)]
        assert machine == [None, "1"]


@pytest.mark.parametrize(
    ("env", "code", "expected"),
    [({}, "import ehcama", "1 True"), ({"THP_MEM_ALLOC_ENABLE": "0"}, "import ehcama", "0 False"),
     ({"THP_MEM_ALLOC_ENABLE": "1"}, "import ehcama", "1 False"), ({}, "import torch, ehcama", "None False"),
     ({"THP_MEM_ALLOC_ENABLE": "1", "EHCAMA_THP_DEFAULT": "1"}, "import ehcama", "1 True")],  # from an ehcama parent
)  # fmt: skip
def test_huge_pages_are_on_unless_the_user_or_torch_came_first(env, code, expected):
    """torch reads THP_MEM_ALLOC_ENABLE once, when it is imported: ehcama sets it when torch is
    not imported yet and the user has not chosen (ehcama/__init__.py), and marks it as its default."""
    clean = {k: v for k, v in os.environ.items() if k not in ("THP_MEM_ALLOC_ENABLE", "EHCAMA_THP_DEFAULT")}
    probe = f"{code}; import os; print(os.environ.get('THP_MEM_ALLOC_ENABLE'), ehcama.huge_pages_by_default)"
    proc = subprocess.run([sys.executable, "-c", probe], env={**clean, **env}, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.split() == expected.split(), proc.stderr[-500:]


def test_a_run_uses_one_thread_unless_told_and_a_trial_keeps_its_cpus(tmp_path, monkeypatch):
    """Two or more torch threads round differently from process to process (``use_threads``), so
    a config's ``threads=0`` means one; a trial trains (and resumes) with the threads its config
    asks for, else those its runner gave it, and the thread count stays out of trial keys."""
    from ehcama.experiments import trial as trial_module
    from ehcama.experiments.plan import make_plan

    cfg = replace(preset("smoke"), device="cpu")
    before = torch.get_num_threads()
    try:
        for threads, given, expected in ((0, None, 1), (2, None, 2), (0, 2, 2), (2, 1, 1)):
            torch.set_num_threads(3)
            Trainer(replace(cfg, threads=threads), tmp_path / f"run-{threads}-{given}", progress=False, threads=given)
            assert torch.get_num_threads() == expected, (threads, given)
        seen = []
        record = lambda *args, threads, **kwargs: seen.append(threads) or {}  # noqa: E731
        monkeypatch.setattr(trial_module, "train", record)
        monkeypatch.setattr(trial_module, "resume", record)
        plain, asked = (make_plan("scalability", "smoke", methods=("ehcama",), uavs=(3,), seeds=(0,), overrides=o).trials[0]
                        for o in (None, {"threads": 3}))  # fmt: skip
        torch.set_num_threads(2)  # as execute_trial sets the runner's CPUs
        trial_module._train(plain, tmp_path / "plain" / "run")
        trial_module._train(asked, tmp_path / "asked" / "run")
        (tmp_path / "resumed" / "run").mkdir(parents=True)
        (tmp_path / "resumed" / "run" / "config.json").write_text("{}")
        trial_module._train(plain, tmp_path / "resumed" / "run")
        assert seen == [2, 3, 2]
        # the committed converged trials keep their keys
        spec = make_plan("scalability", "converged", methods=("ehcama",), uavs=(20,), seeds=(0,)).trials[0]
        assert spec.key == "ehcama-n20-s0-5142577b"
    finally:
        torch.set_num_threads(before)
