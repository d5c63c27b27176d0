"""Whether ``torch.compile`` makes an update cheaper: one update with the learner's losses
compiled (forward and backward, dynamic shapes: the edge lists change size with every
minibatch) against the same update in eager mode, timed in turns in one process, on the replay
of ``benchmarks/train_throughput.py`` (``Bench``: whole episodes of a fill, minibatch of 128
timeslots x 20 UAVs, each update right after one 2048^3 float32 matmul).

The policy's noise comes from the trainer's ``torch.Generator``, as in training: Dynamo cannot
trace that draw, so it runs eagerly between compiled graphs (``ehcama.nn.heads.standard_normal``;
the same numbers). ``--global-rng`` draws it from torch's global generator instead, which Dynamo
traces (fewer graphs; a run would then no longer be reproducible from its seed alone). The
``nonzero`` of the edge lists is captured as an operation of data-dependent size
(``capture_dynamic_output_shape_ops``); under compilation the encoders skip the shared pairs'
cache and the empty-edge-list shortcut (the same results), so that besides the draws only the
critics' freezing in the actor loss breaks the graph; the script prints how many graphs it
made. On CUDA (``--device cuda``), where an update is many small kernel launches, fusion may
matter more than on the CPU. ``--cpp-wrapper`` calls the kernels from inductor's C++ wrapper
instead of its Python one (fewer costs per call); ``--max-autotune`` lets inductor time its own
C++ matrix products against ATen's (a much longer compile).

    python benchmarks/compiled_losses.py [--method ehcama] [--hidden 64] [--fill heuristic]
        [--repeats 11] [--threads 1] [--device cpu] [--global-rng] [--cpp-wrapper] [--max-autotune]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_throughput import Bench  # noqa: E402  (imports ehcama before torch, as training does)

# isort: split
import torch  # noqa: E402


def _global_rng_rsample(orig):  # noqa: ANN001, ANN202
    def rsample(mu, log_std, deterministic, generator=None):  # noqa: ANN001, ANN202
        return orig(mu, log_std, deterministic, None)

    return rsample


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="ehcama")
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--fill", default="heuristic")
    parser.add_argument("--repeats", type=int, default=11)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    parser.add_argument("--global-rng", action="store_true", help="draw the policy noise from the global RNG")
    parser.add_argument("--cpp-wrapper", action="store_true", help="inductor's C++ wrapper around the kernels (CPU)")
    parser.add_argument("--max-autotune", action="store_true", help="inductor's max_autotune (its own C++ GEMMs on the CPU)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import ehcama.nn.heads as heads

    if args.global_rng:
        heads.squashed_gaussian_rsample = _global_rng_rsample(heads.squashed_gaussian_rsample)
    torch._dynamo.config.capture_dynamic_output_shape_ops = True
    from ehcama.envs import resolve_device

    device = resolve_device(args.device)
    bench = Bench(args.method, args.hidden, args.fill, device)
    trainer = bench.trainer
    eager = trainer.learner.losses
    options = {name: True for name, on in (("cpp_wrapper", args.cpp_wrapper), ("max_autotune", args.max_autotune)) if on}
    compiled = torch.compile(eager, dynamic=True, options=options or None)
    t0 = time.perf_counter()
    trainer.learner.losses = compiled
    for _ in range(3):  # compile (and recompile for the first new sizes)
        bench.update()
    from torch._dynamo.utils import counters

    print(f"{args.method}, d = {args.hidden}, {args.fill} fill, {device}, threads {torch.get_num_threads()}: "
          f"compiled in {time.perf_counter() - t0:.0f} s, {counters['stats']['unique_graphs']} graphs")  # fmt: skip
    rows: dict[str, list[tuple[float, float]]] = {"eager": [], "compiled": []}
    for r in range(args.repeats):
        for name in (("eager", "compiled") if r % 2 == 0 else ("compiled", "eager")):
            trainer.learner.losses = eager if name == "eager" else compiled
            rows[name].append(bench.time_once())
    for name, times in rows.items():
        update = statistics.median(u for u, _ in times)
        ratio = statistics.median(u / m for u, m in times)
        print(f"{name:<9} update {update * 1e3:7.1f} ms   upd/matmul {ratio:5.2f}")
    paired = statistics.median(c[0] / e[0] for c, e in zip(rows["compiled"], rows["eager"], strict=True))
    print(f"compiled / eager, median over repeats: {paired:.3f}")


if __name__ == "__main__":
    main()
