"""Property-based tests (hypothesis): random valid scenarios, states and actions keep the
environment's invariants; random invalid ones raise the one-line error and change nothing; the
config check agrees with what a run really does.

Derandomized (the same examples on every run and machine), no deadline (a 200-UAV step on a
shared CPU has no fixed cost), few examples per property to keep the suite fast.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ehcama.config import TrainConfig, check_trainable, planned_updates, preset
from ehcama.envs import ReconConfig, ReconEnv, metrics_from_history

PROPERTY = settings(max_examples=25, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])

scenarios = st.builds(
    ReconConfig,
    num_uavs=st.integers(1, 200),
    num_pois=st.integers(1, 60),
    horizon=st.integers(1, 4),
    area=st.floats(20.0, 400.0),
    v_max=st.floats(0.5, 30.0),
    acc=st.floats(0.1, 10.0),
    recon_range=st.floats(1.0, 40.0),
    obs_range=st.floats(1.0, 60.0),
    comm_range=st.floats(1.0, 90.0),
    e_hover=st.floats(0.01, 2.0),
    e_move=st.floats(0.0, 2.0),
    boundary=st.sampled_from(["clip", "free"]),
    share_scope=st.sampled_from(["group", "neighbours"]),
    poi_layout=st.sampled_from(["uniform", "clustered"]),
)


def start_state(cfg: ReconConfig, num_envs: int, gen: torch.Generator, corners: bool) -> dict[str, torch.Tensor]:
    """Random positions in the area (some on its border or corners) and velocities of speed <= v_max."""
    pos = torch.rand(num_envs, cfg.num_uavs, 2, generator=gen) * cfg.area
    if corners:
        pos[..., ::2, :] = torch.randint(0, 2, pos[..., ::2, :].shape, generator=gen).float() * cfg.area
    angle = torch.rand(num_envs, cfg.num_uavs, generator=gen) * 2 * math.pi
    speed = torch.rand(num_envs, cfg.num_uavs, generator=gen) * cfg.v_max
    speed[..., ::3] = cfg.v_max  # full speed too
    vel = torch.stack([angle.cos(), angle.sin()], -1) * speed.unsqueeze(-1) * (1 - 1e-6)
    return {"uav_pos": pos, "uav_vel": vel}


def random_actions(shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    """Actions inside and beyond the box [-1, 1]^2, its border and zeros included."""
    actions = (torch.rand(shape, generator=gen) * 2 - 1) * 3
    pick = torch.randint(0, 4, shape, generator=gen)
    actions = torch.where(pick == 1, actions.sign(), actions)
    return torch.where(pick == 2, torch.zeros_like(actions), actions)


@PROPERTY
@given(cfg=scenarios, num_envs=st.integers(1, 3), seed=st.integers(0, 2**31 - 1), corners=st.booleans())
@example(cfg=ReconConfig(num_uavs=200, num_pois=60, horizon=2, boundary="free", share_scope="neighbours"), num_envs=2,
         seed=1, corners=True)  # the largest team, explicitly
@example(cfg=ReconConfig(num_uavs=200, num_pois=60, horizon=3, poi_layout="clustered"), num_envs=1, seed=2, corners=True)
def test_random_scenarios_states_and_actions_keep_the_invariants(cfg, num_envs, seed, corners):
    gen = torch.Generator().manual_seed(seed)
    env = ReconEnv(cfg, num_envs=num_envs, seed=seed, obs_mode="both")
    env.reset(state=start_state(cfg, num_envs, gen, corners))
    B, N, n, T = num_envs, cfg.num_uavs, cfg.num_pois, cfg.horizon
    covered, energies = [], []
    episodes = 0
    for step in range(2 * T + 1):
        obs, reward, done, info = env.step(random_actions((B, N, 2), gen))
        speed = env.uav_vel.norm(dim=-1)
        assert bool((speed <= cfg.v_max * (1 + 1e-5)).all())
        if cfg.boundary == "clip":
            assert bool(((env.uav_pos >= 0) & (env.uav_pos <= cfg.area)).all())
        assert bool(torch.isfinite(reward).all()) and bool(torch.isfinite(obs.flat).all())
        assert bool(((info["energy"] >= cfg.e_hover - 1e-6) & (info["energy"] <= cfg.e_hover + cfg.e_move + 1e-5)).all())
        cover = info["cover"]  # (B, N, n)
        counts = cover.sum(1)  # UAVs covering each PoI
        assert bool(((counts >= 0) & (counts <= N)).all())
        n_covered = cover.any(1).sum(-1)
        assert bool(((n_covered >= 0) & (n_covered <= n)).all())
        covered.append(cover.any(1))
        energies.append(info["energy"])
        assert bool(((env.poi_cover_time >= 0) & (env.poi_cover_time <= T)).all())
        if "episode" in info:
            episodes += 1
            assert bool(done.all()) and (step + 1) % T == 0
            m = info["episode"]
            for key in ("coverage", "fairness"):
                assert bool(((m[key] >= 0) & (m[key] <= 1 + 1e-6)).all()), key
            assert bool(((m["energy"] >= cfg.e_hover - 1e-6) & (m["energy"] <= cfg.e_hover + cfg.e_move + 1e-5)).all())
            torch.testing.assert_close(m["cfe"], m["coverage"] * m["fairness"] / m["energy"])
            # the episode's sums started from zero at the auto-reset: they equal its own history
            history = metrics_from_history(torch.stack(covered[-T:], 1), torch.stack(energies[-T:], 1))
            for key in ("coverage", "fairness", "energy", "cfe"):
                torch.testing.assert_close(m[key], history[key], rtol=1e-5, atol=1e-6)
            # the auto-reset is exact: a fresh episode at t = 0, at rest, nothing covered yet, and
            # the returned observation is that episode's first one
            assert bool((env.t == 0).all()) and bool((env.uav_vel == 0).all())
            assert bool((env.poi_cover_time == 0).all())
            assert bool(((env.uav_pos >= 0) & (env.uav_pos <= cfg.area)).all())
            torch.testing.assert_close(obs.uav[..., :2], env.uav_pos / cfg.area)
            assert bool((obs.uav[..., 2:] == 0).all())
            final = info["final_obs"]
            assert final.uav.shape == obs.uav.shape
        else:
            assert not bool(done.any())
    assert episodes == (2 * T + 1) // T


# ---------------------------------------------------------------------------- invalid input
NUMBER_FIELDS = ["area", "v_max", "acc", "recon_range", "obs_range", "comm_range", "e_hover", "poi_cluster_std"]
bad_numbers = st.sampled_from([0.0, -1.0, -1e9, float("nan"), float("inf"), float("-inf"), "10", None, True])
bad_ints = st.sampled_from([0, -3, 2.5, "4", None, True, float("nan")])
bad_choices = st.sampled_from(["", "Clip", "wrap", 3, None])


@PROPERTY
@given(data=st.data())
def test_random_invalid_configs_raise_one_line_naming_the_field(data):
    kind = data.draw(st.sampled_from(["number", "int", "choice"]))
    if kind == "number":
        field, value = data.draw(st.sampled_from(NUMBER_FIELDS)), data.draw(bad_numbers)
    elif kind == "int":
        field, value = data.draw(st.sampled_from(["num_uavs", "num_pois", "horizon", "poi_clusters"])), data.draw(bad_ints)
    else:
        field, value = data.draw(st.sampled_from(["boundary", "share_scope", "poi_layout"])), data.draw(bad_choices)
    with pytest.raises(ValueError) as info:
        ReconConfig(**{field: value})
    message = str(info.value)
    assert f"ReconConfig.{field}" in message and "\n" not in message


def _same(before: dict[str, torch.Tensor], after: dict[str, torch.Tensor]) -> bool:
    return before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)


def _stepped_env(num_uavs: int, num_envs: int, seed: int) -> tuple[ReconEnv, torch.Generator]:
    gen = torch.Generator().manual_seed(seed)
    env = ReconEnv(ReconConfig(num_uavs=num_uavs, num_pois=7, horizon=3), num_envs=num_envs, seed=seed)
    env.reset()
    env.step(random_actions((num_envs, num_uavs, 2), gen))
    return env, gen


@PROPERTY
@given(num_uavs=st.integers(1, 200), num_envs=st.integers(1, 3), seed=st.integers(0, 2**31 - 1), data=st.data())
def test_random_invalid_actions_raise_one_line_and_change_nothing(num_uavs, num_envs, seed, data):
    env, gen = _stepped_env(num_uavs, num_envs, seed)
    before = env.state_dict()
    B, N = num_envs, num_uavs
    if data.draw(st.booleans()):
        actions = torch.zeros(data.draw(st.sampled_from([(B, N + 1, 2), (B + 1, N, 2), (B, N), (B, N, 3), (N, 2)])))
    else:
        actions = random_actions((B, N, 2), gen)
        index = tuple(data.draw(st.integers(0, s - 1)) for s in actions.shape)
        actions[index] = data.draw(st.sampled_from([float("nan"), float("inf"), float("-inf")]))
    with pytest.raises(ValueError) as info:
        env.step(actions)
    assert "\n" not in str(info.value) and str(info.value).startswith("actions must")
    assert _same(before, env.state_dict())  # nothing changed: the env goes on as before
    env.step(torch.zeros(B, N, 2))


@settings(PROPERTY)
@given(num_uavs=st.integers(1, 200), num_envs=st.integers(1, 3), seed=st.integers(0, 2**31 - 1), data=st.data())
def test_random_invalid_states_raise_one_line_and_change_nothing(num_uavs, num_envs, seed, data):
    env, gen = _stepped_env(num_uavs, num_envs, seed)
    cfg, B, N = env.config, num_envs, num_uavs
    before = env.state_dict()
    state = start_state(cfg, B, gen, corners=False)
    i, u, axis = data.draw(st.integers(0, B - 1)), data.draw(st.integers(0, N - 1)), data.draw(st.integers(0, 1))
    kind = data.draw(st.sampled_from(["outside", "too-fast", "nan", "shape"]))
    if kind == "outside":
        state["uav_pos"][i, u, axis] = data.draw(st.sampled_from([-1e-3, -50.0, cfg.area * 1.001, 1e9]))
    elif kind == "too-fast":
        state["uav_vel"][i, u] = torch.tensor([cfg.v_max, cfg.v_max])
    elif kind == "nan":
        state[data.draw(st.sampled_from(["uav_pos", "uav_vel"]))][i, u, axis] = float("nan")
    else:
        state["uav_pos"] = torch.zeros(B, N + 1, 2)
    with pytest.raises(ValueError) as info:
        env.reset(state=state)
    assert "\n" not in str(info.value) and str(info.value).startswith("state[")
    assert _same(before, env.state_dict())  # nothing changed: the env goes on as before


# ---------------------------------------------------------------------------- the config check
def _counted_updates(cfg: TrainConfig, monkeypatch, tmp_path) -> int:
    """Updates a real trainer pays for in ``cfg``'s run (the collection loop of Trainer.train,
    with each update counted instead of computed)."""
    import ehcama.train as train_module

    monkeypatch.setattr(train_module, "check_trainable", lambda *a, **k: None)
    trainer = train_module.Trainer(cfg, tmp_path, progress=False)
    counted = []
    monkeypatch.setattr(trainer, "update", lambda batch=None: counted.append(1))
    trainer.start_collection()
    while trainer.episodes < cfg.episodes:
        done, info = trainer.step()
        if "episode" in info:
            trainer.episodes += int(done.sum())
    return len(counted)


@settings(PROPERTY, max_examples=20, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(
    horizon=st.integers(1, 6), num_envs=st.integers(1, 4), episodes=st.integers(1, 12), extra_slots=st.integers(0, 3),
    batch=st.integers(1, 40), warmup=st.integers(0, 60), upt=st.sampled_from([0.01, 0.05, 0.1, 0.25, 0.5, 1.0]),
)  # fmt: skip
def test_the_config_check_predicts_the_updates_of_a_real_run(monkeypatch, tmp_path_factory, horizon, num_envs, episodes,
                                                             extra_slots, batch, warmup, upt):  # fmt: skip
    cfg = replace(preset("smoke", method="sac"), device="cpu", hidden=4, heads=1, env=ReconConfig(num_uavs=1, num_pois=2, horizon=horizon),
                  num_envs=num_envs, episodes=episodes, buffer_capacity=(num_envs + extra_slots) * horizon, batch_size=batch,
                  warmup_timeslots=warmup, updates_per_timeslot=upt, eval_every=0, checkpoint_every=0)  # fmt: skip
    with monkeypatch.context() as patch:
        counted = _counted_updates(cfg, patch, tmp_path_factory.mktemp("run"))
    assert planned_updates(cfg) == counted
    if counted:
        check_trainable(cfg)
    else:
        with pytest.raises(ValueError, match=r"TrainConfig\.(batch_size|warmup_timeslots|updates_per_timeslot)") as info:
            check_trainable(cfg)
        assert "\n" not in str(info.value)
