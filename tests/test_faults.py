"""Faults injected into experiment grids, with nothing lost and nothing done twice.

(a) the driver SIGKILLed mid-grid and the command run again; (c) a full disk while the result
files are written; (d) a real two-node Ray cluster on loopback addresses (``ray start --head``
and ``ray start --address``, each with its own temp dir), the grid run through ``RAY_ADDRESS``,
the second node killed mid-grid and, (b), the worker of the trial on the head node SIGKILLed:
Tune retries both (a bounded number of times) and each resumes from its checkpoint. The kills happen at known points: ``tests/fault_hook/sitecustomize.py``, on the
subprocesses' ``PYTHONPATH``, makes a trainer kill itself or pause right after a checkpoint.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from ehcama.cli import main
from ehcama.experiments import make_plan, run_experiment

# One xdist worker runs this module (its grid fixture is built once) and, in turn, the other
# test that starts a Ray cluster (tests/test_experiments.py): two clusters at once on two cores
# would starve the node health checks this module's cluster test relies on.
pytestmark = pytest.mark.xdist_group("ray")

HOOK = Path(__file__).parent / "fault_hook"
METHODS = ("sac", "ddpg")
GRID = ["experiment", "scalability", "--preset", "smoke", "--methods", ",".join(METHODS), "--uavs", "4", "--seeds", "0"]
WALL = ("train_wall_s", "eval_wall_s")


def plan():
    return make_plan("scalability", "smoke", methods=METHODS, uavs=(4,), seeds=(0,))


def keys() -> list[str]:
    return [t.key for t in plan().trials]


def results(out: Path) -> tuple[list[dict[str, str]], str]:
    """The result CSV without its wall times, and the Markdown table."""
    with open(out / "scalability.csv", newline="") as handle:
        rows = [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(handle)]
    return rows, (out / "scalability.md").read_text()


def log(out: Path, key: str) -> str:
    return (out / "trials" / key / "run" / "train.log").read_text()


def started(text: str) -> int:
    """How many times a run was started from scratch (the trainer logs 'training ...')."""
    return sum(" INFO training " in line for line in text.splitlines())


def files(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def fault_env(control: Path, **extra: str) -> dict[str, str]:
    src = str(Path(__file__).parents[1] / "src")
    path = os.pathsep.join([str(HOOK), src, os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "EHCAMA_FAULTS": str(control), "RAY_DEDUP_LOGS": "0", **extra}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The grid, uninterrupted (local backend, one torch thread per trial like every backend)."""
    out = tmp_path_factory.mktemp("reference")
    summary = run_experiment(plan(), out, backend="local", echo=lambda *_: None)
    assert summary["ran"] == 2 and not summary["errors"]
    return out


# ---------------------------------------------------------------------------- (a) the driver
def test_a_driver_killed_mid_grid_continues_where_it_stopped(tmp_path, capsys, reference):
    first, second = keys()
    out, control = tmp_path / "exp", tmp_path / "control"
    control.mkdir()
    (control / f"kill-{second}").touch()  # the driver dies right after the second trial's first checkpoint
    proc = subprocess.run([sys.executable, "-m", "ehcama.cli", *GRID, "--backend", "local", "--out", str(out)],
                          env=fault_env(control), capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-800:]
    assert (out / "trials" / first / "result.json").is_file()
    assert (out / "trials" / second / "run" / "checkpoints" / "last.pt").is_file()
    assert not (out / "trials" / second / "result.json").exists()
    finished = files(out / "trials" / first)

    assert main([*GRID, "--backend", "local", "--out", str(out)]) == 0  # the same command again
    assert "2 trials, 1 already finished, 1 to run" in capsys.readouterr().out
    assert files(out / "trials" / first) == finished  # the finished trial is kept as it was
    assert f"resumed {plan().trials[1].method} at 4 episodes" in log(out, second)
    assert [started(log(out, k)) for k in (first, second)] == [1, 1]  # none trained twice
    assert results(out) == results(reference)


# ---------------------------------------------------------------------------- (c) a full disk
@pytest.mark.parametrize("target", ["scalability.csv", "scalability.md", "scalability.json"])
def test_a_full_disk_while_result_files_are_written_keeps_the_last_good_ones(tmp_path, capsys, monkeypatch, reference, target):
    out = tmp_path / "exp"
    shutil.copytree(reference, out, ignore=shutil.ignore_patterns("ray", ".lock"))
    one = [*GRID[:5], METHODS[0], *GRID[6:], "--backend", "local", "--out", str(out)]
    assert main(one) == 0  # results of one method: the last good files
    capsys.readouterr()
    good = {name: (out / name).read_bytes() for name in ("scalability.csv", "scalability.md", "scalability.json")}

    real = os.fdopen

    def filling(fd, *args, **kwargs):
        handle = real(fd, *args, **kwargs)
        if f".{target}." not in os.readlink(f"/proc/self/fd/{fd}"):
            return handle

        class Full:  # writes half, then the disk is full
            def __getattr__(self, name):
                return getattr(handle, name)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                handle.close()

            def write(self, data):
                handle.write(data[: len(data) // 2])
                raise OSError(errno.ENOSPC, "No space left on device")

        return Full()

    monkeypatch.setattr(os, "fdopen", filling)
    code = main([*GRID, "--backend", "local", "--out", str(out)])  # both methods: every file changes
    monkeypatch.setattr(os, "fdopen", real)
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("ehcama: error: ") and err.count("\n") == 1, err
    assert "No space left on device" in err and target in err
    assert (out / target).read_bytes() == good[target]  # the last good file, whole
    assert not [p for p in out.rglob("*.tmp")]  # no temp file left
    assert main([*GRID, "--backend", "local", "--out", str(out)]) == 0  # room again: the same command finishes
    assert results(out) == results(reference)


# ---------------------------------------------------------------------------- (d) a real cluster
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree(marker: str) -> list[int]:
    """The processes whose command line names ``marker`` (a node's temp dir), and all their
    descendants (Ray's workers rename themselves, so they are found by parent)."""
    parents: dict[int, int] = {}
    roots = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if marker in cmdline and "ray start" not in cmdline:
            roots.append(int(entry.name))
    found, frontier = set(roots), list(roots)
    while frontier:
        pid = frontier.pop()
        for child, parent in parents.items():
            if parent == pid and child not in found:
                found.add(child)
                frontier.append(child)
    return sorted(found)


def _kill(pids: list[int], sig: int) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class Cluster:
    """A head node and a worker node on this machine, on loopback addresses only."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.dirs = {name: tempfile.mkdtemp(prefix=f"ehc{name}") for name in ("head", "node")}  # short: socket paths
        self.port = _free_port()
        self.address = f"127.0.0.2:{self.port}"
        common = ["--num-cpus=1", "--object-store-memory=100000000", "--disable-usage-stats"]
        # Ray turns 127.0.0.1 into this machine's outward address; other loopback addresses are kept.
        self._start(["--head", f"--port={self.port}", "--node-ip-address=127.0.0.2", f"--temp-dir={self.dirs['head']}",
                     "--include-dashboard=false", f"--ray-client-server-port={_free_port()}", *common])  # fmt: skip
        self._start([f"--address={self.address}", "--node-ip-address=127.0.0.3", f"--temp-dir={self.dirs['node']}", *common])

    def _start(self, args: list[str]) -> None:
        ray = Path(sys.executable).with_name("ray")  # the console script beside this Python
        proc = subprocess.run([str(ray), "start", *args], env=self.env,
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        if proc.returncode != 0:
            self.stop()
            pytest.fail(f"ray start failed: {proc.stderr[-1500:]}")

    def pids(self, name: str) -> list[int]:
        return _tree(self.dirs[name])

    def kill_node(self) -> list[int]:
        pids = self.pids("node")
        _kill(pids, signal.SIGKILL)
        return pids

    def stop(self, timeout: float = 20.0) -> None:
        """SIGTERM every process of both nodes, SIGKILL what is left after ``timeout`` seconds."""
        pids = sorted(set(self.pids("node")) | set(self.pids("head")))
        _kill(pids, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(_alive(p) for p in pids):
            time.sleep(0.1)
        _kill([p for p in pids if _alive(p)], signal.SIGKILL)
        for directory in self.dirs.values():
            shutil.rmtree(directory, ignore_errors=True)


@pytest.mark.slow
def test_a_grid_on_a_two_node_cluster_survives_a_lost_node_and_a_killed_worker(tmp_path, reference):
    pytest.importorskip("ray")
    control = tmp_path / "control"
    control.mkdir()
    # Token authentication (Ray's default) with a token of this test's own; a dead node is
    # noticed within seconds rather than the default half minute.
    # (1 s x 5: a live node on two cores shared with another test worker is not declared dead)
    env = fault_env(control, RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_health_check_period_ms="1000",
                    RAY_health_check_timeout_ms="1000", RAY_health_check_failure_threshold="5")  # fmt: skip
    env.pop("RAY_ADDRESS", None)
    cluster = Cluster(env)
    try:
        # The smoke grid through RAY_ADDRESS. Both trials pause after their first checkpoint, one
        # on each node (one CPU each); then the second node is killed, and (b) the worker of the
        # trial on the head node too.
        (control / "pause").touch()
        out = tmp_path / "exp"
        driver = subprocess.Popen([sys.executable, "-m", "ehcama.cli", *GRID, "--out", str(out)],
                                  env={**env, "RAY_ADDRESS": cluster.address},
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        try:
            paused = {k: control / f"paused-{k}" for k in keys()}
            # a hang guard, not a speed target: the whole test takes about 100 s alone, but the two
            # trials took over 180 s to pause beside other work on a heavily loaded host
            deadline = time.monotonic() + 600
            while not all(p.is_file() and p.read_text() for p in paused.values()):
                assert driver.poll() is None and time.monotonic() < deadline, driver.communicate()[1][-1500:]
                time.sleep(0.1)
            workers = {k: int(p.read_text()) for k, p in paused.items()}
            node = set(cluster.pids("node"))
            on_node = [k for k, pid in workers.items() if pid in node]
            on_head = [k for k, pid in workers.items() if pid not in node]
            assert len(on_node) == len(on_head) == 1, (workers, node)  # one CPU per node: one trial each
            killed = cluster.kill_node()
            assert workers[on_node[0]] in killed
            os.kill(workers[on_head[0]], signal.SIGKILL)  # (b): a worker dies on a live node
            (control / "go").touch()
            stdout, stderr = driver.communicate(timeout=300)
        finally:
            if driver.poll() is None:
                driver.kill()
        assert driver.returncode == 0, stderr[-1500:]
        for key in keys():  # both resumed from their checkpoints; none started twice
            assert "resumed" in log(out, key) and started(log(out, key)) == 1, log(out, key)
        assert results(out) == results(reference)  # nothing lost: the files of an uninterrupted grid
        assert not any(_alive(p) for p in killed)
    finally:
        stopping = time.monotonic()
        cluster.stop(timeout=20)
    assert time.monotonic() - stopping < 30
    assert not cluster.pids("head") and not cluster.pids("node")
