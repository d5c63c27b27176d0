"""The observation batch returned by :class:`ehcama.envs.ReconEnv`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor


@dataclass
class ReconObs:
    """Observations of a batch of environments, batch first.

    Graph form (SPEC section 1, K = 2 entity groups: UAVs and PoIs):

    Attributes:
        uav: ``(B, N, 4)`` float, local state of each UAV: position / area, velocity / v_max.
        poi: ``(B, n, 2)`` float, local state of each PoI: position / area.
        obs_uav: ``(B, N, N)`` bool, observation graph UAV i -> UAV j (distance <= obs_range;
            the diagonal is True: every UAV is its own neighbour).
        obs_poi: ``(B, N, n)`` bool, observation graph UAV i -> PoI k (distance <= obs_range).
        comm: ``(B, N, N)`` bool, communication graph (distance <= comm_range; diagonal True).
        flat: ``(B, N, F)`` float or None, the flat padded vector for methods without graphs
            (own state, then observed UAVs and PoIs nearest first, relative positions; layout in
            :meth:`ehcama.envs.ReconEnv.flat_layout`). Present when the env was built with
            ``obs_mode`` "flat" or "both".
    """

    uav: Tensor
    poi: Tensor
    obs_uav: Tensor
    obs_poi: Tensor
    comm: Tensor
    flat: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.uav.shape[0]

    @property
    def num_uavs(self) -> int:
        return self.uav.shape[1]

    @property
    def num_pois(self) -> int:
        return self.poi.shape[1]

    def apply(self, fn: Callable[[Tensor], Tensor]) -> ReconObs:
        """A new observation with ``fn`` applied to every tensor field."""
        return replace(
            self,
            **{f.name: fn(getattr(self, f.name)) for f in fields(self) if getattr(self, f.name) is not None},
        )

    def to(self, device: torch.device | str) -> ReconObs:
        return self.apply(lambda t: t.to(device))

    def __getitem__(self, index: Tensor | slice | int) -> ReconObs:
        """Select environments (first dimension)."""
        return self.apply(lambda t: t[index])

    def where(self, mask: Tensor, other: ReconObs) -> ReconObs:
        """``self`` where ``mask`` (shape ``(B,)``) is True, else ``other``."""

        def pick(name: str) -> Tensor | None:
            a, b = getattr(self, name), getattr(other, name)
            if a is None or b is None:
                return None
            m = mask.view(-1, *([1] * (a.dim() - 1)))
            return torch.where(m, a, b)

        return ReconObs(**{f.name: pick(f.name) for f in fields(self)})  # type: ignore[arg-type]
