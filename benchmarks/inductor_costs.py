"""Two costs of torch.compile (inductor) on the CPU that shaped ``ReconEnv(compile=True)``.

1. Storing a graph mask: a compiled distance test of 1024 envs x 20 UAVs x 120 PoIs that returns
   the mask as bool, against one that returns it as uint8 through a float (what the compiled step
   does, viewing the bytes as bool afterwards).
2. The fixed cost of calling a compiled function: a one-element-per-UAV addition, compiled, which
   is what any compiled step pays on top of its arithmetic.

    python benchmarks/inductor_costs.py
"""

from __future__ import annotations

import statistics
import time

import torch

from ehcama.envs.recon import sq_dist_to


def per_call(fn, *args, calls: int, repeats: int = 9) -> float:
    """Median over repeats of the seconds per call."""
    for _ in range(5):
        fn(*args)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn(*args)
        times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def as_bool(pos: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    return sq_dist_to(pos, px, py) <= 100.0


def as_uint8(pos: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    return torch.where(sq_dist_to(pos, px, py) <= 100.0, 1.0, 0.0).to(torch.uint8)


def main() -> None:
    print(f"torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}, threads {torch.get_num_threads()}")
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(1024, 20, 2, generator=gen) * 200
    px, py = (torch.rand(1024, 120, generator=gen) * 200 for _ in range(2))
    t_bool = per_call(torch.compile(as_bool), pos, px, py, calls=50)
    t_u8 = per_call(torch.compile(as_uint8), pos, px, py, calls=50)
    print(f"mask 1024 x 20 x 120: bool store {t_bool * 1e3:.3f} ms, uint8 store {t_u8 * 1e3:.3f} ms, ratio {t_bool / t_u8:.1f}")
    x = torch.rand(1, 20, 2, generator=gen)
    t_call = per_call(torch.compile(lambda x: x + 1), x, calls=3000)
    t_eager = per_call(lambda x: x + 1, x, calls=3000)
    print(f"call of a trivial compiled function: {t_call * 1e6:.1f} us (the same addition eager: {t_eager * 1e6:.1f} us)")


if __name__ == "__main__":
    main()
