"""Hierarchical graph attention (HGAT) and the observation encoders (the paper's Section 4).

Every operation is per agent or an attention over boolean masks, so one set of weights serves any
number of UAVs N and PoIs n, and the outputs are equivariant to a consistent permutation of the
UAVs (and their adjacencies).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ehcama.envs.obs import ReconObs
from ehcama.nn.per_agent import linear

T = TypeVar("T")


@dataclass
class EdgeGroup:
    """A group given as the edges of its graph, each with its own (pairwise) features.

    Attributes:
        features: ``(E, d)`` features of the neighbour j as seen from query i, one per edge.
        row: ``(E,)`` long, flat index ``b * N + i`` of the query of each edge.
    """

    features: Tensor
    row: Tensor


def edges_of(mask: Tensor) -> tuple[Tensor, Tensor]:
    """The True entries of ``mask (B, N, M)``, row-major, as ``(row, j)``: the flat query
    index ``row = b * N + i`` and the entity index ``j`` of each.

    One ``nonzero`` of the flattened mask and integer arithmetic: the same entries in the same
    order as ``mask.nonzero()``, at two thirds of its cost.
    """
    m = mask.shape[-1]
    flat = mask.reshape(-1).nonzero().squeeze(1)
    return flat.div(m, rounding_mode="floor"), flat.remainder(m)


@dataclass
class RelativeEdges:
    """An observation's pairs as the relative encoders read them, before any weights.

    Attributes:
        uav: ``(E_u, uav_dim)`` per observed UAV j of query i: ``(pos_j - pos_i) * scale`` and
            j's other features.
        uav_row: ``(E_u,)`` flat query index ``b * N + i`` of each.
        poi: ``(E_p, 2)`` per observed PoI k: ``(poi_k - pos_i) * scale``.
        poi_row: ``(E_p,)`` flat query index of each.
    """

    uav: Tensor
    uav_row: Tensor
    poi: Tensor
    poi_row: Tensor


def relative_edges(obs: ReconObs, obs_uav: Tensor, uav: Tensor, scale: float) -> RelativeEdges:
    """The observed pairs of ``obs`` (UAVs under ``obs_uav``, PoIs under ``obs.obs_poi``) with
    their relative features; ``uav (B, N, k)`` are the UAV features the pairs carry.

    Gathers go through ``index_select`` on flattened tensors (a copy of whole rows, a third of
    the cost of advanced indexing; the same values).
    """
    b, n, _ = uav.shape
    rows, j = edges_of(obs_uav)
    pos = obs.uav[..., :2].reshape(b * n, 2)
    seen = uav.reshape(b * n, uav.shape[-1]).index_select(0, rows - rows.remainder(n) + j)  # row b * N + j
    rel = (seen[:, :2] - pos.index_select(0, rows)) * scale
    near_uav = torch.cat([rel, seen[:, 2:]], dim=-1)
    poi_rows, k = edges_of(obs.obs_poi)
    m = obs.poi.shape[1]
    poi = obs.poi.reshape(b * m, obs.poi.shape[-1]).index_select(0, poi_rows.div(n, rounding_mode="floor") * m + k)
    rel_poi = (poi - pos.index_select(0, poi_rows)) * scale
    return RelativeEdges(near_uav, rows, rel_poi, poi_rows)


@dataclass
class AttentionMask:
    """A boolean mask ``(B, N, M)`` prepared for the attention of :class:`HGATLayer` over a
    group shared by all queries (:func:`attention_mask`).

    Attributes:
        bias: ``(B * heads, N, M)`` added to the scores: 0 where query i attends to entity j,
            ``-inf`` elsewhere. A query without any neighbour attends to every entity (finite
            softmax, finite gradient) and is zeroed by ``has_neighbour``.
        has_neighbour: ``(B, N, 1)`` bool, whether the query's mask row has a True entry.
    """

    bias: Tensor
    has_neighbour: Tensor


def masked_attention(q: Tensor, k: Tensor, v: Tensor, mask: AttentionMask) -> Tensor:
    """Scaled dot-product attention of ``q (B * heads, N, hd)`` over ``k, v (B * heads, M, hd)``
    with ``mask``'s additive bias: ``(B * heads, N, hd)`` (rows without a neighbour are left for
    the caller to zero with ``mask.has_neighbour``).

    Written out (a batched product with the bias, softmax, a batched product) rather than
    ``scaled_dot_product_attention``, whose CPU kernel took 1.4-1.5x as long as these three
    forward and backward at the communication layer's sizes (128 x 20 queries of 4 heads over
    20 UAVs, one thread; forward alone 1.0-1.2x): ``benchmarks/update_parts.py``. Equal to it
    up to rounding.
    """
    scores = torch.baddbmm(mask.bias, q, k.transpose(1, 2), alpha=q.shape[-1] ** -0.5)
    return torch.bmm(scores.softmax(dim=-1), v)


def attention_mask(mask: Tensor, heads: int, dtype: torch.dtype = torch.float32) -> AttentionMask:
    """:class:`AttentionMask` of ``mask (B, N, M)`` for ``heads`` attention heads."""
    b, n, m = mask.shape
    has_neighbour = mask.any(dim=-1, keepdim=True)
    blocked = ~(mask | ~has_neighbour)
    bias = torch.zeros(b, 1, n, m, dtype=dtype, device=mask.device).masked_fill_(blocked.unsqueeze(1), float("-inf"))
    return AttentionMask(bias.expand(b, heads, n, m).reshape(b * heads, n, m), has_neighbour)


def _cached(obs: ReconObs, name: str, sources: tuple[Tensor, ...], key: tuple[object, ...], compute: Callable[[], T]) -> T:
    """``compute()``, computed once per observation for all the networks that read it (actor
    and critics, their targets): kept on the observation under ``name`` with the tensors it
    read (``sources``) and their in-place versions, plus ``key`` (a field replaced or written in
    place, or another key, computes it again), and never for tensors that require grad (the
    result would tie one autograd graph to the next). Writes that bypass the version counter
    (through ``.data`` or a NumPy view) are not seen: replace the observation's tensors, or
    build a new observation."""
    if torch.compiler.is_compiling() or any(t.requires_grad for t in sources):  # (compiled: no Python-side cache)
        return compute()
    versions = (*key, *(t._version for t in sources))
    cached = obs.__dict__.get(name)
    if cached is not None and cached[1] == versions and all(a is b for a, b in zip(cached[0], sources, strict=True)):
        return cached[2]  # type: ignore[no-any-return]
    value = compute()
    obs.__dict__[name] = (sources, versions, value)
    return value


def _cached_relative_edges(obs: ReconObs, scale: float) -> RelativeEdges:
    """:func:`relative_edges` of ``obs``'s own graph, once per observation (:func:`_cached`)."""
    sources = (obs.uav, obs.poi, obs.obs_uav, obs.obs_poi)
    return _cached(obs, "_relative_edges", sources, (scale,), lambda: relative_edges(obs, obs.obs_uav, obs.uav, scale))


def _cached_attention_mask(obs: ReconObs, field: str, heads: int, dtype: torch.dtype) -> AttentionMask:
    """:func:`attention_mask` of the observation's mask ``field`` (``comm``, ``obs_uav`` or
    ``obs_poi``), once per observation (:func:`_cached`)."""
    mask = getattr(obs, field)
    return _cached(obs, f"_attention_mask_{field}", (mask,), (heads, dtype), lambda: attention_mask(mask, heads, dtype))


class HGATLayer(nn.Module):
    """One hierarchical graph attention layer over K entity groups.

    For each group l, query entity i attends (multi-head, scaled dot product) over its neighbours
    in group l: query ``W_q x_i``, keys ``W_k^l e_j``, values ``W_v^l e_j``. The query projection
    ``W_q`` is shared by all groups (keys and values are per group, so each group still gets its
    own bilinear score ``W_q^T W_k^l``). The per-group aggregates and the query entity's own
    embedding are concatenated and mapped by a fully connected layer + ReLU to ``hidden`` units:
    the paper replaces the group-level attention of HGAT by this FC layer.

    A query whose mask row in group l is all False (e.g. no PoI in range) gets a zero aggregate
    for that group, with zero (never NaN) gradients.

    Args:
        query_dim: Feature size q of the query entities.
        group_dims: Feature size d_l of each entity group.
        hidden: Output size, also the attention width (split over ``heads``).
        heads: Number of attention heads; must divide ``hidden``.
    """

    def __init__(
        self, query_dim: int, group_dims: Sequence[int], hidden: int, heads: int = 4
    ) -> None:
        super().__init__()
        if hidden % heads != 0:
            raise ValueError(f"HGATLayer: hidden={hidden} must be divisible by heads={heads}")
        if len(group_dims) == 0:
            raise ValueError("HGATLayer: needs at least one entity group")
        self.query_dim = query_dim
        self.group_dims = tuple(group_dims)
        self.hidden = hidden
        self.heads = heads
        self.head_dim = hidden // heads
        self.query = nn.Linear(query_dim, hidden, bias=False)
        self.keys = nn.ModuleList(nn.Linear(d, hidden, bias=False) for d in self.group_dims)
        self.values = nn.ModuleList(nn.Linear(d, hidden, bias=False) for d in self.group_dims)
        self.out = nn.Linear(query_dim + hidden * len(self.group_dims), hidden)
        self.out_dim = hidden

    def _split_heads(self, x: Tensor) -> Tensor:
        """``(B, M, hidden) -> (B, heads, M, head_dim)``."""
        b, m, _ = x.shape
        return x.view(b, m, self.heads, self.head_dim).transpose(1, 2)

    def _aggregate(self, q: Tensor, group: Tensor, mask: AttentionMask, index: int) -> Tensor:
        """Masked attention of the queries over one group shared by all queries:
        ``group (B, M, d)``, ``mask`` prepared from ``(B, N, M)``. Returns ``(B, N, hidden)``
        (:func:`masked_attention` per head).
        """
        b, heads, n, hd = q.shape
        m = group.shape[1]
        if m == 0:  # an empty group (e.g. zero PoIs): nothing to attend to
            return q.new_zeros(b, n, self.hidden)
        k = self.keys[index](group).view(b, m, heads, hd).transpose(1, 2).reshape(b * heads, m, hd)
        v = self.values[index](group).view(b, m, heads, hd).transpose(1, 2).reshape(b * heads, m, hd)
        attended = masked_attention(q.reshape(b * heads, n, hd), k, v, mask).view(b, heads, n, hd).transpose(1, 2).reshape(b, n, self.hidden)
        return torch.where(mask.has_neighbour, attended, torch.zeros_like(attended))

    def _aggregate_edges(self, q: Tensor, edges: EdgeGroup, index: int) -> Tensor:
        """Attention over an edge list: each edge carries its own (pairwise) features.

        Written by hand because torch has no segment softmax: scores per edge, the softmax
        over the edges of each query row with ``scatter_reduce`` (max, for stability) and
        ``index_add_`` (sums). Queries without an edge get exactly zero. Returns ``(B, N, hidden)``.
        """
        b, heads, n, hd = q.shape
        rows = b * n
        q_rows = q.transpose(1, 2).reshape(rows, heads, hd)
        # (a data-dependent test that torch.compile cannot trace; the general path gives the same zeros)
        if not torch.compiler.is_compiling() and edges.row.numel() == 0:
            return q.new_zeros(b, n, self.hidden)
        k = self.keys[index](edges.features).view(-1, heads, hd)
        v = self.values[index](edges.features).view(-1, heads, hd)
        # index_select rather than advanced indexing: the same values, a third of the cost
        scores = (q_rows.index_select(0, edges.row) * k).sum(-1) * hd**-0.5  # (E, heads)
        row_max = scores.new_full((rows, heads), float("-inf"))
        row_max = row_max.scatter_reduce(0, edges.row.unsqueeze(1).expand_as(scores), scores.detach(), "amax")
        weights = (scores - row_max.index_select(0, edges.row)).exp()
        total = scores.new_zeros(rows, heads).index_add_(0, edges.row, weights)
        weights = weights / total.index_select(0, edges.row)
        out = q.new_zeros(rows, heads, hd).index_add_(0, edges.row, weights.unsqueeze(-1) * v)
        return out.view(b, n, self.hidden)

    def forward(
        self, query: Tensor, groups: Sequence[Tensor | EdgeGroup], masks: Sequence[Tensor | AttentionMask | None]
    ) -> Tensor:
        """Attend from every query entity over its neighbours in each group.

        Args:
            query: ``(B, N, q)`` features of the query entities.
            groups: One per group: a ``(B, M_l, d_l)`` tensor of entities shared by all queries,
                or an :class:`EdgeGroup` (an edge list with pairwise features).
            masks: One ``(B, N, M_l)`` bool tensor per shared group (True = i attends to j), or
                its :func:`attention_mask` for this layer's heads; None for an edge group (its
                edges are the mask).

        Returns:
            ``(B, N, hidden)`` new embeddings of the query entities.
        """
        assert query.dim() == 3 and query.shape[-1] == self.query_dim, (
            f"HGATLayer: query must be (B, N, {self.query_dim}), got {tuple(query.shape)}"
        )
        assert len(groups) == len(self.group_dims) == len(masks), (
            f"HGATLayer: expected {len(self.group_dims)} groups and masks, "
            f"got {len(groups)} groups and {len(masks)} masks"
        )
        b, n, _ = query.shape
        q = self._split_heads(self.query(query))
        parts = [query]
        for index, (group, mask, dim) in enumerate(
            zip(groups, masks, self.group_dims, strict=True)
        ):
            if isinstance(group, EdgeGroup):
                assert group.features.shape[-1] == dim, (
                    f"HGATLayer: edge features of group {index} must have size {dim}, got {group.features.shape[-1]}"
                )
                parts.append(self._aggregate_edges(q, group, index))
                continue
            assert group.dim() == 3 and group.shape[0] == b and group.shape[-1] == dim, (
                f"HGATLayer: group {index} must be ({b}, M, {dim}), got {tuple(group.shape)}"
            )
            if isinstance(mask, AttentionMask):
                assert tuple(mask.bias.shape) == (b * self.heads, n, group.shape[1]), (
                    f"HGATLayer: prepared mask {index} must be for ({b}, {n}, {group.shape[1]}) and {self.heads} heads, "
                    f"got a bias of {tuple(mask.bias.shape)}"
                )
            else:
                assert mask is not None and mask.dtype == torch.bool and tuple(mask.shape) == (b, n, group.shape[1]), (
                    f"HGATLayer: mask {index} must be bool ({b}, {n}, {group.shape[1]}), "
                    f"got {None if mask is None else (mask.dtype, tuple(mask.shape))}"
                )
                mask = attention_mask(mask, self.heads, q.dtype)
            parts.append(self._aggregate(q, group, mask, index))
        return F.relu(self.out(torch.cat(parts, dim=-1)))


class GraphEncoder(nn.Module):
    """Observation encoder of EHCAMA: entity encoders, HGAT over A^O, then HGAT over A^C.

    UAV and PoI local states are encoded by per-group Linear + ReLU layers to ``hidden``. HGAT
    layer 1 (query: UAV i; groups: UAVs under ``obs_uav``, PoIs under ``obs_poi``) gives ``e'_i``.
    With ``communication``, each UAV sends ``e'_i`` to its ``comm`` neighbours and HGAT layer 2
    (query ``e'_i``; one group: the messages) gives ``e''_i``; the output is ``[e'_i, e''_i]``.

    Args:
        uav_dim: Size of a UAV's local state, plus that of ``uav_extra`` when one is passed.
        poi_dim: Size of a PoI's local state.
        hidden: Width d of every layer.
        heads: Attention heads per HGAT layer.
        communication: Whether to run the communication layer.
        relative: encode each observed entity relative to the observing UAV (its position
            minus the UAV's, times ``relative_scale``, and its other features) instead of its
            absolute local state; the UAV's own state stays absolute (it needs to know where
            the border is). The pairs are encoded as an edge list of the observation graph, so
            only observed entities cost anything. False gives the paper's absolute local states.
        relative_scale: factor on relative positions (area / obs_range brings them to [-1, 1]).

    Attributes:
        out_dim: ``2 * hidden`` with communication, else ``hidden``.
    """

    def __init__(
        self,
        uav_dim: int = 4,
        poi_dim: int = 2,
        hidden: int = 256,
        heads: int = 4,
        communication: bool = True,
        relative: bool = False,
        relative_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.relative = relative
        self.relative_scale = relative_scale
        self.uav_dim = uav_dim
        self.poi_dim = poi_dim
        self.communication = communication
        self.uav_encoder = nn.Sequential(nn.Linear(uav_dim, hidden), nn.ReLU())
        self.poi_encoder = nn.Sequential(nn.Linear(poi_dim, hidden), nn.ReLU())
        # relative mode: the observed UAVs and PoIs get their own (pairwise) encoders
        self.neighbour_encoder = nn.Sequential(nn.Linear(uav_dim, hidden), nn.ReLU()) if relative else None
        self.observe = HGATLayer(hidden, [hidden, hidden], hidden, heads)
        self.communicate = HGATLayer(hidden, [hidden], hidden, heads) if communication else None
        self.out_dim = 2 * hidden if communication else hidden

    def forward(self, obs: ReconObs, uav_extra: Tensor | None = None) -> Tensor:
        """Encode a batch of graph observations.

        Args:
            obs: Graph observation (``uav (B, N, 4)``, ``poi (B, n, 2)`` and the three masks).
            uav_extra: Optional ``(B, N, k)`` features of each UAV seen by the UAVs that observe
                it, e.g. the UAVs' actions for a HAMA-style critic. They are not part of the
                UAV's own state (zeros there), and a UAV is then not its own neighbour.

        Returns:
            ``(B, N, out_dim)`` per-UAV features.
        """
        uav = obs.uav if uav_extra is None else torch.cat([obs.uav, uav_extra], dim=-1)
        assert uav.shape[-1] == self.uav_dim, (
            f"GraphEncoder: UAV features have size {uav.shape[-1]} (state + uav_extra), "
            f"the encoder was built with uav_dim={self.uav_dim}"
        )
        assert obs.poi.shape[-1] == self.poi_dim, (
            f"GraphEncoder: PoI features have size {obs.poi.shape[-1]}, expected {self.poi_dim}"
        )
        obs_uav = obs.obs_uav
        if uav_extra is None:
            own = uav
        else:
            # A UAV's extra features (HAMA: its action) are for its observers only: its own
            # state (the query) carries zeros there and it is not its own neighbour, so that a
            # critic sees its own action only through its action input.
            own = torch.cat([obs.uav, torch.zeros_like(uav_extra)], dim=-1)
            obs_uav = obs_uav & ~torch.eye(obs_uav.shape[1], dtype=torch.bool, device=obs_uav.device)
        e_uav = self.uav_encoder(own)
        if self.relative:
            assert self.neighbour_encoder is not None
            # Only the observed pairs are encoded (about 2 PoIs and 1.3 UAVs per UAV at the
            # paper's density): an edge list instead of dense (N x M) pairwise tensors.
            if uav_extra is None:  # the observation's own pairs, shared by every network
                pairs = _cached_relative_edges(obs, self.relative_scale)
            else:
                pairs = relative_edges(obs, obs_uav, uav, self.relative_scale)
            near_uav = EdgeGroup(self.neighbour_encoder(pairs.uav), pairs.uav_row)
            near_poi = EdgeGroup(self.poi_encoder(pairs.poi), pairs.poi_row)
            observed = self.observe(e_uav, [near_uav, near_poi], [None, None])
        else:
            e_poi = self.poi_encoder(obs.poi)
            e_near = e_uav if uav_extra is None else self.uav_encoder(uav)
            heads, dtype = self.observe.heads, e_uav.dtype
            # the observation's own masks are prepared once for every network (the one without
            # self-edges of an action-seeing critic is the encoder's own)
            near_mask = _cached_attention_mask(obs, "obs_uav", heads, dtype) if uav_extra is None else obs_uav
            poi_mask = _cached_attention_mask(obs, "obs_poi", heads, dtype)
            observed = self.observe(e_uav, [e_near, e_poi], [near_mask, poi_mask])
        if self.communicate is None:
            return observed
        comm_mask = _cached_attention_mask(obs, "comm", self.communicate.heads, observed.dtype)
        communicated = self.communicate(observed, [observed], [comm_mask])
        return torch.cat([observed, communicated], dim=-1)


class FlatEncoder(nn.Module):
    """MLP on the flat padded observation vector (methods without graphs).

    Args:
        in_dim: Size F of ``obs.flat`` plus that of ``uav_extra`` when one is passed.
        hidden: Width of every layer.
        layers: Number of Linear + ReLU layers (>= 1).
        num_agents: None: one MLP shared by all UAVs (any N). An int N: one MLP per UAV
            (:class:`~ehcama.nn.per_agent.PerAgentLinear` layers), for exactly N UAVs.
        centralised: Every UAV's MLP reads the concatenation of ALL UAVs' vectors (a MADDPG
            critic), so the first layer has ``num_agents * in_dim`` inputs; needs ``num_agents``.

    Attributes:
        out_dim: ``hidden``.
    """

    def __init__(
        self,
        in_dim: int,
        hidden: int = 256,
        layers: int = 2,
        num_agents: int | None = None,
        centralised: bool = False,
    ) -> None:
        super().__init__()
        if layers < 1:
            raise ValueError(f"FlatEncoder: layers must be >= 1, got {layers}")
        if centralised and num_agents is None:
            raise ValueError("FlatEncoder: a centralised encoder needs num_agents (its input grows with N)")
        self.in_dim = in_dim
        self.num_agents = num_agents
        self.centralised = centralised
        modules: list[nn.Module] = []
        width = in_dim * num_agents if centralised and num_agents is not None else in_dim
        for _ in range(layers):
            modules += [linear(width, hidden, num_agents), nn.ReLU()]
            width = hidden
        self.mlp = nn.Sequential(*modules)
        self.out_dim = hidden

    def forward(self, obs: ReconObs, uav_extra: Tensor | None = None) -> Tensor:
        """Encode ``obs.flat``.

        Args:
            obs: Observation with ``flat (B, N, F)``.
            uav_extra: Optional ``(B, N, k)`` features appended to the flat vector.

        Returns:
            ``(B, N, hidden)`` per-UAV features.
        """
        if obs.flat is None:
            raise ValueError(
                "FlatEncoder needs obs.flat: build the env with obs_mode 'flat' or 'both'"
            )
        x = obs.flat if uav_extra is None else torch.cat([obs.flat, uav_extra], dim=-1)
        assert x.shape[-1] == self.in_dim, (
            f"FlatEncoder: input has size {x.shape[-1]} (flat + uav_extra), built with in_dim={self.in_dim}"
        )
        if self.centralised:
            b, n, f = x.shape
            x = x.reshape(b, 1, n * f).expand(b, n, n * f)  # the same joint vector for every UAV
        return self.mlp(x)
