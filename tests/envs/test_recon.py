"""The reconnaissance environment against hand-computed cases and a slow loop reference."""

from __future__ import annotations

import math

import pytest
import torch

from ehcama.envs import (
    ReconConfig,
    ReconEnv,
    connected_components,
    jain_fairness,
    metrics_from_history,
)
from ehcama.envs.recon import _reachable


def make_env(uav_pos, poi_pos, uav_vel=None, **overrides) -> ReconEnv:
    uav = torch.tensor(uav_pos, dtype=torch.float32)
    poi = torch.tensor(poi_pos, dtype=torch.float32)
    config = ReconConfig(num_uavs=uav.shape[0], num_pois=poi.shape[0], **overrides)
    env = ReconEnv(config, num_envs=1, seed=0)
    state = {"uav_pos": uav, "poi_pos": poi}
    if uav_vel is not None:
        state["uav_vel"] = torch.tensor(uav_vel, dtype=torch.float32)
    env.reset(state=state)
    return env


def step(env: ReconEnv, actions=None):
    if actions is None:
        actions = torch.zeros(1, env.config.num_uavs, 2)
    else:
        actions = torch.tensor(actions, dtype=torch.float32).view(1, env.config.num_uavs, 2)
    return env.step(actions)


FAR_POIS = [[5.0, 5.0], [5.0, 195.0], [195.0, 5.0]]


# ---------------------------------------------------------------------------- rewards by hand
def test_lone_uav_covering_nothing_is_penalised():
    env = make_env([[100, 100]], FAR_POIS)
    _, reward, _, _ = step(env)
    # r_indv = -1, r_shared = 0, E = E_h = 0.5  ->  -1 / 0.5
    assert reward.item() == pytest.approx(-2.0)


def test_lone_uav_covering_three_pois():
    # distances 0, 5 and exactly 10 (the range test is inclusive)
    env = make_env([[100, 100]], [[100, 100], [105, 100], [100, 110], [100, 111]])
    _, reward, _, info = step(env)
    assert info["cover"][0, 0].tolist() == [True, True, True, False]
    assert reward.item() == pytest.approx(3 / 0.5)


def test_two_uavs_of_one_component_share():
    # A covers P1 (shared) and P2; B covers P1 and P3. Others' PoIs: 2 for each.
    env = make_env([[50, 50], [60, 50]], [[55, 50], [42, 50], [68, 50]])
    _, reward, _, _ = step(env)
    # n_indv = 1, n_shared = 2, N_share = 1: (1 + 0.1 * 2 / 1) / 0.5
    assert reward[0].tolist() == pytest.approx([2.4, 2.4])


def _chain(scope: str):
    # A - B - C chained by communication (25 apart, comm 30); A and C are 50 apart.
    uavs = [[20, 100], [45, 100], [70, 100]]
    pois = [[20, 100], [70, 105], [45, 100], [72, 100]]  # A: P1; C: P2, P4; B: P3
    env = make_env(uavs, pois, share_scope=scope)
    return step(env)[1][0].tolist()


def test_three_uavs_chained_into_one_multi_hop_group():
    # group scope: A sees others' {P3, P2, P4} over N_share = 2 -> r_shared = 1.5
    # A: (1 + 0.15) / 0.5; B: others {P1, P2, P4} / 2 -> same; C: n_indv 2, others {P1, P3} / 2
    assert _chain("group") == pytest.approx([2.3, 2.3, 4.2])


def test_neighbours_scope_differs_from_group():
    # neighbours: A only hears B (P3, N_share 1): (1 + 0.1) / 0.5; B hears A and C as before
    assert _chain("neighbours") == pytest.approx([2.2, 2.3, 4.2])


def test_uav_pushing_out_of_the_area_is_clamped_and_penalised():
    env = make_env([[199, 100]], FAR_POIS, uav_vel=[[10, 0]])
    _, reward, _, info = step(env, [[1.0, 0.0]])
    # velocity 14 -> clipped to 10 -> x = 209 -> clamped to 200, x-velocity zeroed
    assert env.uav_pos[0, 0].tolist() == pytest.approx([200.0, 100.0])
    assert env.uav_vel[0, 0].tolist() == pytest.approx([0.0, 0.0])
    assert bool(info["penalty"][0, 0])
    # energy from the speed after the v_max clip, before the boundary: 0.5 + 0.5 * 10 / 10
    assert info["energy"][0, 0].item() == pytest.approx(1.0)
    assert reward.item() == pytest.approx(-1 / 1.0 - 1)


def test_free_boundary_lets_uavs_leave_and_penalises_while_outside():
    env = make_env([[199, 100]], FAR_POIS, uav_vel=[[10, 0]], boundary="free")
    _, reward, _, info = step(env, [[1.0, 0.0]])
    assert env.uav_pos[0, 0].tolist() == pytest.approx([209.0, 100.0])
    assert env.uav_vel[0, 0].tolist() == pytest.approx([10.0, 0.0])
    assert reward.item() == pytest.approx(-2.0)
    _, reward, _, info = step(env, [[-1.0, 0.0]])  # v = 6, x = 215: still outside
    assert bool(info["penalty"][0, 0])
    assert reward.item() == pytest.approx(-1 / (0.5 + 0.5 * 0.6) - 1)


def test_speed_is_clipped_to_v_max():
    env = make_env([[100, 100]], FAR_POIS)
    step(env, [[1.0, 1.0]])
    assert env.uav_vel[0, 0].tolist() == pytest.approx([4.0, 4.0])
    _, _, _, info = step(env, [[1.0, 1.0]])
    s = 10 / math.sqrt(2)
    assert env.uav_vel[0, 0].tolist() == pytest.approx([s, s])
    assert env.uav_pos[0, 0].tolist() == pytest.approx([104 + s, 104 + s])
    assert info["energy"][0, 0].item() == pytest.approx(1.0)


def test_energy_at_rest_half_and_full_speed():
    env = make_env([[100, 100]], FAR_POIS)
    assert step(env)[3]["energy"].item() == pytest.approx(0.5)
    assert step(env, [[1.0, 0.0]])[3]["energy"].item() == pytest.approx(0.5 + 0.5 * 0.4)
    for _ in range(3):
        info = step(env, [[1.0, 0.0]])[3]
    assert info["energy"].item() == pytest.approx(1.0)


def test_actions_outside_the_box_are_clipped():
    env = make_env([[100, 100]], FAR_POIS)
    step(env, [[7.0, -3.0]])
    assert env.uav_vel[0, 0].tolist() == pytest.approx([4.0, -4.0])


# ---------------------------------------------------------------------------- metrics
@pytest.mark.parametrize(
    ("counts", "expected"),
    [([1, 1, 1, 1], 1.0), ([1, 0, 0, 0], 0.25), ([2, 1], 0.9), ([0, 0, 0], 0.0), ([3, 3, 0], 2 / 3)],
)
def test_jain_index_of_known_vectors(counts, expected):
    assert jain_fairness(torch.tensor(counts, dtype=torch.float32)).item() == pytest.approx(expected)


def test_metrics_of_a_short_scripted_episode():
    # one UAV hovering over P1 for T = 3 timeslots; P2 is never covered
    env = make_env([[100, 100]], [[100, 100], [10, 10]], horizon=3)
    for _ in range(3):
        _, _, done, info = step(env)
    assert bool(done.item())
    ep = {k: v.item() for k, v in info["episode"].items()}
    # C = 1/2 each timeslot; c = [3, 0] -> F = 9 / (2 * 9); E = 0.5; CFE = 0.5 * 0.5 / 0.5
    assert ep["coverage"] == pytest.approx(0.5)
    assert ep["fairness"] == pytest.approx(0.5)
    assert ep["energy"] == pytest.approx(0.5)
    assert ep["cfe"] == pytest.approx(0.5)
    assert ep["return"] == pytest.approx(3 * 1 / 0.5)
    history = metrics_from_history(torch.tensor([[True, False]] * 3), torch.full((3, 1), 0.5))
    assert {k: v.item() for k, v in history.items()} == pytest.approx({k: ep[k] for k in history})


def test_episode_metrics_match_the_history_form_on_random_play():
    cfg = ReconConfig(num_uavs=6, num_pois=30, horizon=12)
    env = ReconEnv(cfg, num_envs=4, seed=3)
    env.reset()
    gen = torch.Generator().manual_seed(0)
    covered, energy = [], []
    for _ in range(cfg.horizon):
        _, _, done, info = env.step(torch.rand(4, 6, 2, generator=gen) * 2 - 1)
        covered.append(info["cover"].any(1))
        energy.append(info["energy"])
    ref = metrics_from_history(torch.stack(covered, 1), torch.stack(energy, 1))
    for key, value in ref.items():
        torch.testing.assert_close(info["episode"][key], value)


# ---------------------------------------------------------------------------- slow reference
def reference_step(cfg: ReconConfig, pos, vel, pois, actions):
    """Loop-based step over plain floats, written from SPEC section 1 alone."""
    N, n = len(pos), len(pois)
    new_pos, new_vel, energy, penalty = [], [], [], []
    for i in range(N):
        ax = min(max(actions[i][0], -1.0), 1.0) * cfg.acc
        ay = min(max(actions[i][1], -1.0), 1.0) * cfg.acc
        vx, vy = vel[i][0] + ax, vel[i][1] + ay
        speed = math.hypot(vx, vy)
        if speed > cfg.v_max:
            vx, vy, speed = vx * cfg.v_max / speed, vy * cfg.v_max / speed, cfg.v_max
        px, py = pos[i][0] + vx, pos[i][1] + vy
        out_x, out_y = not 0 <= px <= cfg.area, not 0 <= py <= cfg.area
        if cfg.boundary == "clip":
            if out_x:
                px, vx = min(max(px, 0.0), cfg.area), 0.0
            if out_y:
                py, vy = min(max(py, 0.0), cfg.area), 0.0
        new_pos.append((px, py))
        new_vel.append((vx, vy))
        energy.append(cfg.e_hover + speed / cfg.v_max * cfg.e_move)
        penalty.append(1.0 if (out_x or out_y) else 0.0)

    def dist(a, b):
        return math.hypot(a[0] - b[0], a[1] - b[1])

    comm = [[dist(new_pos[i], new_pos[j]) <= cfg.comm_range for j in range(N)] for i in range(N)]
    cover = [[dist(new_pos[i], pois[k]) <= cfg.recon_range for k in range(n)] for i in range(N)]
    groups = []
    for i in range(N):
        if cfg.share_scope == "neighbours":
            groups.append({j for j in range(N) if comm[i][j]})
            continue
        seen, stack = {i}, [i]
        while stack:
            u = stack.pop()
            for v in range(N):
                if comm[u][v] and v not in seen:
                    seen.add(v)
                    stack.append(v)
        groups.append(seen)
    rewards = []
    for i in range(N):
        others = groups[i] - {i}
        other_cover = {k for j in others for k in range(n) if cover[j][k]}
        mine = {k for k in range(n) if cover[i][k]}
        n_indv = len(mine - other_cover)
        n_shared = len(other_cover)
        r_indv = -1.0 if n_indv == 0 else float(n_indv)
        r_shared = 0.0 if (len(others) == 0 or n_shared == 0) else n_shared / len(others)
        rewards.append((cfg.eta1 * r_indv + cfg.eta2 * r_shared) / energy[i] - penalty[i])
    return new_pos, new_vel, rewards, energy, penalty


@pytest.mark.parametrize("num_uavs", [1, 5, 23, 60])
@pytest.mark.parametrize("boundary", ["clip", "free"])
@pytest.mark.parametrize("scope", ["group", "neighbours"])
def test_batched_step_matches_loop_reference(num_uavs, boundary, scope):
    cfg = ReconConfig(num_uavs=num_uavs, num_pois=40, boundary=boundary, share_scope=scope, horizon=50)
    B = 3
    env = ReconEnv(cfg, num_envs=B, seed=num_uavs)
    gen = torch.Generator().manual_seed(7)
    # dense teams near the border, so components, sharing and boundary cases all occur
    start = {
        "uav_pos": torch.rand(B, num_uavs, 2, generator=gen) * 80 + torch.tensor([120.0, 0.0]),
        "uav_vel": (torch.rand(B, num_uavs, 2, generator=gen) - 0.5) * 12,
        "poi_pos": torch.rand(B, 40, 2, generator=gen) * 200,
    }
    start["uav_vel"] = start["uav_vel"] * (10 / start["uav_vel"].norm(dim=-1, keepdim=True)).clamp(max=1)
    env.reset(state=start)
    for _ in range(4):
        actions = (torch.rand(B, num_uavs, 2, generator=gen) - 0.5) * 3  # some outside [-1, 1]
        pos0, vel0, pois = env.uav_pos.clone(), env.uav_vel.clone(), env.poi_pos.clone()
        _, reward, _, info = env.step(actions)
        for b in range(B):
            p, v, r, e, pen = reference_step(cfg, pos0[b].tolist(), vel0[b].tolist(), pois[b].tolist(), actions[b].tolist())
            torch.testing.assert_close(env.uav_pos[b], torch.tensor(p), atol=1e-4, rtol=0)
            torch.testing.assert_close(env.uav_vel[b], torch.tensor(v), atol=1e-4, rtol=0)
            torch.testing.assert_close(reward[b], torch.tensor(r), atol=1e-4, rtol=1e-5)
            torch.testing.assert_close(info["energy"][b], torch.tensor(e), atol=1e-5, rtol=0)
            assert info["penalty"][b].float().tolist() == pen


def test_connected_components_against_union_find():
    gen = torch.Generator().manual_seed(1)
    for n in (1, 7, 50, 200):
        pts = torch.rand(4, n, 2, generator=gen) * 200
        adj = torch.cdist(pts, pts) <= 25
        adj |= torch.eye(n, dtype=torch.bool)
        labels = connected_components(adj)
        same = _reachable(adj.float()) > 0  # the closure of the small teams' sharing groups
        for b in range(4):
            parent = list(range(n))

            def find(x, parent=parent):
                while parent[x] != x:
                    parent[x] = parent[parent[x]]
                    x = parent[x]
                return x

            for i, j in adj[b].nonzero().tolist():
                parent[find(i)] = find(j)
            ref = torch.tensor([[find(i) == find(j) for j in range(n)] for i in range(n)])
            assert torch.equal(labels[b].unsqueeze(1) == labels[b].unsqueeze(0), ref)
            assert torch.equal(same[b], ref)
            # each node is labelled with the smallest index of its component
            assert all(labels[b, i] == min(j for j in range(n) if ref[i, j]) for i in range(n))


def test_connected_components_of_long_chains_numbered_at_random():
    # the labelling's hardest case: paths whose node numbers are shuffled along the chain
    gen = torch.Generator().manual_seed(2)
    n = 300
    adj = torch.eye(n, dtype=torch.bool).repeat(3, 1, 1)
    expected = torch.empty(3, n, dtype=torch.long)
    for b, pieces in enumerate((1, 2, 5)):  # one chain, two chains, five chains
        order = torch.randperm(n, generator=gen)
        for chain in order.chunk(pieces):
            adj[b, chain[:-1], chain[1:]] = True
            adj[b, chain[1:], chain[:-1]] = True
            expected[b, chain] = chain.min()
    assert torch.equal(connected_components(adj), expected)


def test_connected_components_without_self_loops():
    # the graphs of the env always have self-loops; a graph without them must not hang
    assert torch.equal(connected_components(torch.zeros(2, 50, 50, dtype=torch.bool)), torch.arange(50).expand(2, 50))


# ---------------------------------------------------------------------------- observations
def test_graphs_have_self_loops_and_inclusive_ranges():
    env = make_env([[100, 100], [115, 100], [130, 100], [161, 100]], [[100, 115], [100, 116]])
    obs = env.observation
    assert obs.obs_uav[0].diagonal().all() and obs.comm[0].diagonal().all()
    assert obs.obs_uav[0, 0].tolist() == [True, True, False, False]  # 15 is in range, 30 is not
    assert obs.comm[0, 0].tolist() == [True, True, True, False]  # 30 is in range, 61 is not
    assert obs.comm[0, 3].tolist() == [False, False, False, True]
    assert obs.obs_poi[0, 0].tolist() == [True, False]
    torch.testing.assert_close(obs.uav[0, 1], torch.tensor([115 / 200, 0.5, 0.0, 0.0]))
    torch.testing.assert_close(obs.poi[0, 1], torch.tensor([0.5, 116 / 200]))


def test_flat_observation_layout_nearest_first():
    cfg = ReconConfig(num_uavs=3, num_pois=3, flat_uavs=2, flat_pois=2)
    env = ReconEnv(cfg, num_envs=1, seed=0, obs_mode="flat")
    obs = env.reset(
        state={
            "uav_pos": torch.tensor([[100.0, 100.0], [110.0, 100.0], [100.0, 150.0]]),
            "uav_vel": torch.tensor([[1.0, 0.0], [0.0, -5.0], [0.0, 0.0]]),
            "poi_pos": torch.tensor([[100.0, 112.0], [97.0, 100.0], [150.0, 150.0]]),
        }
    )
    flat = obs.flat[0, 0]
    assert flat.shape == (cfg.flat_dim,) == (4 + 5 * 2 + 3 * 2,)
    expected = [0.5, 0.5, 0.1, 0.0]  # own position / area, velocity / v_max
    expected += [1.0, 10 / 15, 0.0, 0.0, -0.5] + [0.0] * 5  # one UAV in range, one empty slot
    expected += [1.0, -3 / 15, 0.0] + [1.0, 0.0, 12 / 15]  # PoIs nearest first
    torch.testing.assert_close(flat, torch.tensor(expected))


# ---------------------------------------------------------------------------- episodes, seeds
def test_done_at_horizon_auto_reset_and_final_observation():
    cfg = ReconConfig(num_uavs=4, num_pois=10, horizon=5)
    env = ReconEnv(cfg, num_envs=2, seed=0)
    env.reset()
    for t in range(5):
        obs, _, done, info = env.step(torch.zeros(2, 4, 2))
        assert bool(done.all()) == (t == 4)
    final = info["final_obs"]
    assert not torch.equal(final.uav, obs.uav)  # the new episode starts elsewhere
    torch.testing.assert_close(obs.uav[..., :2], env.uav_pos / cfg.area)
    assert torch.equal(env.t, torch.zeros(2, dtype=torch.long))
    assert set(info["episode"]) == {"coverage", "fairness", "energy", "cfe", "return"}
    assert all(v.shape == (2,) for v in info["episode"].values())


def test_same_seed_same_episode_and_different_seeds_differ():
    def rollout(seed):
        env = ReconEnv(ReconConfig(num_uavs=5, num_pois=20, horizon=10, poi_layout="clustered"), num_envs=3, seed=seed)
        obs = env.reset()
        rewards = []
        gen = torch.Generator().manual_seed(0)
        for _ in range(10):
            obs, r, _, _ = env.step(torch.rand(3, 5, 2, generator=gen) * 2 - 1)
            rewards.append(r)
        return torch.stack(rewards), obs.uav

    r1, u1 = rollout(11)
    r2, u2 = rollout(11)
    r3, _ = rollout(12)
    assert torch.equal(r1, r2) and torch.equal(u1, u2)
    assert not torch.equal(r1, r3)


def test_reset_seed_argument_reseeds():
    env = ReconEnv(ReconConfig(num_uavs=3, num_pois=5), seed=0)
    a = env.reset(seed=5).uav
    env.step(torch.zeros(1, 3, 2))
    b = env.reset(seed=5).uav
    assert torch.equal(a, b)


def test_reset_by_mask_keeps_other_envs():
    env = ReconEnv(ReconConfig(num_uavs=3, num_pois=5, horizon=10), num_envs=3, seed=0)
    env.reset()
    env.step(torch.ones(3, 3, 2))
    before = env.uav_pos.clone()
    env.reset(mask=torch.tensor([False, True, False]))
    assert torch.equal(env.uav_pos[0], before[0]) and torch.equal(env.uav_pos[2], before[2])
    assert not torch.equal(env.uav_pos[1], before[1])
    assert env.t.tolist() == [1, 0, 1]


def test_clustered_pois_stay_in_the_area_and_cluster():
    env = ReconEnv(ReconConfig(poi_layout="clustered"), num_envs=8, seed=0)
    env.reset()
    pois = env.poi_pos
    assert bool(((pois >= 0) & (pois <= 200)).all())
    spread_uniform = 200 / math.sqrt(12)
    assert pois.std(dim=1).mean().item() < spread_uniform


@pytest.mark.parametrize("num_uavs", [1, 2, 100, 1000])
def test_any_team_size(num_uavs):
    env = ReconEnv(ReconConfig(num_uavs=num_uavs, horizon=3), num_envs=1, seed=0, obs_mode="both")
    obs = env.reset()
    obs, reward, _, _ = env.step(torch.zeros(1, num_uavs, 2))
    assert reward.shape == (1, num_uavs) and torch.isfinite(reward).all()
    assert obs.obs_uav.shape == (1, num_uavs, num_uavs) and obs.flat.shape == (1, num_uavs, 48)


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_uavs": 0}, "num_uavs must be an integer >= 1"),
        ({"num_uavs": 2.5}, "num_uavs must be an integer >= 1"),
        ({"area": -1.0}, "area must be a finite number > 0"),
        ({"comm_range": float("nan")}, "comm_range must be a finite number > 0"),
        ({"boundary": "wrap"}, "boundary must be one of 'clip', 'free'"),
        ({"share_scope": "all"}, "share_scope must be one of 'group', 'neighbours'"),
        ({"poi_layout": "grid"}, "poi_layout must be one of 'uniform', 'clustered'"),
        ({"e_hover": 0.0}, "e_hover must be > 0"),
        ({"eta2": -1.0}, "eta2 must be a finite number >= 0"),
    ],
)
def test_bad_config_is_rejected_with_a_clear_message(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ReconConfig(**kwargs)


def test_unknown_config_key_lists_accepted_fields():
    with pytest.raises(ValueError, match="unknown ReconConfig field.*num_uav.*accepted"):
        ReconConfig.from_dict({"num_uav": 3})


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        (torch.zeros(1, 2, 2), r"actions must have shape \(1, 3, 2\)"),
        (torch.zeros(1, 3), r"actions must have shape"),
        (torch.tensor([[[0.0, float("nan")]] * 3]), "actions must be finite"),
        (torch.tensor([[[0.0, float("inf")]] * 3]), "actions must be finite"),
    ],
)
def test_bad_actions_are_rejected(actions, message):
    env = ReconEnv(ReconConfig(num_uavs=3, num_pois=5), seed=0)
    env.reset()
    env.step(torch.full((1, 3, 2), 0.5))
    before = env.state_dict()
    with pytest.raises(ValueError, match=message):
        env.step(actions)
    after = env.state_dict()  # a rejected step changes nothing
    assert all(torch.equal(after[key], value) for key, value in before.items())


def test_finite_float64_actions_beyond_float32_are_clipped_not_rejected():
    env = ReconEnv(ReconConfig(num_uavs=3, num_pois=5), seed=0)
    env.reset()
    _, reward, _, _ = env.step(torch.full((1, 3, 2), 1e300, dtype=torch.float64))
    twin = ReconEnv(ReconConfig(num_uavs=3, num_pois=5), seed=0)
    twin.reset()
    assert torch.equal(twin.step(torch.ones(1, 3, 2))[1], reward)


def test_a_bad_state_dict_changes_nothing():
    env = ReconEnv(ReconConfig(num_uavs=3, num_pois=5, horizon=3), num_envs=4, seed=0)
    env.reset()
    env.step(torch.zeros(4, 3, 2))
    before = env.state_dict()
    bad = dict(before, t=torch.full((4,), 2), poi_cover_time=torch.zeros(1))  # t first, then a bad field
    with pytest.raises(ValueError, match="poi_cover_time"):
        env.load_state_dict(bad)
    assert all(torch.equal(env.state_dict()[key], value) for key, value in before.items())
    assert "episode" not in env.step(torch.zeros(4, 3, 2))[3]  # t = 2
    assert "episode" in env.step(torch.zeros(4, 3, 2))[3]  # t = 3: the horizon still ends episodes
    assert torch.equal(env.t, torch.zeros(4, dtype=torch.long))


@pytest.mark.parametrize(
    ("state", "message"),
    [
        ({"poi_pos": torch.zeros(120, 2)}, "state must give 'uav_pos'"),
        ({"uav_pos": torch.zeros(4, 2)}, r"state\['uav_pos'\] must have shape"),
        ({"uav_pos": torch.full((3, 2), 250.0)}, "must lie in the area"),
        ({"uav_pos": torch.zeros(3, 2), "uav_vel": torch.full((3, 2), 20.0)}, "speeds must be <= v_max"),
        ({"uav_pos": torch.zeros(3, 2), "wind": 1}, "unknown state key"),
    ],
)
def test_bad_states_are_rejected(state, message):
    env = ReconEnv(ReconConfig(num_uavs=3), seed=0)
    with pytest.raises(ValueError, match=message):
        env.reset(state=state)


def test_step_before_reset_and_bad_constructor_args():
    with pytest.raises(RuntimeError, match="reset"):
        ReconEnv(ReconConfig(num_uavs=2)).step(torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="num_envs"):
        ReconEnv(num_envs=0)
    with pytest.raises(ValueError, match="obs_mode"):
        ReconEnv(obs_mode="image")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="device"):
        ReconEnv(device="tpu")
