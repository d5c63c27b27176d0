"""``ReconEnv(compile=True)``: the torch.compile-d step gives the eager step's results."""

from __future__ import annotations

import pytest
import torch

from ehcama.envs import ReconConfig, ReconEnv, recon


@pytest.mark.slow
@pytest.mark.parametrize(
    ("num_uavs", "obs_mode", "boundary"),
    [(7, "graph", "clip"), (60, "both", "free")],  # sharing groups by the closure; by the labelling
)
def test_compiled_step_matches_the_eager_step(num_uavs, obs_mode, boundary):
    cfg = ReconConfig(num_uavs=num_uavs, boundary=boundary, horizon=15)
    eager = ReconEnv(cfg, num_envs=6, seed=3, obs_mode=obs_mode)
    fused = ReconEnv(cfg, num_envs=6, seed=3, obs_mode=obs_mode, compile=True)
    eager.reset()
    fused.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):  # across an auto-reset
        a = torch.rand(6, num_uavs, 2, generator=gen) * 2.4 - 1.2
        o1, r1, d1, i1 = eager.step(a)
        o2, r2, d2, i2 = fused.step(a)
        torch.testing.assert_close(r2, r1, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(fused.uav_pos, eager.uav_pos, rtol=1e-5, atol=1e-4)
        for name in ("obs_uav", "obs_poi", "comm"):
            assert getattr(o2, name).dtype == torch.bool, name
            assert torch.equal(getattr(o1, name), getattr(o2, name)), name
        torch.testing.assert_close(o2.uav, o1.uav)
        if obs_mode != "graph":
            torch.testing.assert_close(o2.flat, o1.flat, rtol=1e-5, atol=1e-5)
        assert torch.equal(d1, d2) and torch.equal(i1["cover"], i2["cover"])
        if "episode" in i1:
            for key, value in i1["episode"].items():
                torch.testing.assert_close(i2["episode"][key], value, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_compiled_step_falls_back_to_the_eager_step_when_labels_have_not_settled(monkeypatch):
    # One labelling round is too few for most swarms of 60: the compiled step must notice and
    # give the eager (exact) step's results.
    monkeypatch.setattr(recon, "_sv_rounds", lambda n: 1)
    cfg = ReconConfig(num_uavs=60, horizon=8)
    eager = ReconEnv(cfg, num_envs=3, seed=5)
    fused = ReconEnv(cfg, num_envs=3, seed=5, compile=True)
    redone = []
    exact = fused._transition_eager
    fused._transition_eager = lambda *args: redone.append(1) or exact(*args)
    eager.reset()
    fused.reset()
    gen = torch.Generator().manual_seed(1)
    for _ in range(5):
        a = torch.rand(3, 60, 2, generator=gen) * 2 - 1
        _, r1, _, i1 = eager.step(a)
        _, r2, _, i2 = fused.step(a)
        torch.testing.assert_close(r2, r1, rtol=1e-5, atol=1e-5)
        assert torch.equal(i1["cover"], i2["cover"])
    assert redone, "the labels always settled in one round: the fallback was not exercised"


@pytest.mark.slow
def test_compiled_step_rejects_non_finite_actions_and_changes_nothing():
    env = ReconEnv(ReconConfig(num_uavs=4, num_pois=6), num_envs=2, seed=0, compile=True)
    env.reset()
    env.step(torch.zeros(2, 4, 2))
    before = env.state_dict()
    bad = torch.zeros(2, 4, 2)
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="actions must be finite"):
        env.step(bad)
    after = env.state_dict()
    assert all(torch.equal(after[key], value) for key, value in before.items())


def test_compile_must_be_a_bool():
    with pytest.raises(ValueError, match="compile must be true or false, got 'yes'"):
        ReconEnv(ReconConfig(num_uavs=3), compile="yes")
