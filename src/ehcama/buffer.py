"""Replay storage for graph experiences and recurrent hidden states (the paper's Section 4).

Each timeslot stands for ``(s, A^O, A^C, a, r, s', A'^O, A'^C, h, h')`` of all UAVs of one
environment. The storage is episode-structured so that nothing is stored twice:

* ``num_slots = ceil(capacity / T)`` episode slots, each with ``T + 1`` observation and hidden rows
  and ``T`` action and reward rows. Row ``t + 1`` is the successor of row ``t``, so
  ``s'[t] = s[t + 1]`` and ``h'[t] = h[t + 1]`` exactly; row ``T`` (or ``L`` for an episode cut at
  ``L < T``) holds the terminal observation and hidden state that the env reports on ``done``.
* PoI positions are static within an episode (the paper's Section 5.1), so ``poi`` is stored once per slot,
  from the episode's first observation; later observations' ``poi`` are not read.
* Adjacencies are stored as packed bits (8 edges per byte), hidden states in ``hidden_dtype``
  (float16 by default: GRU hidden states lie in (-1, 1), where float16's rounding error is at most
  2^-12 < 2.5e-4; float32 gives an exact round trip).
* Graph adjacencies are stored only with ``graphs=True`` and flat observations only with
  ``flat_dim``; the UAV states ``uav`` and PoI positions ``poi`` are always stored (16 bytes per
  UAV, 8 per PoI per episode) so that every sampled :class:`ReconObs` has its batch and sizes.

New episodes take slots from a ring cursor, skipping the slots that other environments are still
writing, so an unfinished episode is never overwritten; overwriting a slot invalidates its rows.
The rows of unfinished episodes are sampleable as soon as their successor row exists.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ehcama.envs.obs import ReconObs

_HIDDEN_DTYPES = (torch.float16, torch.bfloat16, torch.float32)
_BIT_SHIFTS = torch.arange(8, dtype=torch.uint8)


def pack_bits(x: Tensor) -> Tensor:
    """Pack booleans along the last dimension, 8 per byte (bit ``j`` of byte ``k`` is ``x[8k + j]``).

    torch has no ``packbits``; this is the vectorized shift-and-sum over groups of 8.

    Args:
        x: ``(..., L)`` bool.

    Returns:
        ``(..., ceil(L / 8))`` uint8; the last byte is zero-padded.
    """
    if x.dtype != torch.bool:
        raise ValueError(f"pack_bits expects a bool tensor, got {x.dtype}")
    pad = (-x.shape[-1]) % 8
    if pad:
        x = torch.cat([x, x.new_zeros(*x.shape[:-1], pad)], dim=-1)
    groups = x.reshape(*x.shape[:-1], -1, 8).to(torch.uint8)
    return (groups << _BIT_SHIFTS.to(x.device)).sum(-1, dtype=torch.uint8)


def unpack_bits(packed: Tensor, length: int) -> Tensor:
    """Inverse of :func:`pack_bits`: ``(..., ceil(length / 8))`` uint8 to ``(..., length)`` bool."""
    if packed.dtype != torch.uint8:
        raise ValueError(f"unpack_bits expects a uint8 tensor, got {packed.dtype}")
    if packed.shape[-1] != math.ceil(length / 8):
        raise ValueError(
            f"unpack_bits: length {length} needs {math.ceil(length / 8)} bytes, got {packed.shape[-1]}"
        )
    bits = (packed.unsqueeze(-1) >> _BIT_SHIFTS.to(packed.device)) & 1
    return bits.reshape(*packed.shape[:-1], -1)[..., :length].bool()


@dataclass
class ReplayBatch:
    """A minibatch of timeslots, on the buffer's device.

    Attributes:
        obs: observations ``s`` (graphs unpacked to bool; ``obs_uav``, ``obs_poi``, ``comm`` are
            None without ``graphs``, ``flat`` is None without ``flat_dim``).
        action: ``(b, N, act_dim)`` float32.
        reward: ``(b, N)`` float32.
        next_obs: successor observations ``s'`` (the terminal observation at an episode's end).
        hidden: ``{name: (b, N, H) float32}`` hidden states ``h`` before the step.
        next_hidden: ``{name: (b, N, H) float32}`` hidden states ``h'`` after the step.
        slot: ``(b,)`` long, episode slot of each timeslot (for debugging and priorities).
        step: ``(b,)`` long, timeslot index within its episode.
    """

    obs: ReconObs
    action: Tensor
    reward: Tensor
    next_obs: ReconObs
    hidden: dict[str, Tensor] = field(default_factory=dict)
    next_hidden: dict[str, Tensor] = field(default_factory=dict)
    slot: Tensor | None = None
    step: Tensor | None = None

    def __len__(self) -> int:
        return self.action.shape[0]


# Rows are addressed by flat index ``slot * rows_per_slot + row``: index_select / index_copy_ on
# the (slot, row)-flattened view are several times faster on CPU than 2-D advanced indexing.
def _take(storage: Tensor, index: Tensor) -> Tensor:
    return storage.flatten(0, 1).index_select(0, index)


def _put(storage: Tensor, index: Tensor, values: Tensor) -> None:
    storage.view(-1, *storage.shape[2:]).index_copy_(0, index, values)


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"GraphReplayBuffer.{name} must be an integer >= {minimum}, got {value!r}")
    return value


def _check_shape(name: str, t: Any, shape: tuple[int, ...]) -> None:
    if not isinstance(t, Tensor) or tuple(t.shape) != shape:
        got = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
        raise ValueError(f"GraphReplayBuffer: {name} must have shape {shape}, got {got}")


class GraphReplayBuffer:
    """Episode-structured replay of graph observations, actions, rewards and hidden states.

    Args:
        capacity: timeslots kept (paper: 50K), rounded up to whole episodes:
            ``num_slots = ceil(capacity / horizon)``; must be at least ``num_envs * horizon``.
        num_envs: B, environments stepped together.
        num_uavs: N.
        num_pois: n.
        horizon: T, the episode length (episodes may be cut earlier by ``done``).
        hidden_sizes: ``{name: H}`` recurrent states stored per UAV, e.g.
            ``{"actor": 256, "critic1": 256, "critic2": 256}``; ``H = 0`` stores nothing and returns
            ``(b, N, 0)`` tensors.
        act_dim: action dimension per UAV.
        graphs: store the adjacencies ``obs_uav``, ``obs_poi``, ``comm``.
        flat_dim: F, store the flat observation ``(N, F)`` (None: not stored).
        hidden_dtype: float16 (default), bfloat16 or float32 storage of the hidden states.
        device: where storage and sampled batches live.
    """

    def __init__(
        self,
        capacity: int,
        num_envs: int,
        num_uavs: int,
        num_pois: int,
        horizon: int,
        hidden_sizes: Mapping[str, int],
        act_dim: int = 2,
        graphs: bool = True,
        flat_dim: int | None = None,
        hidden_dtype: torch.dtype = torch.float16,
        device: torch.device | str = "cpu",
    ) -> None:
        self.num_envs = _check_int("num_envs", num_envs, 1)
        self.num_uavs = _check_int("num_uavs", num_uavs, 1)
        self.num_pois = _check_int("num_pois", num_pois, 1)
        self.horizon = _check_int("horizon", horizon, 1)
        self.act_dim = _check_int("act_dim", act_dim, 1)
        if (
            isinstance(capacity, bool)
            or not isinstance(capacity, int)
            or capacity < num_envs * horizon
        ):
            raise ValueError(
                f"GraphReplayBuffer.capacity must be an integer >= num_envs * horizon "
                f"(= {num_envs * horizon}: one episode slot per env), got {capacity!r}"
            )
        if not isinstance(graphs, bool):
            raise ValueError(f"GraphReplayBuffer.graphs must be True or False, got {graphs!r}")
        if flat_dim is not None:
            _check_int("flat_dim", flat_dim, 1)
        if hidden_dtype not in _HIDDEN_DTYPES:
            raise ValueError(
                f"GraphReplayBuffer.hidden_dtype must be one of torch.float16, torch.bfloat16, "
                f"torch.float32, got {hidden_dtype!r}"
            )
        if not isinstance(hidden_sizes, Mapping) or not all(
            isinstance(k, str) for k in hidden_sizes
        ):
            raise ValueError(
                f"GraphReplayBuffer.hidden_sizes must be a mapping of str to int >= 0, got {hidden_sizes!r}"
            )
        for key, size in hidden_sizes.items():
            _check_int(f"hidden_sizes[{key!r}]", size, 0)
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(
                f"GraphReplayBuffer.device must be a torch device, got {device!r}"
            ) from err

        self.graphs = graphs
        self.flat_dim = flat_dim
        self.hidden_sizes = dict(hidden_sizes)
        self.hidden_dtype = hidden_dtype
        self.num_slots = math.ceil(capacity / horizon)
        self.capacity = self.num_slots * horizon
        """Timeslots actually kept: ``capacity`` rounded up to whole episodes."""

        S, R, N, n = self.num_slots, horizon + 1, num_uavs, num_pois

        def zeros(*shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
            return torch.zeros(*shape, dtype=dtype, device=self.device)

        self._store: dict[str, Tensor] = {
            "uav": zeros(S, R, N, 4),
            "poi": zeros(S, n, 2),
            "action": zeros(S, horizon, N, act_dim),
            "reward": zeros(S, horizon, N),
        }
        if graphs:
            self._store["obs_uav"] = zeros(S, R, math.ceil(N * N / 8), dtype=torch.uint8)
            self._store["obs_poi"] = zeros(S, R, math.ceil(N * n / 8), dtype=torch.uint8)
            self._store["comm"] = zeros(S, R, math.ceil(N * N / 8), dtype=torch.uint8)
        if flat_dim is not None:
            self._store["flat"] = zeros(S, R, N, flat_dim)
        self._hidden: dict[str, Tensor] = {
            k: zeros(S, R, N, h, dtype=hidden_dtype) for k, h in self.hidden_sizes.items() if h > 0
        }
        # rows[s]: observation rows written in slot s (0 = empty); rows[s] - 1 timeslots sampleable.
        self._rows = torch.zeros(S, dtype=torch.long, device=self.device)
        self._slot = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._step = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self._cursor = 0
        self._started = False

    # ------------------------------------------------------------------ writing

    def start(self, obs: ReconObs, hidden: Mapping[str, Tensor]) -> None:
        """Begin new episodes in all environments from their first observation (after ``reset``).

        Unfinished episodes from before stay stored, truncated at their last written row.

        Args:
            obs: first observations, batch ``num_envs``.
            hidden: ``{name: (B, N, H)}`` initial hidden states (zeros in the paper's Section 4).
        """
        B = self.num_envs
        self._check_obs("obs", obs, B)
        hidden = self._check_hidden("hidden", hidden, B)
        self._started = False  # every env's slot is free for reallocation
        all_envs = torch.arange(B, device=self.device)
        self._begin_episodes(all_envs, obs, hidden)
        self._started = True

    def add(
        self,
        action: Tensor,
        reward: Tensor,
        next_obs: ReconObs,
        next_hidden: Mapping[str, Tensor],
        done: Tensor,
        final_obs: ReconObs | None = None,
        final_hidden: Mapping[str, Tensor] | None = None,
    ) -> None:
        """Store one timeslot of all ``B`` environments.

        Args:
            action: ``(B, N, act_dim)`` actions taken.
            reward: ``(B, N)`` rewards received.
            next_obs: observation returned by the env; for done envs it is already the first
                observation of the new episode (auto-reset).
            next_hidden: ``{name: (B, N, H)}`` hidden states after the step; for done envs the
                (zero) initial state of the new episode.
            done: ``(B,)`` bool, episode ended with this step (at the horizon, or earlier on a
                manual reset). An episode must end by ``done`` at its ``T``-th step.
            final_obs: terminal observations of the done envs: either a batch of all ``B`` envs
                (rows of envs that are not done are ignored) or of the done envs only, in env order.
                Required when any env is done.
            final_hidden: post-step hidden states of the done envs, batched like ``final_obs``.
        """
        if not self._started:
            raise RuntimeError("GraphReplayBuffer.add called before start()")
        B, N = self.num_envs, self.num_uavs
        _check_shape("action", action, (B, N, self.act_dim))
        _check_shape("reward", reward, (B, N))
        _check_shape("done", done, (B,))
        self._check_obs("next_obs", next_obs, B)
        next_hidden = self._check_hidden("next_hidden", next_hidden, B)
        done = done.to(self.device, torch.bool)
        slot, step = self._slot, self._step
        nxt = step + 1
        if bool(((nxt >= self.horizon) & ~done).any()):
            raise ValueError(
                f"GraphReplayBuffer.add: an episode reached the horizon T={self.horizon} without done=True"
            )

        done_envs = done.nonzero().squeeze(1)
        k = done_envs.numel()
        if k:  # validate before writing anything, so a rejected call leaves the buffer unchanged
            if final_obs is None or final_hidden is None:
                raise ValueError(
                    "GraphReplayBuffer.add: final_obs and final_hidden are required when an env is done"
                )
            if final_obs.batch_size == B and k != B:
                final_obs = final_obs[done_envs]
                final_hidden = {key: h[done_envs] for key, h in final_hidden.items()}
            self._check_obs("final_obs", final_obs, k)
            final_hidden = self._check_hidden("final_hidden", final_hidden, k)

        store = self._store
        step_index = slot * self.horizon + step
        _put(store["action"], step_index, action.to(self.device, torch.float32))
        _put(store["reward"], step_index, reward.to(self.device, torch.float32))
        self._write_row(slot, nxt, next_obs, next_hidden)
        self._rows[slot] = nxt + 1
        self._step = nxt
        if k:
            # The terminal row replaces the new episode's first observation written above.
            self._write_row(slot[done_envs], nxt[done_envs], final_obs, final_hidden)  # type: ignore[arg-type]
            self._begin_episodes(
                done_envs,
                next_obs[done_envs],
                {key: h[done_envs] for key, h in next_hidden.items()},
            )

    def _begin_episodes(self, envs: Tensor, obs: ReconObs, hidden: Mapping[str, Tensor]) -> None:
        """Give each env of ``envs`` (ascending) a fresh slot and write its first row."""
        new = self._allocate(envs)
        self._store["poi"][new] = obs.poi.to(self.device, torch.float32)
        zero = torch.zeros_like(new)
        self._write_row(new, zero, obs, hidden)
        self._rows[new] = 1  # invalidates the rows of the episode that held the slot
        self._slot[envs] = new
        self._step[envs] = 0

    def _allocate(self, envs: Tensor) -> Tensor:
        """Next ``len(envs)`` slots in ring order that no other env is still writing."""
        S = self.num_slots
        order = (self._cursor + torch.arange(S, device=self.device)) % S
        busy = torch.zeros(S, dtype=torch.bool, device=self.device)
        if self._started:
            keeps = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
            keeps[envs] = False
            busy[self._slot[keeps]] = True
        free = order[~busy[order]]
        new = free[: envs.numel()]
        self._cursor = (int(new[-1]) + 1) % S
        return new

    def _write_row(
        self, slot: Tensor, row: Tensor, obs: ReconObs, hidden: Mapping[str, Tensor]
    ) -> None:
        store, b = self._store, slot.shape[0]
        index = slot * (self.horizon + 1) + row
        _put(store["uav"], index, obs.uav.to(self.device, torch.float32))
        if self.graphs:
            for name in ("obs_uav", "obs_poi", "comm"):
                graph = getattr(obs, name).to(self.device, torch.bool)
                _put(store[name], index, pack_bits(graph.reshape(b, -1)))
        if self.flat_dim is not None:
            _put(store["flat"], index, obs.flat.to(self.device, torch.float32))  # type: ignore[union-attr]
        for key, buf in self._hidden.items():
            _put(buf, index, hidden[key].to(self.device, self.hidden_dtype))

    # ------------------------------------------------------------------ reading

    def __len__(self) -> int:
        """Number of sampleable timeslots (stored rows that have a successor row)."""
        return int((self._rows - 1).clamp(min=0).sum())

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> ReplayBatch:
        """A minibatch of ``batch_size`` timeslots drawn uniformly with replacement.

        Reproducible: the same buffer contents and generator state give the same batch.
        """
        _check_int("sample batch_size", batch_size, 1)
        total = len(self)
        if total == 0:
            raise RuntimeError("GraphReplayBuffer.sample: no timeslot stored yet")
        gen_device = generator.device if generator is not None else self.device
        index = torch.randint(total, (batch_size,), generator=generator, device=gen_device)
        # drawn in range: no bounds check (its reads from the device would wait on CUDA)
        return self._gather(index.to(self.device))

    def get(self, index: Tensor) -> ReplayBatch:
        """The timeslots at flat indices ``index`` in ``[0, len(self))`` (ordered by slot, then step)."""
        index = torch.as_tensor(index, dtype=torch.long, device=self.device).reshape(-1)
        end = len(self)
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= end):
            raise IndexError(f"GraphReplayBuffer.get: indices must lie in [0, {end})")
        return self._gather(index)

    def _gather(self, index: Tensor) -> ReplayBatch:
        """:meth:`get` of indices known to be in range."""
        counts = (self._rows - 1).clamp(min=0)
        ends = counts.cumsum(0)
        slot = torch.searchsorted(ends, index, right=True)
        step = index - (ends[slot] - counts[slot])
        row = slot * (self.horizon + 1) + step
        step_index = slot * self.horizon + step
        return ReplayBatch(
            obs=self._read_obs(slot, row),
            action=_take(self._store["action"], step_index),
            reward=_take(self._store["reward"], step_index),
            next_obs=self._read_obs(slot, row + 1),
            hidden=self._read_hidden(row),
            next_hidden=self._read_hidden(row + 1),
            slot=slot,
            step=step,
        )

    def _read_obs(self, slot: Tensor, row: Tensor) -> ReconObs:
        """Observations at flat row indices ``row`` (``slot * (T + 1) + t``) of slots ``slot``."""
        store, b, N, n = self._store, slot.shape[0], self.num_uavs, self.num_pois
        graphs: dict[str, Tensor | None] = {"obs_uav": None, "obs_poi": None, "comm": None}
        if self.graphs:
            for name, cols in (("obs_uav", N), ("obs_poi", n), ("comm", N)):
                graphs[name] = unpack_bits(_take(store[name], row), N * cols).view(b, N, cols)
        return ReconObs(
            uav=_take(store["uav"], row),
            poi=store["poi"].index_select(0, slot),
            flat=_take(store["flat"], row) if self.flat_dim is not None else None,
            **graphs,  # type: ignore[arg-type]
        )

    def _read_hidden(self, row: Tensor) -> dict[str, Tensor]:
        out = {}
        for key, size in self.hidden_sizes.items():
            if size > 0:
                out[key] = _take(self._hidden[key], row).float()
            else:
                out[key] = torch.zeros(row.shape[0], self.num_uavs, 0, device=self.device)
        return out

    # ------------------------------------------------------------------ checks

    def _check_obs(self, name: str, obs: Any, b: int) -> None:
        if not isinstance(obs, ReconObs):
            raise ValueError(
                f"GraphReplayBuffer: {name} must be a ReconObs, got {type(obs).__name__}"
            )
        N, n = self.num_uavs, self.num_pois
        _check_shape(f"{name}.uav", obs.uav, (b, N, 4))
        _check_shape(f"{name}.poi", obs.poi, (b, n, 2))
        if self.graphs:
            _check_shape(f"{name}.obs_uav", obs.obs_uav, (b, N, N))
            _check_shape(f"{name}.obs_poi", obs.obs_poi, (b, N, n))
            _check_shape(f"{name}.comm", obs.comm, (b, N, N))
        if self.flat_dim is not None:
            _check_shape(f"{name}.flat", obs.flat, (b, N, self.flat_dim))

    def _check_hidden(self, name: str, hidden: Any, b: int) -> Mapping[str, Tensor]:
        if not isinstance(hidden, Mapping):
            raise ValueError(f"GraphReplayBuffer: {name} must be a mapping name -> tensor")
        for key, size in self.hidden_sizes.items():
            if size > 0:
                if key not in hidden:
                    raise ValueError(f"GraphReplayBuffer: {name} lacks hidden state {key!r}")
                _check_shape(f"{name}[{key!r}]", hidden[key], (b, self.num_uavs, size))
        return hidden

    # ------------------------------------------------------------------ memory

    def nbytes(self) -> int:
        """Total bytes of storage, bookkeeping included."""
        tensors = [
            *self._store.values(),
            *self._hidden.values(),
            self._rows,
            self._slot,
            self._step,
        ]
        return sum(t.numel() * t.element_size() for t in tensors)

    def bytes_per_timeslot(self) -> float:
        """Storage bytes per timeslot of capacity (``nbytes() / capacity``)."""
        return self.nbytes() / self.capacity

    @staticmethod
    def naive_bytes_per_timeslot(
        num_uavs: int,
        num_pois: int,
        hidden_sizes: Mapping[str, int],
        act_dim: int = 2,
        graphs: bool = True,
        flat_dim: int | None = None,
    ) -> int:
        """Bytes of one timeslot stored naively: every field of
        ``(s, A^O, A^C, a, r, s', A'^O, A'^C, h, h')`` as float32, PoI states in every timeslot."""
        N, n = num_uavs, num_pois
        state = N * 4 + n * 2 + (N * flat_dim if flat_dim is not None else 0)
        adjacency = (N * N + N * n + N * N) if graphs else 0  # A^O over both groups, A^C
        hidden = N * sum(hidden_sizes.values())
        return 4 * (2 * state + 2 * adjacency + N * act_dim + N + 2 * hidden)

    # ------------------------------------------------------------------ checkpoints

    def _config(self) -> dict[str, Any]:
        return {  # capacity last: it follows from the horizon
            "num_envs": self.num_envs,
            "num_uavs": self.num_uavs,
            "num_pois": self.num_pois,
            "horizon": self.horizon,
            "act_dim": self.act_dim,
            "graphs": int(self.graphs),
            "flat_dim": self.flat_dim or 0,
            "hidden_sizes": dict(self.hidden_sizes),
            "capacity": self.capacity,
        }

    def state_dict(self) -> dict[str, Any]:
        """Contents as plain tensors and ints (loadable with ``torch.load(weights_only=True)``)."""
        return {
            "config": self._config(),
            "store": dict(self._store),
            "hidden": dict(self._hidden),
            "rows": self._rows,
            "slot": self._slot,
            "step": self._step,
            "cursor": self._cursor,
            "started": int(self._started),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` output into a buffer of the same configuration.

        Raises:
            ValueError: naming the first field whose value, shape or dtype differs.
        """
        config = state.get("config", {})
        for key, value in self._config().items():
            if config.get(key) != value:
                raise ValueError(
                    f"GraphReplayBuffer.load_state_dict: {key} mismatch: checkpoint {config.get(key)!r}, buffer {value!r}"
                )
        pairs = [(f"store.{k}", t, state["store"].get(k)) for k, t in self._store.items()]
        pairs += [(f"hidden.{k}", t, state["hidden"].get(k)) for k, t in self._hidden.items()]
        pairs += [(k, getattr(self, f"_{k}"), state.get(k)) for k in ("rows", "slot", "step")]
        for name, mine, theirs in pairs:
            if (
                not isinstance(theirs, Tensor)
                or theirs.shape != mine.shape
                or theirs.dtype != mine.dtype
            ):
                got = (
                    f"{tuple(theirs.shape)} {theirs.dtype}"
                    if isinstance(theirs, Tensor)
                    else repr(theirs)
                )
                raise ValueError(
                    f"GraphReplayBuffer.load_state_dict: {name} mismatch: checkpoint {got}, "
                    f"buffer {tuple(mine.shape)} {mine.dtype}"
                )
        for _, mine, theirs in pairs:
            mine.copy_(theirs)
        self._cursor = int(state["cursor"])
        self._started = bool(state["started"])
