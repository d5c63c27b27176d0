"""Peer methods: today's standard MARL baselines, trained through BenchMARL, beside the paper's.

``benchmarl-mappo``, ``benchmarl-ippo`` and ``benchmarl-masac`` are BenchMARL 1.5's MAPPO, IPPO
and MASAC with BenchMARL's own default configurations (``*Config.get_from_yaml()``) and MLP
models (``MlpConfig.get_from_yaml()`` for the policy and the critic), nothing tuned, on the
:mod:`ehcama.envs.benchmarl` task (the flat observation). A peer trial trains for the same number
of environment steps as the grid's other methods (``ceil(episodes / num_envs) * num_envs *
horizon`` of its training config); what is changed from BenchMARL's experiment defaults is only
that budget (the number of iterations, and the frames per batch shrunk from BenchMARL's 6,000
so that whole batches fit the budget, see :func:`_batches`), the devices, the seed, and no loggers, rendering, BenchMARL-side
evaluation or checkpoints; and in the ``smoke`` preset (tests, seconds) a few optimizer steps
per batch (:data:`SMOKE_OVERRIDES`) instead of BenchMARL's 45 minibatch passes or 1,000 steps,
which take a minute per batch on a CPU. Its policy is saved in the trial's ``run/`` directory and evaluated by
:func:`ehcama.evaluation.run_episodes` on the same episodes and seeds as every other method
(mean action: BenchMARL's deterministic mode).

A peer run directory holds ``peer.json`` (the trial's config, the BenchMARL configs, versions,
frames trained, wall time) and ``policy.pt`` (the policy's state dict, loaded with
``weights_only=True``). An interrupted peer trial trains again from the start (BenchMARL's own
checkpoints are not used).
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from ehcama import __version__
from ehcama.config import TrainConfig
from ehcama.envs.obs import ReconObs
from ehcama.envs.recon import ReconEnv, resolve_device
from ehcama.io import atomic_write, atomic_write_json
from ehcama.machine import describe_machine

PEERS: dict[str, str] = {"benchmarl-mappo": "mappo", "benchmarl-ippo": "ippo", "benchmarl-masac": "masac"}
"""Peer method name -> BenchMARL algorithm."""

SMOKE_OVERRIDES: dict[str, Any] = {"on_policy_n_minibatch_iters": 1, "on_policy_minibatch_size": 100,
                                   "off_policy_n_optimizer_steps": 4, "off_policy_train_batch_size": 32}
"""BenchMARL experiment fields replaced in the ``smoke`` preset only."""

PEER_FILE = "peer.json"
POLICY_FILE = "policy.pt"
_STAND_IN = "sac"
"""The registered method whose training config a peer trial takes its scenario and budget from
(a flat-observation method; its learning fields are unused)."""


def is_peer(method: str) -> bool:
    return method in PEERS


def base_config(peer_config: dict[str, Any]) -> TrainConfig:
    """The scenario, seed, budget and device of a peer trial's config dict."""
    return TrainConfig.from_dict({**peer_config, "method": _STAND_IN})


def env_steps(cfg: TrainConfig) -> int:
    """Environment steps (timeslots of one env) a run of ``cfg`` trains for: the trainer's
    collection envs run in lockstep, so the episodes round up to a multiple of ``num_envs``."""
    return math.ceil(cfg.episodes / cfg.num_envs) * cfg.num_envs * cfg.env.horizon


def _import_benchmarl() -> Any:
    try:
        import benchmarl.algorithms as algorithms
    except ImportError:
        raise ValueError("the benchmarl-* peer methods need BenchMARL: pip install 'ehcama[benchmarl]'") from None
    return algorithms


def _batches(frames: int, default_batch: int, n_envs: int) -> tuple[int, int]:
    """(frames per batch, iterations) that collect ``frames`` in as many batches as BenchMARL's
    default batch size needs, each a multiple of its ``n_envs`` envs: BenchMARL itself would
    round the budget up to whole default batches (18,000 frames for a 12,800-frame budget);
    this trains within ``n_envs`` frames per batch below the budget (12,780), never above."""
    iters = max(1, math.ceil(frames / default_batch))
    batch = max(n_envs, frames // iters // n_envs * n_envs)
    return batch, iters


def _configs(algorithm: str) -> tuple[Any, Any, Any]:
    algorithms = _import_benchmarl()
    from benchmarl.experiment import ExperimentConfig
    from benchmarl.models import MlpConfig

    algo_cls = {"mappo": algorithms.MappoConfig, "ippo": algorithms.IppoConfig, "masac": algorithms.MasacConfig}[algorithm]
    return algo_cls.get_from_yaml(), MlpConfig.get_from_yaml(), ExperimentConfig.get_from_yaml()


def _experiment(peer: str, cfg: TrainConfig, frames: int, save_folder: Path) -> Any:
    """A BenchMARL experiment of ``peer`` on ``cfg``'s scenario and seed, ``frames`` env steps."""
    _import_benchmarl()  # first: its one-line error when BenchMARL is missing
    from benchmarl.experiment import Experiment

    from ehcama.envs.benchmarl import ReconTask

    algo, model, exp_cfg = _configs(PEERS[peer])
    device = str(resolve_device(cfg.device))
    exp_cfg.max_n_frames = None
    on_batch, on_iters = _batches(frames, exp_cfg.on_policy_collected_frames_per_batch, exp_cfg.on_policy_n_envs_per_worker)
    off_batch, off_iters = _batches(frames, exp_cfg.off_policy_collected_frames_per_batch, exp_cfg.off_policy_n_envs_per_worker)
    exp_cfg.on_policy_collected_frames_per_batch, exp_cfg.off_policy_collected_frames_per_batch = on_batch, off_batch
    exp_cfg.max_n_iters = on_iters if algo.on_policy() else off_iters
    exp_cfg.sampling_device = exp_cfg.train_device = exp_cfg.buffer_device = device
    exp_cfg.loggers, exp_cfg.create_json, exp_cfg.render = [], False, False
    exp_cfg.evaluation, exp_cfg.checkpoint_at_end, exp_cfg.checkpoint_interval = False, False, 0
    exp_cfg.save_folder = str(save_folder)
    if cfg.preset == "smoke":
        for name, value in SMOKE_OVERRIDES.items():
            setattr(exp_cfg, name, value)
    critic = model  # BenchMARL's default critic model is the same MLP config
    task = ReconTask.RECON.get_task(config=cfg.env.to_dict())  # type: ignore[attr-defined]
    experiment = Experiment(task=task, algorithm_config=algo, model_config=model, critic_model_config=critic,
                            seed=cfg.seed, config=exp_cfg)  # fmt: skip
    # the save folder is a temporary directory, removed after training: not recorded
    recorded = {**asdict(exp_cfg), "save_folder": None}
    return experiment, {"algorithm": asdict(algo), "model": asdict(model), "critic_model": asdict(critic),
                        "experiment": recorded}  # fmt: skip


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: getattr(o, "__name__", str(o))))


def train_peer(peer: str, config: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """Train ``peer`` for the budget of ``config`` into ``run_dir``, or reuse a finished run.

    Returns ``{"train_episodes", "train_wall_s", "train_env_steps"}`` like :func:`ehcama.train.train`.
    """
    run_dir = Path(run_dir)
    record = read_peer(run_dir) if (run_dir / PEER_FILE).is_file() else None
    if record is not None and record.get("config") == config and (run_dir / POLICY_FILE).is_file():
        return record["result"]
    cfg = base_config(config)
    frames = env_steps(cfg)
    _import_benchmarl()  # before anything is written
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=run_dir, prefix=".benchmarl-") as tmp:
        experiment, configs = _experiment(peer, cfg, frames, Path(tmp))
        experiment.run()
        trained = int(experiment.total_frames)
        state = {k: v.detach().cpu() if isinstance(v, torch.Tensor) else v for k, v in experiment.policy.state_dict().items()}
    wall = time.perf_counter() - start
    atomic_write(run_dir / POLICY_FILE, lambda h: torch.save(state, h))
    import benchmarl

    result = {"train_episodes": trained // cfg.env.horizon, "train_wall_s": round(wall, 1), "train_env_steps": trained}
    atomic_write_json(run_dir / PEER_FILE, {
        "peer": peer, "config": config, "benchmarl_configs": _jsonable(configs), "result": result,
        "version": __version__, "benchmarl": benchmarl.__version__, "torch": torch.__version__,
        "machine": describe_machine(resolve_device(cfg.device)),
    })  # fmt: skip
    return result


def read_peer(run_dir: Path) -> dict[str, Any]:
    """The ``peer.json`` of a peer run directory, with one-line errors."""
    path = Path(run_dir) / PEER_FILE
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{run_dir} is not a peer run directory ({path.name}: {exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict) or data.get("peer") not in PEERS or not isinstance(data.get("config"), dict):
        raise ValueError(f"{path} is not a peer run record (accepted peers: {', '.join(PEERS)})")
    return data


def peer_run_dir(path: Path) -> Path | None:
    """The peer run directory at ``path`` (a run directory or its trial directory), or None."""
    for candidate in (Path(path), Path(path) / "run"):
        if (candidate / PEER_FILE).is_file():
            return candidate
    return None


class PeerController:
    """Drives a :class:`ReconEnv` with a BenchMARL policy (its deterministic action) on the
    flat observation, as one ``"agents"`` group."""

    obs_mode = "flat"

    def __init__(self, policy: Any, num_uavs: int) -> None:
        self.policy = policy
        self.num_uavs = num_uavs

    def reset(self, env: ReconEnv) -> None:
        if env.config.num_uavs != self.num_uavs:
            raise ValueError(f"this peer policy was trained with {self.num_uavs} UAVs; it runs only with them, not {env.config.num_uavs}")
        self.policy.to(env.device)

    @torch.no_grad()
    def act(self, obs: ReconObs, env: ReconEnv) -> torch.Tensor:
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        B, N = obs.batch_size, obs.num_uavs
        td = TensorDict({"agents": TensorDict({"observation": obs.flat}, batch_size=(B, N))}, batch_size=(B,), device=env.device)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.policy(td)
        return out.get(("agents", "action"))


def load_peer_controller(path: Path, device: str | torch.device = "cpu") -> tuple[TrainConfig, PeerController, str]:
    """(scenario config, controller, peer name) of a peer run or trial directory."""
    run_dir = peer_run_dir(path)
    if run_dir is None:
        raise ValueError(f"{path} is not a peer run directory (no {PEER_FILE})")
    record = read_peer(run_dir)
    cfg = base_config(record["config"])
    cfg = TrainConfig.from_dict({**cfg.to_dict(), "device": str(device)})
    with tempfile.TemporaryDirectory(prefix="ehcama-peer-") as tmp:
        experiment, _ = _experiment(record["peer"], cfg, cfg.env.horizon, Path(tmp))  # rebuilds the same networks
        policy = experiment.policy
    try:
        state = torch.load(run_dir / POLICY_FILE, map_location=device, weights_only=True)
        policy.load_state_dict(state)
    except FileNotFoundError:
        raise ValueError(f"{run_dir} has no {POLICY_FILE}: the peer run did not finish") from None
    except Exception as exc:  # a truncated file, pickled objects, or other networks
        first = " ".join(str(exc).split())[:160]
        raise ValueError(f"{run_dir / POLICY_FILE} cannot be loaded as the {record['peer']} policy ({type(exc).__name__}: {first})") from None
    policy.eval()
    return cfg, PeerController(policy, cfg.env.num_uavs), record["peer"]
