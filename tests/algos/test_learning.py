"""A learning check for every registered method: a short run beats its untrained self.

Parametrized over the registry, so a new method shows up here automatically. EHCAMA and
Variant B have their own, stricter checks (tests/algos/test_maxent.py, tests/algos/test_a2c.py).
A method without an established budget is skipped with that reason, visibly: HAMA and MADDPG
do not yet beat their untrained selves within 320 episodes of this small scenario, and Variant A
did in one run (-213.6 -> +160.1) but not in another (-213.6 -> -194.0), so its budget is not
established either (see the closing notes of issue #4); no budget is chosen to force it.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from ehcama.algos import METHODS
from ehcama.config import preset
from ehcama.envs import ReconConfig
from ehcama.train import Trainer

DEDICATED = {"ehcama", "variant-b"}
BUDGET = {"sac": 160, "ddpg": 320, "dhcama": 320}
"""Training episodes (6 UAVs, 8 envs, d = 32) after which the method must beat its untrained self."""


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(set(METHODS) - DEDICATED))
def test_method_learns_beyond_its_untrained_self(tmp_path, method):
    if method not in BUDGET:
        pytest.skip(f"{method}: no learning budget established yet")
    episodes = BUDGET[method]
    cfg = replace(
        preset("quick", method=method), device="cpu", env=ReconConfig(num_uavs=6), episodes=episodes, num_envs=8,
        hidden=32, batch_size=64, buffer_capacity=episodes * 100, updates_per_timeslot=0.1, warmup_timeslots=800,
        eval_every=0, final_eval_episodes=32, gif=False,
    )  # fmt: skip
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    before = trainer.evaluate(32, deterministic=True)["return"]["mean"]
    result = trainer.train()
    after = result["results"][f"{method} (mean action)"]["return"]["mean"]
    assert after > before + 50, (method, before, after)
