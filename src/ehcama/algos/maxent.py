"""Maximum-entropy off-policy learning (EHCAMA, Variant A, SAC): the paper's Section 4.

- Soft value ``V = min_c Q_c(o, m, a, h^Qc) - alpha * log pi(a | o, m, h^pi)``.
- Critic loss: for each twin critic, the mean over UAVs and timeslots of ``(y - Q_c)^2`` with
  ``y = r + gamma * V'(o', m', a')`` and ``V'`` from the target critics at the stored next
  hidden states ``h'``. ``a'`` and ``log pi(a' | o')`` come from the policy that
  ``MethodSpec.critic_target`` names: the target actor ``pi'`` (EHCAMA and Variant A, as the
  EHCAMA paper writes) or the current policy ``pi`` (the SAC baseline: Haarnoja et al.'s SAC).
  The horizon truncates, so ``y`` always bootstraps.
- Actor loss: ``-V`` with the reparameterised sample (critics frozen).
- Temperature: fixed (paper: 2.5), or learned toward a target entropy (the paper's future work)
  with ``alpha_loss = -log_alpha * (log pi + target_entropy)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ehcama.algos.base import Learner
from ehcama.algos.registry import MethodSpec
from ehcama.buffer import ReplayBatch
from ehcama.config import TrainConfig


class MaxEntropyLearner(Learner):
    """Twin-critic soft actor-critic over any encoder of the registry."""

    def __init__(self, spec: MethodSpec, cfg: TrainConfig, flat_dim: int | None = None) -> None:
        super().__init__(spec, cfg, flat_dim, num_critics=2)
        alpha = cfg.alpha if spec.alpha is None else spec.alpha
        self.adaptive = cfg.adaptive_alpha and alpha > 0
        self.target_entropy = cfg.target_entropy if cfg.target_entropy is not None else -2.0
        log_alpha = torch.tensor(math.log(alpha) if alpha > 0 else 0.0)
        if self.adaptive:
            self.log_alpha = nn.Parameter(log_alpha)
        else:
            self.register_buffer("log_alpha", log_alpha)
        self.entropy_on = alpha > 0

    @property
    def alpha(self) -> Tensor:
        if not self.entropy_on:
            return torch.zeros((), device=self.log_alpha.device)
        return self.log_alpha.detach().exp()

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        groups = super().param_groups()
        if self.adaptive:
            groups["alpha"] = [self.log_alpha]  # type: ignore[list-item]
        return groups

    def critic_target(self, batch: ReplayBatch, generator: torch.Generator | None) -> Tensor:
        """``y = r + gamma * (min_c Q'_c(o', a') - alpha * log p(a' | o'))``, ``(b, N)``, with
        ``a' ~ p`` and ``p`` the target actor or the current policy (:attr:`next_actor`)."""
        with torch.no_grad():
            nh = batch.next_hidden
            next_action, next_logp, _ = self.next_actor.act(batch.next_obs, nh["actor"], generator=generator)
            assert next_logp is not None
            v_next = self.target_q(batch.next_obs, next_action, nh) - self.alpha * next_logp
            return batch.reward + self.cfg.gamma * v_next

    def losses(self, batch: ReplayBatch, generator: torch.Generator | None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        y = self.critic_target(batch, generator)
        critic_loss, qs, prefixes = self.critic_loss(batch, y)
        action, logp, _ = self.actor.act(batch.obs, batch.hidden["actor"], generator=generator)
        assert logp is not None
        actor_loss = (self.alpha * logp - self.policy_q(batch, action, prefixes)).mean()
        losses = {"critic": critic_loss, "actor": actor_loss}
        if self.adaptive:
            losses["alpha"] = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        stats = {"q": qs[0].detach().mean(), "target": y.mean(), "entropy": -logp.detach().mean(), "alpha": self.alpha}
        return losses, stats
