"""The batched cooperative-reconnaissance environment, its metrics, policies and adapters."""

from ehcama.envs.config import ReconConfig
from ehcama.envs.metrics import cfe, episode_metrics, jain_fairness, metrics_from_history
from ehcama.envs.obs import ReconObs
from ehcama.envs.recon import ReconEnv, StepResult, connected_components, resolve_device

__all__ = [
    "ReconConfig",
    "ReconEnv",
    "ReconObs",
    "StepResult",
    "cfe",
    "connected_components",
    "episode_metrics",
    "jain_fairness",
    "metrics_from_history",
    "resolve_device",
]
