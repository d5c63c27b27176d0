"""The one training loop shared by every learner: collect, update, evaluate, checkpoint, log.

A run directory holds::

    config.json        resolved TrainConfig, method parts, package and torch versions
    train.log          the log
    metrics.csv        one row per collection round that finished episodes (training metrics)
    eval.csv           periodic evaluations (mean action and sampled)
    tb/                TensorBoard events
    checkpoints/       last.pt (written atomically, state dicts only)
    eval.json, eval.md final evaluation next to the reference policies
    learning_curve.png, swarm.gif, swarm.png
"""

from __future__ import annotations

import csv
import logging
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ehcama import __version__
from ehcama.agent import AgentController
from ehcama.algos import Learner, build_learner, get_method
from ehcama.buffer import GraphReplayBuffer
from ehcama.config import TrainConfig
from ehcama.envs.policies import make_policy
from ehcama.envs.recon import ReconEnv, resolve_device
from ehcama.evaluation import METRICS, run_episodes
from ehcama.io import atomic_write_json, atomic_write_text, save_checkpoint
from ehcama.stats import summarize

log = logging.getLogger("ehcama.train")

EVAL_SEED_OFFSET = 1_000_003
"""Evaluation environments use ``seed + EVAL_SEED_OFFSET``: never the training episodes."""


class NonFiniteError(RuntimeError):
    """A loss or a parameter became NaN or infinite."""


class CsvLog:
    """Append-only CSV with a fixed header, flushed after each row."""

    def __init__(self, path: Path, fields: list[str]) -> None:
        self.fields = fields
        new = not path.exists()
        self.handle = open(path, "a", newline="")  # noqa: SIM115 - kept open for the run
        self.writer = csv.DictWriter(self.handle, fieldnames=fields, extrasaction="ignore")
        if new:
            self.writer.writeheader()

    def write(self, row: dict[str, Any]) -> None:
        self.writer.writerow({k: row.get(k, "") for k in self.fields})
        self.handle.flush()

    def close(self) -> None:
        self.handle.close()


TRAIN_FIELDS = ["episode", "timeslot", "updates", "wall", *METRICS, "loss_critic", "loss_actor", "loss_alpha",
                "q", "target", "entropy", "alpha"]  # fmt: skip
EVAL_FIELDS = ["episode", "timeslot", "mode", *METRICS]


def describe_run(cfg: TrainConfig) -> dict[str, Any]:
    """What ``config.json`` holds."""
    return {
        "version": __version__,
        "torch": torch.__version__,
        "method": asdict(get_method(cfg.method)),
        "config": cfg.to_dict(),
    }


class Trainer:
    """Trains ``cfg.method`` into ``run_dir``.

    Args:
        cfg: the resolved configuration.
        run_dir: the run directory (created; must not hold another run).
        progress: show a progress bar with ETA and the latest CFE and return.
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path, progress: bool = True) -> None:
        self.cfg = cfg
        self.spec = get_method(cfg.method)
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.device = resolve_device(cfg.device)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.env = ReconEnv(cfg.env, num_envs=cfg.num_envs, device=self.device, seed=cfg.seed, obs_mode=self.spec.obs_mode)
        self.learner: Learner = build_learner(cfg).to(self.device)
        self.groups = self.learner.param_groups()
        self.optimizers = {name: torch.optim.Adam(params, lr=cfg.lr) for name, params in self.groups.items()}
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
        self.last_stats: dict[str, float] = {}
        self._last_eval = -1

    # ------------------------------------------------------------------ one update
    def update(self) -> None:
        batch = self.buffer.sample(self.cfg.batch_size, generator=self.sample_gen)
        losses, stats = self.learner.losses(batch, generator=self.act_gen)
        for name, loss in losses.items():
            if not torch.isfinite(loss):
                raise NonFiniteError(f"loss {name!r} became {loss.item()} at update {self.updates}")
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        torch.stack(list(losses.values())).sum().backward()
        for name, opt in self.optimizers.items():
            if self.cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(self.groups[name], self.cfg.grad_clip)
            opt.step()
        self.learner.update_targets()
        self.updates += 1
        self.last_stats = {**{f"loss_{k}": v.item() for k, v in losses.items()}, **stats}

    # ------------------------------------------------------------------ collection
    def start_collection(self) -> None:
        """Reset the collection envs and hidden states and open the replay's episodes."""
        obs = self.env.reset()
        self._obs = obs
        self._hidden = self.learner.initial_hidden(self.cfg.num_envs, self.cfg.env.num_uavs, self.device)
        self.buffer.start(obs, self._hidden)

    def step(self) -> tuple[torch.Tensor, dict[str, Any]]:
        """One timeslot of every collection env, stored, then the updates it pays for.

        Hidden states are zeroed for envs whose episode just ended (the auto-reset), and the
        post-step state of those envs is stored as the ``h'`` of their last timeslot.
        """
        cfg = self.cfg
        action, new_hidden = self.learner.collect(self._obs, self._hidden, self.act_gen)
        self._obs, reward, done, info = self.env.step(action)
        ended = bool(done.any())
        fresh = done.view(-1, 1, 1)
        self._hidden = {k: torch.where(fresh, torch.zeros_like(v), v) for k, v in new_hidden.items()} if ended else new_hidden
        self.buffer.add(action, reward, self._obs, self._hidden, done, info.get("final_obs"), new_hidden if ended else None)
        self.timeslots += cfg.num_envs
        if self.timeslots >= cfg.warmup_timeslots and len(self.buffer) >= cfg.batch_size:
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
    def checkpoint(self) -> None:
        payload = {
            "version": __version__,
            "config": self.cfg.to_dict(),
            "learner": self.learner.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "counters": {"episodes": self.episodes, "timeslots": self.timeslots, "updates": self.updates},
        }
        save_checkpoint(self.run_dir / "checkpoints" / "last.pt", payload)

    # ------------------------------------------------------------------ the loop
    def _prepare_dir(self) -> None:
        if (self.run_dir / "config.json").exists():
            raise ValueError(f"{self.run_dir} already holds a run; choose another --out")
        try:
            (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
            atomic_write_json(self.run_dir / "config.json", describe_run(self.cfg))
        except OSError as exc:
            raise ValueError(f"cannot write the run directory {self.run_dir}: {exc.strerror}") from None
        handler = logging.FileHandler(self.run_dir / "train.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        self._log_handler = handler

    def train(self) -> dict[str, Any]:
        """Run the whole budget; returns the final evaluation (also written to eval.json)."""
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.cfg
        self._prepare_dir()
        log.info("training %s on %d UAVs, preset %s, seed %d, device %s", cfg.method, cfg.env.num_uavs, cfg.preset, cfg.seed, self.device)
        train_csv = CsvLog(self.run_dir / "metrics.csv", TRAIN_FIELDS)
        eval_csv = CsvLog(self.run_dir / "eval.csv", EVAL_FIELDS)
        writer = SummaryWriter(str(self.run_dir / "tb"))
        start = time.perf_counter()
        bar = tqdm(total=cfg.episodes, unit="ep", disable=not self.progress, dynamic_ncols=True, desc=cfg.method)
        self.start_collection()
        next_eval = cfg.eval_every or math.inf
        next_ckpt = cfg.checkpoint_every or math.inf
        try:
            while self.episodes < cfg.episodes:
                done, info = self.step()
                if "episode" in info:
                    finished = int(done.sum())
                    self.episodes += finished
                    ep = {k: v[done].mean().item() for k, v in info["episode"].items()}
                    row = {"episode": self.episodes, "timeslot": self.timeslots, "updates": self.updates,
                           "wall": round(time.perf_counter() - start, 2), **ep, **self.last_stats}  # fmt: skip
                    train_csv.write(row)
                    for k, v in {**ep, **self.last_stats}.items():
                        writer.add_scalar(f"train/{k}", v, self.episodes)
                    bar.update(finished)
                    bar.set_postfix(cfe=f"{ep['cfe']:.3f}", ret=f"{ep['return']:.1f}", refresh=False)
                    if self.episodes >= next_eval:
                        self._periodic_eval(eval_csv, writer)
                        next_eval += cfg.eval_every
                    if self.episodes >= next_ckpt:
                        self.checkpoint()
                        next_ckpt += cfg.checkpoint_every
            self.checkpoint()
        finally:
            bar.close()
            train_csv.close()
            writer.flush()
            writer.close()
        wall = time.perf_counter() - start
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
                  "results": rows}  # fmt: skip
        atomic_write_json(self.run_dir / "eval.json", result)
        atomic_write_text(self.run_dir / "eval.md", results_markdown(rows, cfg.final_eval_episodes, cfg.env.num_uavs))
        learning_curve(self.run_dir)
        if cfg.gif:
            from ehcama.envs.render import record_episode, save_gif, save_png

            env = ReconEnv(cfg.env, num_envs=1, device=self.device, seed=seed, obs_mode=self.spec.obs_mode)
            controller = AgentController(self.learner.actor, self.spec.obs_mode, True, seed=cfg.seed)
            frames, _ = record_episode(env, controller, seed=seed)
            save_gif(frames, self.run_dir / "swarm.gif")
            save_png(frames[-1], self.run_dir / "swarm.png")
        log.info("final evaluation written to %s", self.run_dir / "eval.md")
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


def train(cfg: TrainConfig, run_dir: Path, progress: bool = True) -> dict[str, Any]:
    """Train ``cfg`` into ``run_dir`` and return its final evaluation."""
    return Trainer(cfg, run_dir, progress=progress).train()
