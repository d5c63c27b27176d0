"""Gymnasium spaces of the reconnaissance environment, per UAV and batched.

One source for :class:`ehcama.envs.ReconEnv` (``single_*`` and batched spaces), the PettingZoo
view and the TorchRL wrapper, so that they agree on every bound.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from ehcama.envs.config import ReconConfig

SLACK = 1e-5
"""Speeds are scaled to v_max in float32, so a velocity component / v_max can exceed 1 by an ulp
or two; the bounds allow for that rather than silently clipping the observation."""


def uav_bounds(config: ReconConfig) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(4,)`` of a UAV's local state (position / area, velocity / v_max)."""
    if config.boundary == "clip":
        lo_pos, hi_pos = 0.0, 1.0
    else:  # a UAV starts inside and moves at most v_max per timeslot
        reach = config.v_max * config.horizon / config.area
        lo_pos, hi_pos = -reach, 1.0 + reach
    low = np.array([lo_pos, lo_pos, -1.0, -1.0], np.float32) - SLACK
    high = np.array([hi_pos, hi_pos, 1.0, 1.0], np.float32) + SLACK
    return low, high


def flat_bounds(config: ReconConfig) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(flat_dim,)`` of one UAV's flat vector: its own state, then present flags,
    relative positions / obs_range and velocities / v_max of the padded neighbour slots, all in
    [-1, 1]."""
    low, high = uav_bounds(config)
    flat_low = np.full(config.flat_dim, -1.0 - SLACK, np.float32)
    flat_high = np.full(config.flat_dim, 1.0 + SLACK, np.float32)
    flat_low[:4], flat_high[:4] = low, high
    return flat_low, flat_high


def action_space(shape: tuple[int, ...] = ()) -> spaces.Box:
    """Actions in [-1, 1]^2 (the acceleration as a fraction of ``acc`` per axis); ``shape`` is
    prepended, e.g. ``(B, N)`` for a batch."""
    return spaces.Box(-1.0, 1.0, (*shape, 2), np.float32)


def flat_space(config: ReconConfig, shape: tuple[int, ...] = ()) -> spaces.Box:
    """The flat vector of one UAV, or of ``shape`` UAVs (e.g. ``(B, N)``)."""
    low, high = flat_bounds(config)
    return spaces.Box(np.broadcast_to(low, (*shape, config.flat_dim)).copy(),
                      np.broadcast_to(high, (*shape, config.flat_dim)).copy(), dtype=np.float32)  # fmt: skip


def agent_graph_space(config: ReconConfig) -> spaces.Dict:
    """One UAV's graph observation: ``own`` (4,) its local state; ``uav`` (N, 4) and ``poi``
    (n, 2) the local states of every entity; its rows of the graphs ``obs_uav`` (N,),
    ``obs_poi`` (n,), ``comm`` (N,) as ``MultiBinary``."""
    low, high = uav_bounds(config)
    n_uav, n_poi = config.num_uavs, config.num_pois
    return spaces.Dict(
        {
            "own": spaces.Box(low, high, dtype=np.float32),
            "uav": spaces.Box(np.tile(low, (n_uav, 1)), np.tile(high, (n_uav, 1)), dtype=np.float32),
            "poi": spaces.Box(0.0, 1.0, (n_poi, 2), np.float32),
            "obs_uav": spaces.MultiBinary(n_uav),
            "obs_poi": spaces.MultiBinary(n_poi),
            "comm": spaces.MultiBinary(n_uav),
        }
    )


def agent_observation_space(config: ReconConfig, obs_mode: str) -> spaces.Space[Any]:
    """One UAV's observation: the flat vector (``"flat"``), the graph ``Dict`` (``"graph"``), or
    the graph ``Dict`` with a ``flat`` entry (``"both"``)."""
    if obs_mode == "flat":
        return flat_space(config)
    graph = agent_graph_space(config)
    if obs_mode == "both":
        graph.spaces["flat"] = flat_space(config)
    return graph


def batch_observation_space(config: ReconConfig, num_envs: int, obs_mode: str) -> spaces.Dict:
    """The fields of a :class:`ehcama.envs.ReconObs` batch: ``uav (B,N,4)``, ``poi (B,n,2)``,
    ``obs_uav (B,N,N)``, ``obs_poi (B,N,n)``, ``comm (B,N,N)`` and, unless ``obs_mode`` is
    ``"graph"``, ``flat (B,N,F)``."""
    low, high = uav_bounds(config)
    B, N, n = num_envs, config.num_uavs, config.num_pois
    fields: dict[str, spaces.Space[Any]] = {
        "uav": spaces.Box(np.broadcast_to(low, (B, N, 4)).copy(), np.broadcast_to(high, (B, N, 4)).copy(), dtype=np.float32),
        "poi": spaces.Box(0.0, 1.0, (B, n, 2), np.float32),
        "obs_uav": spaces.MultiBinary((B, N, N)),
        "obs_poi": spaces.MultiBinary((B, N, n)),
        "comm": spaces.MultiBinary((B, N, N)),
    }
    if obs_mode != "graph":
        fields["flat"] = flat_space(config, (B, N))
    return spaces.Dict(fields)
