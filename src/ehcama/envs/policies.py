"""Reference policies (not learned) for every results table: random, hover and a heuristic.

A controller follows :class:`Controller`: ``reset(env)`` after ``env.reset()``, then
``act(obs, env)`` each timeslot. Controllers may read the environment's state: the heuristic
uses the global state (all PoIs and how long each has been covered), which makes it a
reference, not a competitor under the same partial observability.
"""

from __future__ import annotations

from typing import Literal, Protocol

import torch
from torch import Tensor

from ehcama.envs import seeding
from ehcama.envs.obs import ReconObs
from ehcama.envs.recon import ReconEnv, pairwise_sq_dist

PolicyName = Literal["random", "hover", "heuristic"]
POLICIES: tuple[str, ...] = ("random", "hover", "heuristic")


class Controller(Protocol):
    """Anything that drives a :class:`ReconEnv`."""

    def reset(self, env: ReconEnv) -> None:
        """Called after ``env.reset()`` (hidden states, generators)."""

    def act(self, obs: ReconObs, env: ReconEnv) -> Tensor:
        """Actions ``(B, N, 2)`` in [-1, 1] for the current observation."""


class RandomPolicy:
    """Uniform actions in [-1, 1]^2.

    The actions of timeslot t in episode k are a function of ``(seed, k, t)`` alone (counter-based,
    :mod:`ehcama.envs.seeding`), so that like the episodes themselves they do not depend on how
    many envs run side by side: the random policy scores the same at any batch width.

    Args:
        seed: the policy's seed (None: a random one, drawn once).
    """

    def __init__(self, seed: int | None = None) -> None:
        self.seed = seeding.fresh_seed() if seed is None else seed

    def reset(self, env: ReconEnv) -> None:
        return None

    def act(self, obs: ReconObs, env: ReconEnv) -> Tensor:
        shape = (env.num_envs, env.config.num_uavs, 2)
        u = seeding.uniform(self.seed, env.episode_index, seeding.STREAM_POLICY + env.t, shape[1] * 2)
        return u.view(shape) * 2 - 1


class HoverPolicy:
    """Zero acceleration: UAVs keep their (initially zero) velocity."""

    def reset(self, env: ReconEnv) -> None:
        return None

    def act(self, obs: ReconObs, env: ReconEnv) -> Tensor:
        return torch.zeros(env.num_envs, env.config.num_uavs, 2, device=env.device)


class HeuristicPolicy:
    """Greedy, coordinated coverage with a braking controller.

    Every timeslot each UAV picks a target PoI: among the PoIs to which it is the closest UAV
    (its Voronoi cell, so that no closer UAV is heading there), the one minimising
    ``distance + cover_weight * timeslots already covered``; a UAV whose cell is empty picks
    from all PoIs. It then steers toward the target with the fastest speed from which it can
    still brake to a stop at it (``sqrt(2 * acc * distance)``, capped at v_max), and hovers
    once it is within ``hover_radius`` of it. Re-picking each timeslot moves a UAV on once the
    PoI under it has been covered more than its neighbours in the cell.

    Args:
        cover_weight: units of distance that one timeslot of past coverage is worth.
        hover_radius: distance to the target under which the UAV brakes to a stop.
    """

    def __init__(self, cover_weight: float = 1.0, hover_radius: float = 2.0) -> None:
        self.cover_weight = cover_weight
        self.hover_radius = hover_radius

    def reset(self, env: ReconEnv) -> None:
        return None

    def act(self, obs: ReconObs, env: ReconEnv) -> Tensor:
        c = env.config
        pos, vel, pois = env.uav_pos, env.uav_vel, env.poi_pos
        dist = pairwise_sq_dist(pos, pois).sqrt()  # (B, N, n)
        closest = dist.argmin(1, keepdim=True)  # (B, 1, n): the UAV nearest to each PoI
        mine = closest == torch.arange(c.num_uavs, device=env.device).view(1, -1, 1)
        score = dist + self.cover_weight * env.poi_cover_time.unsqueeze(1)
        has_cell = mine.any(-1, keepdim=True)
        score = torch.where(mine | ~has_cell, score, score + 4.0 * c.area)
        idx = score.argmin(-1)  # (B, N)
        target = torch.gather(pois, 1, idx.unsqueeze(-1).expand(-1, -1, 2))  # (B, N, 2)
        offset = target - pos
        gap = offset.norm(dim=-1, keepdim=True)
        speed = torch.sqrt(2.0 * c.acc * gap).clamp(max=c.v_max)
        speed = torch.where(gap < self.hover_radius, torch.zeros_like(speed), speed)
        desired = offset / gap.clamp_min(1e-6) * speed
        return ((desired - vel) / c.acc).clamp(-1.0, 1.0)


def make_policy(name: str, seed: int | None = None) -> Controller:
    """A reference policy by name: "random", "hover" or "heuristic"."""
    if name == "random":
        return RandomPolicy(seed)
    if name == "hover":
        return HoverPolicy()
    if name == "heuristic":
        return HeuristicPolicy()
    raise ValueError(f"policy must be one of {', '.join(POLICIES)}, got {name!r}")
