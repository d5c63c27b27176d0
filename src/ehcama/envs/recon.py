"""The batched cooperative-reconnaissance environment (SPEC section 1).

Everything is batch first: ``B`` environments of ``N`` UAVs and ``n`` PoIs, all tensors on the
device fixed at construction. No Python loop runs over environments, UAVs or PoIs; the only loop
is the pointer-jumping of the connected-components labelling, over iterations (logarithmic in
the component diameter).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from ehcama.envs.config import ReconConfig
from ehcama.envs.metrics import episode_metrics
from ehcama.envs.obs import ReconObs

ObsMode = Literal["graph", "flat", "both"]
_OBS_MODES = ("graph", "flat", "both")


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` picks CUDA when available, else the CPU; anything else is passed to torch."""
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:K', got {device!r}") from exc
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} was asked for but CUDA is not available; use 'cpu' or 'auto'")
    return resolved


def pairwise_sq_dist(a: Tensor, b: Tensor) -> Tensor:
    """Exact squared distances ``(B, P, Q)`` between ``a (B, P, 2)`` and ``b (B, Q, 2)``.

    Computed from coordinate differences rather than ``torch.cdist``'s matmul expansion, so that
    range tests at the boundary (``distance <= range``) are exact for representable positions;
    per axis rather than over a trailing size-2 dimension, which is several times faster.
    """
    ax, ay = a.unbind(-1)
    bx, by = b.unbind(-1)
    dx = ax.unsqueeze(2) - bx.unsqueeze(1)
    dy = ay.unsqueeze(2) - by.unsqueeze(1)
    return torch.addcmul(dx * dx, dy, dy)


def connected_components(adj: Tensor) -> Tensor:
    """Component labels ``(B, N)`` of symmetric boolean graphs ``adj (B, N, N)`` with self-loops.

    Each node ends labelled with the smallest node index of its component. Min-label
    propagation with pointer jumping: a label is always the index of a node of the same
    component and the component minimum never changes, so the fixed point is the minimum. The
    loop is over iterations (about log of the component diameter), each fully batched. Labels
    are floats so that masking is an addition (exact for N < 2^24) instead of a slower
    ``torch.where`` over an expanded tensor.
    """
    batch, n = adj.shape[:2]
    labels = torch.arange(n, dtype=torch.float32, device=adj.device).expand(batch, n)
    non_edge = (~adj).float() * n  # pushes non-neighbours' labels above every real label
    while True:
        neighbour_min = (labels.unsqueeze(1) + non_edge).amin(-1)
        new = torch.minimum(labels, neighbour_min)
        new = torch.gather(new, 1, new.long())  # pointer jumping: adopt the label of one's label
        if torch.equal(new, labels):
            return labels.long()
        labels = new


def same_component(adj: Tensor) -> Tensor:
    """``(B, N, N)`` bool: UAVs i and j lie in the same connected component of ``adj``.

    Small teams use the transitive closure by repeated squaring (a fixed, small number of
    batched matmuls: cheapest in kernel launches); large teams the labelling of
    :func:`connected_components` (O(N^2) per iteration instead of O(N^3)). Both are exact.
    """
    n = adj.shape[-1]
    if n > _CLOSURE_MAX_N:
        labels = connected_components(adj)
        return labels.unsqueeze(2) == labels.unsqueeze(1)
    reach = adj.float()
    for _ in range(max(1, math.ceil(math.log2(n)))):
        reach = torch.bmm(reach, reach).clamp_(max=1.0)
    return reach > 0


_CLOSURE_MAX_N = 48


@dataclass
class StepInfo:
    """Quantities of one timeslot computed at the new positions (all batch first)."""

    cover: Tensor  # (B, N, n) bool, UAV i covers PoI k
    energy: Tensor  # (B, N) float
    penalty: Tensor  # (B, N) bool, p_i
    reward: Tensor  # (B, N) float


class ReconEnv:
    """Batched UAV cooperative reconnaissance (the paper's Section 5.1, SPEC section 1).

    Args:
        config: the scenario; ``ReconConfig()`` (the paper's) when None.
        num_envs: B, environments stepped together.
        device: "cpu", "cuda", "cuda:K" or "auto".
        seed: seed of the environment's own random generator (positions of UAVs and PoIs).
        obs_mode: "graph" (graph form only), "flat" (adds the flat vector) or "both"; the graph
            fields are always present since the flat vector is derived from the same distances.
        compile: run the step's arithmetic through ``torch.compile`` (same results up to float
            rounding; a one-off compile of tens of seconds, then a faster step).

    Observations are :class:`ReconObs`. ``step`` returns ``(obs, reward, done, info)``; when
    ``done`` (at the horizon, for every env in lockstep unless reset by index), ``info["episode"]``
    holds the episode metrics and ``info["final_obs"]`` the observation at the last timeslot
    of the finished episode, and the environment has already reset itself: the returned ``obs``
    is the first observation of the next episode for those envs. The horizon truncates: for
    bootstrapping, use ``final_obs``.
    """

    def __init__(
        self,
        config: ReconConfig | None = None,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        obs_mode: ObsMode = "graph",
        compile: bool = False,
    ) -> None:
        self.config = config if config is not None else ReconConfig()
        if not isinstance(self.config, ReconConfig):
            raise ValueError(f"config must be a ReconConfig, got {type(self.config).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if obs_mode not in _OBS_MODES:
            raise ValueError(f"obs_mode must be one of {', '.join(map(repr, _OBS_MODES))}, got {obs_mode!r}")
        if not isinstance(compile, bool):
            raise ValueError(f"compile must be true or false, got {compile!r}")
        self.num_envs = num_envs
        self.device = resolve_device(device)
        self.compiled = compile
        # torch.compile (inductor) fuses the step; it needs a C++ compiler on the CPU (Triton on
        # CUDA) and compiles once per (num_envs, N, obs_mode) on the first step.
        self._transition = torch.compile(self._transition_eager, dynamic=False) if compile else self._transition_eager
        self.obs_mode: ObsMode = obs_mode
        self.generator = torch.Generator(device=self.device)
        self._seed(seed)
        c = self.config
        B, N, n = num_envs, c.num_uavs, c.num_pois
        f = dict(device=self.device, dtype=torch.float32)
        self.uav_pos = torch.zeros(B, N, 2, **f)
        self.uav_vel = torch.zeros(B, N, 2, **f)
        self.poi_pos = torch.zeros(B, n, 2, **f)
        self.t = torch.zeros(B, dtype=torch.long, device=self.device)
        self.poi_cover_time = torch.zeros(B, n, **f)  # c_j so far
        self.coverage_sum = torch.zeros(B, **f)  # sum_t n_C(t) / n
        self.energy_sum = torch.zeros(B, **f)  # sum_t mean_i E_i(t)
        self.return_sum = torch.zeros(B, **f)  # sum_t mean_i r_i(t)
        self._eye = torch.eye(N, dtype=torch.bool, device=self.device)
        scale = [1 / self.config.area] * 2 + [1 / self.config.v_max] * 2
        self._state_scale = torch.tensor(scale, device=self.device)
        self._poi_cache: tuple[Tensor, Tensor] | None = None
        self._not_eye = ~self._eye
        self._obs: ReconObs | None = None

    # ------------------------------------------------------------------ seeding and resets
    def _seed(self, seed: int | None) -> None:
        if seed is None:
            self.generator.seed()
        else:
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
            self.generator.manual_seed(seed)

    def _rand(self, *shape: int) -> Tensor:
        return torch.rand(*shape, generator=self.generator, device=self.device)

    def _sample_pois(self, count: int) -> Tensor:
        c = self.config
        if c.poi_layout == "uniform":
            return self._rand(count, c.num_pois, 2) * c.area
        centres = self._rand(count, c.poi_clusters, 1, 2) * c.area
        which = torch.randint(
            c.poi_clusters, (count, c.num_pois), generator=self.generator, device=self.device
        )
        centre = torch.gather(centres.squeeze(2), 1, which.unsqueeze(-1).expand(count, c.num_pois, 2))
        noise = torch.randn(count, c.num_pois, 2, generator=self.generator, device=self.device)
        return (centre + noise * c.poi_cluster_std * c.area).clamp(0.0, c.area)

    def _reset_where(self, mask: Tensor) -> None:
        """Fresh random episodes for the envs where ``mask (B,)`` is True (no loop)."""
        c = self.config
        B, N = self.num_envs, c.num_uavs
        m2 = mask.view(B, 1, 1)
        # Random draws for every env keep the generator's stream independent of which envs reset.
        self.uav_pos = torch.where(m2, self._rand(B, N, 2) * c.area, self.uav_pos)
        self.uav_vel = torch.where(m2, torch.zeros_like(self.uav_vel), self.uav_vel)
        self.poi_pos = torch.where(m2, self._sample_pois(B), self.poi_pos)
        self._clear_stats(mask)

    def _clear_stats(self, mask: Tensor) -> None:
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)
        zero = torch.zeros((), device=self.device)
        self.poi_cover_time = torch.where(mask.unsqueeze(1), zero, self.poi_cover_time)
        self.coverage_sum = torch.where(mask, zero, self.coverage_sum)
        self.energy_sum = torch.where(mask, zero, self.energy_sum)
        self.return_sum = torch.where(mask, zero, self.return_sum)

    def reset(
        self,
        seed: int | None = None,
        state: dict[str, Any] | None = None,
        mask: Tensor | None = None,
    ) -> ReconObs:
        """Start new episodes and return their first observation.

        Args:
            seed: reseed the environment's generator first.
            state: an exact situation to start from, in area units: ``uav_pos (B,N,2)``,
                optionally ``uav_vel (B,N,2)`` (zero when absent) and ``poi_pos (B,n,2)``
                (random when absent). Tensors without the batch dimension, ``(N,2)`` or
                ``(n,2)``, are used for every env.
            mask: ``(B,)`` bool, reset only these envs (the others keep their episode).
        """
        if seed is not None:
            self._seed(seed)
        B = self.num_envs
        if mask is None:
            mask_t = torch.ones(B, dtype=torch.bool, device=self.device)
        else:
            mask_t = torch.as_tensor(mask, device=self.device)
            if mask_t.shape != (B,) or mask_t.dtype != torch.bool:
                raise ValueError(f"reset mask must be a bool tensor of shape ({B},), got {tuple(mask_t.shape)} {mask_t.dtype}")
        self._reset_where(mask_t)
        if state is not None:
            self._apply_state(state, mask_t)
        self._obs = self._observe_now()
        return self._obs

    def _apply_state(self, state: dict[str, Any], mask: Tensor) -> None:
        c = self.config
        shapes = {"uav_pos": (c.num_uavs, 2), "uav_vel": (c.num_uavs, 2), "poi_pos": (c.num_pois, 2)}
        unknown = sorted(set(state) - set(shapes))
        if unknown:
            raise ValueError(f"unknown state key(s) {', '.join(unknown)}; accepted: uav_pos, uav_vel, poi_pos")
        if "uav_pos" not in state:
            raise ValueError("state must give 'uav_pos' (B,N,2); 'uav_vel' and 'poi_pos' are optional")
        for key, value in state.items():
            tensor = torch.as_tensor(value, dtype=torch.float32, device=self.device)
            want = shapes[key]
            if tensor.shape == want:
                tensor = tensor.expand(self.num_envs, *want)
            if tensor.shape != (self.num_envs, *want):
                raise ValueError(
                    f"state[{key!r}] must have shape ({self.num_envs}, {want[0]}, 2) or {want}, got {tuple(tensor.shape)}"
                )
            if not torch.isfinite(tensor).all():
                raise ValueError(f"state[{key!r}] must be finite")
            outside = bool(((tensor < 0) | (tensor > c.area)).any())
            if outside and (key == "poi_pos" or (key == "uav_pos" and c.boundary == "clip")):
                raise ValueError(f"state[{key!r}] must lie in the area [0, {c.area:g}]^2")
            if key == "uav_vel" and (tensor.norm(dim=-1) > c.v_max + 1e-5).any():
                raise ValueError(f"state['uav_vel'] speeds must be <= v_max = {c.v_max:g}")
            current = getattr(self, key)
            setattr(self, key, torch.where(mask.view(-1, 1, 1), tensor.clone(), current))

    # ------------------------------------------------------------------ the step
    def _check_actions(self, actions: Tensor) -> Tensor:
        want = (self.num_envs, self.config.num_uavs, 2)
        actions = torch.as_tensor(actions, device=self.device)
        if tuple(actions.shape) != want:
            raise ValueError(f"actions must have shape {want} (num_envs, num_uavs, 2), got {tuple(actions.shape)}")
        if not actions.is_floating_point():
            actions = actions.float()
        if not torch.isfinite(actions).all():
            raise ValueError("actions must be finite (got NaN or inf)")
        return actions.to(torch.float32).clamp(-1.0, 1.0)

    def step(self, actions: Tensor) -> tuple[ReconObs, Tensor, Tensor, dict[str, Any]]:
        """Advance every environment by one timeslot.

        Args:
            actions: ``(B, N, 2)`` in [-1, 1] (finite values outside are clipped).

        Returns:
            obs, reward ``(B, N)``, done ``(B,)`` and info (see the class docstring; also
            ``info["energy"] (B,N)``, ``info["penalty"] (B,N)`` and ``info["cover"] (B,N,n)``).
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        c = self.config
        a = self._check_actions(actions)
        sums = (self.poi_cover_time, self.coverage_sum, self.energy_sum, self.return_sum)
        pos, vel, energy, penalty, fields, cover, reward, sums = self._transition(self.uav_pos, self.uav_vel, self.poi_pos, a, self._poi_obs(), sums)
        self.uav_pos, self.uav_vel = pos, vel
        self.poi_cover_time, self.coverage_sum, self.energy_sum, self.return_sum = sums
        obs = ReconObs(*fields)
        info = StepInfo(cover=cover, energy=energy, penalty=penalty, reward=reward)
        self.t = self.t + 1
        done = self.t >= c.horizon

        out: dict[str, Any] = {"energy": energy, "penalty": penalty, "cover": info.cover}
        if bool(done.any()):
            out["episode"] = episode_metrics(
                coverage_sum=self.coverage_sum,
                cover_time=self.poi_cover_time,
                energy_sum=self.energy_sum,
                steps=self.t.float(),
                extra={"return": self.return_sum},
            )
            out["final_obs"] = obs
            out["done_mask"] = done
            self._reset_where(done)
            fresh = self._observe_now()
            obs = fresh.where(done, obs)
        self._obs = obs
        return obs, info.reward, done, out

    # ------------------------------------------------------------------ graphs and reward
    def _observe_now(self) -> ReconObs:
        """The observation of the current state (resets and restores)."""
        return ReconObs(*self._observe(self.uav_pos, self.uav_vel, self.poi_pos, self._poi_obs())[0])

    def _kinematics(self, uav_pos: Tensor, uav_vel: Tensor, a: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """New positions and velocities, energy and out-of-area flags of actions ``a``."""
        c = self.config
        vel = torch.add(uav_vel, a, alpha=c.acc)
        speed = vel.norm(dim=-1, keepdim=True)
        vel = vel * (c.v_max / speed).clamp_(max=1.0)  # speed 0 gives inf, clamped to 1
        speed = speed.squeeze(-1).clamp_(max=c.v_max)
        pos = uav_pos + vel
        out_axis = (pos < 0) | (pos > c.area)
        penalty = out_axis.any(-1)
        if c.boundary == "clip":
            pos = pos.clamp(0.0, c.area)
            vel = torch.where(out_axis, torch.zeros_like(vel), vel)
        energy = speed.mul_(c.e_move / c.v_max).add_(c.e_hover)
        return pos, vel, energy, penalty

    def _observe(self, uav_pos: Tensor, uav_vel: Tensor, poi_pos: Tensor, poi_obs: Tensor) -> tuple[tuple, Tensor]:
        """The fields of :class:`ReconObs` at these positions, and the squared distances to every
        entity ``(B, N, N + n)``."""
        c = self.config
        N = c.num_uavs
        # One distance computation to every entity (UAVs then PoIs) instead of two: the step is
        # bound by per-operator overhead at small batches. The diagonal is exactly 0, so every
        # UAV is its own neighbour in both graphs.
        d_all = pairwise_sq_dist(uav_pos, torch.cat([uav_pos, poi_pos], dim=1))
        d_uu, d_up = d_all[..., :N], d_all[..., N:]  # (B, N, N), (B, N, n)
        observed = d_all <= c.obs_range**2
        obs_uav, obs_poi = observed[..., :N], observed[..., N:]
        comm = d_uu <= c.comm_range**2
        uav = torch.cat([uav_pos, uav_vel], dim=-1).mul_(self._state_scale)
        flat = self._flat(uav_pos, uav_vel, poi_pos, d_uu, d_up, obs_uav & self._not_eye, obs_poi) if self.obs_mode != "graph" else None
        return (uav, poi_obs, obs_uav, obs_poi, comm, flat), d_all

    def _score(self, d_up: Tensor, comm: Tensor, energy: Tensor, penalty: Tensor) -> tuple[Tensor, Tensor]:
        """Coverage ``(B, N, n)`` and the reward ``(B, N)`` of SPEC section 1."""
        c = self.config
        cover = d_up <= c.recon_range**2  # (B, N, n)
        same = same_component(comm) if c.share_scope == "group" else comm
        # Counting in float32 (exact for these integer counts) avoids the bool -> int64 copies
        # that sums over bool tensors make, the largest cost of the step otherwise.
        others = (same & self._not_eye).float()  # (B, N, N) the other UAVs of G_i
        cover_f = cover.float()
        # PoIs covered by at least one other UAV of G_i: a batched (N x N) @ (N x n) product.
        other_cover = torch.bmm(others, cover_f).clamp_(max=1.0)
        n_shared = other_cover.sum(-1)
        n_indv = cover_f.sum(-1) - (cover_f * other_cover).sum(-1)
        n_share = others.sum(-1)
        r_indv = n_indv - (n_indv == 0).float()  # -1 when nothing is covered individually
        # n_shared > 0 implies N_share > 0; n_shared == 0 gives 0 either way
        r_shared = n_shared / n_share.clamp_min(1.0)
        reward = (c.eta1 * r_indv + c.eta2 * r_shared) / energy - penalty.float()
        return cover, reward

    def _transition_eager(self, uav_pos: Tensor, uav_vel: Tensor, poi_pos: Tensor, a: Tensor, poi_obs: Tensor,
                          sums: tuple[Tensor, Tensor, Tensor, Tensor]) -> tuple:  # fmt: skip
        """One timeslot as a pure function of tensors: kinematics, graphs, coverage, reward and the
        episode sums. ``compile=True`` runs it through ``torch.compile``, which fuses its
        element-wise work into a few loops (the step is memory-bound: each unfused operator
        writes and reads a ``(B, N, N + n)`` temporary)."""
        pos, vel, energy, penalty = self._kinematics(uav_pos, uav_vel, a)
        fields, d_all = self._observe(pos, vel, poi_pos, poi_obs)
        cover, reward = self._score(d_all[..., self.config.num_uavs :], fields[4], energy, penalty)
        cover_time, coverage_sum, energy_sum, return_sum = sums
        covered = cover.any(1).float()  # (B, n)
        sums = (cover_time + covered, coverage_sum + covered.mean(-1), energy_sum + energy.mean(-1), return_sum + reward.mean(-1))
        return pos, vel, energy, penalty, fields, cover, reward, sums

    def _poi_obs(self) -> Tensor:
        """PoI local states; PoIs are static within an episode, so this is cached per tensor
        (``poi_pos`` is replaced, never written in place, whenever the PoIs change)."""
        if self._poi_cache is None or self._poi_cache[0] is not self.poi_pos:
            self._poi_cache = (self.poi_pos, self.poi_pos / self.config.area)
        return self._poi_cache[1]

    def flat_layout(self) -> dict[str, tuple[int, int]]:
        """Slices ``(start, stop)`` of the flat observation vector."""
        c = self.config
        u0 = 4
        p0 = u0 + 5 * c.flat_uavs
        return {"own": (0, 4), "uavs": (u0, p0), "pois": (p0, p0 + 3 * c.flat_pois)}

    def _flat(self, uav_pos: Tensor, uav_vel: Tensor, poi_pos: Tensor, d_uu: Tensor, d_up: Tensor, obs_others: Tensor, obs_poi: Tensor) -> Tensor:
        """Flat vector ``(B, N, F)``: own state (pos / area, vel / v_max); then up to
        ``flat_uavs`` observed UAVs nearest first as (present, rel pos / obs_range,
        vel / v_max); then up to ``flat_pois`` observed PoIs as (present, rel pos / obs_range);
        absent slots are zeros."""
        c = self.config
        B, N = self.num_envs, c.num_uavs
        own = torch.cat([uav_pos / c.area, uav_vel / c.v_max], dim=-1)
        parts = [own]

        def nearest(dist: Tensor, visible: Tensor, k: int, pos: Tensor, extra: Tensor | None) -> Tensor:
            M = dist.shape[-1]
            k_eff = min(k, M)
            if k_eff == 0:
                return own.new_zeros(B, N, 0)
            masked = torch.where(visible, dist, torch.full_like(dist, float("inf")))
            d_sorted, order = masked.topk(k_eff, dim=-1, largest=False)
            present = torch.isfinite(d_sorted).unsqueeze(-1)
            idx = order.unsqueeze(-1).expand(B, N, k_eff, 2)
            other = torch.gather(pos.unsqueeze(1).expand(B, N, M, 2), 2, idx)
            rel = (other - uav_pos.unsqueeze(2)) / c.obs_range
            feats = [present.float(), rel]
            if extra is not None:
                feats.append(torch.gather(extra.unsqueeze(1).expand(B, N, M, 2), 2, idx))
            slot = torch.cat(feats, dim=-1) * present
            if k_eff < k:
                slot = torch.cat([slot, slot.new_zeros(B, N, k - k_eff, slot.shape[-1])], dim=2)
            return slot.reshape(B, N, -1)

        if c.flat_uavs:
            parts.append(nearest(d_uu, obs_others, c.flat_uavs, uav_pos, uav_vel / c.v_max))
        if c.flat_pois:
            parts.append(nearest(d_up, obs_poi, c.flat_pois, poi_pos, None))
        return torch.cat(parts, dim=-1)

    # ------------------------------------------------------------------ helpers
    @property
    def observation(self) -> ReconObs:
        """The latest observation (after ``reset`` or ``step``)."""
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs

    _STATE_FIELDS = ("uav_pos", "uav_vel", "poi_pos", "t", "poi_cover_time", "coverage_sum", "energy_sum", "return_sum")

    def state_dict(self) -> dict[str, Tensor]:
        """Everything needed to continue exactly: physical state, episode sums, generator."""
        out = {name: getattr(self, name).clone() for name in self._STATE_FIELDS}
        out["generator"] = self.generator.get_state()
        return out

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore :meth:`state_dict` (same config and num_envs) and recompute the observation."""
        for name in self._STATE_FIELDS:
            current = getattr(self, name)
            value = state.get(name)
            if not isinstance(value, Tensor) or value.shape != current.shape:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"ReconEnv state {name!r} must have shape {tuple(current.shape)}, got {got}")
            setattr(self, name, value.to(device=self.device, dtype=current.dtype).clone())
        self.generator.set_state(state["generator"].cpu())
        self._obs = self._observe_now()

    def state(self) -> dict[str, Tensor]:
        """A copy of the physical state, in the format ``reset(state=...)`` accepts."""
        return {"uav_pos": self.uav_pos.clone(), "uav_vel": self.uav_vel.clone(), "poi_pos": self.poi_pos.clone()}
