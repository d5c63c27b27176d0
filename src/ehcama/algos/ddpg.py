"""DDPG-style deterministic off-policy learning (DHCAMA, DDPG, HAMA): the paper's Table 1.

The same networks as any spec, with a deterministic tanh actor ``mu`` and ONE critic: this is
DDPG, not TD3 (no twin critics, no target-policy smoothing, no delayed actor updates).

- Critic loss: the mean over UAVs and timeslots of ``(y - Q(o, a, h^Q))^2`` at the stored
  (joint) actions, with ``y = r + gamma * Q'(o', mu'(o', h'^pi), h'^Q)`` from the target actor and
  critic at the stored next hidden states ``h'``. The horizon truncates, so ``y`` always
  bootstraps (no done mask), as in the max-entropy learner.
- Actor loss: ``-Q(o, mu(o, h^pi), h^Q)`` with the critic frozen.
- Exploration while collecting: ``clip(mu + N(0, exploration_noise^2), -1, 1)``.

With ``MethodSpec.critic_sees_actions`` (HAMA) the critic's encoder also sees every UAV's
action, so each UAV's critic attends over the actions of the UAVs it observes: the stored joint
actions in the critic loss, the target actor's in the target, and the current actor's in the
actor loss (see :meth:`Learner.policy_q` for where that gradient flows).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ehcama.algos.base import Learner
from ehcama.algos.registry import MethodSpec
from ehcama.buffer import ReplayBatch
from ehcama.config import TrainConfig
from ehcama.nn import gaussian_exploration


class DeterministicLearner(Learner):
    """Single-critic deterministic actor-critic (DDPG) over any encoder of the registry."""

    def __init__(self, spec: MethodSpec, cfg: TrainConfig, flat_dim: int | None = None) -> None:
        if spec.policy != "deterministic":
            raise ValueError(f"method {spec.name!r}: the ddpg learner needs a deterministic policy, got {spec.policy!r}")
        super().__init__(spec, cfg, flat_dim, num_critics=1)

    def explore(self, action: Tensor, generator: torch.Generator | None) -> Tensor:
        """Gaussian exploration noise of std ``cfg.exploration_noise``, clipped to [-1, 1]."""
        return gaussian_exploration(action, self.cfg.exploration_noise, generator)

    def critic_target(self, batch: ReplayBatch) -> Tensor:
        """``y = r + gamma * Q'(o', mu'(o', h'^pi), h'^Q)``, ``(b, N)`` (``mu'``: :attr:`next_actor`,
        the target actor for every registered method)."""
        with torch.no_grad():
            nh = batch.next_hidden
            next_action = self.next_actor.act(batch.next_obs, nh["actor"])[0]
            return batch.reward + self.cfg.gamma * self.target_q(batch.next_obs, next_action, nh)

    def losses(self, batch: ReplayBatch, generator: torch.Generator | None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        y = self.critic_target(batch)
        critic_loss, qs, prefixes = self.critic_loss(batch, y)
        action = self.actor.act(batch.obs, batch.hidden["actor"])[0]
        actor_loss = -self.policy_q(batch, action, prefixes).mean()
        stats = {"q": qs[0].detach().mean(), "target": y.mean()}
        return {"critic": critic_loss, "actor": actor_loss}, stats
