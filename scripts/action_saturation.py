"""How saturated a trained policy's actions are: the fraction of action components with
|a| > 0.999 (tanh at its bound, where its gradient vanishes), over the first timeslots of fresh
episodes of the run's evaluation seed, mean action. Reads ``policy.pt`` or the last checkpoint.

    python scripts/action_saturation.py RUN_OR_TRIAL_DIR [...] [--envs 8] [--timeslots 50]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ehcama.agent import load_controller
from ehcama.algos import get_method
from ehcama.envs import ReconEnv
from ehcama.train import EVAL_SEED_OFFSET, use_threads


def saturation(run_dir: Path, envs: int, timeslots: int) -> float:
    cfg, controller = load_controller(run_dir, deterministic=True, seed=0)
    env = ReconEnv(cfg.env, num_envs=envs, seed=cfg.seed + EVAL_SEED_OFFSET, obs_mode=get_method(cfg.method).obs_mode)
    obs = env.reset()
    saturated = []
    for _ in range(timeslots):
        action = controller.act(obs, env)
        saturated.append((action.abs() > 0.999).float().mean())
        obs = env.step(action)[0]
    return float(torch.stack(saturated).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+", type=Path)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--timeslots", type=int, default=50)
    args = parser.parse_args()
    use_threads(0)  # one thread: the same numbers in every process
    for path in args.dirs:
        run_dir = path / "run" if (path / "run" / "config.json").is_file() else path
        print(f"{path}: {saturation(run_dir, args.envs, args.timeslots):.1%} of action components at |a| > 0.999")


if __name__ == "__main__":
    main()
