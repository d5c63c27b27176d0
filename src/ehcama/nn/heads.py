"""Policy and value heads: squashed Gaussian, deterministic tanh, scalar Q."""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from ehcama.nn.per_agent import linear

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)
LogStdBound = Literal["clamp", "tanh"]
ACTION_CLAMP = 1e-6
"""Given actions are clamped to ``[-1 + ACTION_CLAMP, 1 - ACTION_CLAMP]`` before ``atanh``."""


def tanh_log_det_jacobian(u: Tensor) -> Tensor:
    """``log(1 - tanh(u)^2)`` written as ``2 (log 2 - u - softplus(-2u))``, stable for large ``|u|``.

    This is the formula of ``torch.distributions.TanhTransform.log_abs_det_jacobian``.
    """
    return 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))


def squashed_gaussian_distribution(mu: Tensor, log_std: Tensor) -> TransformedDistribution:
    """The library form of the policy: ``tanh(N(mu, exp(log_std)^2))``, per action dimension.

    Its ``log_prob`` is per dimension (sum over the last axis for the joint density); its
    ``rsample`` draws from the global RNG. :func:`squashed_gaussian_sample` is the same
    distribution with an explicit generator.
    """
    return TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform(cache_size=1)])


@torch.compiler.disable
def _draw_with(generator: torch.Generator, like: Tensor) -> Tensor:
    # run eagerly under torch.compile, which cannot trace a draw from a Generator
    return torch.randn(like.shape, generator=generator, device=like.device, dtype=like.dtype)


def standard_normal(like: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """A standard normal draw of ``like``'s shape, device and dtype: from ``generator``, or
    torch's global RNG when None (``randn_like`` in contiguous layout: the same numbers as
    ``torch.randn(like.shape)``). Under ``torch.compile`` the global draw is traced and the
    generator's runs eagerly, so a compiled loss draws exactly what the eager one draws."""
    if generator is None:
        return torch.randn_like(like, memory_format=torch.contiguous_format)
    return _draw_with(generator, like)


def squashed_gaussian_rsample(
    mu: Tensor,
    log_std: Tensor,
    deterministic: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Reparameterised sample ``a = tanh(u)``, ``u = mu + std * eps``, its log-density and ``u``.

    ``eps`` is drawn with ``torch.randn(generator=generator)`` (the global RNG when ``generator``
    is None) so that sampling is reproducible per stream; the log-density is the closed form
    ``sum_k [log N(u_k; mu_k, std_k) - log(1 - tanh(u_k)^2)]``, equal to
    ``squashed_gaussian_distribution(mu, log_std).log_prob(a).sum(-1)`` but computed from ``u``,
    so it stays finite when ``tanh(u)`` rounds to +-1.

    Args:
        mu: ``(..., A)`` mean of the pre-tanh Gaussian.
        log_std: ``(..., A)`` log standard deviation.
        deterministic: Return ``tanh(mu)`` (the mode of u) with the log-density of that point.
        generator: Optional RNG for ``eps``.

    Returns:
        ``(action (..., A) in [-1, 1], log_prob (...,), u (..., A))``; ``u`` is what
        :func:`squashed_gaussian_log_prob_of_pre_tanh` needs to recompute the exact density.
    """
    if deterministic:
        u = mu
        log_normal = -log_std - _LOG_SQRT_2PI
    else:
        eps = standard_normal(mu, generator)
        u = mu + log_std.exp() * eps
        log_normal = -0.5 * eps.square() - log_std - _LOG_SQRT_2PI
    log_prob = (log_normal - tanh_log_det_jacobian(u)).sum(dim=-1)
    return torch.tanh(u), log_prob, u


def squashed_gaussian_sample(
    mu: Tensor,
    log_std: Tensor,
    deterministic: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """``(action, log_prob)`` of :func:`squashed_gaussian_rsample`."""
    action, log_prob, _ = squashed_gaussian_rsample(mu, log_std, deterministic, generator)
    return action, log_prob


def squashed_gaussian_log_prob_of_pre_tanh(mu: Tensor, log_std: Tensor, u: Tensor) -> Tensor:
    """Exact log-density of the action ``tanh(u)`` under ``tanh(N(mu, std^2))``, from ``u``.

    Unlike :func:`squashed_gaussian_log_prob`, which has to invert ``tanh`` (and so clamps
    saturated actions: any ``|u| > 7.25`` maps back to 7.25), this is the density the sample was
    drawn with, whatever ``u`` was, and its gradients in ``mu`` and ``log_std`` are exact.

    Args:
        mu: ``(..., A)``.
        log_std: ``(..., A)``.
        u: ``(..., A)`` pre-tanh samples (:func:`squashed_gaussian_rsample`'s third output).

    Returns:
        ``(...,)`` log-densities.
    """
    z = (u - mu) * torch.exp(-log_std)
    log_normal = -0.5 * z.square() - log_std - _LOG_SQRT_2PI
    return (log_normal - tanh_log_det_jacobian(u)).sum(dim=-1)


def squashed_gaussian_log_prob(mu: Tensor, log_std: Tensor, action: Tensor) -> Tensor:
    """Log-density of given actions under ``tanh(N(mu, std^2))``, summed over action dimensions.

    Actions are clamped to ``[-1 + ACTION_CLAMP, 1 - ACTION_CLAMP]`` so that ``atanh`` is finite;
    a saturated action (``|u| > 7.25`` before the tanh, and every ``|u| > 9`` in float32, where
    ``tanh(u)`` is exactly 1) therefore gets a wrong density. Where the pre-tanh sample is known,
    use :func:`squashed_gaussian_log_prob_of_pre_tanh`.

    Args:
        mu: ``(..., A)``.
        log_std: ``(..., A)``.
        action: ``(..., A)`` in [-1, 1].

    Returns:
        ``(...,)`` log-densities.
    """
    a = action.clamp(-1.0 + ACTION_CLAMP, 1.0 - ACTION_CLAMP)
    return squashed_gaussian_log_prob_of_pre_tanh(mu, log_std, torch.atanh(a))


class SquashedGaussianHead(nn.Module):
    """Two linear layers for ``mu`` and ``log sigma`` of a tanh-squashed Gaussian policy.

    ``log sigma`` is bounded to ``[log_std_min, log_std_max]`` in one of two ways:

    - ``bound="clamp"``: ``clamp(raw, min, max)``, the paper's "clamped" (the paper preset);
      the gradient is zero outside the bounds.
    - ``bound="tanh"``: ``min + (max - min) * (tanh(raw) + 1) / 2``, a smooth bound whose
      gradient never vanishes (the SpinningUp / CleanRL SAC choice; the quick preset).

    Args:
        in_dim: Input feature size.
        act_dim: Action dimension A.
        log_std_min: Lower bound of ``log sigma``.
        log_std_max: Upper bound of ``log sigma``.
        num_agents: None: shared by all agents; an int N: one pair of layers per agent.
        bound: "clamp" or "tanh".
    """

    def __init__(
        self,
        in_dim: int,
        act_dim: int = 2,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        num_agents: int | None = None,
        bound: LogStdBound = "tanh",
    ) -> None:
        super().__init__()
        if not log_std_min < log_std_max:
            raise ValueError(
                f"SquashedGaussianHead: need log_std_min < log_std_max, got {log_std_min}, {log_std_max}"
            )
        if bound not in ("clamp", "tanh"):
            raise ValueError(f"SquashedGaussianHead: bound must be 'clamp' or 'tanh', got {bound!r}")
        self.act_dim = act_dim
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        self.bound = bound
        self.mu = linear(in_dim, act_dim, num_agents)
        self.log_std = linear(in_dim, act_dim, num_agents)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x (..., in_dim) -> (mu (..., A), log_std (..., A))``, log_std in [min, max]."""
        raw = self.log_std(x)
        if self.bound == "clamp":
            return self.mu(x), raw.clamp(self.log_std_min, self.log_std_max)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1.0)
        return self.mu(x), log_std

    @staticmethod
    def sample(
        mu: Tensor,
        log_std: Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """See :func:`squashed_gaussian_sample`."""
        return squashed_gaussian_sample(mu, log_std, deterministic, generator)

    @staticmethod
    def log_prob(mu: Tensor, log_std: Tensor, action: Tensor) -> Tensor:
        """See :func:`squashed_gaussian_log_prob`."""
        return squashed_gaussian_log_prob(mu, log_std, action)

    @staticmethod
    def distribution(mu: Tensor, log_std: Tensor) -> TransformedDistribution:
        """See :func:`squashed_gaussian_distribution`."""
        return squashed_gaussian_distribution(mu, log_std)


class DeterministicHead(nn.Module):
    """Deterministic policy head ``tanh(W x + b)`` (DDPG / MADDPG-style learners).

    Args:
        in_dim: Input feature size.
        act_dim: Action dimension A.
        num_agents: None: shared by all agents; an int N: one layer per agent.
    """

    def __init__(self, in_dim: int, act_dim: int = 2, num_agents: int | None = None) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.linear = linear(in_dim, act_dim, num_agents)

    def forward(self, x: Tensor) -> Tensor:
        """``x (..., in_dim) -> action (..., A)`` in [-1, 1]."""
        return torch.tanh(self.linear(x))


def gaussian_exploration(
    action: Tensor, std: float | Tensor, generator: torch.Generator | None = None
) -> Tensor:
    """DDPG-style exploration: ``clip(action + std * eps, -1, 1)`` with ``eps ~ N(0, I)``.

    Args:
        action: ``(..., A)`` actions in [-1, 1].
        std: Noise standard deviation (a float or a tensor broadcastable to ``action``).
        generator: Optional RNG for ``eps`` (the global RNG when None).

    Returns:
        Noisy actions, same shape, clipped to [-1, 1].
    """
    eps = standard_normal(action, generator)
    return (action + std * eps).clamp(-1.0, 1.0)


class QHead(nn.Module):
    """Linear layer to a scalar value per agent: ``(B, N, in_dim) -> (B, N)`` (``num_agents``:
    one layer per agent)."""

    def __init__(self, in_dim: int, num_agents: int | None = None) -> None:
        super().__init__()
        self.linear = linear(in_dim, 1, num_agents)

    def forward(self, x: Tensor) -> Tensor:
        """``x (..., in_dim) -> q (...)``."""
        return self.linear(x).squeeze(-1)
