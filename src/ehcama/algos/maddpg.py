"""MADDPG: DDPG-style learning with one actor and one centralised critic per UAV (the paper's Table 1).

The networks are the DDPG baseline's (flat MLPs, no recurrence), but without parameter sharing:
UAV i has its own actor ``mu_i(o_i)`` and its own critic ``Q_i(o_1..o_N, a_1..a_N)`` on the
observations and actions of ALL UAVs (:class:`~ehcama.nn.PerAgentLinear` layers, all N networks
in one batched product). The learning is :class:`DeterministicLearner`'s, unchanged:

- Target: ``y_i = r_i + gamma * Q'_i(o', mu'_1(o'_1), .., mu'_N(o'_N))`` (no done mask: the
  horizon truncates).
- Critic loss: the mean over UAVs and timeslots of ``(y_i - Q_i(o, a_1..a_N))^2`` at the stored
  joint action.
- Actor loss: ``-Q_i(o, a_1, .., mu_i(o_i), .., a_N)`` for every i at once, with the other UAVs'
  actions from the replay and UAV i's from its current actor (:func:`policy_joint_actions`),
  the critics frozen.
- Exploration: Gaussian noise, as DDPG.
- Gradient clipping: each UAV's actor and each UAV's critic by its own gradient norm
  (:func:`~ehcama.nn.per_agent.clip_grad_norm_per_agent_`), as N separate networks would be.

The networks exist for exactly the N UAVs of ``cfg.env.num_uavs``; they do not transfer.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ehcama.algos.ddpg import DeterministicLearner
from ehcama.algos.registry import MethodSpec
from ehcama.buffer import ReplayBatch
from ehcama.config import TrainConfig
from ehcama.nn.core import CorePrefix
from ehcama.nn.per_agent import PerAgentParams


def policy_joint_actions(replay_action: Tensor, policy_action: Tensor) -> Tensor:
    """The joint action each UAV's critic evaluates in the actor loss.

    Args:
        replay_action: ``(B, N, A)`` the stored actions of all UAVs.
        policy_action: ``(B, N, A)`` the current actors' actions.

    Returns:
        ``(B, N, N, A)``: row i (critic i) holds UAV i's action from ``policy_action`` and every
        other UAV's from ``replay_action``, so ``Q_i``'s gradient reaches actor i only.
    """
    assert replay_action.shape == policy_action.shape and replay_action.dim() == 3, (
        f"policy_joint_actions: need two (B, N, A) tensors, got {tuple(replay_action.shape)}, {tuple(policy_action.shape)}"
    )
    n = replay_action.shape[1]
    own = torch.eye(n, dtype=torch.bool, device=replay_action.device).view(1, n, n, 1)
    return torch.where(own, policy_action.unsqueeze(1), replay_action.unsqueeze(1))


class MADDPGLearner(DeterministicLearner):
    """:class:`DeterministicLearner` with per-UAV networks and centralised critics."""

    centralised_critic = True

    def __init__(self, spec: MethodSpec, cfg: TrainConfig, flat_dim: int | None = None) -> None:
        if spec.sharing or spec.encoder != "flat" or spec.recurrent:
            raise ValueError(
                f"method {spec.name!r}: the maddpg learner needs per-UAV networks (sharing=False) on the flat encoder "
                "without recurrence"
            )
        super().__init__(spec, cfg, flat_dim)

    def clip_units(self) -> dict[str, list[list[nn.Parameter]]]:
        """Every UAV's actor and every UAV's critic on its own: the N networks of a group are
        rows of the same tensors (:class:`~ehcama.nn.per_agent.PerAgentParams`)."""
        n = self.cfg.env.num_uavs
        return {"actor": [PerAgentParams(self.actor.parameters(), n)],
                "critic": [PerAgentParams(critic.parameters(), n) for critic in self.critics]}  # fmt: skip

    def policy_q(self, batch: ReplayBatch, action: Tensor, prefixes: list[CorePrefix]) -> Tensor:
        """``Q_i(o, a_1, .., mu_i(o_i), .., a_N)`` for every UAV i, ``(b, N)``, critics frozen."""
        return super().policy_q(batch, policy_joint_actions(batch.action, action), prefixes)
