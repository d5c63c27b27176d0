"""The batched cooperative-reconnaissance environment (the paper's Section 5.1).

Everything is batch first: ``B`` environments of ``N`` UAVs and ``n`` PoIs, all tensors on the
device fixed at construction. No Python loop runs over environments, UAVs or PoIs; the only loop
is the pointer-jumping of the connected-components labelling, over iterations (logarithmic in
the component diameter).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, Literal, NamedTuple

import torch
from torch import Tensor

from ehcama.envs import seeding, spaces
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
    if resolved.type not in ("cpu", "cuda"):  # (meta, mps, xpu ...: what the environment and networks are not built for)
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:K', got {device!r}")
    if resolved.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"device {device!r} was asked for but CUDA is not available")
        if resolved.index is not None and resolved.index >= count:
            raise ValueError(f"device {device!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return resolved


def pairwise_sq_dist(a: Tensor, b: Tensor) -> Tensor:
    """Exact squared distances ``(B, P, Q)`` between ``a (B, P, 2)`` and ``b (B, Q, 2)``.

    Computed from coordinate differences rather than ``torch.cdist``'s matmul expansion, so that
    range tests at the boundary (``distance <= range``) are exact for representable positions;
    per axis rather than over a trailing size-2 dimension, which is several times faster.
    """
    bx, by = b.unbind(-1)
    return sq_dist_to(a, bx, by)


def sq_dist_to(a: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    """:func:`pairwise_sq_dist` to points given as coordinate planes ``bx, by (B, Q)``.

    Contiguous planes let ``torch.compile`` vectorize the inner loop over the points (interleaved
    ``(x, y)`` pairs are loaded one scalar at a time)."""
    ax, ay = a.unbind(-1)
    dx = ax.unsqueeze(2) - bx.unsqueeze(1)
    dy = ay.unsqueeze(2) - by.unsqueeze(1)
    return torch.addcmul(dx * dx, dy, dy)


def _mask(condition: Tensor) -> Tensor:
    """A bool ``condition`` to return from the step: itself, or, inside a graph compiled for the
    CPU, the same 0/1 values as uint8, which the step views as bool once the graph has returned.

    On an AVX-512 CPU with torch 2.13, inductor's vectorized store of a bool tensor is 30-40x
    slower than its float -> uint8 store of the same values (``benchmarks/inductor_costs.py``),
    and a ``view`` to bool inside the graph brings the slow store back."""
    if torch.compiler.is_compiling() and condition.device.type == "cpu":
        return torch.where(condition, 1.0, 0.0).to(torch.uint8)
    return condition


def _within(d2: Tensor, limit: float) -> Tensor:
    """The graph mask ``d2 <= limit``, through :func:`_mask`."""
    return _mask(d2 <= limit)


def _as_bool(mask: Tensor) -> Tensor:
    """A mask from :func:`_within` as bool (a free view of the uint8 bytes)."""
    return mask.view(torch.bool) if mask.dtype == torch.uint8 else mask


def _sv_round(labels: Tensor, non_edge: Tensor) -> tuple[Tensor, Tensor]:
    """One round of min-label hooking with shortcuts, after FastSV (Zhang, Azad and Hu, 2020):
    every node and its parent adopt the smallest label among the node's neighbours, then two
    pointer jumps.

    ``labels (B, N)`` are float node indices with ``labels[i] <= i``, each the index of a node of
    i's component; ``non_edge (B, N, N)`` is 0 on edges and N elsewhere, so that a masked minimum
    is an addition. Every round keeps both invariants and lowers the label of any node with a
    lower-labelled neighbour, so rounds until nothing changes give each component its smallest
    index. Their number grows with the log of the component diameter: labels settle after 4
    rounds on random 100-UAV swarms and after 7 on a 1000-node path numbered at random
    (``benchmarks/labelling_rounds.py``).
    Returns the new labels and whether the given ones had already settled (every node's label
    equal to its neighbours': then nothing changed).
    """
    # smallest label among the neighbours and oneself (oneself too, so that a graph given
    # without self-loops still settles)
    low = torch.minimum((labels.unsqueeze(1) + non_edge).amin(-1), labels)
    settled = torch.eq(low, labels).all()
    new = labels.scatter_reduce(1, labels.long(), low, "amin")  # the parent adopts it
    new = torch.minimum(new, low)
    new = torch.gather(new, 1, new.long())
    return torch.gather(new, 1, new.long()), settled


def _sv_rounds(n: int) -> int:
    """Rounds of :func:`_sv_round` that a compiled step runs (enough for almost every graph of
    the environment; a compiled step whose labels had not settled falls back to the eager
    step, which runs rounds until they do)."""
    return math.ceil(math.log2(n + 1) / 2) + 2


def _labels_from(non_edge: Tensor, rounds: int) -> tuple[Tensor, Tensor]:
    """Float labels after ``rounds`` rounds from the identity, and whether they are final
    (settled before the last round)."""
    batch, n = non_edge.shape[:2]
    labels, settled = _sv_round(torch.arange(n, dtype=non_edge.dtype, device=non_edge.device).expand(batch, n), non_edge)
    for _ in range(rounds - 1):
        labels, settled = _sv_round(labels, non_edge)
    return labels, settled


def _components(non_edge: Tensor) -> Tensor:
    """Final float labels: rounds until they settle (one host sync per round)."""
    labels, settled = _labels_from(non_edge, 1)
    while not bool(settled):
        labels, settled = _sv_round(labels, non_edge)
    return labels


def connected_components(adj: Tensor) -> Tensor:
    """Component labels ``(B, N)`` of symmetric boolean graphs ``adj (B, N, N)`` with self-loops.

    Each node ends labelled with the smallest node index of its component: FastSV rounds (see
    :func:`_sv_round`), batched, repeated until the labels settle (a few rounds: about the log of
    the component diameter). Labels are floats inside, so that masking is an addition (exact
    for N < 2^24) instead of a slower ``torch.where`` over an expanded tensor.
    """
    return _components((~adj).float() * adj.shape[-1]).long()


def _reachable(link: Tensor) -> Tensor:
    """Transitive closure ``(B, N, N)`` as float 0/1 of float 0/1 graphs with self-loops, by
    repeated squaring: a fixed, small number of batched matmuls, exact and cheapest for small
    teams (O(N^3 log N) against the labelling's O(N^2) per round)."""
    reach = link
    for _ in range(max(1, math.ceil(math.log2(link.shape[-1])))):
        reach = torch.bmm(reach, reach).clamp_(max=1.0)
    return reach


_CLOSURE_MAX_N = 48  # sharing groups by the closure up to this team size, by the labelling above


class StepResult(NamedTuple):
    """What :meth:`ReconEnv.step` returns: unpacks as ``obs, reward, done, info``.

    Attributes:
        obs: the observation after the step (for envs whose episode just ended, the first one
            of their next episode: see ``info["final_obs"]``).
        reward: ``(B, N)`` float.
        done: ``(B,)`` bool, ``terminated | truncated``: the episode ended with this step.
        info: see :class:`ReconEnv`.
    """

    obs: ReconObs
    reward: Tensor
    done: Tensor
    info: dict[str, Any]

    @property
    def terminated(self) -> Tensor:
        """``(B,)`` bool, always False: no state of the task ends an episode early."""
        return self.info["terminated"]

    @property
    def truncated(self) -> Tensor:
        """``(B,)`` bool, True at the horizon: the time limit cuts the episode, so a learner
        bootstraps through it (from ``info["final_obs"]``)."""
        return self.info["truncated"]


class ReconEnv:
    """Batched UAV cooperative reconnaissance (the paper's Section 5.1).

    Args:
        config: the scenario; ``ReconConfig()`` (the paper's) when None.
        num_envs: B, environments stepped together.
        device: "cpu", "cuda", "cuda:K" or "auto".
        seed: the episodes' seed (a non-negative integer below 2**63; None: a random one). The
            initial state of episode k (UAV starts, PoIs) is a function of ``(seed, k)`` alone
            (:mod:`ehcama.envs.seeding`): at any ``num_envs``, episode k of a seed is the same
            episode. ``reset()`` numbers the episodes it starts 0, 1, ... in env order (or from
            ``episode=``); every later start, reset or auto-reset, takes the next numbers, so
            ``ReconEnv(num_envs=64, seed=s)`` runs episodes 0-63, then 64-127 at the horizon.
        obs_mode: "graph" (graph form only), "flat" (adds the flat vector) or "both"; the graph
            fields are always present since the flat vector is derived from the same distances.
            With "graph", ``obs.flat`` is computed on demand (on first access).
        compile: run the step's arithmetic through ``torch.compile`` (same results up to float
            rounding; a one-off compile of seconds, then a faster step). ``eager_redos`` counts
            the compiled steps redone eagerly because their component labels had not settled in
            the compiled step's fixed rounds.

    Observations are :class:`ReconObs`. ``step`` returns a :class:`StepResult`, which unpacks as
    ``(obs, reward, done, info)`` and also has ``.terminated`` (always False) and ``.truncated``
    (True at the horizon); ``done = terminated | truncated``. ``info`` holds, every step,
    ``energy (B,N)``, ``penalty (B,N)``, ``cover (B,N,n)``, ``terminated (B,)``,
    ``truncated (B,)`` and ``episode_index (B,)`` (the episode each env played this step). In a
    step where at least one episode ended (at the horizon, every env in lockstep unless reset by
    mask), ``info`` also holds, for the whole batch so that shapes stay fixed (no host sync, no
    ragged tensors):

    - ``done_mask (B,)``: which envs just ended (the same tensor as ``done``);
    - ``episode``: ``coverage``, ``fairness``, ``energy``, ``cfe`` and ``return``, each
      ``(B,)``; only the rows where ``done_mask`` is True are finished
      episodes (the others are the running sums of unfinished ones: select with the mask);
    - ``final_obs``: the observation at the last timeslot of the finished episodes (the other
      rows equal the returned ``obs``).

    Envs that ended have already reset themselves: the returned ``obs`` is the first observation
    of their next episode. The horizon truncates: for bootstrapping, use ``final_obs``.

    Spaces (Gymnasium, :mod:`ehcama.envs.spaces`): ``single_action_space`` ``Box(-1, 1, (2,))``
    and ``single_observation_space`` per UAV (the PettingZoo view's: the flat ``Box`` with
    ``obs_mode="flat"``, the graph ``Dict`` with "graph", the graph ``Dict`` plus ``flat`` with
    "both"); ``action_space`` ``(B, N, 2)`` and ``observation_space`` a ``Dict`` of the
    :class:`ReconObs` fields with their batch shapes.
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
        self._transition = torch.compile(self._transition_eager, dynamic=False, options=self._compile_options()) if compile else self._transition_eager
        self.obs_mode: ObsMode = obs_mode
        c = self.config
        B, N, n = num_envs, c.num_uavs, c.num_pois
        self.seed = 0
        self.next_episode = torch.zeros((), dtype=torch.long, device=self.device)  # index of the next episode to start
        self.episode_index = torch.zeros(B, dtype=torch.long, device=self.device)  # the episode each env runs
        self._seed(seed)
        self.single_action_space = spaces.action_space()
        self.action_space = spaces.action_space((B, N))
        self.single_observation_space = spaces.agent_observation_space(c, obs_mode)
        self.observation_space = spaces.batch_observation_space(c, B, obs_mode)
        f = dict(device=self.device, dtype=torch.float32)
        self.uav_pos = torch.zeros(B, N, 2, **f)
        self.uav_vel = torch.zeros(B, N, 2, **f)
        self.poi_pos = torch.zeros(B, n, 2, **f)
        self.t = torch.zeros(B, dtype=torch.long, device=self.device)
        self.poi_cover_time = torch.zeros(B, n, **f)  # c_j so far
        self.coverage_sum = torch.zeros(B, **f)  # sum_t n_C(t) / n
        self.energy_sum = torch.zeros(B, **f)  # sum_t mean_i E_i(t)
        self.return_sum = torch.zeros(B, **f)  # sum_t mean_i r_i(t)
        scale = [1 / self.config.area] * 2 + [1 / self.config.v_max] * 2
        self._state_scale = torch.tensor(scale, device=self.device)
        self._poi_cache: tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor]] | None = None
        self._t_max = 0  # max(t) over the envs, kept on the host
        self.eager_redos = 0  # compiled steps redone eagerly (labels not settled in the fixed rounds)
        self._not_eye = ~torch.eye(N, dtype=torch.bool, device=self.device)
        self._not_eye_f = self._not_eye.float()
        self._obs: ReconObs | None = None

    def _compile_options(self) -> dict[str, Any]:
        """Inductor options of the compiled step. On the CPU: a C++ wrapper around the kernels
        (a Python one costs more per call than a small step's arithmetic), and one thread when
        the step is smaller than ATen's parallel grain (32,768 elements), where starting and
        joining the kernels' OpenMP regions costs more than the work they split."""
        if self.device.type != "cpu":
            return {}
        c = self.config
        small = self.num_envs * c.num_uavs * (c.num_uavs + c.num_pois) < 32768
        return {"cpp_wrapper": True, **({"cpp.threads": 1} if small else {})}

    # ------------------------------------------------------------------ seeding and resets
    def _seed(self, seed: int | None) -> None:
        """Set the episodes' seed and number the next episode 0."""
        if seed is None:
            seed = seeding.fresh_seed()
        elif isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= seeding.MAX_SEED:
            raise ValueError(f"seed must be an integer in [0, 2**63 - 1] or None, got {seed!r}")
        self.seed = seed
        self.next_episode = torch.zeros((), dtype=torch.long, device=self.device)

    def _sample_pois(self, episode: Tensor) -> Tensor:
        """PoI positions ``(M, n, 2)`` of episodes ``episode (M,)`` (independent of N)."""
        c = self.config
        M, n = episode.shape[0], c.num_pois
        if c.poi_layout == "uniform":
            return seeding.uniform(self.seed, episode, seeding.STREAM_POI_POS, n * 2).view(M, n, 2) * c.area
        k = c.poi_clusters
        centres = seeding.uniform(self.seed, episode, seeding.STREAM_POI_CENTRES, k * 2).view(M, k, 2) * c.area
        which = (seeding.uniform(self.seed, episode, seeding.STREAM_POI_CLUSTER, n) * k).long().clamp_(max=k - 1)
        centre = torch.gather(centres, 1, which.unsqueeze(-1).expand(M, n, 2))
        noise = seeding.normal(self.seed, episode, seeding.STREAM_POI_NOISE, n * 2).view(M, n, 2)
        return (centre + noise * c.poi_cluster_std * c.area).clamp(0.0, c.area)

    def _reset_where(self, mask: Tensor, first: int | None = None) -> None:
        """Start episodes in the envs where ``mask (B,)`` is True (no loop): the next episode
        numbers (from ``first`` when given) in env order, each drawn from ``(seed, index)``."""
        c = self.config
        B, N = self.num_envs, c.num_uavs
        count = mask.long()
        start = self.next_episode if first is None else torch.full_like(self.next_episode, first)
        index = torch.where(mask, start + torch.cumsum(count, 0) - 1, self.episode_index)
        self.episode_index = index
        self.next_episode = start + count.sum()
        m2 = mask.view(B, 1, 1)
        # Draws for every env (the others' are discarded): a fixed shape, no indexing by the mask.
        uav_pos = seeding.uniform(self.seed, index, seeding.STREAM_UAV_POS, N * 2).view(B, N, 2) * c.area
        self.uav_pos = torch.where(m2, uav_pos, self.uav_pos)
        self.uav_vel = torch.where(m2, torch.zeros_like(self.uav_vel), self.uav_vel)
        self.poi_pos = torch.where(m2, self._sample_pois(index), self.poi_pos)
        self._clear_stats(mask)

    def _clear_stats(self, mask: Tensor) -> None:
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)
        self._t_max = int(self.t.max())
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
        episode: int | None = None,
    ) -> ReconObs:
        """Start new episodes and return their first observation.

        Args:
            seed: set the episodes' seed first (and number the next episode 0).
            state: an exact situation to start from, in area units: ``uav_pos (B,N,2)``,
                optionally ``uav_vel (B,N,2)`` (zero when absent) and ``poi_pos (B,n,2)``
                (random when absent). Tensors without the batch dimension, ``(N,2)`` or
                ``(n,2)``, are used for every env.
            mask: ``(B,)`` bool, reset only these envs (the others keep their episode).
            episode: the index of the first episode to start (the reset envs run ``episode``,
                ``episode + 1``, ... in env order); default: the next ones of the seed.
        """
        # every argument is checked before anything changes: a rejected reset leaves the env as it was
        if episode is not None and (isinstance(episode, bool) or not isinstance(episode, int) or not 0 <= episode <= seeding.MAX_SEED):
            raise ValueError(f"episode must be an integer in [0, 2**63 - 1] or None, got {episode!r}")
        B = self.num_envs
        if mask is None:
            mask_t = torch.ones(B, dtype=torch.bool, device=self.device)
        else:
            mask_t = torch.as_tensor(mask, device=self.device)
            if mask_t.shape != (B,) or mask_t.dtype != torch.bool:
                raise ValueError(f"reset mask must be a bool tensor of shape ({B},), got {tuple(mask_t.shape)} {mask_t.dtype}")
        given = self._checked_state(state) if state is not None else {}
        if seed is not None:
            self._seed(seed)
        self._reset_where(mask_t, episode)
        for key, tensor in given.items():
            setattr(self, key, torch.where(mask_t.view(-1, 1, 1), tensor.clone(), getattr(self, key)))
        self._obs = self._observe_now()
        return self._obs

    def _checked_state(self, state: dict[str, Any]) -> dict[str, Tensor]:
        """The fields of a ``reset(state=...)`` as ``(B, ., 2)`` tensors, each checked (changes nothing)."""
        c = self.config
        shapes = {"uav_pos": (c.num_uavs, 2), "uav_vel": (c.num_uavs, 2), "poi_pos": (c.num_pois, 2)}
        unknown = sorted(set(state) - set(shapes))
        if unknown:
            raise ValueError(f"unknown state key(s) {', '.join(unknown)}; accepted: uav_pos, uav_vel, poi_pos")
        if "uav_pos" not in state:
            raise ValueError("state must give 'uav_pos' (B,N,2); 'uav_vel' and 'poi_pos' are optional")
        checked: dict[str, Tensor] = {}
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
            checked[key] = tensor
        return checked

    # ------------------------------------------------------------------ the step
    def _as_actions(self, actions: Tensor) -> Tensor:
        """Actions as float32 on the device, shape checked (finiteness is checked in the step)."""
        want = (self.num_envs, self.config.num_uavs, 2)
        actions = torch.as_tensor(actions, device=self.device)
        if tuple(actions.shape) != want:
            raise ValueError(f"actions must have shape {want} (num_envs, num_uavs, 2), got {tuple(actions.shape)}")
        if actions.dtype == torch.float32:
            return actions
        if actions.is_floating_point():
            # clip in the given precision first: a finite float64 beyond float32's range is
            # clipped like any other, not overflowed to inf (non-finite values stay so)
            actions = torch.where(torch.isfinite(actions), actions.clamp(-1.0, 1.0), actions)
        return actions.to(torch.float32)

    def step(self, actions: Tensor) -> StepResult:
        """Advance every environment by one timeslot.

        Args:
            actions: ``(B, N, 2)`` in [-1, 1] (finite values outside are clipped).

        Returns:
            ``(obs, reward (B, N), done (B,), info)`` with ``.terminated`` and ``.truncated``
            (see the class docstring for ``info``).
        """
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        c = self.config
        args = (self.uav_pos, self.uav_vel, self._as_actions(actions), self._pois(), self.t,
                (self.poi_cover_time, self.coverage_sum, self.energy_sum, self.return_sum))  # fmt: skip
        out = self._transition(*args)
        if not bool(out[-1]):  # nothing has been changed yet
            if not bool(torch.isfinite(args[2]).all()):
                raise ValueError("actions must be finite (got NaN or inf)")
            # The compiled step runs a fixed number of component-labelling rounds; on the rare
            # graph whose labels had not settled by then, the eager step (rounds until settled)
            # gives the exact result.
            out = self._transition_eager(*args)
            self.eager_redos += 1
        pos, vel, energy, penalty, (uav, obs_uav, obs_poi, comm, flat), cover, reward, t, done, sums, _ = out
        self.uav_pos, self.uav_vel, self.t = pos, vel, t
        self.poi_cover_time, self.coverage_sum, self.energy_sum, self.return_sum = sums
        obs = self._with_flat(ReconObs(uav, args[3][1], _as_bool(obs_uav), _as_bool(obs_poi), _as_bool(comm), flat), pos, vel)
        info: dict[str, Any] = {"energy": energy, "penalty": _as_bool(penalty), "cover": _as_bool(cover),
                                "terminated": torch.zeros_like(done), "truncated": done,
                                "episode_index": self.episode_index}  # fmt: skip
        self._t_max += 1
        if self._t_max >= c.horizon:  # max(t) is tracked on the host: no device read to test it
            info["episode"] = episode_metrics(
                coverage_sum=self.coverage_sum,
                cover_time=self.poi_cover_time,
                energy_sum=self.energy_sum,
                steps=self.t.float(),
                extra={"return": self.return_sum},
            )
            info["final_obs"] = obs
            info["done_mask"] = done
            self._reset_where(done)
            fresh = self._observe_now()
            obs = fresh.where(done, obs)
        self._obs = obs
        return StepResult(obs, reward, done, info)

    # ------------------------------------------------------------------ graphs and reward
    def _observe_now(self) -> ReconObs:
        """The observation of the current state (resets and restores)."""
        pois = self._pois()
        uav, obs_uav, obs_poi, comm, flat = self._observe(self.uav_pos, self.uav_vel, pois)[0]
        return self._with_flat(ReconObs(uav, pois[1], obs_uav, obs_poi, comm, flat), self.uav_pos, self.uav_vel)

    def _with_flat(self, obs: ReconObs, uav_pos: Tensor, uav_vel: Tensor) -> ReconObs:
        """In graph mode, attach the on-demand computation of ``obs.flat`` at these positions."""
        if self.obs_mode != "graph":
            return obs
        return obs.with_flat_source(partial(self._flat_on_demand, uav_pos, uav_vel, self._pois(), obs.obs_uav, obs.obs_poi))

    def _flat_on_demand(self, uav_pos: Tensor, uav_vel: Tensor, pois: tuple[Tensor, Tensor, Tensor, Tensor],
                        obs_uav: Tensor, obs_poi: Tensor) -> Tensor:  # fmt: skip
        """The flat vector of a graph-mode observation: the step's own function on the same
        distances and masks, so the same numbers as an eager ``obs_mode="flat"`` env."""
        poi_pos, _, poi_x, poi_y = pois
        d_uu = pairwise_sq_dist(uav_pos, uav_pos)
        d_up = sq_dist_to(uav_pos, poi_x, poi_y)
        return self._flat(uav_pos, uav_vel, poi_pos, d_uu, d_up, obs_uav & self._not_eye, obs_poi)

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

    def _observe(self, uav_pos: Tensor, uav_vel: Tensor, pois: tuple[Tensor, Tensor, Tensor, Tensor]) -> tuple[tuple, Tensor, Tensor]:
        """The fields of :class:`ReconObs` but the PoIs' (``uav, obs_uav, obs_poi, comm, flat``) at
        these positions, and the squared distances ``(B, N, N)`` between UAVs and ``(B, N, n)``
        from UAVs to PoIs. The diagonal is exactly 0, so every UAV is its own neighbour in both
        graphs."""
        c = self.config
        poi_pos, _, poi_x, poi_y = pois
        d_uu = pairwise_sq_dist(uav_pos, uav_pos)
        d_up = sq_dist_to(uav_pos, poi_x, poi_y)
        obs_uav, obs_poi = _within(d_uu, c.obs_range**2), _within(d_up, c.obs_range**2)
        comm = _within(d_uu, c.comm_range**2)
        uav = torch.cat([uav_pos, uav_vel], dim=-1).mul_(self._state_scale)
        # .bool() is the mask itself in the eager step and fuses into the loops of a compiled one
        flat = self._flat(uav_pos, uav_vel, poi_pos, d_uu, d_up, obs_uav.bool() & self._not_eye, obs_poi.bool()) if self.obs_mode != "graph" else None
        return (uav, obs_uav, obs_poi, comm, flat), d_uu, d_up

    def _score(self, comm: Tensor, cover_mask: Tensor, energy: Tensor, penalty: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The reward ``(B, N)`` of the paper's Section 5.1, the coverage ``(B, N, n)`` as float 0/1, and
        whether the sharing groups are exact (always, except in a compiled step; see ``step``).

        ``comm`` and ``cover_mask`` are the masks of :func:`_within` (bool, or uint8 in a graph
        compiled for the CPU): reading them, rather than recomputing them from the distances,
        lets the compiled loops load contiguous bytes."""
        c = self.config
        N = c.num_uavs
        # Counting in float32 (exact for these integer counts) avoids the bool -> int64 copies
        # that sums over bool tensors make.
        cover = cover_mask.to(torch.float32)
        link_f = comm.to(torch.float32)
        settled = torch.ones((), dtype=torch.bool, device=comm.device)
        if c.share_scope == "group" and N > _CLOSURE_MAX_N:
            # G_i is i's connected component: label it, then count each PoI's coverage per
            # component with a scatter over the labels, O(N n) rather than the O(N^2 n) of an
            # (N x N) @ (N x n) product.
            non_edge = (1.0 - link_f) * N
            if torch.compiler.is_compiling():
                labels, settled = _labels_from(non_edge, _sv_rounds(N))
            else:
                labels = _components(non_edge)
            idx = labels.long()
            idx_k = idx.unsqueeze(-1).expand_as(cover)
            in_group = torch.zeros_like(cover).scatter_add_(1, idx_k, cover).gather(1, idx_k)
            other_cover = in_group - cover  # other UAVs of G_i covering PoI k
            size = torch.zeros_like(labels).scatter_add_(1, idx, torch.ones_like(labels)).gather(1, idx)
            n_share = size - 1.0
        else:
            # small teams: G_i from the closure (group) or the direct neighbours, and each
            # PoI's count of other covering UAVs of G_i as a batched (N x N) @ (N x n) product
            others = (_reachable(link_f) if c.share_scope == "group" else link_f) * self._not_eye_f
            other_cover = torch.bmm(others, cover)
            n_share = others.sum(-1)
        other_cover = other_cover.clamp_(max=1.0)  # 1 where some other UAV of G_i covers PoI k
        n_shared = other_cover.sum(-1)
        n_indv = cover.sum(-1) - (cover * other_cover).sum(-1)  # covered by i alone
        r_indv = n_indv - (n_indv == 0).float()  # -1 when nothing is covered individually
        # n_shared > 0 implies N_share > 0; n_shared == 0 gives 0 either way
        r_shared = n_shared / n_share.clamp_min(1.0)
        reward = (c.eta1 * r_indv + c.eta2 * r_shared) / energy - penalty.float()
        return reward, cover, settled

    def _transition_eager(self, uav_pos: Tensor, uav_vel: Tensor, a: Tensor, pois: tuple[Tensor, Tensor, Tensor, Tensor],
                          t: Tensor, sums: tuple[Tensor, Tensor, Tensor, Tensor]) -> tuple:  # fmt: skip
        """One timeslot as a pure function of tensors: kinematics, graphs, coverage, reward, the
        clock and the episode sums, and last a flag: the actions were finite and the sharing
        groups are exact. ``compile=True`` runs it through ``torch.compile``, which fuses its
        element-wise work into a few loops (the step is memory-bound: each unfused operator
        writes and reads a ``(B, N, n)`` temporary)."""
        finite = torch.isfinite(a).all()
        a = a.nan_to_num(0.0, 0.0, 0.0).clamp(-1.0, 1.0)  # finite either way; the step raises when not `finite`
        pos, vel, energy, penalty = self._kinematics(uav_pos, uav_vel, a)
        fields, _, d_up = self._observe(pos, vel, pois)
        cover_mask = _within(d_up, self.config.recon_range**2)
        reward, cover, settled = self._score(fields[3], cover_mask, energy, penalty)
        cover_time, coverage_sum, energy_sum, return_sum = sums
        covered = cover.amax(1)  # (B, n) covered by some UAV
        sums = (cover_time + covered, coverage_sum + covered.mean(-1), energy_sum + energy.mean(-1), return_sum + reward.mean(-1))
        t = t + 1
        done = t >= self.config.horizon
        return pos, vel, energy, _mask(penalty), fields, cover_mask, reward, t, done, sums, finite & settled

    def _pois(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """PoI local states and coordinate planes; PoIs are static within an episode, so these
        are cached per tensor (``poi_pos`` is replaced, never written in place, whenever the PoIs
        change)."""
        if self._poi_cache is None or self._poi_cache[0] is not self.poi_pos:
            x, y = self.poi_pos.unbind(-1)
            self._poi_cache = (self.poi_pos, (self.poi_pos, self.poi_pos / self.config.area, x.contiguous(), y.contiguous()))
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

    _STATE_FIELDS = ("uav_pos", "uav_vel", "poi_pos", "t", "poi_cover_time", "coverage_sum", "energy_sum", "return_sum",
                     "episode_index", "next_episode")  # fmt: skip

    def state_dict(self) -> dict[str, Tensor]:
        """Everything needed to continue exactly: physical state, episode sums, the seed and
        the episode numbers."""
        out = {name: getattr(self, name).clone() for name in self._STATE_FIELDS}
        out["seed"] = torch.tensor(self.seed, dtype=torch.long)
        return out

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore :meth:`state_dict` (same config and num_envs) and recompute the observation.
        Every field is checked before any is set, so a bad state changes nothing."""
        values = {}
        for name in self._STATE_FIELDS:
            current = getattr(self, name)
            value = state.get(name)
            if not isinstance(value, Tensor) or value.shape != current.shape:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"ReconEnv state {name!r} must have shape {tuple(current.shape)}, got {got}")
            values[name] = value.to(device=self.device, dtype=current.dtype).clone()
        seed = state.get("seed")
        if not isinstance(seed, Tensor) or seed.shape != () or seed.dtype != torch.long or int(seed) < 0:
            raise ValueError("ReconEnv state 'seed' must be the non-negative int64 scalar tensor of state_dict()")
        self.seed = int(seed)
        for name, value in values.items():
            setattr(self, name, value)
        self._t_max = int(self.t.max())
        self._obs = self._observe_now()

    def state(self) -> dict[str, Tensor]:
        """A copy of the physical state, in the format ``reset(state=...)`` accepts."""
        return {"uav_pos": self.uav_pos.clone(), "uav_vel": self.uav_vel.clone(), "poi_pos": self.poi_pos.clone()}
