"""The reconnaissance scenario as a BenchMARL task (needs ``pip install 'ehcama[benchmarl]'``).

In the style of BenchMARL's VMAS task (``benchmarl.environments.vmas.common``): a
:class:`ReconTaskClass` that builds :class:`ehcama.envs.torchrl.ReconTorchRLEnv` and a
:class:`ReconTask` enum, with :class:`TaskConfig` mirroring :class:`ehcama.envs.ReconConfig`::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig
    from ehcama.envs.benchmarl import ReconTask

    experiment = Experiment(
        task=ReconTask.RECON.get_task(config={"num_uavs": 20}),   # or .get_from_yaml()
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=ExperimentConfig.get_from_yaml(),
    )
    experiment.run()

One group, ``"agents"``, observing the flat vector; the horizon truncates (BenchMARL's
``max_steps`` is the horizon). The episode metrics of the episodes that ended in a collected
batch are logged as ``collection/episode/<metric>``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from benchmarl.environments.common import Task, TaskClass
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase

from ehcama.envs.config import ReconConfig
from ehcama.envs.torchrl import EPISODE_METRICS, GROUP, ReconTorchRLEnv

_DEFAULTS = ReconConfig()


@dataclass
class TaskConfig:
    """The task's configuration: every field of :class:`ehcama.envs.ReconConfig`, same
    defaults (the paper's), and the same validation when the env is built."""

    num_uavs: int = _DEFAULTS.num_uavs
    num_pois: int = _DEFAULTS.num_pois
    area: float = _DEFAULTS.area
    horizon: int = _DEFAULTS.horizon
    v_max: float = _DEFAULTS.v_max
    acc: float = _DEFAULTS.acc
    recon_range: float = _DEFAULTS.recon_range
    obs_range: float = _DEFAULTS.obs_range
    comm_range: float = _DEFAULTS.comm_range
    e_hover: float = _DEFAULTS.e_hover
    e_move: float = _DEFAULTS.e_move
    eta1: float = _DEFAULTS.eta1
    eta2: float = _DEFAULTS.eta2
    boundary: str = _DEFAULTS.boundary
    share_scope: str = _DEFAULTS.share_scope
    poi_layout: str = _DEFAULTS.poi_layout
    poi_clusters: int = _DEFAULTS.poi_clusters
    poi_cluster_std: float = _DEFAULTS.poi_cluster_std
    flat_uavs: int = _DEFAULTS.flat_uavs
    flat_pois: int = _DEFAULTS.flat_pois

    def recon_config(self) -> ReconConfig:
        return ReconConfig.from_dict(asdict(self))


assert {f.name for f in fields(TaskConfig)} == {f.name for f in fields(ReconConfig)}, "TaskConfig must mirror ReconConfig"


class ReconTaskClass(TaskClass):
    """Builds the batched TorchRL env of the task (continuous actions only)."""

    def recon_config(self) -> ReconConfig:
        """The task's scenario; an unknown or bad field gets ReconConfig's one-line error."""
        return ReconConfig.from_dict(dict(self.config))

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError("the ehcama recon task has continuous actions only")
        config = self.recon_config()
        return lambda: ReconTorchRLEnv(copy.deepcopy(config), num_envs=num_envs, device=device, seed=seed)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return self.recon_config().horizon

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return {GROUP: list(env.group_map[GROUP])}

    def state_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()
        return Composite({GROUP: spec[GROUP]})  # the group's observation only: what the models read

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    @staticmethod
    def env_name() -> str:
        return "ehcama"

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """Means of the episode metrics over the episodes that ended in ``batch``."""
        done = batch.get(("next", "done")).squeeze(-1)
        if not bool(done.any()):
            return {}
        episode = batch.get(("next", "episode"))
        return {f"collection/episode/{m}": float(episode.get(m).squeeze(-1)[done].to(torch.float32).mean()) for m in EPISODE_METRICS}


class ReconTask(Task):
    """The ehcama tasks: ``RECON``, the cooperative reconnaissance scenario."""

    RECON = None

    @staticmethod
    def associated_class() -> type[ReconTaskClass]:
        return ReconTaskClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with :class:`TaskConfig`'s defaults, or the fields of the YAML file at ``path``
        (BenchMARL keeps its own tasks' YAML inside its package; this one has none there)."""
        if path is None:
            return self.get_task(config=asdict(TaskConfig()))
        from benchmarl.utils import _read_yaml_config

        return self.get_task(config=asdict(TaskConfig(**_read_yaml_config(path))))
