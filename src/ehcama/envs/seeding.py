"""Counter-based random numbers: episode k of seed s is the same episode at any batch width.

The initial state of an episode (UAV starts, PoI layout) is a pure function of
``(seed, episode index, stream, draw index)``: every uniform number is a hash of those integers,
computed for a whole batch at once with integer tensor operations. Which environment slot runs
episode k, how many run side by side and in which order they reset change nothing, so
``ReconEnv(num_envs=64, seed=s)`` and ``ReconEnv(num_envs=100, seed=s)`` play the same episodes,
and so do the TorchRL and BenchMARL wrappers over them.

Written by hand because torch has no keyed (counter-based) generator that takes one key per
element: ``torch.Generator`` is one sequential stream per batch, so its draws depend on the batch
width, and one generator per episode would mean a Python loop over the environments. The hash is
Chris Wellons' ``lowbias32`` (an integer finaliser with near-ideal avalanche), chained over the
32-bit words of the key; products are split into 16-bit halves so that no int64 product
overflows (results are exact and identical on every device).
"""

from __future__ import annotations

import math
import secrets

import torch
from torch import Tensor

_M32 = 0xFFFFFFFF
_M16 = 0xFFFF
_GOLDEN = 0x9E3779B9
MAX_SEED = 2**63 - 1
"""Seeds are non-negative integers up to this (they are stored in an int64 tensor)."""

STREAM_UAV_POS = 0
STREAM_POI_POS = 1
STREAM_POI_CENTRES = 2
STREAM_POI_CLUSTER = 3
STREAM_POI_NOISE = 4
STREAM_POLICY = 1 << 20
"""Streams from here on are free for controllers (the random policy draws stream
``STREAM_POLICY + t`` at timeslot t)."""


def fresh_seed() -> int:
    """A random seed from the operating system (for ``seed=None``)."""
    return secrets.randbits(62)


def _mul32(x: Tensor, c: int) -> Tensor:
    """``(x * c) mod 2**32`` for ``x`` in [0, 2**32) held in int64, without int64 overflow."""
    lo = (x & _M16) * c
    hi = ((x >> 16) * c) & _M16
    return (lo + (hi << 16)) & _M32


def mix32(x: Tensor) -> Tensor:
    """lowbias32: a bijective 32-bit mixing function (int64 tensors holding uint32 values)."""
    x = x ^ (x >> 16)
    x = _mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = _mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def _words(value: Tensor) -> tuple[Tensor, Tensor]:
    """Low and high 32-bit words of non-negative int64 values."""
    return value & _M32, (value >> 32) & _M32


def episode_keys(seed: int, episode: Tensor, stream: int | Tensor) -> Tensor:
    """A 32-bit key ``(M,)`` per episode for one stream of draws.

    Args:
        seed: the environment's seed.
        episode: ``(M,)`` int64 episode indices (>= 0).
        stream: which quantity is drawn (one of the ``STREAM_*`` constants), an int or ``(M,)``.
    """
    episode = episode.to(torch.int64)
    s_lo, s_hi = seed & _M32, (seed >> 32) & _M32
    key = mix32(torch.full_like(episode, s_lo ^ _GOLDEN))
    key = mix32(key ^ s_hi)
    e_lo, e_hi = _words(episode)
    key = mix32(((key ^ e_lo) + _GOLDEN) & _M32)
    key = mix32(key ^ e_hi)
    stream_t = torch.as_tensor(stream, dtype=torch.int64, device=episode.device)
    return mix32(key ^ (stream_t & _M32))


def uniform(seed: int, episode: Tensor, stream: int | Tensor, count: int) -> Tensor:
    """Uniform float32 numbers in [0, 1): ``(M, count)``, row m a function of
    ``(seed, episode[m], stream)`` and the column only.

    24 random bits per number (float32's mantissa), so every value is exact.
    """
    key = episode_keys(seed, episode, stream).unsqueeze(-1)
    j = torch.arange(count, dtype=torch.int64, device=episode.device)
    h = mix32(_mul32(j, _GOLDEN) ^ key)
    h = mix32((h + key) & _M32)
    return (h >> 8).to(torch.float32) * (1.0 / (1 << 24))


def normal(seed: int, episode: Tensor, stream: int | Tensor, count: int) -> Tensor:
    """Standard normal float32 numbers ``(M, count)`` by Box-Muller on :func:`uniform` pairs."""
    u = uniform(seed, episode, stream, 2 * count)
    u1, u2 = 1.0 - u[:, :count], u[:, count:]  # u1 in (0, 1]: the log is finite
    return torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * math.pi) * u2)
