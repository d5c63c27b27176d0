"""Evaluation of any controller on fresh episodes: the numbers of every results table."""

from __future__ import annotations

import math

import numpy as np
import torch

from ehcama.envs.config import ReconConfig
from ehcama.envs.policies import Controller
from ehcama.envs.recon import ReconEnv
from ehcama.stats import summarize

METRICS: tuple[str, ...] = ("coverage", "fairness", "energy", "cfe", "return")


@torch.no_grad()
def run_episodes(
    controller: Controller,
    config: ReconConfig,
    episodes: int,
    seed: int = 0,
    num_envs: int | None = None,
    device: str | torch.device = "cpu",
) -> dict[str, np.ndarray]:
    """Per-episode metrics of ``controller`` over ``episodes`` fresh episodes.

    Episodes run ``num_envs`` at a time (default: all at once, at most 64) on environments
    seeded with ``seed``, so two calls with the same seed see the same PoIs and starts.

    Returns:
        ``{metric: array (episodes,)}`` for coverage, fairness, energy, cfe and return.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    width = num_envs or min(episodes, 64)
    obs_mode = getattr(controller, "obs_mode", "graph")
    env = ReconEnv(config, num_envs=width, device=device, seed=seed, obs_mode=obs_mode)
    obs = env.reset()
    controller.reset(env)
    chunks: dict[str, list[np.ndarray]] = {m: [] for m in METRICS}
    for _ in range(math.ceil(episodes / width)):
        for _ in range(config.horizon):
            obs, _, done, info = env.step(controller.act(obs, env))
        assert bool(done.all()), "episodes of one round end together"
        for m in METRICS:
            chunks[m].append(info["episode"][m].cpu().numpy())
    return {m: np.concatenate(v)[:episodes] for m, v in chunks.items()}


def evaluate_controller(
    controller: Controller,
    config: ReconConfig,
    episodes: int,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> dict[str, dict[str, float]]:
    """Means and 95% bootstrap intervals of the episode metrics."""
    return summarize(run_episodes(controller, config, episodes, seed=seed, device=device), seed=seed)
