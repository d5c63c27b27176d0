"""Training throughput: the cost of one update on a replay like the one training sees, against a
2048^3 float32 matmul timed in the same process, before and after a code change.

For each method and width d (the paper's 256 and the quick preset's 64) at N = 20 UAVs (``--uavs``:
the team size; the PoIs stay at the environment's 120), a fresh
trainer (quick preset, 16 collection environments, minibatch 128 timeslots) fills its replay
with whole episodes (100 timeslots of each of the 16 environments: 1,600 timeslots) of one of
these policies, then one update (minibatch sampled from the replay: target, critic and actor
losses, backward, clipping, Adam, soft update) is timed ``--repeats`` times:

- ``untrained``: the trainer's own collection with its untrained networks, which is what the
  warm-up stores: the untrained actor gives every UAV about the same action, so the swarm piles
  up in a corner and every UAV observes most of the others (the densest graphs training sees);
- ``random``: uniform actions (``ehcama.envs.policies`` ``random``), a swarm spread at random;
- ``heuristic``: ``ehcama.envs.policies`` ``heuristic``, standing in for a trained policy: each
  UAV flies to a PoI and hovers over it, as trained EHCAMA policies do.

The critics' hidden states are those of the networks run on the stored actions, as in training.
The on-policy Variant B is timed on its 20-timeslot rollout of the 16 environments (the last 20
timeslots of the episode). Each update is timed right after one matmul of the reference, and
``update / matmul`` is the median of those per-repeat ratios: the machine may be shared, and
the ratio of two timings taken together moves less than either. ``edges`` is the mean number of
UAVs and of PoIs each UAV observes per stored timeslot (itself included among the UAVs): an
update's cost grows with it in the graph methods (the relative-position encoders work on the
observation graph's edge list). FLOPs of one update come from
``torch.utils.flop_counter.FlopCounterMode`` (matmuls and attention, forward and backward).
``mm / matmul`` is the time an update spends inside its matrix-product kernels (profiled: their
own time, forward and backward, mean of 3 updates) over the reference matmul: the floor of
``update / matmul`` for eager code that computes the same products with the same kernels.

Before and after: with ``--baseline REV`` (default: the revision before the update's latest
change) each measurement runs in two subprocesses, one importing the package's ``src`` of
``REV`` (extracted with ``git archive`` into a temporary directory) and one the ``src`` next to
this script. Both fill their replays (one after the other), then their updates are timed in
turns, the order alternating between repeats, each right after its own process's matmul
reference: both revisions meet the same machine, and ``vs before`` is the median over repeats
of the current update's time over the baseline's timed beside it (a change of a few percent
shows there, where two runs minutes apart on a shared machine differ by more). Both run the
same updates from the same seed, so a line after each pair says whether their parameters
ended bit-identical (a change meant to compute the same thing should say "the same"). ``--baseline
none`` measures the current code only, in this process. Each process
imports the package before torch, as ``ehcama train`` does, so each gets the huge-page setting of
its revision (``ehcama/__init__.py``; ``THP_MEM_ALLOC_ENABLE=0`` in the environment turns it off
for both, to time the code alone).

    python benchmarks/train_throughput.py [--methods ehcama,sac] [--hidden 64,256]
        [--fills untrained,random,heuristic] [--baseline REV|none] [--threads 1] [--device cpu]
        [--profile K]  (with --baseline none: the K operations of largest own time per row)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import ehcama  # (before torch, as in training: it puts large tensors on huge pages)

# isort: split
import torch

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "da49e7b"
"""The last revision before the update's latest change (``c27b0fa``: the critics' split step, the
written-out attention, fused Adam; issue 13)."""
PAPER_RATIO = 0.04
FILLS = ("untrained", "random", "heuristic")
MATMUL_OPS = frozenset({"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::addbmm"})
"""The matrix-product kernels whose own time (profiled) is an update's floor (see ``matmul_floor``)."""
EPISODE = 100
"""Timeslots of one episode (the environment's default horizon)."""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _timed(fn: Any, device: torch.device) -> float:
    _sync(device)
    t0 = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t0


def forced_actions(trainer: Any, name: str) -> None:
    """Make the trainer collect with the reference policy ``name`` instead of its own actor's
    actions (the networks still run, so the stored hidden states are those of the networks on
    the actions taken)."""
    from ehcama.envs.policies import make_policy

    policy = make_policy(name, seed=trainer.cfg.seed)
    policy.reset(trainer.env)
    learner = trainer.learner
    if learner.off_policy:
        learner.explore = lambda action, generator: policy.act(trainer._obs, trainer.env)
        return
    own = learner.collect_rollout

    def collect_rollout(obs: Any, hidden: Any, generator: Any) -> Any:
        _, _, new_hidden = own(obs, hidden, generator)
        action = policy.act(obs, trainer.env)
        return action, torch.atanh(action.clamp(-1 + 1e-6, 1 - 1e-6)), new_hidden

    learner.collect_rollout = collect_rollout


def matmul_floor(update: Any, device: torch.device, repeats: int = 3) -> float:
    """Seconds per update spent inside matrix-product kernels (``MATMUL_OPS``, their own time in
    ``torch.profiler``, forward and backward), the mean over ``repeats`` profiled updates.

    However the rest of an update is fused or removed, an eager update costs at least this much
    without fewer FLOPs or faster kernels, so ``floor / matmul`` bounds ``update / matmul`` from below.
    """
    prof, attr = _profiled(update, device, repeats)
    micros = sum(getattr(event, attr) for event in prof.key_averages() if event.key in MATMUL_OPS)
    return micros * 1e-6 / repeats


def _profiled(update: Any, device: torch.device, repeats: int, record_shapes: bool = False) -> tuple[Any, str]:
    """``torch.profiler`` over ``repeats`` updates, and the name of the events' own-time
    attribute on ``device``."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities, record_shapes=record_shapes) as prof:
        for _ in range(repeats):
            update()
        _sync(device)
    return prof, "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"


def top_ops(update: Any, device: torch.device, count: int, repeats: int = 3) -> list[str]:
    """The ``count`` operations of largest own time in ``repeats`` profiled updates, as lines:
    milliseconds per update, share of the profiled total, name, and the input shapes of the
    operation's costliest call signature."""
    prof, attr = _profiled(update, device, repeats, record_shapes=True)
    costliest: dict[str, Any] = {}
    for e in prof.key_averages(group_by_input_shape=True):
        if e.key not in costliest or getattr(e, attr) > getattr(costliest[e.key], attr):
            costliest[e.key] = e
    events = sorted(prof.key_averages(), key=lambda e: getattr(e, attr), reverse=True)
    total = sum(getattr(e, attr) for e in events)
    lines = [f"  own time per update: {total * 1e-3 / repeats:.1f} ms in all"]
    for e in events[:count]:
        own = getattr(e, attr)
        shapes = str(costliest[e.key].input_shapes)[:80] if e.key in costliest else ""
        lines.append(f"  {own * 1e-3 / repeats:8.2f} ms {100 * own / total:5.1f}%  {e.key:<32} costliest: {shapes}")
    return lines


class Bench:
    """One measurement (method, width, fill) in this process: a fresh trainer whose replay (or
    rollout) is filled with whole episodes of ``fill``; :meth:`time_once` times one matmul of
    the reference and one update right after it, :meth:`finish` adds the figures that need no
    repeats (profiled floor, FLOPs, collection)."""

    def __init__(self, method: str, hidden: int, fill: str, device: torch.device, uavs: int = 20) -> None:
        from ehcama.config import preset
        from ehcama.train import Trainer

        base = preset("quick", method=method)
        cfg = replace(base, hidden=hidden, device=str(device), buffer_capacity=2 * 16 * EPISODE, env=replace(base.env, num_uavs=uavs),
                      threads=torch.get_num_threads())  # the --threads asked for (a config's 0 now means one)  # fmt: skip
        self.device = device
        self.a = torch.randn(2048, 2048, device=device)
        self.b = torch.randn(2048, 2048, device=device)
        self._tmp = tempfile.TemporaryDirectory()
        trainer = Trainer(cfg, Path(self._tmp.name) / "run", progress=False)
        # collect without updates (they are timed alone); set after construction, which refuses
        # a warm-up longer than the run
        trainer.cfg = replace(cfg, warmup_timeslots=10**9)
        if fill != "untrained":
            forced_actions(trainer, fill)
        trainer.start_collection()
        if trainer.rollout is not None:  # on-policy: the update is timed on the episode's last rollout
            trainer.rollout.length = 10**9
        collect = []
        for t in range(EPISODE):
            if trainer.rollout is not None and t == EPISODE - cfg.rollout_length:
                trainer.rollout.clear()
            collect.append(_timed(trainer.step, device))
        if trainer.rollout is not None:
            batch = trainer.rollout.batch()
            graphs = batch.obs
            self.ratio = 1 / (cfg.rollout_length * cfg.num_envs)
        else:
            batch = None
            graphs = trainer.buffer.get(torch.arange(len(trainer.buffer), device=device)).obs
            self.ratio = PAPER_RATIO
        self.edges_uav = graphs.obs_uav.sum(-1).float().mean().item() if graphs.obs_uav is not None else float("nan")
        self.edges_poi = graphs.obs_poi.sum(-1).float().mean().item() if graphs.obs_poi is not None else float("nan")
        self.trainer = trainer
        self.update = lambda: trainer.update(batch)
        self.num_envs = cfg.num_envs
        self.t_collect = statistics.median(collect[EPISODE // 2 :])
        self.update()  # warm-up (allocator, lazy initialisation)
        self.a @ self.b

    def time_once(self) -> tuple[float, float]:
        """Seconds of one reference matmul and of one update timed right after it."""
        t_matmul = _timed(lambda: self.a @ self.b, self.device)
        return _timed(self.update, self.device), t_matmul

    def finish(self, t_update: list[float], t_matmul: list[float], flops: bool) -> dict[str, Any]:
        """The row of this measurement from its timings (one pair per repeat), with a digest of
        the learner's parameters after all its updates (``params``, ``updates``): two revisions
        that compute the same updates from the same seed end with the same digest."""
        t_floor = matmul_floor(self.update, self.device)
        total_flops = float("nan")
        if flops:
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as counter:
                self.update()
            total_flops = counter.get_total_flops()
        digest = hashlib.sha256()
        for tensor in self.trainer.learner.state_dict().values():
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        self._tmp.cleanup()
        t_up = statistics.median(t_update)
        per_slot = self.t_collect / self.num_envs
        return {
            "edges_uav": self.edges_uav,
            "edges_poi": self.edges_poi,
            "collect_ms": self.t_collect * 1e3,
            "update_ms": t_up * 1e3,
            "matmul_ms": statistics.median(t_matmul) * 1e3,
            "update_over_matmul": statistics.median(u / m for u, m in zip(t_update, t_matmul, strict=True)),
            "floor_over_matmul": t_floor / statistics.median(t_matmul),
            "ratio": self.ratio,
            "slots_per_s": 1 / (per_slot + self.ratio * t_up),
            "gflop_per_update": total_flops / 1e9,
            "params": digest.hexdigest(),
            "updates": self.trainer.updates,
        }


def measure(method: str, hidden: int, fill: str, device: torch.device, repeats: int, flops: bool,
            uavs: int = 20, profile: int = 0) -> dict[str, Any]:  # fmt: skip
    """Fill a fresh trainer's replay (or rollout) with whole episodes of ``fill`` and time its
    update; with ``profile`` the row carries the lines of :func:`top_ops` (``profile``)."""
    bench = Bench(method, hidden, fill, device, uavs)
    timings = [bench.time_once() for _ in range(repeats)]
    ops = top_ops(bench.update, device, profile) if profile else []
    return {**bench.finish([u for u, _ in timings], [m for _, m in timings], flops), "profile": ops}


class Worker:
    """A :class:`Bench` in a subprocess that imports the package from ``src``, driven over its
    stdin and stdout (``--worker``): it fills its replay when started, then times one update per
    ``go`` line and prints the row on ``end``. Lines it writes for the driver start with ``@@``."""

    def __init__(self, src: Path, args: argparse.Namespace, method: str, hidden: int, fill: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(src)}
        if ehcama.huge_pages_by_default:  # not the user's choice: each revision makes its own
            env.pop("THP_MEM_ALLOC_ENABLE")
            env.pop("EHCAMA_THP_DEFAULT")
        cmd = [sys.executable, __file__, "--worker", "--methods", method, "--hidden", str(hidden), "--fills", fill,
               "--device", args.device, "--threads", str(args.threads), "--uavs", str(args.uavs)]  # fmt: skip
        if args.no_flops:
            cmd.append("--no-flops")
        self.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.read()  # filled and warmed up

    def read(self) -> Any:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith("@@"):
                return json.loads(line[2:])
        raise RuntimeError(f"benchmark worker exited with code {self.proc.wait()} (its error is above)")

    def send(self, command: str) -> Any:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self.read()

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()


def serve(method: str, hidden: int, fill: str, device: torch.device, flops: bool, uavs: int) -> None:
    """The ``--worker`` side of :class:`Worker`."""
    bench = Bench(method, hidden, fill, device, uavs)
    print("@@null", flush=True)
    t_update: list[float] = []
    t_matmul: list[float] = []
    for line in sys.stdin:
        if line.strip() == "go":
            u, m = bench.time_once()
            t_update.append(u)
            t_matmul.append(m)
            print(f"@@{json.dumps([u, m])}", flush=True)
        elif line.strip() == "end":
            print(f"@@{json.dumps(bench.finish(t_update, t_matmul, flops))}", flush=True)
            return


def interleaved(before: Worker, after: Worker, repeats: int) -> tuple[dict[str, Any], dict[str, Any], list[float]]:
    """Time the two workers' updates in turns (the order alternating from one repeat to the
    next), so that both revisions meet the same machine; returns their rows and, per repeat, the
    ``after`` update's time over the ``before`` one's."""
    times: dict[Worker, list[float]] = {before: [], after: []}
    for r in range(repeats):
        for worker in (before, after) if r % 2 == 0 else (after, before):
            times[worker].append(worker.send("go")[0])
    paired = [b / a for a, b in zip(times[before], times[after], strict=True)]
    return before.send("end"), after.send("end"), paired


def _extract(rev: str, into: Path) -> Path:
    """``src`` of the git revision ``rev`` in ``into`` (``git archive``)."""
    archive = into / "src.tar"
    with open(archive, "wb") as handle:
        subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, "src"], stdout=handle, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default=None, help="comma-separated (default: every registered method)")
    parser.add_argument("--hidden", default="64,256", help="widths d to measure (quick 64, paper 256)")
    parser.add_argument("--fills", default=",".join(FILLS), help=f"replay fills among {', '.join(FILLS)}")
    parser.add_argument("--baseline", default=BASELINE, help="git revision to time as 'before', or 'none'")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--uavs", type=int, default=20, help="team size N (20: the paper's training size)")
    parser.add_argument("--no-flops", action="store_true", help="skip the FLOP count")
    parser.add_argument("--profile", type=int, default=0, metavar="K",
                        help="with --baseline none: after each row, the K operations of largest own time")  # fmt: skip
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.profile and args.baseline != "none":
        parser.error(f"--profile needs --baseline none (it profiles the current code), got --baseline {args.baseline}")
    if args.threads:
        torch.set_num_threads(args.threads)
    from ehcama.algos import METHODS
    from ehcama.envs import resolve_device

    device = resolve_device(args.device)
    methods = args.methods.split(",") if args.methods else list(METHODS)
    widths = [int(h) for h in args.hidden.split(",")]
    fills = args.fills.split(",")
    if args.worker:
        serve(methods[0], widths[0], fills[0], device, not args.no_flops, args.uavs)
        return
    print(f"N = {args.uavs}, device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"baseline {args.baseline}; medians of {args.repeats} repeats; edges: UAVs / PoIs observed per UAV and timeslot")  # fmt: skip
    print(f"{'method':<10} {'d':>4} {'fill':<10} {'edges':>11} {'code':<9} {'collect ms':>10} {'update ms':>10} "
          f"{'matmul ms':>10} {'upd/matmul':>10} {'mm/matmul':>9} {'slots/s':>8} {'GFLOP/upd':>10} {'vs before':>10}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        baseline = None if args.baseline == "none" else _extract(args.baseline, Path(tmp))
        for method in methods:
            for hidden in widths:
                for fill in fills:
                    if baseline is None:
                        row = measure(method, hidden, fill, device, args.repeats, not args.no_flops, args.uavs, args.profile)
                        rows = [("current", row, "")]
                    else:
                        workers = []
                        try:
                            for src in (baseline, ROOT / "src"):  # filled one after the other
                                workers.append(Worker(src, args, method, hidden, fill))
                            before, after, paired = interleaved(*workers, args.repeats)
                        finally:
                            for worker in workers:
                                worker.close()
                        rows = [(args.baseline, before, ""), ("current", after, f"{statistics.median(paired):.3f}")]
                    for name, r, versus in rows:
                        edges = "-" if r["edges_uav"] != r["edges_uav"] else f"{r['edges_uav']:.1f} / {r['edges_poi']:.1f}"
                        print(f"{method:<10} {hidden:>4} {fill:<10} {edges:>11} {name:<9} {r['collect_ms']:>10.1f} "
                              f"{r['update_ms']:>10.1f} {r['matmul_ms']:>10.1f} {r['update_over_matmul']:>10.2f} "
                              f"{r['floor_over_matmul']:>9.2f} "
                              f"{r['slots_per_s']:>8.0f} {r['gflop_per_update']:>10.2f} {versus:>10}", flush=True)  # fmt: skip
                        for line in r.get("profile", []):
                            print(line, flush=True)
                    if baseline is not None:
                        same = "the same as" if before["params"] == after["params"] else "DIFFERENT from"
                        print(f"  parameters after {after['updates']} updates from one seed: {same} {args.baseline}'s", flush=True)


if __name__ == "__main__":
    main()
