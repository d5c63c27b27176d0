"""The observation batch returned by :class:`ehcama.envs.ReconEnv`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor


class _LazyFlat:
    """The ``flat`` field of :class:`ReconObs`: a stored tensor, or one computed on first access
    by a zero-argument function that the environment attaches (``_flat_source``)."""

    def __get__(self, obj: Any, objtype: Any = None) -> Tensor | None:
        if obj is None:  # the dataclass default
            return None
        value = obj.__dict__.get("_flat")
        if value is None:
            source = obj.__dict__.get("_flat_source")
            if source is not None:
                value = source()
                obj.__dict__["_flat"] = value
                obj.__dict__["_flat_source"] = None
        return value

    def __set__(self, obj: Any, value: Tensor | None) -> None:
        obj.__dict__["_flat"] = value
        obj.__dict__["_flat_source"] = None


@dataclass(repr=False)
class ReconObs:
    """Observations of a batch of environments, batch first.

    Graph form (the paper's Section 4.1, K = 2 entity groups: UAVs and PoIs):

    Attributes:
        uav: ``(B, N, 4)`` float, local state of each UAV: position / area, velocity / v_max.
        poi: ``(B, n, 2)`` float, local state of each PoI: position / area.
        obs_uav: ``(B, N, N)`` bool, observation graph UAV i -> UAV j (distance <= obs_range;
            the diagonal is True: every UAV is its own neighbour).
        obs_poi: ``(B, N, n)`` bool, observation graph UAV i -> PoI k (distance <= obs_range).
        comm: ``(B, N, N)`` bool, communication graph (distance <= comm_range; diagonal True).
        flat: ``(B, N, F)`` float, the flat padded vector for methods without graphs (own
            state, then observed UAVs and PoIs nearest first, relative positions; layout in
            :meth:`ehcama.envs.ReconEnv.flat_layout`). Computed in the step when the env was
            built with ``obs_mode`` "flat" or "both"; with "graph" it is computed on demand, on
            first access, from the positions of that timeslot (the same function and inputs as
            the step's, so the same numbers as an eager "flat" env). ``None`` only for
            observations built without it (e.g. replay samples of graph methods);
            :attr:`has_flat` tells without computing anything.
    """

    uav: Tensor
    poi: Tensor
    obs_uav: Tensor
    obs_poi: Tensor
    comm: Tensor
    flat: Tensor | None = _LazyFlat()  # type: ignore[assignment]

    def __repr__(self) -> str:  # shapes only; a pending ``flat`` is not computed
        shapes = {k: tuple(v.shape) for k, v in self.tensors().items()}
        if "flat" not in shapes and self.has_flat:
            shapes["flat"] = "on demand"  # type: ignore[assignment]
        return f"ReconObs({', '.join(f'{k}={v}' for k, v in shapes.items())})"

    def with_flat_source(self, source: Callable[[], Tensor] | None) -> ReconObs:
        """Attach the function that computes ``flat`` on first access (``flat`` must be unset)."""
        if self.__dict__.get("_flat") is None:
            self.__dict__["_flat_source"] = source
        return self

    @property
    def has_flat(self) -> bool:
        """Whether ``flat`` is stored or can be computed (without computing it)."""
        return self.__dict__.get("_flat") is not None or self.__dict__.get("_flat_source") is not None

    def tensors(self) -> dict[str, Tensor]:
        """The stored tensor fields by name (a pending ``flat`` is not computed)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "flat"}
        if self.__dict__.get("_flat") is not None:
            out["flat"] = self.__dict__["_flat"]
        return {k: v for k, v in out.items() if v is not None}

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
        """A new observation with ``fn`` applied to every tensor field (to a pending ``flat``
        when it is computed)."""
        values: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "flat"}
        values = {k: (None if v is None else fn(v)) for k, v in values.items()}
        stored = self.__dict__.get("_flat")
        out = ReconObs(**values, flat=None if stored is None else fn(stored))
        source = self.__dict__.get("_flat_source")
        if stored is None and source is not None:
            out.with_flat_source(lambda: fn(source()))
        return out

    def to(self, device: torch.device | str) -> ReconObs:
        return self.apply(lambda t: t.to(device))

    def __getitem__(self, index: Tensor | slice | int) -> ReconObs:
        """Select environments (first dimension)."""
        return self.apply(lambda t: t[index])

    def where(self, mask: Tensor, other: ReconObs) -> ReconObs:
        """``self`` where ``mask`` (shape ``(B,)``) is True, else ``other``."""

        def pick(a: Tensor | None, b: Tensor | None) -> Tensor | None:
            if a is None or b is None:
                return None
            m = mask.view(-1, *([1] * (a.dim() - 1)))
            return torch.where(m, a, b)

        names = [f.name for f in fields(self) if f.name != "flat"]
        out = ReconObs(**{n: pick(getattr(self, n), getattr(other, n)) for n in names})  # type: ignore[arg-type]
        stored_a, stored_b = self.__dict__.get("_flat"), other.__dict__.get("_flat")
        if stored_a is not None and stored_b is not None:
            out.flat = pick(stored_a, stored_b)
        elif self.has_flat and other.has_flat:  # at least one pending: combine on demand
            out.with_flat_source(lambda: pick(self.flat, other.flat))  # type: ignore[arg-type, return-value]
        return out
