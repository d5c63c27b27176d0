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

Hidden = dict[str, Tensor]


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
    """Base of the off-policy learners.

    Subclasses build ``self.actor`` and ``self.critics`` and implement :meth:`losses`.
    """

    #: whether the learner trains from the replay buffer (False: on-policy rollouts)
    off_policy: bool = True

    def __init__(self, spec: MethodSpec, cfg: TrainConfig, flat_dim: int | None, num_critics: int) -> None:
        super().__init__()
        self.spec = spec
        self.cfg = cfg
        kind = "graph" if spec.encoder == "hgat" else "flat"
        net = dict(kind=kind, hidden=cfg.hidden, heads=cfg.heads, communication=spec.communication,
                   recurrent=spec.recurrent, flat_dim=flat_dim, relative=cfg.relative_positions,
                   relative_scale=cfg.env.area / cfg.env.obs_range)  # fmt: skip
        self.actor: Actor = build_actor(policy=spec.policy, **net)  # type: ignore[arg-type]
        self.critics = nn.ModuleList([build_critic(**net) for _ in range(num_critics)])  # type: ignore[arg-type]
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)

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
        be stored with the timeslot (SPEC section 2).
        """
        action, _, h_actor = self.actor.act(obs, hidden["actor"], deterministic=False, generator=generator)
        action = self.explore(action, generator)
        new = {"actor": h_actor}
        for i, critic in enumerate(self.critics):
            key = f"critic{i + 1}"
            if critic.hidden_size:  # type: ignore[union-attr]
                new[key] = critic(obs, action, hidden[key])[1]
            else:
                new[key] = hidden[key]
        return action, new

    # ------------------------------------------------------------------ learning
    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters each named loss may reach (disjoint)."""
        return {"critic": list(self.critics.parameters()), "actor": list(self.actor.parameters())}

    def losses(self, batch: ReplayBatch, generator: torch.Generator | None) -> tuple[dict[str, Tensor], dict[str, float]]:
        """Named losses of one minibatch, and scalar statistics to log."""
        raise NotImplementedError

    def update_targets(self) -> None:
        soft_update(self.target_actor, self.actor, self.cfg.tau)
        soft_update(self.target_critics, self.critics, self.cfg.tau)

    def extra_state(self) -> dict[str, Any]:
        """Non-parameter state to checkpoint (none here)."""
        return {}


def q_min(critics: nn.ModuleList, obs: ReconObs, action: Tensor, hidden: Hidden) -> Tensor:
    """``min_c Q_c(o, a, h^Qc)`` over the critics, ``(b, N)``."""
    qs = [c(obs, action, hidden[f"critic{i + 1}"])[0] for i, c in enumerate(critics)]
    return torch.stack(qs).amin(0)
