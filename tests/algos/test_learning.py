"""A learning check for every registered method: a short run beats its untrained self.

Parametrized over the registry, so a new method shows up here automatically. EHCAMA and
Variant B have their own, stricter checks (tests/algos/test_maxent.py, tests/algos/test_a2c.py).
The runs use one torch thread, so that a check gives the same run on any machine and in any
process (RL training is chaotic: a different thread count rounds differently and gives another
run). Measured at these budgets (mean-action return, untrained -> trained, 6 UAVs): SAC
-192.7 -> +117.3; DDPG -192.7 -> +18.7; DHCAMA -213.6 -> +78.0; HAMA -197.8 -> +431.0 (and
-160.9 -> +352.3 with seed 1); Variant A -213.6 -> +211.0 (seeds 1 and 2: -135.9 -> +185.8,
-210.3 -> +185.5); MADDPG -160.1 -> -56.8 (one network per UAV: each sees a sixth of
the data a shared network sees, hence the longer budget; 640 episodes gave -120.5).
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from ehcama.algos import METHODS
from ehcama.config import preset
from ehcama.envs import ReconConfig
from ehcama.train import Trainer

DEDICATED = {"ehcama", "variant-b"}
SEEDS = (0, 1)
"""A method must learn with one of these seeds, tried in turn. One seed is not enough on every
machine: a seed's run is the same on one machine, but CPUs round differently (ATen's vector
kernels and the BLAS pick their code by CPU) and RL training is chaotic, so a seed that learns
on one CPU may still be at its start on another after this budget (HAMA, seed 0: +431.0 on the
machines this was first measured on, -193.9 on a later AVX-512 one, where it learns again with
ATEN_CPU_CAPABILITY=default; seed 1 learns on both)."""
FIRST = {"hama": 1, "ddpg": 1}
"""The seed a method tries first where seed 0 is known to fail on the machines measured (HAMA:
-193.9 on the AVX-512 machine and -203.9 -> -193.8 on an AMD EPYC with AVX2; DDPG: -199.0 ->
-154.5 on the AVX2 one, short of the 50; seed 1 learns there, and HAMA's on both): the same
check, without a run known to fail first (a learning check is the suite's longest kind of test)."""
BUDGET = {"sac": 160, "ddpg": 320, "dhcama": 320, "hama": 320, "variant-a": 320, "maddpg": 1280}
"""Training episodes (6 UAVs, 8 envs, d = 32) after which the method must beat its untrained self."""


@pytest.mark.slow
@pytest.mark.parametrize("method", sorted(set(METHODS) - DEDICATED))
def test_method_learns_beyond_its_untrained_self(tmp_path, method):
    assert method in BUDGET, f"{method}: give the new method a learning budget in BUDGET"
    episodes = BUDGET[method]
    cfg = replace(
        preset("quick", method=method), device="cpu", env=ReconConfig(num_uavs=6), episodes=episodes, num_envs=8,
        hidden=32, batch_size=64, buffer_capacity=episodes * 100, updates_per_timeslot=0.1, warmup_timeslots=800,
        eval_every=0, final_eval_episodes=32, gif=False, threads=1,
    )  # fmt: skip
    runs = []
    first = FIRST.get(method, SEEDS[0])
    for seed in (first, *(s for s in SEEDS if s != first)):
        trainer = Trainer(replace(cfg, seed=seed), tmp_path / f"seed{seed}", progress=False)
        before = trainer.evaluate(32, deterministic=True)["return"]["mean"]
        result = trainer.train()
        after = result["results"][f"{method} (mean action)"]["return"]["mean"]
        runs.append((seed, before, after))
        if after > before + 50:
            return
    pytest.fail(f"{method} did not beat its untrained self by 50 with any seed: (seed, before, after) = {runs}")
