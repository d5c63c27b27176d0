"""A trained policy as a controller, and loading one from a run directory."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ehcama import __version__
from ehcama.algos import Learner, build_learner, get_method
from ehcama.config import TrainConfig
from ehcama.envs.obs import ReconObs
from ehcama.envs.recon import ReconEnv
from ehcama.io import load_checkpoint, save_checkpoint
from ehcama.nn import Actor

log = logging.getLogger(__name__)


class AgentController:
    """Drives a :class:`ReconEnv` with a trained actor, at any team size if it is shared.

    Hidden states are zero at the start of each episode: they are reset for every env whose
    timeslot counter is 0 (just reset, or auto-reset at the horizon).

    Args:
        actor: the policy network.
        obs_mode: the observation form the actor reads ("graph" or "flat").
        deterministic: the mean action ``tanh(mu)`` (True) or a sample.
        seed: seed of the sampling generator.
    """

    def __init__(self, actor: Actor, obs_mode: str = "graph", deterministic: bool = True, seed: int = 0) -> None:
        self.actor = actor
        self.obs_mode = obs_mode
        self.deterministic = deterministic
        self.seed = seed
        self.hidden: Tensor | None = None
        self.generator: torch.Generator | None = None

    def reset(self, env: ReconEnv) -> None:
        self.hidden = torch.zeros(env.num_envs, env.config.num_uavs, self.actor.hidden_size, device=env.device)
        self.generator = torch.Generator(device=env.device).manual_seed(self.seed)
        self.actor.to(env.device)

    @torch.no_grad()
    def act(self, obs: ReconObs, env: ReconEnv) -> Tensor:
        if self.hidden is None or self.hidden.shape[:2] != (env.num_envs, env.config.num_uavs):
            self.reset(env)
        assert self.hidden is not None
        fresh = (env.t == 0).view(-1, 1, 1)
        h = torch.where(fresh, torch.zeros_like(self.hidden), self.hidden)
        action, _, self.hidden = self.actor.act(obs, h, deterministic=self.deterministic, generator=self.generator)
        return action


def read_run_config(run_dir: Path) -> TrainConfig:
    """The resolved config of a run directory, with a one-line error when it is not one."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a run directory (no config.json)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict) or "config" not in data:
        raise ValueError(f"{path} has no 'config' entry: not written by ehcama train")
    major = str(data.get("version", "0")).split(".")[0]
    if major != __version__.split(".")[0]:
        raise ValueError(f"{run_dir} was written by ehcama {data.get('version')}, incompatible with {__version__}")
    return TrainConfig.from_dict(data["config"])


def load_learner(run_dir: Path, checkpoint: str = "checkpoints/last.pt", device: str | torch.device = "cpu") -> tuple[TrainConfig, Learner, dict[str, Any]]:
    """Config, learner with its trained weights, and the raw checkpoint (``checkpoint``: its path
    in the run directory) of a run directory."""
    cfg = read_run_config(run_dir)
    learner = build_learner(cfg).to(device)
    payload = _load_into(learner, "learner", run_dir, Path(run_dir) / checkpoint, f"checkpoint {checkpoint}", cfg, device)
    learner.eval()
    return cfg, learner, payload


def _load_into(module: torch.nn.Module, key: str, run_dir: Path, file: Path, what: str, cfg: TrainConfig,
               device: str | torch.device) -> dict[str, Any]:  # fmt: skip
    """Load ``payload[key]`` of ``file`` (``what``: the checkpoint or ``policy.pt`` of ``run_dir``,
    written with ``cfg``) into ``module``; returns the payload. One-line errors."""
    payload = load_checkpoint(file, map_location=device)
    if not cfg.same_run(payload.get("config")):
        raise ValueError(f"{run_dir}: {what} was written with a different config than config.json")
    try:
        module.load_state_dict(payload[key])
    except (RuntimeError, KeyError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise ValueError(f"{run_dir}: {what} does not match the networks of its config ({first})") from None
    return payload


class NoTrainedPolicy(ValueError):
    """A run directory with neither its last checkpoint nor ``policy.pt``."""


POLICY_FILE = "policy.pt"
"""A finished run's trained policy alone: the actor's weights (under 1 MB at d = 64), what
evaluation and transfer need. Kept where the checkpoints (tens to hundreds of MB: the replay)
are not, such as an experiment grid's committed trials, so that a policy outlives the machine
that trained it."""


PORTABLE_FILE = "portable.pt"
"""An unfinished run's last checkpoint without its replay: a few MiB at d = 64, against hundreds
with it (750 MiB for the 50K-timeslot replay at N = 50). Written on demand by ``ehcama checkpoint
DIR`` (:func:`ehcama.train.write_portable`) into the run directory, outside ``checkpoints/``, so that it travels
with the small files an experiment grid commits and lets a run continue on a machine its
checkpoints never reached (of the same kind of device: the generators' states are the device's).
A resume reads it when it is further on than ``checkpoints/last.pt`` (or there is none): the run
continues with an empty replay, refilled from its own policy, and its updates wait for
``warmup_timeslots`` new timeslots as at the start; not an exact resume, so train.log says so
and ``eval.json`` lists the episodes at which it happened (``replay_refilled_at``). Removed when
the run finishes (``policy.pt`` and the final ``last.pt`` supersede it)."""


def checkpoint_episodes(payload: dict[str, Any]) -> int:
    """The training episodes a checkpoint's payload is at; -1 when it has no counters."""
    try:
        return int(payload["counters"]["episodes"])
    except (KeyError, TypeError, ValueError):
        return -1


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with a run's newest state: ``checkpoints/last.pt``, or ``PORTABLE_FILE``
    when that is further on (brought from a machine that trained further) or the only readable
    one (the other is named in a warning; ``last.pt`` on a tie: the exact one); None when there
    is neither. Their replays are not read (``mmap``)."""
    run_dir = Path(run_dir)
    found, bad = [], []
    for rank, path in enumerate((run_dir / "checkpoints" / "last.pt", run_dir / PORTABLE_FILE)):
        if not path.is_file():
            continue
        try:
            episodes = checkpoint_episodes(load_checkpoint(path, mmap=True))
        except ValueError as exc:
            bad.append(exc)
            episodes = -2  # (chosen only when neither is readable: its loader then says why)
        found.append((episodes, -rank, path))
    if not found:
        return None
    best = max(found)
    if best[0] > -2:
        for exc in bad:
            log.warning("%s; using %s instead", exc, best[2].name)
    return best[2]


def save_policy(run_dir: Path, cfg: TrainConfig, actor: Actor, episodes: int) -> None:
    """Write ``policy.pt`` (atomically; loaded with ``weights_only=True`` like a checkpoint)."""
    path = Path(run_dir) / POLICY_FILE
    try:
        save_checkpoint(path, {"config": cfg.to_dict(), "episodes": episodes, "actor": actor.state_dict()})
    except OSError as exc:
        raise ValueError(f"cannot write {path}: {exc.strerror}; the checkpoint is intact, free space and "
                         f"run `ehcama train --resume {run_dir}`") from None  # fmt: skip


def finished_episodes(run_dir: Path) -> int | None:
    """The training episodes of a finished run (from its ``eval.json``), None while unfinished."""
    path = Path(run_dir) / "eval.json"
    if not path.is_file():
        return None
    try:
        return int(json.loads(path.read_text())["train_episodes"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is unreadable or has no train_episodes ({type(exc).__name__})") from None


def _checkpoint_actor(run_dir: Path, device: str | torch.device, finished: int | None) -> tuple[TrainConfig, Actor, int]:
    """The actor of the latest checkpoint (:func:`latest_checkpoint`); a finished run's
    checkpoint must be its final one."""
    path = latest_checkpoint(run_dir)
    if path is None:
        raise NoTrainedPolicy(f"{run_dir} holds no trained policy: checkpoints/last.pt does not exist, nor {PORTABLE_FILE} or {POLICY_FILE}")
    name = path.relative_to(run_dir).as_posix()
    cfg, learner, payload = load_learner(run_dir, name, device)
    episodes = checkpoint_episodes(payload)
    if finished is not None and episodes != finished:
        raise ValueError(f"{run_dir}: {name} is at {episodes} episodes but the run finished at {finished} "
                         "(a checkpoint of another attempt): delete checkpoints/")  # fmt: skip
    return cfg, learner.actor, episodes


def has_policy(run_dir: Path) -> bool:
    """Whether a run directory holds a trained policy to load: ``policy.pt``, or a checkpoint
    (what :func:`load_actor` reads, and ``policy.pt`` is written from)."""
    return (Path(run_dir) / POLICY_FILE).is_file() or latest_checkpoint(run_dir) is not None


def export_policy(run_dir: Path) -> bool:
    """Write ``policy.pt`` of a finished run from its final checkpoint when it has none (a run
    trained before runs wrote it); True when it was written. An unfinished run gets its policy
    when it ends."""
    run_dir = Path(run_dir)
    finished = finished_episodes(run_dir)
    if finished is None or (run_dir / POLICY_FILE).is_file() or not (run_dir / "checkpoints" / "last.pt").is_file():
        return False
    cfg, actor, episodes = _checkpoint_actor(run_dir, "cpu", finished)
    save_policy(run_dir, cfg, actor, episodes)
    return True


def load_actor(run_dir: Path, device: str | torch.device = "cpu") -> tuple[TrainConfig, Actor]:
    """Config and trained actor of a run directory: a finished run's ``policy.pt``, else its
    last checkpoint (a run in progress: the newest state; a finished run that predates
    ``policy.pt``: its final checkpoint)."""
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    finished = finished_episodes(run_dir)
    policy, checkpoint = run_dir / POLICY_FILE, run_dir / "checkpoints" / "last.pt"
    if not policy.is_file() or (finished is None and checkpoint.is_file()):
        if not has_policy(run_dir):
            raise NoTrainedPolicy(f"{run_dir} holds no trained policy: checkpoints/last.pt does not exist, nor {POLICY_FILE}")
        return _checkpoint_actor(run_dir, device, finished)[:2]
    actor = build_learner(cfg).actor.to(device)
    payload = _load_into(actor, "actor", run_dir, policy, POLICY_FILE, cfg, device)
    if finished is not None and payload.get("episodes") != finished:
        raise ValueError(f"{run_dir}: {POLICY_FILE} is at {payload.get('episodes')} episodes but the run finished at {finished}")
    return cfg, actor.eval()


def load_controller(run_dir: Path, deterministic: bool = True, seed: int = 0, device: str | torch.device = "cpu") -> tuple[TrainConfig, AgentController]:
    cfg, actor = load_actor(run_dir, device=device)
    spec = get_method(cfg.method)
    return cfg, AgentController(actor, obs_mode=spec.obs_mode, deterministic=deterministic, seed=seed)
