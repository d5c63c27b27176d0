"""The PettingZoo adapter: API conformance, seeding, spaces, truncation and agreement with the
batched environment it wraps."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from ehcama.envs import ReconConfig, ReconEnv
from ehcama.envs.pettingzoo_env import ReconParallelEnv

CONFIG = ReconConfig(num_uavs=3, num_pois=10, horizon=20)
MODES = ("flat", "graph")


@pytest.mark.parametrize("obs_mode", MODES)
def test_parallel_api(obs_mode: str) -> None:
    env = ReconParallelEnv(CONFIG, obs_mode=obs_mode)
    with warnings.catch_warnings():
        # parallel_api_test signals key mismatches and revived agents only by warnings
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=CONFIG.horizon + 5)


@pytest.mark.parametrize("obs_mode", MODES)
def test_parallel_seed(obs_mode: str) -> None:
    parallel_seed_test(lambda: ReconParallelEnv(CONFIG, obs_mode=obs_mode))


@pytest.mark.parametrize("boundary", ["clip", "free"])
@pytest.mark.parametrize("obs_mode", MODES)
def test_spaces_contain_observations_and_truncation(obs_mode: str, boundary: str) -> None:
    config = ReconConfig(num_uavs=3, num_pois=10, horizon=20, boundary=boundary, obs_range=60.0)
    env = ReconParallelEnv(config, obs_mode=obs_mode)
    assert env.metadata["name"] == "ehcama_recon_v0"
    obs, infos = env.reset(seed=3)
    assert env.agents == ["uav_0", "uav_1", "uav_2"] and set(infos) == set(env.agents)
    rng = np.random.default_rng(0)
    for t in range(config.horizon):
        for agent in env.possible_agents:
            assert env.observation_space(agent).contains(obs[agent]), (t, agent)
        assert env.state_space.contains(env.state())
        # full-throttle actions so that speeds hit v_max and, with "free", UAVs leave the area
        actions = {a: np.sign(rng.uniform(-1, 1, 2)).astype(np.float32) for a in env.agents}
        obs, rewards, terms, truncs, infos = env.step(actions)
        assert not any(terms.values())
        last = t == config.horizon - 1
        assert all(v == last for v in truncs.values())
        assert all(("episode" in i) == last for i in infos.values())
    for agent in env.possible_agents:
        assert env.observation_space(agent).contains(obs[agent])
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert len(env.agents) == 3


def test_space_objects_are_cached_and_validated() -> None:
    env = ReconParallelEnv(CONFIG, obs_mode="graph")
    assert env.observation_space("uav_1") is env.observation_space("uav_1")
    assert env.action_space("uav_1") is env.action_space("uav_1")
    space = env.action_space("uav_0")
    assert space.shape == (2,) and space.dtype == np.float32
    assert float(space.low.min()) == -1.0 and float(space.high.max()) == 1.0
    assert set(env.observation_space("uav_0").spaces) == {"own", "uav", "poi", "obs_uav", "obs_poi", "comm"}
    assert ReconParallelEnv(CONFIG).observation_space("uav_0").shape == (CONFIG.flat_dim,)
    with pytest.raises(ValueError, match="obs_mode"):
        ReconParallelEnv(CONFIG, obs_mode="both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="render_mode"):
        ReconParallelEnv(CONFIG, render_mode="human")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing"):
        env.step({"uav_0": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="shape"):
        env.step({a: np.zeros(3, np.float32) for a in env.agents})


@pytest.mark.parametrize("obs_mode", MODES)
def test_matches_batched_env(obs_mode: str) -> None:
    """Same seed and actions: same rewards, same final observation (not the auto-reset one)
    and the same episode metrics as ReconEnv run directly."""
    seed = 11
    actions = torch.rand(CONFIG.horizon, 1, CONFIG.num_uavs, 2, generator=torch.Generator().manual_seed(5)) * 2 - 1
    direct = ReconEnv(CONFIG, seed=seed, obs_mode="flat")
    direct.reset()
    env = ReconParallelEnv(CONFIG, obs_mode=obs_mode)
    env.reset(seed=seed)
    for t in range(CONFIG.horizon):
        d_obs, d_reward, d_done, d_info = direct.step(actions[t])
        obs, rewards, _, _, infos = env.step({a: actions[t, 0, i].numpy() for i, a in enumerate(env.possible_agents)})
        assert [rewards[a] for a in env.possible_agents] == d_reward[0].tolist()
    assert bool(d_done[0])
    final = d_info["final_obs"]
    fresh = d_obs  # the first observation of the next episode, which must not leak
    for i, agent in enumerate(env.possible_agents):
        if obs_mode == "flat":
            np.testing.assert_array_equal(obs[agent], final.flat[0, i].numpy())
            assert not np.array_equal(obs[agent], fresh.flat[0, i].numpy())
        else:
            np.testing.assert_array_equal(obs[agent]["uav"], final.uav[0].numpy())
            np.testing.assert_array_equal(obs[agent]["own"], final.uav[0, i].numpy())
            np.testing.assert_array_equal(obs[agent]["obs_poi"], final.obs_poi[0, i].numpy())
            assert not np.array_equal(obs[agent]["uav"], fresh.uav[0].numpy())
        expected = {k: float(v[0]) for k, v in d_info["episode"].items()}
        assert infos[agent]["episode"] == expected
    assert set(expected) >= {"coverage", "fairness", "energy", "cfe"}


def test_render_and_seeded_spaces() -> None:
    env = ReconParallelEnv(CONFIG, render_mode="rgb_array", render_size=96)
    env.reset(seed=2)
    frame = env.render()
    assert frame is not None and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[1:] == (96, 3)
    samples = [env.action_space("uav_0").sample() for _ in range(3)]
    env.reset(seed=2)
    assert all(np.array_equal(a, env.action_space("uav_0").sample()) for a in samples)
    for _ in range(CONFIG.horizon):
        env.step({a: env.action_space(a).sample() for a in env.agents})
    last = env.render()
    assert last is not None and last.shape == frame.shape
    assert env.render() is not None  # the finished episode's last timeslot stays drawable
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert ReconParallelEnv(CONFIG).render() is None  # no render_mode: a warning, no picture
