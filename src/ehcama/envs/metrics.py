"""Episode metrics of the paper (Eq. 8): coverage, Jain fairness, energy and CFE.

The functions work on any coverage and energy history, inside the environment or not.
"""

from __future__ import annotations

import torch
from torch import Tensor


def jain_fairness(counts: Tensor) -> Tensor:
    """Jain's index ``(sum c)^2 / (n * sum c^2)`` over the last dimension; 0 where all c are 0."""
    counts = counts.to(torch.float64) if counts.dtype == torch.float64 else counts.float()
    total = counts.sum(-1)
    squares = counts.square().sum(-1)
    n = counts.shape[-1]
    return torch.where(squares > 0, total.square() / (n * squares.clamp_min(1e-30)), torch.zeros_like(total))


def cfe(coverage: Tensor, fairness: Tensor, energy: Tensor) -> Tensor:
    """The overall indicator ``C * F / E``."""
    return coverage * fairness / energy


def episode_metrics(
    coverage_sum: Tensor,
    cover_time: Tensor,
    energy_sum: Tensor,
    steps: Tensor,
    extra: dict[str, Tensor] | None = None,
) -> dict[str, Tensor]:
    """Metrics from running sums (what the environment keeps).

    Args:
        coverage_sum: ``(B,)`` sum over timeslots of ``n_C(t) / n``.
        cover_time: ``(B, n)`` timeslots each PoI was covered, ``c_j``.
        energy_sum: ``(B,)`` sum over timeslots of the UAV-mean energy.
        steps: ``(B,)`` timeslots elapsed, ``T``.
        extra: further per-env sums to divide by nothing (returned as they are).
    """
    steps = steps.clamp_min(1.0)
    coverage = coverage_sum / steps
    fairness = jain_fairness(cover_time)
    energy = energy_sum / steps
    out = {"coverage": coverage, "fairness": fairness, "energy": energy, "cfe": cfe(coverage, fairness, energy)}
    if extra:
        out.update(extra)
    return out


def metrics_from_history(covered: Tensor, energy: Tensor) -> dict[str, Tensor]:
    """Metrics of whole episodes from their histories.

    Args:
        covered: ``(..., T, n)`` bool, PoI j covered by at least one UAV at timeslot t.
        energy: ``(..., T, N)`` energy of each UAV at each timeslot.

    Returns:
        ``coverage``, ``fairness``, ``energy``, ``cfe``, each of shape ``(...)``.
    """
    if covered.shape[-2] != energy.shape[-2]:
        raise ValueError(f"covered and energy must have the same number of timeslots, got {covered.shape[-2]} and {energy.shape[-2]}")
    covered = covered.float()
    steps = torch.full(covered.shape[:-2], float(covered.shape[-2]), device=covered.device)
    return episode_metrics(
        coverage_sum=covered.mean(-1).sum(-1),
        cover_time=covered.sum(-2),
        energy_sum=energy.float().mean(-1).sum(-1),
        steps=steps,
    )
