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
        learner: "maxent" (soft actor-critic with twin critics), "ddpg", "a2c" or "maddpg".
        sharing: one network shared by all UAVs (transfers to any N) or one per UAV.
        alpha: entropy temperature override (None: the config's); 0 disables the entropy term.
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
        }


METHODS: dict[str, MethodSpec] = {}


def register(spec: MethodSpec) -> MethodSpec:
    if spec.name in METHODS:
        raise ValueError(f"method {spec.name!r} is registered already")
    if spec.communication and spec.encoder != "hgat":
        raise ValueError(f"method {spec.name!r}: communication needs the hgat encoder")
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
