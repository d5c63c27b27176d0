"""Bytes per timeslot of GraphReplayBuffer against the naive float32 layout, and add/sample times.

Usage: ``python benchmarks/buffer_memory.py [--capacity 2000] [--num-envs 4] [--repeats 50]``

Bytes per timeslot do not depend on the capacity (up to the per-episode PoI row and the
bookkeeping), so a small capacity keeps the benchmark's memory small.

On CPU, sample() time is mostly first-touch page faults of its freshly allocated float32 outputs:
glibc returns large blocks to the OS, and the float16 -> float32 conversion allocates twice. Run
with ``MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000`` to see the copy cost
alone. Timings are noisy on a shared machine; compare rows from the same run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from ehcama.buffer import GraphReplayBuffer
from ehcama.envs.obs import ReconObs

NUM_POIS, HORIZON, HIDDEN = 120, 100, {"actor": 256, "critic1": 256, "critic2": 256}


def random_obs(b: int, n_uav: int, g: torch.Generator) -> ReconObs:
    return ReconObs(
        uav=torch.rand(b, n_uav, 4, generator=g),
        poi=torch.rand(b, NUM_POIS, 2, generator=g),
        obs_uav=torch.rand(b, n_uav, n_uav, generator=g) < 0.2,
        obs_poi=torch.rand(b, n_uav, NUM_POIS, generator=g) < 0.1,
        comm=torch.rand(b, n_uav, n_uav, generator=g) < 0.4,
    )


def median_us(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e6


def measure(n_uav: int, dtype: torch.dtype, capacity: int, num_envs: int, repeats: int) -> dict:
    g = torch.Generator().manual_seed(0)
    buf = GraphReplayBuffer(
        capacity, num_envs, n_uav, NUM_POIS, HORIZON, HIDDEN, hidden_dtype=dtype
    )
    obs = random_obs(num_envs, n_uav, g)
    hidden = {k: torch.rand(num_envs, n_uav, h, generator=g) * 2 - 1 for k, h in HIDDEN.items()}
    action = torch.rand(num_envs, n_uav, 2, generator=g)
    reward = torch.rand(num_envs, n_uav, generator=g)
    buf.start(obs, hidden)
    steps = [0]

    def add() -> None:
        steps[0] += 1
        done = torch.full((num_envs,), steps[0] % HORIZON == 0)
        buf.add(action, reward, obs, hidden, done, final_obs=obs, final_hidden=hidden)

    add_us = median_us(add, repeats)
    while len(buf) < 128:
        add()
    sample_gen = torch.Generator().manual_seed(1)
    sample_us = median_us(lambda: buf.sample(128, sample_gen), repeats)
    naive = GraphReplayBuffer.naive_bytes_per_timeslot(n_uav, NUM_POIS, HIDDEN)
    ours = buf.bytes_per_timeslot()
    return {"ours": ours, "naive": naive, "ratio": ours / naive, "add": add_us, "sample": sample_us}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=2000, help="timeslots (multiple of T=100)")
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"n={NUM_POIS} PoIs, T={HORIZON}, hidden {HIDDEN}, capacity {args.capacity}, "
        f"B={args.num_envs} envs per add(), torch {torch.__version__}, 1 thread"
    )
    header = f"{'N':>4} {'hidden':>8} {'bytes/slot':>11} {'naive f32':>11} {'ratio':>6} {'add() us':>9} {'sample(128) us':>15}"
    print(header)
    print("-" * len(header))
    for n_uav in (20, 100):
        for dtype in (torch.float16, torch.float32):
            r = measure(n_uav, dtype, args.capacity, args.num_envs, args.repeats)
            name = str(dtype).removeprefix("torch.")
            print(
                f"{n_uav:>4} {name:>8} {r['ours']:>11,.0f} {r['naive']:>11,} {r['ratio']:>6.1%} "
                f"{r['add']:>9,.0f} {r['sample']:>15,.0f}"
            )


if __name__ == "__main__":
    main()
