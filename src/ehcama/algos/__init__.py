"""Learners and the method registry (the paper's Section 4 and Table 1)."""

from __future__ import annotations

from collections.abc import Callable

from ehcama.algos.a2c import AdvantageActorCritic
from ehcama.algos.base import Learner
from ehcama.algos.ddpg import DeterministicLearner
from ehcama.algos.maddpg import MADDPGLearner
from ehcama.algos.maxent import MaxEntropyLearner
from ehcama.algos.registry import METHODS, MethodSpec, get_method, register
from ehcama.config import TrainConfig

__all__ = [
    "LEARNERS", "METHODS", "AdvantageActorCritic", "DeterministicLearner", "Learner", "MaxEntropyLearner", "MethodSpec",
    "build_learner", "get_method", "register",
]  # fmt: skip

LEARNERS: dict[str, Callable[[MethodSpec, TrainConfig, int | None], Learner]] = {
    "maxent": MaxEntropyLearner,
    "ddpg": DeterministicLearner,
    "a2c": AdvantageActorCritic,
    "maddpg": MADDPGLearner,
}
"""The learner class of each ``MethodSpec.learner``."""


def build_learner(cfg: TrainConfig) -> Learner:
    """The learner of ``cfg.method``, with networks sized for ``cfg``."""
    spec = get_method(cfg.method)
    flat_dim = cfg.env.flat_dim if spec.obs_mode == "flat" else None
    if spec.learner not in LEARNERS:
        raise ValueError(f"method {spec.name!r}: learner {spec.learner!r} is not implemented")
    return LEARNERS[spec.learner](spec, cfg, flat_dim)
