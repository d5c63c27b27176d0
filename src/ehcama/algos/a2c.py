"""On-policy advantage actor-critic (Variant B of Table 1, the paper's Table 1).

The same backbone as EHCAMA (HGAT over the observation graph, communication layer, GRU) and its
squashed-Gaussian actor, with a **state-value** critic ``V(o, m, h^V)`` on the same backbone
(encoder -> GRU -> linear to a scalar; no action input), trained from on-policy rollouts of
``rollout_length`` timeslots of every collection env (no replay, no target networks).

- Advantages: GAE(``gamma``, ``gae_lambda``) per UAV over the rollout. Every timeslot bootstraps
  from ``V(s', h'^V)``: the horizon truncates, it never terminates, so at an episode end ``s'`` is
  the final observation (``info["final_obs"]``) with the hidden state before the reset, and the
  last timeslot of the rollout bootstraps from the observation that follows it. An episode end
  only stops the lambda-recursion, so nothing leaks across the boundary.
- Policy loss: ``-(log pi(a | o, m, h^pi) * A).mean()`` with the advantages normalised over the
  rollout (zero mean, unit std over all timeslots, envs and UAVs: the scale of this
  environment's rewards changes by orders of magnitude while a policy learns;
  ``normalize_advantages=false`` uses them as they are).
- Value loss: ``(V(o, m, h^V) - R)^2`` averaged, ``R = A + V`` the (unnormalised) GAE returns,
  with weight 1: the value network has its own parameters and its own Adam optimizer (the loss
  reaches only its group), so a weight would only rescale a gradient that Adam normalises.
- No entropy term (Table 1: Variant B has no E); the entropy estimate ``-log pi`` is logged only.
- Recurrence without backpropagation through time: collection stores the (detached) hidden
  states each timeslot was acted on, as EHCAMA's replay does, and the update recomputes the
  log-probabilities and values from them in one batched forward over the ``T * B`` timeslots.
  The rollout also stores each action's pre-tanh sample ``u`` (``a = tanh(u)``), and the
  log-probability is the density of ``u`` with the tanh correction: inverting the stored action
  with ``atanh`` would clamp every saturated action (``|u| > 7.25``, and ``tanh(u)`` is exactly 1
  in float32 above about 9), off by nats and with gradients of the wrong sign. With one update
  per rollout these are exactly the behaviour policy's log-probabilities (up to the float
  rounding of a forward over ``T * B`` rows instead of ``B``).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ehcama.algos.base import Hidden, Learner
from ehcama.algos.registry import MethodSpec
from ehcama.config import TrainConfig
from ehcama.envs.obs import ReconObs
from ehcama.nn import QHead, RecurrentCore
from ehcama.nn.networks import Encoder, EncoderKind, build_encoder
from ehcama.rollout import RolloutBatch


class ValueNetwork(nn.Module):
    """Per-UAV state value ``V(o_i, m_i, h^V_i)``: ``encoder -> RecurrentCore -> QHead``.

    Args:
        encoder: :class:`ehcama.nn.GraphEncoder` or :class:`ehcama.nn.FlatEncoder`.
        core: :class:`RecurrentCore` with ``in_dim == encoder.out_dim``.
    """

    def __init__(self, encoder: Encoder, core: RecurrentCore) -> None:
        super().__init__()
        if core.in_dim != encoder.out_dim:
            raise ValueError(f"ValueNetwork: core.in_dim={core.in_dim} must equal the input size {encoder.out_dim}")
        self.encoder = encoder
        self.core = core
        self.v = QHead(core.out_dim)

    @property
    def hidden_size(self) -> int:
        """Size of the hidden state ``h^V`` (0 without recurrence)."""
        return self.core.hidden_size

    def forward(self, obs: ReconObs, h: Tensor) -> tuple[Tensor, Tensor]:
        """``(v (B, N), h_new (B, N, hidden_size))`` for ``obs`` of ``B`` envs and ``h (B, N, H)``."""
        out, h_new = self.core(self.encoder(obs), h)
        return self.v(out), h_new


def build_value(
    kind: EncoderKind = "graph",
    hidden: int = 256,
    heads: int = 4,
    communication: bool = True,
    recurrent: bool = True,
    flat_dim: int | None = None,
    relative: bool = False,
    relative_scale: float = 1.0,
) -> ValueNetwork:
    """A shared state-value network with the same parts as :func:`ehcama.nn.build_actor`."""
    encoder = build_encoder(kind, hidden, heads, communication, flat_dim, 0, relative, relative_scale)
    return ValueNetwork(encoder, RecurrentCore(encoder.out_dim, hidden, recurrent))


def gae(reward: Tensor, value: Tensor, next_value: Tensor, done: Tensor, gamma: float, lam: float) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation over a rollout whose horizon truncates.

    ``delta_t = r_t + gamma * V(s'_t) - V(s_t)`` always bootstraps (``s'_t`` is the final
    observation where an episode ended); ``A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}``.

    Args:
        reward: ``(T, B, N)``.
        value: ``(T, B, N)`` ``V(s_t)``.
        next_value: ``(T, B, N)`` ``V(s'_t)``.
        done: ``(T, B)`` bool, the episode ended with timeslot t.
        gamma: discount.
        lam: GAE lambda.

    Returns:
        ``(advantages (T, B, N), returns = advantages + value)``.
    """
    assert reward.shape == value.shape == next_value.shape and done.shape == reward.shape[:2]
    delta = reward + gamma * next_value - value
    carry = (~done).to(reward.dtype).unsqueeze(-1) * (gamma * lam)
    adv = torch.empty_like(delta)
    running = torch.zeros_like(delta[0])
    for t in range(delta.shape[0] - 1, -1, -1):  # a recursion over time: no library op does it
        running = delta[t] + carry[t] * running
        adv[t] = running
    return adv, adv + value


class AdvantageActorCritic(Learner):
    """A2C with a squashed-Gaussian actor and a state-value critic over any encoder."""

    off_policy = False

    def __init__(self, spec: MethodSpec, cfg: TrainConfig, flat_dim: int | None = None) -> None:
        if spec.policy != "gaussian":
            raise ValueError(f"method {spec.name!r}: the a2c learner needs a gaussian policy, got {spec.policy!r}")
        if spec.critic_sees_actions:
            raise ValueError(f"method {spec.name!r}: a state-value critic sees no actions")
        if not spec.sharing:
            raise ValueError(f"method {spec.name!r}: the a2c learner shares its networks across UAVs")
        super().__init__(spec, cfg, flat_dim, num_critics=1)

    def build_critics(self, net: dict[str, Any], num_critics: int) -> nn.ModuleList:
        """One state-value network (stored as ``critics[0]``, hidden state ``"critic1"``)."""
        return nn.ModuleList([build_value(**net) for _ in range(num_critics)])

    @property
    def value(self) -> ValueNetwork:
        return self.critics[0]  # type: ignore[return-value]

    @torch.no_grad()
    def collect_rollout(self, obs: ReconObs, hidden: Hidden, generator: torch.Generator | None) -> tuple[Tensor, Tensor, Hidden]:
        """Sampled actions, their pre-tanh samples ``u`` (the rollout stores them: see
        :meth:`losses`) and the next hidden states of the actor and the value network."""
        action, _, pre_tanh, h_actor = self.actor.sample(obs, hidden["actor"], generator=generator)
        h_value = self.value(obs, hidden["critic1"])[1] if self.value.hidden_size else hidden["critic1"]
        return action, pre_tanh, {"actor": h_actor, "critic1": h_value}

    def collect(self, obs: ReconObs, hidden: Hidden, generator: torch.Generator | None) -> tuple[Tensor, Hidden]:
        """Sampled actions and the next hidden states (:meth:`collect_rollout` without ``u``)."""
        action, _, new = self.collect_rollout(obs, hidden, generator)
        return action, new

    def advantages(self, batch: RolloutBatch) -> tuple[Tensor, Tensor, Tensor]:
        """``(V(s_t, h_t) with grad, GAE advantages, returns)``, each ``(T, B, N)``, from one
        batched forward over the ``T * B`` stored timeslots and one (no grad) over their ``s'``."""
        shape = batch.reward.shape
        value = self.value(batch.obs, batch.hidden["critic1"])[0].view(shape)
        with torch.no_grad():
            next_value = self.value(batch.next_obs, batch.next_hidden["critic1"])[0].view(shape)
        adv, ret = gae(batch.reward, value.detach(), next_value, batch.done, self.cfg.gamma, self.cfg.gae_lambda)
        return value, adv, ret

    def losses(self, batch: RolloutBatch, generator: torch.Generator | None = None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:  # type: ignore[override]
        """Policy and value losses of one rollout (``generator`` is unused: nothing is sampled)."""
        value, adv, ret = self.advantages(batch)
        logp = self.actor.log_prob(batch.obs, batch.hidden["actor"], pre_tanh=batch.pre_tanh)[0].view_as(adv)
        if not self.cfg.normalize_advantages:
            norm = adv
        elif adv.numel() > 1:
            norm = (adv - adv.mean()) / (adv.std() + 1e-8)
        else:
            norm = adv - adv.mean()
        actor_loss = -(logp * norm).mean()
        critic_loss = (value - ret).square().mean()
        # the critic's estimate (a state value here), its target and the policy's entropy
        stats = {"q": value.detach().mean(), "target": ret.mean(), "entropy": -logp.detach().mean()}
        return {"critic": critic_loss, "actor": actor_loss}, stats

    def update_targets(self) -> None:
        """No target networks on-policy."""
