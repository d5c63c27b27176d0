"""Environment throughput: env-steps/s and UAV-steps/s, against the pairwise-distance floor.

For each (num_envs, N) the step runs with random actions and observation graphs built; the
floor is the time of the two pairwise distance computations of the same sizes (UAV-UAV and
UAV-PoI), the least any step that builds the graphs must do. Figures are medians of repeats;
the steps and the floor of a size take turns within each repeat, and step/floor is the median of
the per-repeat ratios, so that a shared machine's swings cancel out of it.

With ``--compile both`` (the default) every size is measured twice in the same run: the eager
step and the ``torch.compile``-d step (``ReconEnv(compile=True)``; the one-off compile time is
printed and excluded from the rate). ``redone`` is the share of compiled steps whose component
labels had not settled in the compiled step's fixed rounds, and which the eager step redid.

    python benchmarks/env_throughput.py [--device cpu|cuda|auto] [--repeats 7] [--compile no|yes|both]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from ehcama.envs import ReconConfig, ReconEnv, resolve_device
from ehcama.envs.recon import pairwise_sq_dist


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def interleaved_times(fns, steps: int, repeats: int, device: torch.device) -> list[list[float]]:
    """Seconds per call of each of ``fns``, ``repeats`` times, the functions taking turns in each
    repeat so that they all see the same state of a shared, noisy machine; ratios are then taken
    within a repeat."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            _sync(device)
            t0 = time.perf_counter()
            for _ in range(steps):
                fn()
            _sync(device)
            times[k].append((time.perf_counter() - t0) / steps)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--obs-mode", default="graph", choices=["graph", "flat", "both"])
    parser.add_argument("--compile", default="both", choices=["no", "yes", "both"])
    args = parser.parse_args()
    device = resolve_device(args.device)
    modes = {"no": (False,), "yes": (True,), "both": (False, True)}[args.compile]
    print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, obs {args.obs_mode}")
    print(f"{'envs':>6} {'N':>5} {'step':>9} {'env-steps/s':>13} {'UAV-steps/s':>13} {'step ms':>9} {'floor ms':>9} "
          f"{'step/floor':>11} {'compile s':>10} {'redone':>7}")
    for num_envs, num_uavs in ((b, n) for b in (1, 64, 1024) for n in (20, 100)):
        gen = torch.Generator(device=device).manual_seed(0)
        actions = [torch.rand(num_envs, num_uavs, 2, generator=gen, device=device) * 2 - 1 for _ in range(8)]
        steps = max(5, min(200, 20000 // (num_envs * max(1, num_uavs // 20))))
        fns, compile_s, envs = [], [], []
        for compiled in modes:
            env = ReconEnv(ReconConfig(num_uavs=num_uavs), num_envs=num_envs, device=device, seed=0,
                           obs_mode=args.obs_mode, compile=compiled)  # fmt: skip
            env.reset()
            i = [0]

            def step(env=env, actions=actions, i=i) -> None:
                env.step(actions[i[0] % 8])
                i[0] += 1

            t0 = time.perf_counter()
            step()  # the compile, when there is one
            _sync(device)
            compile_s.append(time.perf_counter() - t0 if compiled else 0.0)
            fns.append(step)
            envs.append((env, i))
        pos, pois = env.uav_pos, env.poi_pos

        def floor(pos=pos, pois=pois) -> None:
            pairwise_sq_dist(pos, pos)
            pairwise_sq_dist(pos, pois)

        *t_steps, t_floor = interleaved_times([*fns, floor], steps, args.repeats, device)
        for compiled, t_step, t_compile, (env, count) in zip(modes, t_steps, compile_s, envs, strict=True):
            step_s = statistics.median(t_step)
            ratio = statistics.median(a / b for a, b in zip(t_step, t_floor, strict=True))
            print(
                f"{num_envs:>6} {num_uavs:>5} {'compiled' if compiled else 'eager':>9} {num_envs / step_s:>13,.0f} "
                f"{num_envs * num_uavs / step_s:>13,.0f} {step_s * 1e3:>9.3f} {statistics.median(t_floor) * 1e3:>9.3f} "
                f"{ratio:>11.1f} {t_compile:>10.1f} {env.eager_redos / count[0]:>7.1%}"
            )


if __name__ == "__main__":
    main()
