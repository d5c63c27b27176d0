"""Training throughput: timeslots/s including updates at the paper's ratio, updates/s, and the
achieved FLOP rate of an update against the machine's measured matmul rate.

For each method and width d (the paper's 256 and the quick preset's) at N = 20 UAVs: the collection step
of ``num_envs`` environments (actor and both critics forward, env step, replay write) and one
update (minibatch of 128 timeslots: target, critic and actor losses, backward, Adam, soft
update) are timed separately (medians); timeslots/s at the ratio r updates per timeslot is
``1 / (t_collect / num_envs + r * t_update)``, with r = 0.04 (the paper's ratio) for the
off-policy learners and one update per rollout (``1 / (rollout_length * num_envs)``) for the
on-policy Variant B, whose update is timed on one rollout. FLOPs of one update come from
``torch.utils.flop_counter.FlopCounterMode`` (matmuls and attention, forward and backward);
the reference is a large float32 matmul timed in the same run.

    python benchmarks/train_throughput.py [--methods ehcama,variant-a] [--device cpu]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from ehcama.algos import METHODS
from ehcama.config import preset
from ehcama.envs import resolve_device
from ehcama.train import Trainer

PAPER_RATIO = 0.04


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def median_seconds(fn, repeats: int, device: torch.device) -> float:
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_rate(device: torch.device, size: int = 2048, repeats: int = 5) -> float:
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    a @ b
    return 2 * size**3 / median_seconds(lambda: a @ b, repeats, device)


def measure(method: str, hidden: int, device: torch.device, repeats: int) -> dict[str, float]:
    heads = 4
    cfg = replace(preset("quick", method=method), hidden=hidden, heads=heads, device=str(device),
                  buffer_capacity=16 * 100 * 2)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp) / "run", progress=False)
        trainer.cfg = replace(cfg, warmup_timeslots=10**9)  # collect without updates: they are timed alone
        rollout_length = cfg.rollout_length
        if trainer.rollout is not None:  # on-policy: keep collecting, time the update on one rollout
            trainer.rollout.length = 10**9
        trainer.start_collection()
        for _ in range(rollout_length):  # fill the replay (or one rollout) without updates
            trainer.step()
        batch = trainer.rollout.batch() if trainer.rollout is not None else None
        t_collect = median_seconds(trainer.step, repeats * 3, device)

        def update() -> None:
            trainer.update(batch)

        update()
        t_update = median_seconds(update, repeats, device)
        with FlopCounterMode(display=False) as counter:
            update()
        flops = counter.get_total_flops()
        ratio = PAPER_RATIO if batch is None else 1 / (rollout_length * cfg.num_envs)
    per_slot = t_collect / cfg.num_envs
    return {
        "collect_ms": t_collect * 1e3,
        "update_ms": t_update * 1e3,
        "updates_per_s": 1 / t_update,
        "ratio": ratio,
        "slots_per_s_paper_ratio": 1 / (per_slot + ratio * t_update),
        "slots_per_s_collect_only": 1 / per_slot,
        "gflop_per_update": flops / 1e9,
        "gflops": flops / t_update / 1e9,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--hidden", default="256,64", help="widths d to measure (paper 256, quick 64)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    device = resolve_device(args.device)
    peak = matmul_rate(device)
    print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}; "
          f"reference float32 matmul (2048^3): {peak / 1e9:.1f} GFLOP/s")  # fmt: skip
    print(f"{'method':<10} {'d':>4} {'collect ms':>11} {'update ms':>10} {'updates/s':>10} "
          f"{'upd/slot':>9} {'slots/s':>8} {'GFLOP/upd':>10} {'GFLOP/s':>8} {'of matmul':>10}")  # fmt: skip
    for method in args.methods.split(","):
        for hidden in (int(h) for h in args.hidden.split(",")):
            r = measure(method, hidden, device, args.repeats)
            print(f"{method:<10} {hidden:>4} {r['collect_ms']:>11.1f} {r['update_ms']:>10.1f} {r['updates_per_s']:>10.2f} "
                  f"{r['ratio']:>9.4f} {r['slots_per_s_paper_ratio']:>8.0f} {r['gflop_per_update']:>10.2f} {r['gflops']:>8.1f} "
                  f"{r['gflops'] * 1e9 / peak:>9.0%}")  # fmt: skip


if __name__ == "__main__":
    main()
