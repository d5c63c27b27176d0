"""The one training loop shared by every learner: collect, update, evaluate, checkpoint, log.

A run directory holds::

    config.json        resolved TrainConfig, method parts, package and torch versions
    train.log          the log
    metrics.csv        one row per collection round that finished episodes (training metrics)
    eval.csv           periodic evaluations (mean action and sampled)
    tb/                TensorBoard events
    checkpoints/       last.pt (written atomically, state dicts only)
    portable.pt        last.pt without the replay, while unfinished (``ehcama checkpoint DIR``)
    policy.pt          the trained actor alone (``ehcama.agent.POLICY_FILE``), once training ends
    eval.json, eval.md final evaluation next to the reference policies
    learning_curve.png, swarm.gif, swarm.png

Off-policy learners store every timeslot in the replay and pay ``updates_per_timeslot`` updates
per collected timeslot after ``warmup_timeslots``. On-policy learners (``learner.off_policy`` is
False: Variant B) get no replay: the timeslots go to a :class:`~ehcama.rollout.Rollout`, and every
``rollout_length`` timeslots one update is made from it and the rollout is cleared (the replay's
``buffer_capacity``, ``batch_size``, ``warmup_timeslots`` and ``updates_per_timeslot`` do not
apply). Both paths go through :meth:`Trainer.update`. A checkpoint carries an unfinished
rollout, so a run resumes exactly whether or not the horizon is a multiple of ``rollout_length``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import logging.handlers
import math
import shlex
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ehcama import __version__
from ehcama.agent import (
    PORTABLE_FILE,
    AgentController,
    export_policy,
    latest_checkpoint,
    save_policy,
)
from ehcama.algos import LEARNERS, Learner, build_learner, get_method
from ehcama.buffer import GraphReplayBuffer, ReplayBatch
from ehcama.config import TrainConfig, check_trainable
from ehcama.envs.policies import make_policy
from ehcama.envs.recon import ReconEnv, resolve_device
from ehcama.errors import NonFiniteError
from ehcama.evaluation import METRICS, run_episodes
from ehcama.io import atomic_write_json, atomic_write_text, load_checkpoint, save_checkpoint
from ehcama.locks import DirectoryLock
from ehcama.machine import describe_machine, machine_line
from ehcama.nn.per_agent import PerAgentParams, clip_grad_norm_per_agent_
from ehcama.rollout import Rollout, RolloutBatch
from ehcama.stats import summarize

log = logging.getLogger("ehcama.train")

RUN_IN_USE_ADVICE = "another ehcama writes it; nothing was changed (`ehcama evaluate DIR` can read it meanwhile)"


def use_threads(threads: int) -> None:
    """Set torch's intra-op threads to ``threads``, or to one when it is 0 (the default of
    ``TrainConfig.threads``, of ``ehcama evaluate``, ``ehcama render``, an experiment's driver
    and its trials).

    One thread is the default because the same seed must give the same numbers on the CPU, and
    with two or more threads it does not: in some fresh processes the first pass through the
    attention's edge softmax rounds differently from later ones (never with one thread), so two
    runs of one seed drift apart within their first hundred updates (README, Reliability). More
    threads are faster on a machine with cores to spare; a run then reproduces only up to
    rounding."""
    torch.set_num_threads(threads if threads > 0 else 1)


EVAL_SEED_OFFSET = 1_000_003
"""Evaluation environments use ``seed + EVAL_SEED_OFFSET``: never the training episodes."""

# The sizes of a torch.Generator's state: a CPU generator's (Mersenne Twister) and a CUDA
# generator's (Philox seed and offset), which tell on which kind of device a checkpoint was written.
_GENERATOR_BYTES = {"cpu": 5056, "cuda": 16}


def is_off_policy(method: str) -> bool:
    """Whether ``method`` learns from the replay (as its learner class says) or on-policy."""
    learner: type[Learner] = LEARNERS[get_method(method).learner]  # type: ignore[assignment]
    return learner.off_policy


class CsvLog:
    """Append-only CSV with a fixed header: each row is appended to the file at ``path`` and
    flushed.

    The file is opened for each row rather than kept open, so that a file replaced under a
    running trainer (``git stash`` / ``checkout`` of a trial's committed ``metrics.csv`` while its
    grid runs, an editor's save) receives the rows that follow, instead of a deleted file that
    only the trainer still holds. A row per collection round costs nothing measurable.
    """

    def __init__(self, path: Path, fields: list[str]) -> None:
        self.path = Path(path)
        self.fields = fields
        self._append(None)  # the header of a new or empty file

    def _append(self, row: dict[str, Any] | None) -> None:
        with open(self.path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self.fields, extrasaction="ignore")
            if handle.tell() == 0:  # (append mode: at the end) a new, empty or deleted file
                writer.writeheader()
            if row is not None:
                writer.writerow({k: row.get(k, "") for k in self.fields})

    def write(self, row: dict[str, Any]) -> None:
        self._append(row)

    def close(self) -> None:
        """Nothing stays open between rows (kept so that callers close what they opened)."""


TRAIN_FIELDS = ["episode", "timeslot", "updates", "wall", *METRICS, "loss_critic", "loss_actor", "loss_alpha",
                "q", "target", "entropy", "alpha"]  # fmt: skip
EVAL_FIELDS = ["episode", "timeslot", "mode", *METRICS]


def describe_run(cfg: TrainConfig, device: str | torch.device = "cpu") -> dict[str, Any]:
    """What ``config.json`` holds: versions, the method's parts, the resolved config and the
    machine the run started on (:func:`ehcama.machine.describe_machine`; a resume elsewhere is
    in ``train.log``)."""
    return {
        "version": __version__,
        "torch": torch.__version__,
        "machine": describe_machine(device),
        "method": asdict(get_method(cfg.method)),
        "config": cfg.to_dict(),
    }


def _complete(row: dict[Any, Any]) -> bool:
    """Whether a CSV row read back has every field and a number for its episode: a row cut short
    (a copy of the file taken while the row was written, then committed) is dropped at a resume."""
    if None in row or None in row.values():  # (csv.DictReader's marks of too many / too few fields)
        return False
    try:
        float(row["episode"])
    except (KeyError, ValueError):
        return False
    return True


class Trainer:
    """Trains ``cfg.method`` into ``run_dir``.

    Args:
        cfg: the resolved configuration.
        run_dir: the run directory (created; must not hold another run).
        progress: show a progress bar with ETA and the latest CFE and return.
        threads: torch's intra-op threads in this process (default ``cfg.threads``; see
            :func:`use_threads`). An experiment trial passes its CPUs here, so that they are
            not part of the run's config and a trial is the same trial on any machine.
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path, progress: bool = True, threads: int | None = None) -> None:
        self.spec = get_method(cfg.method)
        check_trainable(cfg, off_policy=is_off_policy(cfg.method))
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self._lock = DirectoryLock(self.run_dir, "run directory", advice=RUN_IN_USE_ADVICE)
        self.progress = progress
        self.device = resolve_device(cfg.device)
        use_threads(cfg.threads if threads is None else threads)
        torch.manual_seed(cfg.seed)
        self.env = ReconEnv(cfg.env, num_envs=cfg.num_envs, device=self.device, seed=cfg.seed, obs_mode=self.spec.obs_mode)
        self.learner: Learner = build_learner(cfg).to(self.device)
        self.groups = self.learner.param_groups()
        self.clip_units = self.learner.clip_units()
        # fused: one kernel per step for all of a group's tensors (EHCAMA at d = 64: 2.4-2.6x faster
        # than foreach and 3.6-3.8x than torch's per-tensor default on the CPU,
        # benchmarks/update_parts.py); the same Adam, equal up to rounding
        fused = self.device.type in ("cpu", "cuda")
        self.optimizers = {name: torch.optim.Adam(params, lr=cfg.lr, fused=fused) for name, params in self.groups.items()}
        self.buffer: GraphReplayBuffer | None = None
        self.rollout: Rollout | None = None
        if not self.learner.off_policy:
            self.rollout = Rollout(cfg.rollout_length)
        else:
            self.buffer = GraphReplayBuffer(
                capacity=cfg.buffer_capacity,
                num_envs=cfg.num_envs,
                num_uavs=cfg.env.num_uavs,
                num_pois=cfg.env.num_pois,
                horizon=cfg.env.horizon,
                hidden_sizes=self.learner.hidden_sizes,
                graphs=self.spec.obs_mode == "graph",
                flat_dim=cfg.env.flat_dim if self.spec.obs_mode == "flat" else None,
                hidden_dtype=getattr(torch, cfg.hidden_dtype),
                device=self.device,
            )
        self.act_gen = torch.Generator(device=self.device).manual_seed(cfg.seed + 1)
        self.sample_gen = torch.Generator(device=self.device).manual_seed(cfg.seed + 2)
        self.episodes = 0
        self.timeslots = 0
        self.updates = 0
        self.update_debt = 0.0
        # the latest update's losses and statistics, kept on the device until logged (last_stats)
        self._stats: dict[str, torch.Tensor | float] = {}
        self._last_eval = -1
        self._next_eval = float(cfg.eval_every or math.inf)
        self._next_ckpt = float(cfg.checkpoint_every or math.inf)
        self._wall_offset = 0.0
        self._refills: list[int] = []  # episodes at which a resume continued with an empty replay
        self._refill_until = 0  # ...and the timeslot its updates wait for (a warm-up again)
        self._device_moves: list[int] = []  # episodes at which a resume moved to another kind of device
        self._resume_point = self.checkpoint_path  # what a resume continues from (train.log says it)
        self._start = time.perf_counter()

    # ------------------------------------------------------------------ one update
    def update(self, batch: ReplayBatch | RolloutBatch | None = None) -> None:
        """One gradient step on every parameter group from ``batch`` (default: a minibatch
        sampled from the replay): named losses, one backward, clipping (:meth:`clip_gradients`) and steps."""
        if batch is None:
            if self.buffer is None:
                raise RuntimeError(f"{self.cfg.method} learns on-policy: update() needs its rollout")
            batch = self.buffer.sample(self.cfg.batch_size, generator=self.sample_gen)
        losses, stats = self.learner.losses(batch, generator=self.act_gen)
        values = torch.stack(list(losses.values()))
        # one read for all the losses, not one per loss (on CUDA the device is also waited for by
        # the sample's read of the replay's size and the relative encoders' nonzero, which
        # sizes their edge lists)
        if not bool(torch.isfinite(values).all()):
            name, loss = next((k, v) for k, v in losses.items() if not torch.isfinite(v))
            raise NonFiniteError(f"loss {name!r} became {loss.item()} at update {self.updates}")
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        values.sum().backward()
        self.clip_gradients()
        for opt in self.optimizers.values():
            opt.step()
        self.learner.update_targets()
        self.updates += 1
        self._stats = {**{f"loss_{k}": v.detach() for k, v in losses.items()}, **stats}

    @property
    def last_stats(self) -> dict[str, float]:
        """The latest update's losses (``loss_NAME``) and the learner's statistics, as floats.

        They stay on the device after each update and are read here, in one transfer, when
        they are logged (at episode ends), not once per loss and update: on CUDA each read
        waits for the device.
        """
        pending = {k: v for k, v in self._stats.items() if isinstance(v, torch.Tensor)}
        if pending:
            read = torch.stack([v.detach().float().reshape(()) for v in pending.values()]).tolist()
            self._stats.update(zip(pending, read, strict=True))
        return {k: float(v) for k, v in self._stats.items()}

    def clip_gradients(self) -> None:
        """Clip each of the learner's clip units (:meth:`Learner.clip_units`: every twin critic
        on its own, the actor, the temperature; MADDPG: every UAV's network on its own) to the global norm
        ``grad_clip``."""
        if self.cfg.grad_clip > 0:
            for units in self.clip_units.values():
                for params in units:
                    if isinstance(params, PerAgentParams):  # N networks in one tensor (MADDPG): each its own norm
                        clip_grad_norm_per_agent_(params, self.cfg.grad_clip)
                    else:
                        torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)

    # ------------------------------------------------------------------ collection
    def start_collection(self) -> None:
        """Reset the collection envs and hidden states and open the replay's episodes (or an
        empty rollout)."""
        obs = self.env.reset()
        self._obs = obs
        self._hidden = self.learner.initial_hidden(self.cfg.num_envs, self.cfg.env.num_uavs, self.device)
        if self.buffer is not None:
            self.buffer.start(obs, self._hidden)
        else:
            assert self.rollout is not None
            self.rollout.clear()

    def step(self) -> tuple[torch.Tensor, dict[str, Any]]:
        """One timeslot of every collection env, stored, then the updates it pays for.

        Hidden states are zeroed for envs whose episode just ended (the auto-reset), and the
        post-step state of those envs is stored as the ``h'`` of their last timeslot (and, in a
        rollout, their final observation as its ``s'``).
        """
        cfg = self.cfg
        obs, hidden = self._obs, self._hidden
        if self.buffer is None:
            action, pre_tanh, new_hidden = self.learner.collect_rollout(obs, hidden, self.act_gen)
        else:
            action, new_hidden = self.learner.collect(obs, hidden, self.act_gen)
        self._obs, reward, done, info = self.env.step(action)
        ended = bool(done.any())
        fresh = done.view(-1, 1, 1)
        self._hidden = {k: torch.where(fresh, torch.zeros_like(v), v) for k, v in new_hidden.items()} if ended else new_hidden
        self.timeslots += cfg.num_envs
        if self.buffer is None:
            assert self.rollout is not None
            next_obs = info["final_obs"].where(done, self._obs) if ended else self._obs
            self.rollout.add(obs, hidden, action, pre_tanh, reward, done, next_obs, new_hidden)
            if self.rollout.full:
                self.update(self.rollout.batch())
                self.rollout.clear()
            return done, info
        self.buffer.add(action, reward, self._obs, self._hidden, done, info.get("final_obs"), new_hidden if ended else None)
        if self.timeslots >= max(cfg.warmup_timeslots, self._refill_until) and len(self.buffer) >= cfg.batch_size:
            self.update_debt += cfg.updates_per_timeslot * cfg.num_envs
            while self.update_debt >= 1.0:
                self.update()
                self.update_debt -= 1.0
        return done, info

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, episodes: int, deterministic: bool) -> dict[str, dict[str, float]]:
        controller = AgentController(self.learner.actor, self.spec.obs_mode, deterministic, seed=self.cfg.seed)
        was_training = self.learner.training
        self.learner.eval()
        per_episode = run_episodes(controller, self.cfg.env, episodes, seed=self.cfg.seed + EVAL_SEED_OFFSET, device=self.device)
        self.learner.train(was_training)
        return summarize(per_episode, seed=self.cfg.seed)

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoints" / "last.pt"

    def _in_run(self, path: Path) -> str:
        """``path`` as train.log names it: relative to the run directory, which holds the log, so
        that a log committed with a run's small files never names the machine's directories
        (a trial under Ray gets an absolute run directory)."""
        return f"{path.relative_to(self.run_dir).as_posix()} (in the run directory)"

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the run exactly (on the CPU, bit for bit)."""
        return {
            "version": __version__,
            "config": self.cfg.to_dict(),
            "learner": self.learner.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "counters": {
                "episodes": self.episodes, "timeslots": self.timeslots, "updates": self.updates,
                "update_debt": self.update_debt, "last_eval": self._last_eval,
                "next_eval": self._next_eval, "next_checkpoint": self._next_ckpt, "wall": self._wall(),
                "replay_refilled_at": list(self._refills), "refill_until": self._refill_until,
                "device_changed_at": list(self._device_moves),
            },  # fmt: skip
            "last_stats": dict(self.last_stats),
            "rng": {"act": self.act_gen.get_state(), "sample": self.sample_gen.get_state(), "torch": torch.get_rng_state(),
                    "device": self.device.type},
            "env": self.env.state_dict(),
            "hidden": {k: v.clone() for k, v in self._hidden.items()},
            "buffer": self.buffer.state_dict() if self.buffer is not None and self.cfg.checkpoint_replay else None,
            "rollout": self.rollout.state_dict() if self.rollout is not None else None,
        }

    def load_state_dict(self, payload: dict[str, Any], source: Path | None = None) -> None:
        """Restore :meth:`state_dict` (a checkpoint of this run's config; ``source``: the file it
        was read from, for the errors, by default ``checkpoints/last.pt``)."""
        source = self.checkpoint_path if source is None else source
        if not self.cfg.same_run(payload.get("config")):
            raise ValueError(f"{source} was written with a different config than {self.run_dir / 'config.json'}")
        try:
            self.learner.load_state_dict(payload["learner"])
            for name, opt in self.optimizers.items():
                opt.load_state_dict(payload["optimizers"][name])
            c = payload["counters"]
            self.episodes, self.timeslots, self.updates = int(c["episodes"]), int(c["timeslots"]), int(c["updates"])
            self.update_debt, self._last_eval = float(c["update_debt"]), int(c["last_eval"])
            self._next_eval, self._next_ckpt, self._wall_offset = float(c["next_eval"]), float(c["next_checkpoint"]), float(c["wall"])
            self._refills = [int(e) for e in c.get("replay_refilled_at", ())]  # (both absent before portable.pt)
            self._refill_until = int(c.get("refill_until", 0))
            self._stats = {k: float(v) for k, v in payload["last_stats"].items()}
            self._device_moves = [int(e) for e in c.get("device_changed_at", ())]
            self._restore_generators(payload["rng"])
            torch.set_rng_state(payload["rng"]["torch"].cpu())  # (torch's global generator is the CPU's)
            self.env.load_state_dict(payload["env"])
            self._obs = self.env.observation
            self._hidden = {k: v.to(self.device) for k, v in payload["hidden"].items()}
            if self.rollout is not None:
                self.rollout.load_state_dict(payload["rollout"], device=self.device)
            elif payload["buffer"] is not None:
                assert self.buffer is not None
                self.buffer.load_state_dict(payload["buffer"])
            elif self.episodes < self.cfg.episodes:  # the replay was left out: refill it, a warm-up again
                log.warning("checkpoint holds no replay: continuing with an empty replay, updates again after "
                            "%d new timeslots (not an exact resume)", self.cfg.warmup_timeslots)  # fmt: skip
                assert self.buffer is not None
                self.buffer.start(self._obs, self._hidden)
                self.update_debt = 0.0
                self._refills.append(self.episodes)
                self._refill_until = self.timeslots + self.cfg.warmup_timeslots
        except (KeyError, TypeError, RuntimeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"{source} does not match this run ({type(exc).__name__}: {first})") from None

    def _restore_generators(self, rng: dict[str, Any]) -> None:
        """Set the exploration and minibatch generators to a checkpoint's states. A checkpoint
        written on the other kind of device (a run moved from a laptop's CPU to a CUDA machine,
        or back) holds states that this device's generator cannot take (the CPU's Mersenne
        Twister is 5,056 bytes, CUDA's Philox seed and offset 16): both generators are then
        seeded from a hash of those states, so that the same checkpoint always continues the
        same way on the CPU (on CUDA as far as its kernels are deterministic), and train.log and ``eval.json`` (``device_changed_at``) say
        that this is not an exact resume (the kernels differ too)."""
        states = {"act": rng["act"].cpu(), "sample": rng["sample"].cpu()}
        gens = {"act": self.act_gen, "sample": self.sample_gen}
        if all(states[k].numel() == gens[k].get_state().numel() for k in gens):
            for k, gen in gens.items():
                gen.set_state(states[k])
            return
        written = {states[k].numel() for k in gens}
        other = [kind for kind, size in _GENERATOR_BYTES.items() if kind != self.device.type and written == {size}]
        if not other or rng.get("device", other[0]) != other[0]:
            raise RuntimeError(f"generator states of {sorted(s.numel() for s in states.values())} bytes "
                               f"(written on {rng.get('device', 'an unnamed device')}) fit neither this {self.device.type} "
                               "nor the other kind of device")  # fmt: skip
        digest = hashlib.sha256(b"".join(states[k].numpy().tobytes() for k in sorted(states))).digest()
        seed = int.from_bytes(digest[:8], "little") >> 1  # (a non-negative int64)
        self.act_gen.manual_seed(seed)
        self.sample_gen.manual_seed(seed + 1)
        self._device_moves.append(self.episodes)
        log.warning("checkpoint written on %s, resumed on %s: its generators are seeded anew from its states "
                    "(not an exact resume)", other[0], self.device.type)  # fmt: skip

    def checkpoint(self) -> None:
        """Write ``checkpoints/last.pt`` atomically, after checking that every parameter is finite."""
        for name, param in self.learner.named_parameters():
            if not torch.isfinite(param).all():
                raise NonFiniteError(f"parameter {name!r} is not finite at update {self.updates}; last good checkpoint kept")
        try:
            save_checkpoint(self.checkpoint_path, self.state_dict())
            self._resume_point = self.checkpoint_path
        except OSError as exc:
            raise ValueError(
                f"cannot write the checkpoint {self.checkpoint_path}: {exc.strerror}; the last good one is intact, "
                f"free space and run `ehcama train --resume {self.run_dir}`"
            ) from None

    def _wall(self) -> float:
        return self._wall_offset + time.perf_counter() - self._start

    # ------------------------------------------------------------------ the run directory
    def _prepare_dir(self, resume: bool) -> bool:
        """Create (or, resuming, check) the run directory; returns ``resume``."""
        config_path = self.run_dir / "config.json"
        if resume and not config_path.is_file():
            raise ValueError(f"{self.run_dir} is not a run directory (no config.json)")
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"cannot write the run directory {self.run_dir}: {exc.strerror}") from None
        # One writer per run directory: taken before anything in it is read or written, held
        # until train() returns; a second writer is refused here and has changed nothing.
        self._lock.acquire()
        if not resume and config_path.exists():
            raise ValueError(f"{self.run_dir} already holds a run; choose another --out or --resume it")
        try:
            (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
            if not resume:
                atomic_write_json(config_path, describe_run(self.cfg, self.device))
            probe = self.run_dir / "checkpoints" / ".write-probe"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise ValueError(f"cannot write the run directory {self.run_dir}: {exc.strerror}") from None
        need = self._checkpoint_bytes()
        free = shutil.disk_usage(self.run_dir).free
        if free < 2 * need:
            raise ValueError(
                f"not enough free space in {self.run_dir}: checkpoints need about {need / 2**20:.0f} MiB "
                f"(twice that while one is written), {free / 2**20:.0f} MiB free; free space or set checkpoint_replay=false"
            )
        # reopened when the file at the path is replaced (its inode changes), as CsvLog does
        handler = logging.handlers.WatchedFileHandler(self.run_dir / "train.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        self._log_handler = handler
        return resume

    def _resume_payload(self) -> tuple[dict[str, Any], Path] | None:
        """The checkpoint a resume continues from (:func:`~ehcama.agent.latest_checkpoint`:
        ``checkpoints/last.pt``, or ``portable.pt`` when that is further on or the only readable
        one) and its payload; None when there is neither (killed before the first checkpoint:
        start over).

        Raises:
            ValueError: the one line of :func:`~ehcama.io.load_checkpoint`, when it is unreadable.
        """
        path = latest_checkpoint(self.run_dir)
        return None if path is None else (load_checkpoint(path, map_location=self.device), path)

    def _record_device(self) -> None:
        """A resume told to run elsewhere (``ehcama train --resume DIR --device D``) writes the new
        device into config.json, once its checkpoint has loaded, so that the next plain resume runs
        there too; the rest of config.json (the machine it started on) stays as it was."""
        path = self.run_dir / "config.json"
        data = json.loads(path.read_text())
        was = data["config"].get("device")
        if was != self.cfg.device:
            data["config"]["device"] = self.cfg.device
            atomic_write_json(path, data)
            log.info("device of the run set to %r (was %r) in config.json", self.cfg.device, was)

    def _checkpoint_bytes(self) -> int:
        params = sum(p.numel() * p.element_size() for p in self.learner.parameters())
        replay = self.buffer.nbytes() if self.buffer is not None and self.cfg.checkpoint_replay else 0
        return 4 * params + replay  # networks, targets and two Adam moments, plus the replay (a rollout is small)

    def _truncate_logs(self) -> None:
        """Drop the log rows a killed process wrote after its last checkpoint."""
        for name in ("metrics.csv", "eval.csv"):
            path = self.run_dir / name
            if not path.is_file():
                continue
            with open(path, newline="") as handle:
                rows = list(csv.DictReader(handle))
                fields = list(rows[0].keys()) if rows else None
            if fields is None:
                continue
            keep = [r for r in rows if _complete(r) and float(r["episode"]) <= self.episodes]
            buf = io.StringIO()
            writer = csv.DictWriter(buf, fieldnames=fields)
            writer.writeheader()
            writer.writerows(keep)
            atomic_write_text(path, buf.getvalue())

    # ------------------------------------------------------------------ the loop
    def train(self, resume: bool = False) -> dict[str, Any]:
        """Run the whole budget (or, with ``resume``, continue from the last checkpoint);
        returns the final evaluation (also written to eval.json).

        Holds the run directory's lock (:class:`~ehcama.locks.DirectoryLock`) throughout.

        Raises:
            ehcama.locks.DirectoryInUse: another process is writing the run directory.
        """
        try:
            return self._train(resume)
        finally:
            self._lock.release()

    def _train(self, resume: bool) -> dict[str, Any]:
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.cfg
        source = self._resume_payload() if self._prepare_dir(resume) else None
        resumed = source is not None
        self._start = time.perf_counter()
        where = machine_line(describe_machine(self.device))  # a resume may be on another machine
        if source is not None:
            payload, path = source
            self.load_state_dict(payload, path)
            del payload, source  # (the replay it held is in self.buffer now)
            self._resume_point = path
            self._truncate_logs()
            log.info("resumed %s at %d episodes from %s, device %s, on %s", cfg.method, self.episodes,
                     self._in_run(path), self.device, where)
        else:
            for name in ("metrics.csv", "eval.csv"):  # a resume before the first checkpoint starts over
                (self.run_dir / name).unlink(missing_ok=True)
            self.start_collection()
            log.info("training %s on %d UAVs, preset %s, seed %d, device %s, on %s", cfg.method, cfg.env.num_uavs,
                     cfg.preset, cfg.seed, self.device, where)
        if resume:
            self._record_device()
        train_csv = CsvLog(self.run_dir / "metrics.csv", TRAIN_FIELDS)
        eval_csv = CsvLog(self.run_dir / "eval.csv", EVAL_FIELDS)
        writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.episodes + 1 if resumed else None)
        bar = tqdm(total=cfg.episodes, initial=self.episodes, unit="ep", disable=not self.progress, dynamic_ncols=True, desc=cfg.method)
        try:
            while self.episodes < cfg.episodes:
                done, info = self.step()
                if "episode" not in info:
                    continue
                finished = int(done.sum())
                self.episodes += finished
                ep = {k: v[done].mean().item() for k, v in info["episode"].items()}
                stats = self.last_stats
                row = {"episode": self.episodes, "timeslot": self.timeslots, "updates": self.updates,
                       "wall": round(self._wall(), 2), **ep, **stats}  # fmt: skip
                train_csv.write(row)
                for k, v in {**ep, **stats}.items():
                    writer.add_scalar(f"train/{k}", v, self.episodes)
                bar.update(finished)
                bar.set_postfix(cfe=f"{ep['cfe']:.3f}", ret=f"{ep['return']:.1f}", refresh=False)
                if self.episodes >= self._next_eval:
                    self._periodic_eval(eval_csv, writer)
                    self._next_eval += cfg.eval_every
                if self.episodes >= self._next_ckpt:
                    self._next_ckpt += cfg.checkpoint_every
                    self.checkpoint()
            self.checkpoint()
        finally:
            bar.close()
            train_csv.close()
            writer.flush()
            writer.close()
            if not (self.run_dir / "eval.json").exists() and self.episodes < cfg.episodes:
                log.info("stopped at %d episodes; the last checkpoint is %s", self.episodes, self._in_run(self._resume_point))
        wall = self._wall()
        log.info("trained %d episodes, %d timeslots, %d updates in %.1f s", self.episodes, self.timeslots, self.updates, wall)
        result = self.finish(eval_csv, wall)
        eval_csv.close()
        log.removeHandler(self._log_handler)
        self._log_handler.close()
        return result

    def _periodic_eval(self, eval_csv: CsvLog, writer: Any) -> None:
        self._last_eval = self.episodes
        for mode, deterministic in (("mean", True), ("sample", False)):
            summary = self.evaluate(self.cfg.eval_episodes, deterministic)
            means = {k: v["mean"] for k, v in summary.items()}
            eval_csv.write({"episode": self.episodes, "timeslot": self.timeslots, "mode": mode, **means})
            for k, v in means.items():
                writer.add_scalar(f"eval_{mode}/{k}", v, self.episodes)
            log.info("eval (%s action) at %d episodes: %s", mode, self.episodes, ", ".join(f"{k} {v:.4f}" for k, v in means.items()))

    def finish(self, eval_csv: CsvLog, wall: float) -> dict[str, Any]:
        """Final evaluation next to the reference policies, learning curve and GIF."""
        from ehcama.plots import learning_curve

        cfg = self.cfg
        save_policy(self.run_dir, cfg, self.learner.actor, self.episodes)
        if self._last_eval != self.episodes:  # the learning curve ends at the final policy
            self._periodic_eval(eval_csv, _NullWriter())
        seed = cfg.seed + EVAL_SEED_OFFSET
        rows: dict[str, dict[str, dict[str, float]]] = {
            f"{cfg.method} (mean action)": self.evaluate(cfg.final_eval_episodes, True),
            f"{cfg.method} (sampled)": self.evaluate(cfg.final_eval_episodes, False),
        }
        for name in ("random", "hover", "heuristic"):
            per_episode = run_episodes(make_policy(name, seed=cfg.seed), cfg.env, cfg.final_eval_episodes, seed=seed, device=self.device)
            rows[name] = summarize(per_episode, seed=cfg.seed)
        result = {"episodes": cfg.final_eval_episodes, "eval_seed": seed, "uavs": cfg.env.num_uavs,
                  "train_wall_s": round(wall, 1), "train_episodes": self.episodes, "updates": self.updates,
                  **({"replay_refilled_at": list(self._refills)} if self._refills else {}),
                  **({"device_changed_at": list(self._device_moves)} if self._device_moves else {}),
                  "results": rows}  # fmt: skip
        atomic_write_json(self.run_dir / "eval.json", result)
        (self.run_dir / PORTABLE_FILE).unlink(missing_ok=True)  # superseded by policy.pt and last.pt
        atomic_write_text(self.run_dir / "eval.md", results_markdown(rows, cfg.final_eval_episodes, cfg.env.num_uavs))
        learning_curve(self.run_dir)
        if cfg.gif:
            from ehcama.envs.render import record_episode, save_gif, save_png

            env = ReconEnv(cfg.env, num_envs=1, device=self.device, seed=seed, obs_mode=self.spec.obs_mode)
            controller = AgentController(self.learner.actor, self.spec.obs_mode, True, seed=cfg.seed)
            frames, _ = record_episode(env, controller, seed=seed)
            save_gif(frames, self.run_dir / "swarm.gif")
            save_png(frames[-1], self.run_dir / "swarm.png")
        log.info("final evaluation written to %s", self._in_run(self.run_dir / "eval.md"))
        return result


class _NullWriter:
    def add_scalar(self, *args: Any, **kwargs: Any) -> None:
        return None


def results_markdown(rows: dict[str, dict[str, dict[str, float]]], episodes: int, uavs: int) -> str:
    """A Markdown table of means with 95% intervals, one row per policy."""
    head = "| policy | " + " | ".join(METRICS) + " |\n|---|" + "---|" * len(METRICS) + "\n"
    lines = []
    for name, summary in rows.items():
        cells = [f"{summary[m]['mean']:.3f} [{summary[m]['low']:.3f}, {summary[m]['high']:.3f}]" for m in METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return f"{uavs} UAVs, {episodes} evaluation episodes each (mean [95% bootstrap interval])\n\n" + head + "\n".join(lines) + "\n"


def train(cfg: TrainConfig, run_dir: Path, progress: bool = True, threads: int | None = None) -> dict[str, Any]:
    """Train ``cfg`` into ``run_dir`` and return its final evaluation (``threads``: see :class:`Trainer`)."""
    return Trainer(cfg, run_dir, progress=progress, threads=threads).train()


def write_portable(run_dir: Path) -> tuple[Path, int, bool]:
    """Write ``PORTABLE_FILE`` of an unfinished run from its ``checkpoints/last.pt``: the same
    state without the replay, atomically. Returns the file, its episodes and whether it was
    written: a ``portable.pt`` as far on as ``last.pt`` is kept (one brought from a machine that
    trained further, on which this run resumed and has not checkpointed since). Safe while the
    run trains (its checkpoints are replaced atomically, and this file is only read at a resume).

    Raises:
        ValueError: one line, when ``run_dir`` is not a run, has finished (also while this was
            written), has no checkpoint, or a file cannot be read or written.
    """
    from ehcama.agent import checkpoint_episodes, read_run_config

    run_dir = Path(run_dir)
    finished = ValueError(f"{run_dir} has finished: its policy.pt and checkpoints/last.pt are what it leaves")
    path, last = run_dir / PORTABLE_FILE, run_dir / "checkpoints" / "last.pt"
    try:
        read_run_config(run_dir)  # a run directory, or a one-line error
        if (run_dir / "eval.json").is_file():
            raise finished
        if not last.is_file():
            raise ValueError(f"{run_dir} has no checkpoint yet (checkpoints/last.pt): nothing to write")
        payload = load_checkpoint(last, mmap=True)  # the replay stays in the file: never read
        episodes = checkpoint_episodes(payload)
        if episodes < 0:
            raise ValueError(f"{last} has no counters: not a checkpoint of a run")
        if path.is_file():
            try:
                kept = checkpoint_episodes(load_checkpoint(path))
            except ValueError:
                kept = -1  # unreadable: replaced
            if kept >= episodes:
                return path, kept, False
        payload.pop("format", None)  # (save_checkpoint writes it again)
        payload["buffer"] = None
        save_checkpoint(path, payload)
        if (run_dir / "eval.json").is_file():  # finished meanwhile, and deleted its portable.pt: not brought back
            path.unlink(missing_ok=True)
            raise finished
    except OSError as exc:
        raise ValueError(f"cannot write {path}: {exc.strerror or type(exc).__name__}") from None
    return path, episodes, True


def resume(run_dir: Path, progress: bool = True, threads: int | None = None, device: str | None = None) -> dict[str, Any]:
    """Continue the run in ``run_dir`` from its last checkpoint, or from ``PORTABLE_FILE`` when
    that is further on (or start it over when it was killed before the first one); returns its
    final evaluation. ``device`` moves it to another device from now on (config.json records
    it): a run started with ``device="cuda"`` continues on a machine without one with ``"cpu"``."""
    from ehcama.agent import read_run_config

    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    if device is not None:
        resolve_device(device)  # the one-line error for a device this machine lacks, before anything is written
        cfg = cfg.with_overrides({"device": device})
    elif not (run_dir / "eval.json").is_file():
        try:
            resolve_device(cfg.device)
        except ValueError as exc:
            raise ValueError(f"{run_dir} runs on device {cfg.device!r} ({exc}); continue it here with "
                             f"`ehcama train --resume {shlex.quote(str(run_dir))} --device cpu`") from None
    if (run_dir / "eval.json").is_file():
        try:  # a run finished before runs wrote policy.pt gains it; its result stands either way
            export_policy(run_dir)
        except ValueError as exc:
            log.warning("%s: policy.pt not written: %s", run_dir, exc)
        (run_dir / PORTABLE_FILE).unlink(missing_ok=True)  # (one written as it finished: superseded)
        return json.loads((run_dir / "eval.json").read_text())
    return Trainer(cfg, run_dir, progress=progress, threads=threads).train(resume=True)
