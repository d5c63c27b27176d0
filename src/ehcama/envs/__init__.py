"""The batched cooperative-reconnaissance environment, its metrics, policies and adapters.

The adapters (``ReconParallelEnv``, PettingZoo's ``ParallelEnv``) are imported on first use, so
that ``import ehcama.envs`` does not pay for the libraries they wrap.
"""

from typing import Any

from ehcama.envs.config import ReconConfig
from ehcama.envs.metrics import cfe, episode_metrics, jain_fairness, metrics_from_history
from ehcama.envs.obs import ReconObs
from ehcama.envs.recon import ReconEnv, StepResult, connected_components, resolve_device

__all__ = [
    "ReconConfig",
    "ReconEnv",
    "ReconObs",
    "ReconParallelEnv",
    "StepResult",
    "cfe",
    "connected_components",
    "episode_metrics",
    "jain_fairness",
    "metrics_from_history",
    "resolve_device",
]

_ADAPTERS = {"ReconParallelEnv": "ehcama.envs.pettingzoo_env"}


def __getattr__(name: str) -> Any:
    if name in _ADAPTERS:
        import importlib

        return getattr(importlib.import_module(_ADAPTERS[name]), name)
    raise AttributeError(f"module 'ehcama.envs' has no attribute {name!r}")
