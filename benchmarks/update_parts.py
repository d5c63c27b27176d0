"""Two parts of an update on their own, each against the form it replaced (issue 13): the masked
attention of the communication layer, written out (``ehcama.nn.hgat.masked_attention``, what
``HGATLayer._aggregate`` runs: a batched product with the mask's additive bias, softmax, a
batched product) against
``torch.nn.functional.scaled_dot_product_attention`` with the boolean mask; and one Adam step
over a learner's parameter groups, ``fused=True`` (what the trainer uses on the CPU and CUDA)
against ``foreach=True`` and the per-tensor loop (``foreach=False``).

Attention at the communication layer's sizes: ``--batch`` timeslots x N UAVs (the minibatch of
128 timeslots x 20 UAVs), ``heads`` heads of ``hidden / heads`` dimensions over the N UAVs, a
mask of the given density (each UAV always attends to itself), forward alone and forward with
backward. Adam: the actor and critic groups of the quick preset's learner at width ``--hidden``,
gradients drawn once. The forms are timed in turns (the order rotating between repeats); each
line gives the median milliseconds and the median of the per-repeat ratios to the first form,
and the largest difference from it (equal up to rounding, not bit for bit).

    python benchmarks/update_parts.py [--method ehcama] [--hidden 64] [--uavs 20] [--batch 128]
        [--density 0.3,1.0] [--repeats 21] [--threads 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_throughput import _timed  # noqa: E402  (imports ehcama before torch, as training does)

# isort: split
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402


def in_turns(forms: dict[str, Any], repeats: int, device: torch.device) -> dict[str, list[float]]:
    """Seconds of each form per repeat, the forms' order rotating between repeats."""
    names = list(forms)
    for fn in forms.values():  # warm-up
        fn()
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            times[name].append(_timed(forms[name], device))
    return times


def report(title: str, times: dict[str, list[float]], diffs: dict[str, float]) -> None:
    names = list(times)
    first = times[names[0]]
    print(title)
    for name in names:
        ratio = statistics.median(t / f for t, f in zip(times[name], first, strict=True))
        print(f"  {name:<24} {statistics.median(times[name]) * 1e3:8.3f} ms   x{ratio:5.3f}   max |diff| {diffs.get(name, 0.0):.2e}")


def attention(batch: int, uavs: int, hidden: int, heads: int, density: float, repeats: int, device: torch.device,
              generator: torch.Generator) -> None:  # fmt: skip
    from ehcama.nn.hgat import attention_mask, masked_attention

    hd = hidden // heads
    b, n = batch, uavs
    mask = torch.rand(b, n, n, generator=generator).to(device) < density
    mask |= torch.eye(n, dtype=torch.bool, device=device)
    prepared = attention_mask(mask, heads)
    q0, k0, v0 = (torch.randn(b, heads, n, hd, generator=generator).to(device) for _ in range(3))

    def written_out(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        flat = (t.reshape(b * heads, -1, hd) for t in (q, k, v))
        return masked_attention(*flat, prepared).view(b, heads, n, hd)

    def sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask.unsqueeze(1))

    forms = {"written out": written_out, "SDPA, boolean mask": sdpa}
    with torch.no_grad():
        ref = written_out(q0, k0, v0)
        diffs = {name: (fn(q0, k0, v0) - ref).abs().max().item() for name, fn in forms.items()}
        times = in_turns({name: (lambda fn=fn: fn(q0, k0, v0)) for name, fn in forms.items()}, repeats, device)
    title = f"attention, {b} x {n} queries, {heads} heads of {hd}, mask density {mask.float().mean().item():.2f}"
    report(f"{title}: forward", times, diffs)
    grad = torch.randn(b, heads, n, hd, generator=generator).to(device)

    def backward(fn: Any) -> None:
        q, k, v = (t.detach().requires_grad_() for t in (q0, k0, v0))
        fn(q, k, v).backward(grad)

    times = in_turns({name: (lambda fn=fn: backward(fn)) for name, fn in forms.items()}, repeats, device)
    report(f"{title}: forward and backward", times, {})


def adam(method: str, hidden: int, uavs: int, repeats: int, device: torch.device, generator: torch.Generator) -> None:
    from ehcama.algos import build_learner
    from ehcama.config import preset

    base = preset("quick", method=method)
    cfg = replace(base, hidden=hidden, env=replace(base.env, num_uavs=uavs))
    groups = build_learner(cfg).to(device).param_groups()
    options = {"fused": {"fused": True}, "foreach": {"foreach": True}, "per tensor": {"foreach": False}}
    copies: dict[str, list[torch.Tensor]] = {}
    optimizers: dict[str, list[torch.optim.Adam]] = {}
    for name, kwargs in options.items():
        copies[name] = []
        optimizers[name] = []
        for params in groups.values():
            own = [torch.nn.Parameter(p.detach().clone()) for p in params]
            copies[name].extend(own)
            optimizers[name].append(torch.optim.Adam(own, lr=cfg.lr, **kwargs))
    grads = [torch.randn(p.shape, generator=generator).to(device) for p in copies["fused"]]
    for own in copies.values():
        for p, g in zip(own, grads, strict=True):
            p.grad = g.clone()

    def step(name: str) -> None:
        for optimizer in optimizers[name]:
            optimizer.step()

    times = in_turns({name: (lambda name=name: step(name)) for name in options}, repeats, device)
    ref = copies["fused"]
    diffs = {name: max((a - b).abs().max().item() for a, b in zip(own, ref, strict=True)) for name, own in copies.items()}
    count = sum(p.numel() for p in ref)
    report(f"Adam step, {method} at d = {hidden}: {len(ref)} tensors, {count:,} parameters in {len(groups)} groups "
           f"({repeats + 1} steps each)", times, diffs)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="ehcama")
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--uavs", type=int, default=20)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--density", default="0.3,1.0", help="comma-separated mask densities")
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from ehcama.config import preset
    from ehcama.envs import resolve_device

    device = resolve_device(args.device)
    heads = preset("quick", method=args.method).heads
    generator = torch.Generator().manual_seed(0)
    print(f"torch {torch.__version__}, {device}, threads {torch.get_num_threads()}")
    for density in (float(x) for x in args.density.split(",")):
        attention(args.batch, args.uavs, args.hidden, heads, density, args.repeats, device, generator)
    adam(args.method, args.hidden, args.uavs, args.repeats, device, generator)


if __name__ == "__main__":
    main()
