"""The method registry: each named method of the paper is a preset of shared parts.

A :class:`MethodSpec` names the parts (encoder, recurrence, communication, policy head, learner,
sharing, critic) and Table 1 of the paper is read off these specs, never written by hand.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

EncoderKind = Literal["hgat", "flat"]
PolicyKind = Literal["gaussian", "deterministic"]
LearnerKind = Literal["maxent", "ddpg", "a2c", "maddpg"]
CriticTarget = Literal["target_actor", "current_policy"]
ON_POLICY_LEARNERS = frozenset({"a2c"})
"""The learners that train from on-policy rollouts (no replay, no critic target). The learner
classes live in ``ehcama.algos``, which imports this module, so the registry cannot ask them;
``tests/algos/test_methods.py`` checks this set against every class's ``off_policy``."""


@dataclass(frozen=True)
class MethodSpec:
    """The parts a method is made of.

    Attributes:
        name: registry key (``ehcama train --method NAME``).
        encoder: "hgat" (graph attention over the observation graph) or "flat" (MLP on the
            flat padded vector).
        recurrent: GRU core with hidden states stored in the replay, or a memoryless layer.
        communication: second HGAT layer over the communication graph (hgat only).
        policy: "gaussian" (tanh-squashed, stochastic) or "deterministic" (tanh, with Gaussian
            exploration noise).
        learner: "maxent" (soft actor-critic with twin critics), "ddpg" (deterministic actor,
            one critic), "a2c" or "maddpg".
        sharing: one network shared by all UAVs (transfers to any N) or one per UAV.
        alpha: entropy temperature override (None: the config's); 0 disables the entropy term.
        critic_sees_actions: the critic's graph encoder also sees the actions of the UAVs each
            UAV observes (HAMA): every UAV's action is appended to its local state, so a UAV's
            critic attends over its observed neighbours' actions (hgat only).
        critic_target: which policy gives the next action ``a'`` (and, with an entropy term,
            ``log pi(a' | o')``) in the critic target of an off-policy learner:
            ``"target_actor"`` (the slowly moving copy: the EHCAMA paper's ``a' ~ pi'``, and
            DDPG's and MADDPG's ``mu'``) or ``"current_policy"`` (Haarnoja et al.'s SAC:
            ``a' ~ pi(.|o')`` with the current actor; only the critics have target copies in
            their use). None for on-policy learners, which have no such target.
        summary: one line on how it differs from EHCAMA.
    """

    name: str
    encoder: EncoderKind
    recurrent: bool
    communication: bool
    policy: PolicyKind
    learner: LearnerKind
    sharing: bool = True
    alpha: float | None = None
    critic_sees_actions: bool = False
    critic_target: CriticTarget | None = "target_actor"
    summary: str = ""

    @property
    def entropy(self) -> bool:
        """Whether the objective has an entropy term (Table 1's E column)."""
        return self.learner == "maxent" and self.alpha != 0.0

    @property
    def hgat(self) -> bool:
        return self.encoder == "hgat"

    @property
    def obs_mode(self) -> Literal["graph", "flat"]:
        """What the environment must return for this method."""
        return "graph" if self.encoder == "hgat" else "flat"

    def table_row(self) -> dict[str, object]:
        """The method's row of Table 1."""
        return {
            "policy": "stochastic" if self.policy == "gaussian" else "deterministic",
            "entropy": self.entropy,
            "hgat": self.hgat,
            "sharing": self.sharing,
            "recurrent": self.recurrent,
            "communication": self.communication,
            "critic_target": self.critic_target,
        }


METHODS: dict[str, MethodSpec] = {}


def register(spec: MethodSpec) -> MethodSpec:
    if spec.name in METHODS:
        raise ValueError(f"method {spec.name!r} is registered already")
    if spec.communication and spec.encoder != "hgat":
        raise ValueError(f"method {spec.name!r}: communication needs the hgat encoder")
    if spec.critic_sees_actions and spec.encoder != "hgat":
        # the flat vector has no per-neighbour slot to put an observed UAV's action in
        raise ValueError(f"method {spec.name!r}: critic_sees_actions needs the hgat encoder")
    if spec.critic_sees_actions and spec.communication:
        # the communication layer would hand a UAV's own action back to it through its
        # neighbours' messages, a path the actor loss does not detach
        raise ValueError(f"method {spec.name!r}: critic_sees_actions needs communication=False")
    on_policy = spec.learner in ON_POLICY_LEARNERS
    if spec.critic_target not in ((None,) if on_policy else ("target_actor", "current_policy")):
        accepted = "None (an on-policy learner has no critic target)" if on_policy else "'target_actor', 'current_policy'"
        raise ValueError(f"method {spec.name!r}: critic_target must be {accepted}, got {spec.critic_target!r}")
    METHODS[spec.name] = spec
    return spec


def get_method(name: str) -> MethodSpec:
    """The spec of a registered method, or a ValueError listing the accepted names."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {name!r}") from None


register(MethodSpec(
    name="ehcama", encoder="hgat", recurrent=True, communication=True, policy="gaussian", learner="maxent",
    summary="the method: HGAT over observation and communication graphs, GRU memory, "
            "max-entropy twin-critic off-policy learning",
))  # fmt: skip
register(MethodSpec(
    name="variant-a", encoder="hgat", recurrent=True, communication=True, policy="gaussian", learner="maxent",
    alpha=0.0, summary="EHCAMA with the entropy term disabled (alpha = 0)",
))  # fmt: skip
register(MethodSpec(
    name="dhcama", encoder="hgat", recurrent=True, communication=True, policy="deterministic", learner="ddpg",
    summary="EHCAMA's networks with a deterministic tanh actor, one critic and DDPG-style learning "
            "with Gaussian exploration noise",
))  # fmt: skip
register(MethodSpec(
    name="ddpg", encoder="flat", recurrent=False, communication=False, policy="deterministic", learner="ddpg",
    summary="DDPG: shared MLP actor and critic on the flat observation vector, Gaussian exploration noise",
))  # fmt: skip
register(MethodSpec(
    name="sac", encoder="flat", recurrent=False, communication=False, policy="gaussian", learner="maxent",
    critic_target="current_policy",
    summary="SAC (Haarnoja et al.): shared MLP actor and twin critics on the flat observation vector, alpha from "
            "the config, a' sampled from the current policy in the critic target",
))  # fmt: skip
register(MethodSpec(
    name="hama", encoder="hgat", recurrent=False, communication=False, policy="deterministic", learner="ddpg",
    critic_sees_actions=True,
    summary="HAMA: HGAT actor and critic over the observation graph only (no GRU, no communication); "
            "the critic also sees the observed UAVs' actions",
))  # fmt: skip
register(MethodSpec(
    name="variant-b", encoder="hgat", recurrent=True, communication=True, policy="gaussian", learner="a2c",
    critic_target=None,
    summary="EHCAMA's backbone and squashed-Gaussian actor trained on-policy: advantage actor-critic "
            "with GAE and a state-value critic, no replay, no target networks, no entropy term",
))  # fmt: skip
register(MethodSpec(
    name="maddpg", encoder="flat", recurrent=False, communication=False, policy="deterministic", learner="maddpg",
    sharing=False,
    summary="MADDPG: one MLP actor and one centralised critic per UAV (no sharing: fixed N), the critic on all "
            "UAVs' flat observations and actions",
))  # fmt: skip
