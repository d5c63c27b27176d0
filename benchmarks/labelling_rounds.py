"""Rounds the component labelling of the environment needs before its labels settle.

Random swarms (uniform positions in the paper's 200 x 200 area, communication range 30) and the
labelling's hardest case, paths whose node numbers are shuffled along the chain; the compiled
step runs ``2 + ceil(log2(N + 1) / 2)`` rounds (printed) and redoes a step eagerly when they were
too few.

    python benchmarks/labelling_rounds.py
"""

from __future__ import annotations

import torch

from ehcama.envs import ReconConfig
from ehcama.envs.recon import _labels_from, _sv_round, _sv_rounds, pairwise_sq_dist


def rounds_to_settle(adj: torch.Tensor) -> int:
    """Update rounds after which the labels of every graph of the batch are final."""
    non_edge = (~adj).float() * adj.shape[-1]
    labels, settled = _labels_from(non_edge, 1)
    rounds = 0
    while not bool(settled):
        labels, settled = _sv_round(labels, non_edge)
        rounds += 1
    return rounds


def main() -> None:
    cfg = ReconConfig()
    gen = torch.Generator().manual_seed(0)
    print(f"{'graph':>28} {'N':>5} {'rounds':>7} {'compiled step runs':>19}")
    for n in (20, 64, 100, 300, 1000):
        pos = torch.rand(64, n, 2, generator=gen) * cfg.area
        adj = pairwise_sq_dist(pos, pos) <= cfg.comm_range**2
        print(f"{'random swarm (worst of 64)':>28} {n:>5} {rounds_to_settle(adj):>7} {_sv_rounds(n):>19}")
    for n in (50, 100, 300, 1000):
        adj = torch.eye(n, dtype=torch.bool).repeat(10, 1, 1)
        for b in range(10):
            order = torch.randperm(n, generator=gen)
            adj[b, order[:-1], order[1:]] = adj[b, order[1:], order[:-1]] = True
        print(f"{'shuffled path (worst of 10)':>28} {n:>5} {rounds_to_settle(adj):>7} {_sv_rounds(n):>19}")


if __name__ == "__main__":
    main()
