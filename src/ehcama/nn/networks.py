"""Actor and critic: encoder -> recurrent core -> head (composition only, no learning logic).

One network serves any number of UAVs: every part is per agent or an attention over masks, and
all agents of all environments go through each layer in one batched call. Built with
``num_agents=N`` (methods without parameter sharing, MADDPG), the flat parts hold one set of
weights per UAV (:class:`~ehcama.nn.per_agent.PerAgentLinear`) and serve exactly N UAVs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from ehcama.envs.obs import ReconObs
from ehcama.nn.core import CorePrefix, RecurrentCore
from ehcama.nn.heads import (
    DeterministicHead,
    LogStdBound,
    QHead,
    SquashedGaussianHead,
    squashed_gaussian_log_prob,
    squashed_gaussian_log_prob_of_pre_tanh,
    squashed_gaussian_rsample,
)
from ehcama.nn.hgat import FlatEncoder, GraphEncoder
from ehcama.nn.per_agent import linear

Encoder = GraphEncoder | FlatEncoder
PolicyHead = SquashedGaussianHead | DeterministicHead
EncoderKind = Literal["graph", "flat"]
PolicyKind = Literal["gaussian", "deterministic"]


@dataclass
class ActorOut:
    """What one actor step produces.

    Attributes:
        features: ``(B, N, core.out_dim)`` output of the recurrent core.
        h_new: ``(B, N, hidden_size)`` next hidden state.
        mu: ``(B, N, A)`` pre-tanh mean (Gaussian head), else None.
        log_std: ``(B, N, A)`` bounded log standard deviation (Gaussian head), else None.
        action: ``(B, N, A)`` action in [-1, 1] (deterministic head), else None.
    """

    features: Tensor
    h_new: Tensor
    mu: Tensor | None = None
    log_std: Tensor | None = None
    action: Tensor | None = None


def _check_core(encoder_dim: int, core: RecurrentCore, who: str) -> None:
    if core.in_dim != encoder_dim:
        raise ValueError(
            f"{who}: core.in_dim={core.in_dim} must equal the input size {encoder_dim}"
        )


class Actor(nn.Module):
    """Policy of all UAVs (shared, or one per UAV from per-agent parts): ``encoder -> RecurrentCore -> head``.

    Args:
        encoder: :class:`GraphEncoder` or :class:`FlatEncoder`.
        core: :class:`RecurrentCore` with ``in_dim == encoder.out_dim``.
        head: :class:`SquashedGaussianHead` (stochastic) or :class:`DeterministicHead`.
    """

    def __init__(self, encoder: Encoder, core: RecurrentCore, head: PolicyHead) -> None:
        super().__init__()
        _check_core(encoder.out_dim, core, "Actor")
        self.encoder = encoder
        self.core = core
        self.head = head

    @property
    def hidden_size(self) -> int:
        """Size of the actor's hidden state ``h^pi`` (0 without recurrence)."""
        return self.core.hidden_size

    @property
    def stochastic(self) -> bool:
        """True for a squashed-Gaussian head."""
        return isinstance(self.head, SquashedGaussianHead)

    def initial_state(
        self, batch: int, num_agents: int, device: torch.device | str | None = None
    ) -> Tensor:
        """Zero hidden state ``(batch, num_agents, hidden_size)``."""
        return self.core.initial_state(batch, num_agents, device)

    def forward(self, obs: ReconObs, h: Tensor) -> ActorOut:
        """One step of the policy for every UAV.

        Args:
            obs: Observation batch (``B`` envs, ``N`` UAVs).
            h: ``(B, N, hidden_size)`` hidden state.

        Returns:
            :class:`ActorOut` with ``mu, log_std`` (Gaussian head) or ``action`` (deterministic).
        """
        features, h_new = self.core(self.encoder(obs), h)
        if isinstance(self.head, SquashedGaussianHead):
            mu, log_std = self.head(features)
            return ActorOut(features=features, h_new=h_new, mu=mu, log_std=log_std)
        return ActorOut(features=features, h_new=h_new, action=self.head(features))

    def act(
        self,
        obs: ReconObs,
        h: Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor | None, Tensor]:
        """Choose actions.

        Args:
            obs: Observation batch.
            h: ``(B, N, hidden_size)`` hidden state.
            deterministic: Gaussian head: return ``tanh(mu)`` instead of a sample.
            generator: RNG for the Gaussian sample (global RNG when None). A deterministic head
                ignores it; its exploration noise is :func:`gaussian_exploration`, the learner's.

        Returns:
            ``(action (B, N, A) in [-1, 1], log_prob (B, N) or None for a deterministic head,
            h_new (B, N, hidden_size))``. The Gaussian sample is reparameterised.
        """
        out = self(obs, h)
        if out.action is not None:
            return out.action, None, out.h_new
        assert out.mu is not None and out.log_std is not None
        action, log_prob = SquashedGaussianHead.sample(
            out.mu, out.log_std, deterministic, generator
        )
        return action, log_prob, out.h_new

    def sample(
        self, obs: ReconObs, h: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """A Gaussian head's sample with its pre-tanh value (for exact log-densities later).

        The same draw as :meth:`act` with ``deterministic=False`` and the same ``generator``.

        Returns:
            ``(action (B, N, A), log_prob (B, N), u (B, N, A) with action = tanh(u),
            h_new (B, N, hidden_size))``.
        """
        out = self(obs, h)
        if out.mu is None or out.log_std is None:
            raise TypeError("Actor.sample needs a SquashedGaussianHead")
        action, log_prob, u = squashed_gaussian_rsample(out.mu, out.log_std, False, generator)
        return action, log_prob, u, out.h_new

    def log_prob(
        self, obs: ReconObs, h: Tensor, action: Tensor | None = None, pre_tanh: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Log-density of given actions (Gaussian head only).

        Args:
            obs: Observation batch.
            h: ``(B, N, hidden_size)`` hidden state.
            action: ``(B, N, A)`` actions in [-1, 1]; their density goes through ``atanh`` of
                the clamped action, inexact for saturated actions.
            pre_tanh: ``(B, N, A)`` the pre-tanh samples ``u`` of the actions (:meth:`sample`):
                the exact density of ``tanh(u)``. Give exactly one of the two.

        Returns:
            ``(log_prob (B, N), h_new (B, N, hidden_size))``.
        """
        if (action is None) == (pre_tanh is None):
            raise TypeError("Actor.log_prob takes exactly one of action and pre_tanh")
        out = self(obs, h)
        if out.mu is None or out.log_std is None:
            raise TypeError("Actor.log_prob needs a SquashedGaussianHead")
        if pre_tanh is not None:
            return squashed_gaussian_log_prob_of_pre_tanh(out.mu, out.log_std, pre_tanh), out.h_new
        assert action is not None
        return squashed_gaussian_log_prob(out.mu, out.log_std, action), out.h_new


class Critic(nn.Module):
    """Per-UAV action value ``Q(o_i, m_i, a_i, h^Q_i)`` (the paper's Section 4).

    The encoder's features and a separate Linear + ReLU encoding of the UAV's own action are
    concatenated into the recurrent core, followed by a linear layer to a scalar.

    Centralised (MADDPG, the paper's Table 1): ``Q_i(o_1..o_N, a_1..a_N)``, one critic per UAV on the
    observations (a centralised :class:`FlatEncoder`) and actions of ALL UAVs; the action
    encoder then reads the joint action ``(a_1, .., a_N)``.

    Args:
        encoder: :class:`GraphEncoder` or :class:`FlatEncoder` (built with room for ``uav_extra``
            when one is passed to :meth:`forward`).
        core: :class:`RecurrentCore` with ``in_dim == encoder.out_dim + action_hidden``.
        action_dim: Action dimension A.
        action_hidden: Width of the action encoder.
        num_agents: None: shared by all UAVs; an int N: per-agent action encoder and Q layer.
        centralised: The action encoder reads all N UAVs' actions; needs ``num_agents``.
    """

    def __init__(
        self,
        encoder: Encoder,
        core: RecurrentCore,
        action_dim: int = 2,
        action_hidden: int = 256,
        num_agents: int | None = None,
        centralised: bool = False,
    ) -> None:
        super().__init__()
        _check_core(encoder.out_dim + action_hidden, core, "Critic")
        if centralised and num_agents is None:
            raise ValueError("Critic: a centralised critic needs num_agents (its input grows with N)")
        self.action_dim = action_dim
        self.num_agents = num_agents
        self.centralised = centralised
        self.encoder = encoder
        action_in = action_dim * num_agents if centralised and num_agents is not None else action_dim
        self.action_encoder = nn.Sequential(linear(action_in, action_hidden, num_agents), nn.ReLU())
        self.core = core
        self.q = QHead(core.out_dim, num_agents)

    @property
    def hidden_size(self) -> int:
        """Size of the critic's hidden state ``h^Q`` (0 without recurrence)."""
        return self.core.hidden_size

    def initial_state(
        self, batch: int, num_agents: int, device: torch.device | str | None = None
    ) -> Tensor:
        """Zero hidden state ``(batch, num_agents, hidden_size)``."""
        return self.core.initial_state(batch, num_agents, device)

    def forward(
        self, obs: ReconObs, action: Tensor, h: Tensor, uav_extra: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Q-values of every UAV.

        Args:
            obs: Observation batch (``B`` envs, ``N`` UAVs).
            action: ``(B, N, A)`` each UAV's own action. Centralised: the joint action that every
                critic evaluates, or ``(B, N, N, A)`` one joint action per critic (row i for Q_i).
            h: ``(B, N, hidden_size)`` hidden state.
            uav_extra: Optional ``(B, N, k)`` per-UAV features for the encoder (e.g. actions of
                the observed UAVs, HAMA).

        Returns:
            ``(q (B, N), h_new (B, N, hidden_size))``.
        """
        return self.from_features(self.encoder(obs, uav_extra), action, h)

    def from_features(self, features: Tensor, action: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        """Q-values from precomputed encoder features ``(B, N, encoder.out_dim)``."""
        return self.from_prefix(self.prefix(features, h), action, h)

    def prefix(self, features: Tensor, h: Tensor) -> CorePrefix:
        """The action-independent part of the critic's step: the core's share of the encoder
        ``features`` and of the hidden state ``h`` (:meth:`RecurrentCore.prefix`).

        A learner that evaluates several actions on one observation (the critic loss on the
        stored action, the actor loss on the policy's) encodes the observation and transforms
        its features once: each further action costs the action encoder, its share of the
        core's input transform (a third of it at the paper's sizes) and the gates.
        """
        return self.core.prefix(features, h)

    def from_prefix(self, prefix: CorePrefix, action: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        """``(q (B, N), h_new)`` at ``action`` from :meth:`prefix`'s result for this observation."""
        b, n = h.shape[:2]
        if self.centralised:
            action = self._joint_action(action, b, n)
        else:
            assert action.shape == (b, n, self.action_dim), (
                f"Critic: action must be ({b}, {n}, {self.action_dim}), got {tuple(action.shape)}"
            )
        out, h_new = self.core.from_prefix(prefix, self.action_encoder(action), h)
        return self.q(out), h_new

    def _joint_action(self, action: Tensor, b: int, n: int) -> Tensor:
        """``(B, N, N * A)``: row i is the joint action critic i evaluates."""
        a = self.action_dim
        if action.shape == (b, n, a):
            return action.reshape(b, 1, n * a).expand(b, n, n * a)
        assert action.shape == (b, n, n, a), (
            f"Critic (centralised): action must be ({b}, {n}, {a}) or ({b}, {n}, {n}, {a}), got {tuple(action.shape)}"
        )
        return action.reshape(b, n, n * a)


def build_encoder(
    kind: EncoderKind,
    hidden: int,
    heads: int,
    communication: bool,
    flat_dim: int | None,
    uav_extra_dim: int,
    relative: bool = False,
    relative_scale: float = 1.0,
    num_agents: int | None = None,
    centralised: bool = False,
) -> Encoder:
    if kind == "graph" and num_agents is not None:
        raise ValueError("per-agent networks (no parameter sharing) are implemented for the flat encoder only")
    if kind == "graph":
        return GraphEncoder(
            uav_dim=4 + uav_extra_dim,
            poi_dim=2,
            hidden=hidden,
            heads=heads,
            communication=communication,
            relative=relative,
            relative_scale=relative_scale,
        )
    if kind == "flat":
        if flat_dim is None:
            raise ValueError("a flat encoder needs flat_dim (the size of obs.flat)")
        return FlatEncoder(flat_dim + uav_extra_dim, hidden=hidden, num_agents=num_agents, centralised=centralised)
    raise ValueError(f"unknown encoder kind {kind!r}; expected 'graph' or 'flat'")


def build_actor(
    kind: EncoderKind = "graph",
    hidden: int = 256,
    heads: int = 4,
    communication: bool = True,
    recurrent: bool = True,
    policy: PolicyKind = "gaussian",
    flat_dim: int | None = None,
    act_dim: int = 2,
    relative: bool = False,
    relative_scale: float = 1.0,
    num_agents: int | None = None,
    log_std_bound: LogStdBound = "tanh",
) -> Actor:
    """Build a shared actor, or one actor per UAV (``num_agents``).

    Args:
        kind: "graph" (HGAT encoder on the graph observation) or "flat" (MLP on ``obs.flat``).
        hidden: Width d of every layer.
        heads: Attention heads per HGAT layer (graph only).
        communication: Add the communication HGAT layer (graph only).
        recurrent: GRU core, or Linear + ReLU without memory.
        policy: "gaussian" (squashed Gaussian) or "deterministic" (tanh).
        flat_dim: Size of ``obs.flat`` (flat only).
        act_dim: Action dimension.
        relative: Graph encoder on relative positions (see :class:`GraphEncoder`).
        relative_scale: Factor on relative positions.
        num_agents: None: one network shared by all UAVs (any N). An int N: one network per UAV
            (flat encoder, no recurrence), for exactly N UAVs.
        log_std_bound: How a Gaussian head bounds ``log sigma``: "clamp" or "tanh" (see
            :class:`SquashedGaussianHead`).

    Returns:
        The :class:`Actor`.
    """
    encoder = build_encoder(kind, hidden, heads, communication, flat_dim, 0, relative, relative_scale, num_agents)
    core = RecurrentCore(encoder.out_dim, hidden, recurrent, num_agents)
    head: PolicyHead
    if policy == "gaussian":
        head = SquashedGaussianHead(core.out_dim, act_dim, num_agents=num_agents, bound=log_std_bound)
    elif policy == "deterministic":
        head = DeterministicHead(core.out_dim, act_dim, num_agents)
    else:
        raise ValueError(f"unknown policy {policy!r}; expected 'gaussian' or 'deterministic'")
    return Actor(encoder, core, head)


def build_critic(
    kind: EncoderKind = "graph",
    hidden: int = 256,
    heads: int = 4,
    communication: bool = True,
    recurrent: bool = True,
    flat_dim: int | None = None,
    uav_extra_dim: int = 0,
    act_dim: int = 2,
    relative: bool = False,
    relative_scale: float = 1.0,
    num_agents: int | None = None,
    centralised: bool = False,
) -> Critic:
    """Build a shared critic (build it twice, with separate parameters, for twin critics), or one
    critic per UAV (``num_agents``), optionally centralised.

    Args:
        kind: "graph" or "flat".
        hidden: Width d of every layer, the action encoder included.
        heads: Attention heads per HGAT layer (graph only).
        communication: Add the communication HGAT layer (graph only).
        recurrent: GRU core, or Linear + ReLU without memory.
        flat_dim: Size of ``obs.flat`` (flat only).
        uav_extra_dim: Size k of the ``uav_extra`` passed to :meth:`Critic.forward` (0: none).
        act_dim: Action dimension.
        relative: Graph encoder on relative positions (see :class:`GraphEncoder`).
        relative_scale: Factor on relative positions.
        num_agents: None: shared by all UAVs. An int N: one critic per UAV (flat, no recurrence).
        centralised: Each UAV's critic reads ALL UAVs' flat observations and actions (MADDPG):
            its input size is ``N * (flat_dim + act_dim)``; needs ``num_agents``.

    Returns:
        The :class:`Critic`.
    """
    encoder = build_encoder(
        kind, hidden, heads, communication, flat_dim, uav_extra_dim, relative, relative_scale, num_agents, centralised
    )
    core = RecurrentCore(encoder.out_dim + hidden, hidden, recurrent, num_agents)
    return Critic(encoder, core, action_dim=act_dim, action_hidden=hidden, num_agents=num_agents, centralised=centralised)
