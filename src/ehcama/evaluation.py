"""Evaluation of any controller on fresh episodes: the numbers of every results table."""

from __future__ import annotations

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
    """Per-episode metrics of ``controller`` on episodes ``0`` to ``episodes - 1`` of ``seed``.

    Episode k of a seed is the same episode at any batch width (:class:`ReconEnv`), so the
    result does not depend on ``num_envs`` for a controller whose actions depend only on its
    episode (every reference policy, and a trained policy's mean action): ``ehcama evaluate
    --seed S``, ``ReconEnv(num_envs=E, seed=S)`` and the TorchRL and BenchMARL wrappers seeded
    with S play the same episodes. Episodes run ``num_envs`` at a time (default: all at once, at
    most 64); each round resets its envs to the next episode numbers, and the last round runs
    only the episodes that are left.

    Returns:
        ``{metric: array (episodes,)}`` for coverage, fairness, energy, cfe and return, in
        episode order.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    width = min(num_envs or 64, episodes)
    obs_mode = getattr(controller, "obs_mode", "graph")
    chunks: dict[str, list[np.ndarray]] = {m: [] for m in METRICS}
    env: ReconEnv | None = None
    for first in range(0, episodes, width):
        count = min(width, episodes - first)
        if env is None or env.num_envs != count:
            env = ReconEnv(config, num_envs=count, device=device, seed=seed, obs_mode=obs_mode)
        obs = env.reset(seed=seed, episode=first)
        controller.reset(env)
        for _ in range(config.horizon):
            obs, _, done, info = env.step(controller.act(obs, env))
        assert bool(done.all()), "episodes of one round end together"
        for m in METRICS:
            chunks[m].append(info["episode"][m].cpu().numpy())
    return {m: np.concatenate(v) for m, v in chunks.items()}


def evaluate_controller(
    controller: Controller,
    config: ReconConfig,
    episodes: int,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> dict[str, dict[str, float]]:
    """Means and 95% bootstrap intervals of the episode metrics."""
    return summarize(run_episodes(controller, config, episodes, seed=seed, device=device), seed=seed)
