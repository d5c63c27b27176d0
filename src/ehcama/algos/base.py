"""What every learner shares: networks built from a :class:`MethodSpec`, target copies, soft
updates, named losses over disjoint parameter groups, and acting with hidden-state tracking.

A learner is a loss plus parameter groups (as in TorchRL's objectives): ``losses(batch)``
returns named scalar losses, ``param_groups()`` the parameters each loss may reach; the one
trainer does backward, clipping, optimizer steps and target updates.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

from ehcama.algos.registry import MethodSpec
from ehcama.buffer import ReplayBatch
from ehcama.config import TrainConfig
from ehcama.envs.obs import ReconObs
from ehcama.nn import Actor, build_actor, build_critic
from ehcama.nn.core import CorePrefix

Hidden = dict[str, Tensor]
ACT_DIM = 2
"""Action dimension of a UAV (acceleration in x and y)."""


@contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Parameters of ``modules`` do not require grad inside the block (restored after).

    The actor loss differentiates through the critics with respect to the action only; freezing
    keeps each loss to its own parameters, so one backward over the sum of the losses is exact.
    """
    params = [p for m in modules for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(params, flags, strict=True):
            p.requires_grad_(flag)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target <- (1 - tau) * target + tau * source``, in place, batched over tensors."""
    with torch.no_grad():
        t_params = list(target.parameters())
        s_params = list(source.parameters())
        torch._foreach_lerp_(t_params, s_params, tau)


class Learner(nn.Module):
    """Base of the learners.

    Builds the actor and ``num_critics`` critics from the spec (:meth:`build_critics`), their
    target copies when the learner is off-policy, and the critic-side pieces the off-policy
    learners share (:meth:`critic_loss`, :meth:`policy_q`, :meth:`target_q`); subclasses write
    the target and the actor loss in :meth:`losses`.
    """

    #: whether the learner trains from the replay buffer (False: on-policy rollouts, no targets)
    off_policy: bool = True
    #: whether each UAV's critic reads all UAVs' observations and actions (MADDPG; needs a spec
    #: without parameter sharing)
    centralised_critic: bool = False

    def __init__(self, spec: MethodSpec, cfg: TrainConfig, flat_dim: int | None, num_critics: int) -> None:
        super().__init__()
        self.spec = spec
        self.cfg = cfg
        #: None: networks shared by all UAVs (any N); else one network per UAV, for exactly N
        self.num_agents: int | None = None if spec.sharing else cfg.env.num_uavs
        kind = "graph" if spec.encoder == "hgat" else "flat"
        net = dict(kind=kind, hidden=cfg.hidden, heads=cfg.heads, communication=spec.communication,
                   recurrent=spec.recurrent, flat_dim=flat_dim, relative=cfg.relative_positions,
                   relative_scale=cfg.env.area / cfg.env.obs_range)  # fmt: skip
        self.actor: Actor = build_actor(policy=spec.policy, act_dim=ACT_DIM, num_agents=self.num_agents,  # type: ignore[arg-type]
                                        log_std_bound=cfg.log_std_bound, **net)  # fmt: skip
        self.critics = self.build_critics(net, num_critics)
        if self.off_policy:
            self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
            self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)

    def build_critics(self, net: dict[str, Any], num_critics: int) -> nn.ModuleList:
        """``num_critics`` action-value critics (with separate parameters) on ``net``'s parts."""
        extra = ACT_DIM if self.spec.critic_sees_actions else 0
        return nn.ModuleList(
            [build_critic(uav_extra_dim=extra, act_dim=ACT_DIM, num_agents=self.num_agents,  # type: ignore[arg-type]
                          centralised=self.centralised_critic, **net) for _ in range(num_critics)]  # fmt: skip
        )

    # ------------------------------------------------------------------ hidden states
    @property
    def hidden_sizes(self) -> dict[str, int]:
        """Sizes of the hidden states stored in the replay (actor and every critic)."""
        sizes = {"actor": self.actor.hidden_size}
        for i, critic in enumerate(self.critics):
            sizes[f"critic{i + 1}"] = critic.hidden_size  # type: ignore[union-attr]
        return sizes

    def initial_hidden(self, batch: int, num_uavs: int, device: torch.device) -> Hidden:
        return {k: torch.zeros(batch, num_uavs, s, device=device) for k, s in self.hidden_sizes.items()}

    # ------------------------------------------------------------------ acting
    def explore(self, action: Tensor, generator: torch.Generator | None) -> Tensor:
        """Exploration applied on top of the actor's action while collecting (none here)."""
        return action

    @torch.no_grad()
    def collect(self, obs: ReconObs, hidden: Hidden, generator: torch.Generator | None) -> tuple[Tensor, Hidden]:
        """Exploratory actions for collection, and every network's next hidden state.

        The critics are run on the taken action too, so that their hidden states ``h^Q`` can
        be stored with the timeslot (the paper's Section 4).
        """
        action, _, h_actor = self.actor.act(obs, hidden["actor"], deterministic=False, generator=generator)
        action = self.explore(action, generator)
        new = {"actor": h_actor}
        for i, critic in enumerate(self.critics):
            key = f"critic{i + 1}"
            if critic.hidden_size:  # type: ignore[union-attr]
                new[key] = critic(obs, action, hidden[key], self.critic_extra(action))[1]
            else:
                new[key] = hidden[key]
        return action, new

    def collect_rollout(self, obs: ReconObs, hidden: Hidden, generator: torch.Generator | None) -> tuple[Tensor, Tensor, Hidden]:
        """On-policy learners: ``(action, pre-tanh sample u, next hidden states)`` for a rollout,
        which stores ``u`` so that the update recomputes exactly the behaviour policy's density."""
        raise NotImplementedError(f"method {self.spec.name!r} learns off-policy: it collects into the replay")

    # ------------------------------------------------------------------ critics
    @property
    def next_actor(self) -> Actor:
        """The policy that gives ``a'`` in the critic target (``MethodSpec.critic_target``): the
        target actor, or the current actor (SAC); the target critics evaluate it either way."""
        return self.actor if self.spec.critic_target == "current_policy" else self.target_actor

    def critic_extra(self, joint_action: Tensor) -> Tensor | None:
        """What the critics' encoder sees besides the observation: the actions of all UAVs
        ``(b, N, A)`` when the spec's critic sees the observed UAVs' actions, else None."""
        return joint_action if self.spec.critic_sees_actions else None

    def target_q(self, obs: ReconObs, action: Tensor, hidden: Hidden) -> Tensor:
        """``min_c Q'_c(o, a, h^Qc)`` over the target critics, ``(b, N)``, for the joint action
        ``action`` (one critic: just its value)."""
        return q_min(self.target_critics, obs, action, hidden, self.critic_extra(action))

    def critic_loss(self, batch: ReplayBatch, y: Tensor) -> tuple[Tensor, list[Tensor], list[CorePrefix]]:
        """Sum over the critics of the mean over UAVs and timeslots of ``(y - Q_c(o, a, h))^2``
        at the stored (joint) actions.

        Returns:
            ``(loss, [Q_c (b, N)], [each critic's action-independent part, Critic.prefix])``;
            the prefixes serve :meth:`policy_q` when the encoder does not see actions.
        """
        h, extra = batch.hidden, self.critic_extra(batch.action)
        prefixes = [critic.prefix(critic.encoder(batch.obs, extra), h[f"critic{i + 1}"]) for i, critic in enumerate(self.critics)]
        qs = [
            critic.from_prefix(p, batch.action, h[f"critic{i + 1}"])[0]
            for i, (critic, p) in enumerate(zip(self.critics, prefixes, strict=True))
        ]
        return torch.stack([(q - y).square().mean() for q in qs]).sum(), qs, prefixes

    def policy_q(self, batch: ReplayBatch, action: Tensor, prefixes: list[CorePrefix]) -> Tensor:
        """``min_c Q_c(o, a, h)`` at the current policy's actions ``action (b, N, A)``, the critics
        frozen: the actor loss reaches the critics' action input only.

        Without action inputs to the encoder, the critic loss's ``prefixes`` (the encoded
        observation, its share of the core's input transform and the hidden gates) are reused,
        detached. A critic that sees the observed UAVs' actions (HAMA) re-encodes the
        observation with the current policy's actions of all UAVs, detached there: the gradient
        flows into each UAV's own action through the critic's action encoder, the only way its
        own action enters its critic (the encoder gives the observed UAVs' actions to their
        observers, not to themselves: see :class:`~ehcama.nn.GraphEncoder`), as in MADDPG, where
        agent i's actor loss differentiates ``Q_i`` with respect to ``a_i`` only. Without the
        detach, every UAV's action would be pushed to raise its observers' Q-values as well.
        """
        h = batch.hidden
        with frozen(self.critics):
            if self.spec.critic_sees_actions:
                extra = action.detach()
                prefixes = [critic.prefix(critic.encoder(batch.obs, extra), h[f"critic{i + 1}"])
                            for i, critic in enumerate(self.critics)]  # fmt: skip
            qs = [
                critic.from_prefix(p.detach(), action, h[f"critic{i + 1}"])[0]
                for i, (critic, p) in enumerate(zip(self.critics, prefixes, strict=True))
            ]
        return torch.stack(qs).amin(0)

    # ------------------------------------------------------------------ learning
    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters each named loss may reach (disjoint)."""
        return {"critic": list(self.critics.parameters()), "actor": list(self.actor.parameters())}

    def clip_units(self) -> dict[str, list[list[nn.Parameter]]]:
        """For each parameter group, the sets of parameters whose gradients are clipped to
        ``grad_clip`` by their own global norm: one per critic (twin critics are separate
        networks with separate losses, so one critic's large gradient must not shrink the
        other's), the whole group otherwise."""
        units = {name: [params] for name, params in self.param_groups().items()}
        units["critic"] = [list(critic.parameters()) for critic in self.critics]
        return units

    def losses(self, batch: ReplayBatch, generator: torch.Generator | None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Named losses of one minibatch, and scalar statistics to log (0-d tensors, left on
        the device: the trainer reads them only when it logs them)."""
        raise NotImplementedError

    def update_targets(self) -> None:
        soft_update(self.target_actor, self.actor, self.cfg.tau)
        soft_update(self.target_critics, self.critics, self.cfg.tau)

    def extra_state(self) -> dict[str, Any]:
        """Non-parameter state to checkpoint (none here)."""
        return {}


def q_min(critics: nn.ModuleList, obs: ReconObs, action: Tensor, hidden: Hidden, uav_extra: Tensor | None = None) -> Tensor:
    """``min_c Q_c(o, a, h^Qc)`` over the critics, ``(b, N)`` (``uav_extra``: see :class:`Critic`)."""
    qs = [c(obs, action, hidden[f"critic{i + 1}"], uav_extra)[0] for i, c in enumerate(critics)]
    return torch.stack(qs).amin(0)
