"""Typed configuration of the reconnaissance environment (the paper's Section 5.1)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

Boundary = Literal["clip", "free"]
ShareScope = Literal["group", "neighbours"]
PoiLayout = Literal["uniform", "clustered"]

_CHOICES: dict[str, tuple[str, ...]] = {
    "boundary": ("clip", "free"),
    "share_scope": ("group", "neighbours"),
    "poi_layout": ("uniform", "clustered"),
}


@dataclass(frozen=True)
class ReconConfig:
    """Cooperative reconnaissance scenario. Every default is the paper's (Section 5.1)."""

    num_uavs: int = 20
    """N, the number of UAVs (any N >= 1)."""
    num_pois: int = 120
    """n, the number of ground points of interest."""
    area: float = 200.0
    """Side of the square target area; positions live in [0, area]^2."""
    horizon: int = 100
    """T, timeslots per episode (dt = 1). The horizon truncates, it does not terminate."""
    v_max: float = 10.0
    """Maximum speed (units per timeslot); faster velocities are scaled down to it."""
    acc: float = 4.0
    """Maximum acceleration per axis: actions in [-1, 1]^2 are scaled by it."""
    recon_range: float = 10.0
    """A PoI is covered by a UAV within this distance (<=)."""
    obs_range: float = 15.0
    """Edges of the observation graph (UAV to UAV and UAV to PoI)."""
    comm_range: float = 30.0
    """Edges of the communication graph (UAV to UAV)."""
    e_hover: float = 0.5
    """E_h, energy spent per timeslot when hovering."""
    e_move: float = 0.5
    """E_m, extra energy per timeslot at full speed (scaled by speed / v_max)."""
    eta1: float = 1.0
    """Weight of the individual reward term."""
    eta2: float = 0.1
    """Weight of the shared reward term."""
    boundary: Boundary = "clip"
    """"clip": UAVs are held inside the area; "free": UAVs may leave it (penalised while out)."""
    share_scope: ShareScope = "group"
    """"group": sharing over the connected component of the communication graph;
    "neighbours": over direct communication neighbours only."""
    poi_layout: PoiLayout = "uniform"
    """"uniform" PoIs, or "clustered" around 3 centres (std 0.1 x area)."""
    poi_clusters: int = 3
    """Number of centres for the clustered layout."""
    poi_cluster_std: float = 0.1
    """Standard deviation of the clustered layout, as a fraction of the area side."""
    flat_uavs: int = 4
    """Flat observation: at most this many observed UAVs (nearest first, zero-padded)."""
    flat_pois: int = 8
    """Flat observation: at most this many observed PoIs (nearest first, zero-padded)."""

    def __post_init__(self) -> None:
        for name in ("num_uavs", "num_pois", "horizon", "poi_clusters"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ReconConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("flat_uavs", "flat_pois"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"ReconConfig.{name} must be an integer >= 0, got {value!r}")
        positive = ("area", "v_max", "acc", "recon_range", "obs_range", "comm_range", "poi_cluster_std")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"ReconConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("e_hover", "e_move", "eta1", "eta2"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ValueError(f"ReconConfig.{name} must be a finite number >= 0, got {value!r}")
        if self.e_hover <= 0:
            raise ValueError(f"ReconConfig.e_hover must be > 0 (the reward divides by the energy), got {self.e_hover!r}")
        for name, choices in _CHOICES.items():
            value = getattr(self, name)
            if value not in choices:
                accepted = ", ".join(repr(c) for c in choices)
                raise ValueError(f"ReconConfig.{name} must be one of {accepted}, got {value!r}")

    @property
    def flat_dim(self) -> int:
        """Length of the flat observation vector (see ``ReconEnv`` for its layout)."""
        return 4 + 5 * self.flat_uavs + 3 * self.flat_pois

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReconConfig:
        """Build from a mapping, rejecting unknown keys with the list of accepted ones."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown ReconConfig field(s) {', '.join(unknown)}; accepted: {', '.join(sorted(known))}"
            )
        return cls(**data)
