"""The batched env's public API: Gymnasium spaces, terminated/truncated, the flat vector on
demand, and episodes that do not depend on the batch width."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ehcama.envs import ReconConfig, ReconEnv, seeding
from ehcama.envs.pettingzoo_env import ReconParallelEnv
from ehcama.envs.policies import make_policy
from ehcama.evaluation import run_episodes

CFG = ReconConfig(num_uavs=4, num_pois=12, horizon=6)


def _np(obs_field: torch.Tensor) -> np.ndarray:
    return obs_field.numpy() if obs_field.dtype != torch.bool else obs_field.numpy().astype(np.int8)


@pytest.mark.parametrize("obs_mode", ["graph", "flat", "both"])
@pytest.mark.parametrize("boundary", ["clip", "free"])
def test_spaces_contain_every_observation_and_match_pettingzoo(obs_mode: str, boundary: str) -> None:
    cfg = ReconConfig(num_uavs=4, num_pois=12, horizon=6, boundary=boundary, obs_range=80.0)
    env = ReconEnv(cfg, num_envs=3, seed=0, obs_mode=obs_mode)
    assert env.action_space.shape == (3, 4, 2) and env.single_action_space.shape == (2,)
    assert env.action_space.contains(np.ones((3, 4, 2), np.float32))
    assert not env.action_space.contains(np.full((3, 4, 2), 1.5, np.float32))
    obs = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(2 * cfg.horizon):  # full throttle: speeds reach v_max, UAVs leave with "free"
        batch = {k: _np(v) for k, v in obs.tensors().items()}
        assert set(batch) == set(env.observation_space.spaces)
        assert env.observation_space.contains(batch)
        for i in range(cfg.num_uavs):
            if obs_mode == "flat":
                one = batch["flat"][0, i]
            else:
                one = {"own": batch["uav"][0, i], "uav": batch["uav"][0], "poi": batch["poi"][0],
                       "obs_uav": batch["obs_uav"][0, i], "obs_poi": batch["obs_poi"][0, i], "comm": batch["comm"][0, i]}  # fmt: skip
                if obs_mode == "both":
                    one["flat"] = batch["flat"][0, i]
            assert env.single_observation_space.contains(one)
        obs = env.step(torch.sign(torch.rand(3, 4, 2, generator=gen) - 0.5)).obs
    if obs_mode != "both":  # the PettingZoo view has the same per-UAV spaces
        view = ReconParallelEnv(cfg, obs_mode=obs_mode)
        assert view.observation_space("uav_0") == env.single_observation_space
        assert view.action_space("uav_0") == env.single_action_space


def test_terminated_never_truncated_at_the_horizon_and_done_mask() -> None:
    env = ReconEnv(CFG, num_envs=3, seed=1)
    env.reset()
    env.step(torch.zeros(3, 4, 2))
    env.reset(mask=torch.tensor([False, True, False]))  # env 1 is one timeslot behind
    for t in range(2, CFG.horizon + 2):
        out = env.step(torch.zeros(3, 4, 2))
        obs, reward, done, info = out  # still unpacks as four
        assert not out.terminated.any() and torch.equal(out.truncated, done)
        assert torch.equal(done, out.terminated | out.truncated)
        ended = [t == CFG.horizon, t == CFG.horizon + 1, t == CFG.horizon]
        assert done.tolist() == ended
        if any(ended):
            assert torch.equal(info["done_mask"], done)
            assert all(v.shape == (3,) for v in info["episode"].values())
        else:
            assert "episode" not in info and "done_mask" not in info


def test_flat_on_demand_in_graph_mode_equals_the_flat_env() -> None:
    graph = ReconEnv(CFG, num_envs=2, seed=3, obs_mode="graph")
    flat = ReconEnv(CFG, num_envs=2, seed=3, obs_mode="flat")
    o_g, o_f = graph.reset(), flat.reset()
    assert o_g.has_flat and "flat" not in o_g.tensors()  # not computed until asked
    assert torch.equal(o_g.flat, o_f.flat)
    gen = torch.Generator().manual_seed(0)
    for _ in range(CFG.horizon):  # across the auto-reset, final observation included
        a = torch.rand(2, 4, 2, generator=gen) * 2 - 1
        o_g, _, _, info_g = graph.step(a)
        o_f, _, _, info_f = flat.step(a)
        assert torch.equal(o_g.flat, o_f.flat)
        assert torch.equal(o_g[1:].flat, o_f.flat[1:])
    assert torch.equal(info_g["final_obs"].flat, info_f["final_obs"].flat)


def _starts(env: ReconEnv) -> tuple[torch.Tensor, torch.Tensor]:
    return env.uav_pos.clone(), env.poi_pos.clone()


@pytest.mark.parametrize("layout", ["uniform", "clustered"])
def test_episode_k_is_the_same_at_any_batch_width(layout: str) -> None:
    cfg = ReconConfig(num_uavs=4, num_pois=12, horizon=3, poi_layout=layout)
    wide = ReconEnv(cfg, num_envs=6, seed=9)
    wide.reset()
    uav6, poi6 = _starts(wide)
    narrow = ReconEnv(cfg, num_envs=4, seed=9)
    narrow.reset()
    first = _starts(narrow)
    for _ in range(cfg.horizon):  # the auto-reset starts episodes 4..7
        narrow.step(torch.zeros(4, 4, 2))
    assert narrow.episode_index.tolist() == [4, 5, 6, 7]
    second = _starts(narrow)
    assert torch.equal(torch.cat([first[0], second[0][:2]]), uav6)
    assert torch.equal(torch.cat([first[1], second[1][:2]]), poi6)
    one = ReconEnv(cfg, num_envs=1, seed=9)
    one.reset(episode=5)
    assert torch.equal(one.uav_pos[0], uav6[5]) and torch.equal(one.poi_pos[0], poi6[5])
    # a masked reset takes the next number; another seed gives other episodes
    wide.reset(mask=torch.tensor([False, False, True, False, False, False]))
    assert wide.episode_index.tolist() == [0, 1, 6, 3, 4, 5]
    other = ReconEnv(cfg, num_envs=6, seed=10)
    other.reset()
    assert not torch.equal(other.uav_pos, uav6) and not torch.equal(other.poi_pos, poi6)
    # PoIs depend on (seed, episode) only, not on the team size
    bigger = ReconEnv(ReconConfig(num_uavs=9, num_pois=12, horizon=3, poi_layout=layout), num_envs=6, seed=9)
    bigger.reset()
    assert torch.equal(bigger.poi_pos, poi6)


@pytest.mark.parametrize("policy", ["random", "hover", "heuristic"])
def test_evaluation_does_not_depend_on_the_batch_width(policy: str) -> None:
    cfg = ReconConfig(num_uavs=5, num_pois=20, horizon=8)
    # 70 episodes: one at a time, in rounds of 3 (the last one partial), 7 and 64 (one full, one partial)
    runs = [run_episodes(make_policy(policy, seed=4), cfg, 70, seed=99, num_envs=w) for w in (1, 3, 7, 64)]
    for other in runs[1:]:
        for key, values in runs[0].items():
            np.testing.assert_array_equal(other[key], values)
    assert len(set(runs[0]["return"].tolist())) > 1  # different episodes, not one repeated


def test_state_dict_continues_the_episode_numbering() -> None:
    env = ReconEnv(CFG, num_envs=2, seed=5)
    env.reset()
    for _ in range(CFG.horizon + 1):
        env.step(torch.zeros(2, 4, 2))
    state = env.state_dict()
    twin = ReconEnv(CFG, num_envs=2, seed=0)
    twin.load_state_dict(state)
    assert twin.seed == 5 and twin.episode_index.tolist() == [2, 3]
    for _ in range(CFG.horizon):
        a, b = env.step(torch.zeros(2, 4, 2)), twin.step(torch.zeros(2, 4, 2))
        assert torch.equal(a.reward, b.reward) and torch.equal(a.obs.uav, b.obs.uav)
    assert env.episode_index.tolist() == twin.episode_index.tolist() == [4, 5]
    with pytest.raises(ValueError, match="seed"):
        twin.load_state_dict({k: v for k, v in state.items() if k != "seed"})


def test_bad_seed_and_episode_are_rejected() -> None:
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*63 - 1\]"):
        ReconEnv(CFG, seed=-1)
    for bad in (-2, 2**63, True):
        with pytest.raises(ValueError, match=r"episode must be an integer in \[0, 2\*\*63 - 1\] or None"):
            ReconEnv(CFG).reset(episode=bad)


def test_counter_based_uniforms_are_uniform_and_keyed() -> None:
    u = seeding.uniform(0, torch.arange(200), seeding.STREAM_UAV_POS, 500)
    assert float(u.min()) >= 0.0 and float(u.max()) < 1.0
    assert abs(float(u.mean()) - 0.5) < 0.01 and abs(float(u.std()) - 12**-0.5) < 0.01
    # a row depends on its own (seed, episode, stream) only
    assert torch.equal(seeding.uniform(0, torch.tensor([150]), 0, 500)[0], u[150])
    assert not torch.equal(seeding.uniform(0, torch.arange(200), 1, 500), u)
    z = seeding.normal(0, torch.arange(200), seeding.STREAM_POI_NOISE, 500)
    assert abs(float(z.mean())) < 0.02 and abs(float(z.std()) - 1.0) < 0.02
