"""Behaviour of the HGAT encoders, recurrent cores, heads and the actor / critic networks."""

from __future__ import annotations

import math
from typing import Literal

import pytest
import torch
from torch import Tensor

from ehcama.envs.obs import ReconObs
from ehcama.nn import (
    Actor,
    DeterministicHead,
    GraphEncoder,
    HGATLayer,
    RecurrentCore,
    SquashedGaussianHead,
    build_actor,
    build_critic,
    gaussian_exploration,
    reset_hidden,
    squashed_gaussian_distribution,
    squashed_gaussian_log_prob,
    squashed_gaussian_sample,
)

HIDDEN = 32
FLAT_DIM = 10


def random_obs(
    batch: int,
    num_uavs: int,
    num_pois: int,
    *,
    obs_range: float = 0.3,
    comm_range: float = 0.5,
    flat_dim: int | None = FLAT_DIM,
    seed: int = 0,
) -> ReconObs:
    """Random positions in the unit square; adjacencies from distances (diagonal True)."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(batch, num_uavs, 2, generator=g)
    vel = torch.rand(batch, num_uavs, 2, generator=g) * 2 - 1
    poi = torch.rand(batch, num_pois, 2, generator=g)
    d_uav = torch.cdist(pos, pos)
    eye = torch.eye(num_uavs, dtype=torch.bool).expand(batch, -1, -1)
    flat = torch.randn(batch, num_uavs, flat_dim, generator=g) if flat_dim else None
    return ReconObs(
        uav=torch.cat([pos, vel], dim=-1),
        poi=poi,
        obs_uav=(d_uav <= obs_range) | eye,
        obs_poi=torch.cdist(pos, poi) <= obs_range,
        comm=(d_uav <= comm_range) | eye,
        flat=flat,
    )


def permute_uavs(obs: ReconObs, perm: Tensor) -> ReconObs:
    """The same scene with UAV ``perm[k]`` renamed to ``k``, adjacencies permuted consistently."""
    return ReconObs(
        uav=obs.uav[:, perm],
        poi=obs.poi,
        obs_uav=obs.obs_uav[:, perm][:, :, perm],
        obs_poi=obs.obs_poi[:, perm],
        comm=obs.comm[:, perm][:, :, perm],
        flat=None if obs.flat is None else obs.flat[:, perm],
    )


def hand_obs() -> ReconObs:
    """Five UAVs, four PoIs, hand-made graphs (see the mask tests).

    obs_uav: 0-1, 2-3 (4 alone); comm: 0-1, 0-2, 1-2, 3-4; PoI k seen by UAV k (k < 3), PoI 3 by
    UAV 4; UAV 3 sees no PoI. From UAV 0: UAV 1 / PoI 0 are observed; UAV 2 is a communication
    neighbour only; UAV 3 / PoI 2 reach it only through UAV 2's message; UAV 4 / PoI 3 never.
    """
    g = torch.Generator().manual_seed(1)
    n_uav, n_poi = 5, 4
    obs_uav = torch.eye(n_uav, dtype=torch.bool)
    comm = torch.eye(n_uav, dtype=torch.bool)
    for i, j in [(0, 1), (2, 3)]:
        obs_uav[i, j] = obs_uav[j, i] = True
    for i, j in [(0, 1), (0, 2), (1, 2), (3, 4)]:
        comm[i, j] = comm[j, i] = True
    obs_poi = torch.zeros(n_uav, n_poi, dtype=torch.bool)
    for i, k in [(0, 0), (1, 1), (2, 2), (4, 3)]:
        obs_poi[i, k] = True
    return ReconObs(
        uav=torch.rand(1, n_uav, 4, generator=g),
        poi=torch.rand(1, n_poi, 2, generator=g),
        obs_uav=obs_uav[None],
        obs_poi=obs_poi[None],
        comm=comm[None],
    )


def perturb(obs: ReconObs, *, uav: int | None = None, poi: int | None = None) -> ReconObs:
    new_uav, new_poi = obs.uav.clone(), obs.poi.clone()
    if uav is not None:
        new_uav[:, uav] += torch.tensor([0.3, -0.2, 0.5, 0.4])
    if poi is not None:
        new_poi[:, poi] += torch.tensor([0.25, -0.35])
    return ReconObs(new_uav, new_poi, obs.obs_uav, obs.obs_poi, obs.comm, obs.flat)


# --------------------------------------------------------------------------- masks


@pytest.mark.parametrize(
    ("change", "reaches_without_comm", "reaches_with_comm"),
    [
        ({"uav": 1}, True, True),  # observed UAV
        ({"poi": 0}, True, True),  # observed PoI
        ({"uav": 2}, False, True),  # communication neighbour only
        ({"uav": 3}, False, True),  # observed by a communication neighbour
        ({"poi": 2}, False, True),  # observed by a communication neighbour
        ({"uav": 4}, False, False),  # outside every neighbourhood
        ({"poi": 3}, False, False),
    ],
)
@pytest.mark.parametrize("relative", [False, True])
def test_encoder_respects_masks(
    change: dict[str, int], reaches_without_comm: bool, reaches_with_comm: bool, relative: bool
) -> None:
    obs = hand_obs()
    changed = perturb(obs, **change)
    for communication, reaches in [(False, reaches_without_comm), (True, reaches_with_comm)]:
        torch.manual_seed(0)
        encoder = GraphEncoder(hidden=HIDDEN, communication=communication, relative=relative, relative_scale=5.0)
        with torch.no_grad():
            diff = (encoder(obs)[0, 0] - encoder(changed)[0, 0]).abs().max().item()
        if reaches:
            assert diff > 1e-4, f"communication={communication}: change {change} should reach UAV 0"
        else:
            assert diff < 1e-6, (
                f"communication={communication}: change {change} leaked to UAV 0 ({diff})"
            )


@pytest.mark.parametrize("relative", [False, True])
def test_encoder_receptive_field_on_random_graphs(relative: bool) -> None:
    """d out_i / d uav_j is exactly zero outside obs(i) and obs(k) for k in comm(i)."""
    torch.manual_seed(0)
    encoder = GraphEncoder(hidden=HIDDEN, communication=True, relative=relative, relative_scale=5.0)
    obs = random_obs(2, 12, 15, obs_range=0.25, comm_range=0.4, seed=3)
    uav = obs.uav.clone().requires_grad_(True)
    out = encoder(ReconObs(uav, obs.poi, obs.obs_uav, obs.obs_poi, obs.comm))
    obs_f, comm_f = obs.obs_uav.float(), obs.comm.float()
    # reach[b, i, j]: UAV j is observed by i or by one of i's communication neighbours
    reach = (obs_f + comm_f @ obs_f) > 0
    for b in range(2):
        for i in range(12):
            (grad,) = torch.autograd.grad(out[b, i].sum(), uav, retain_graph=True)
            influence = grad[b].abs().sum(-1) > 0
            assert not (influence & ~reach[b, i]).any(), f"env {b} UAV {i} sees beyond its graphs"
            assert grad[1 - b].abs().max() == 0, "environments must not mix"
    assert (~reach).any(), "the test graph should have non-neighbours"


def test_hgat_mask_shape_is_checked() -> None:
    layer = HGATLayer(8, [8], 8, heads=2)
    x = torch.randn(2, 3, 8)
    with pytest.raises(AssertionError, match="mask 0 must be bool"):
        layer(x, [x], [torch.ones(2, 3, 4, dtype=torch.bool)])


# --------------------------------------------------------------------------- equivariance


def _nets(kind: Literal["graph", "flat"], recurrent: bool = True, relative: bool = False) -> tuple[Actor, torch.nn.Module]:
    torch.manual_seed(0)
    actor = build_actor(kind, hidden=HIDDEN, recurrent=recurrent, flat_dim=FLAT_DIM, relative=relative, relative_scale=5.0)
    critic = build_critic(
        kind, hidden=HIDDEN, recurrent=recurrent, flat_dim=FLAT_DIM, uav_extra_dim=2, relative=relative, relative_scale=5.0
    )
    return actor, critic


@pytest.mark.parametrize(("kind", "relative"), [("graph", False), ("graph", True), ("flat", False)])
def test_permutation_equivariance(kind: Literal["graph", "flat"], relative: bool) -> None:
    actor, critic = _nets(kind, relative=relative)
    b, n = 3, 9
    obs = random_obs(b, n, 14, seed=5)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(7))
    pobs = permute_uavs(obs, perm)
    h_pi = torch.randn(b, n, actor.hidden_size)
    h_q = torch.randn(b, n, critic.hidden_size)
    action = torch.rand(b, n, 2) * 2 - 1
    extra = torch.randn(b, n, 2)
    with torch.no_grad():
        if kind == "graph":
            encoder = actor.encoder
            torch.testing.assert_close(encoder(pobs), encoder(obs)[:, perm])
        out, pout = actor(obs, h_pi), actor(pobs, h_pi[:, perm])
        for name in ("mu", "log_std", "h_new"):
            torch.testing.assert_close(getattr(pout, name), getattr(out, name)[:, perm])
        q, hq = critic(obs, action, h_q, extra)
        pq, phq = critic(pobs, action[:, perm], h_q[:, perm], extra[:, perm])
    torch.testing.assert_close(pq, q[:, perm])
    torch.testing.assert_close(phq, hq[:, perm])


# --------------------------------------------------------------------------- empty rows


@pytest.mark.parametrize("num_pois", [6, 0])
@pytest.mark.parametrize("relative", [False, True])
def test_empty_poi_rows_are_finite(num_pois: int, relative: bool) -> None:
    actor, critic = _nets("graph", relative=relative)
    obs = random_obs(2, 5, num_pois, seed=2)
    obs.obs_poi[:] = False
    if num_pois:
        obs.obs_poi[0, 1, 3] = True  # one UAV sees one PoI, every other row is empty
    poi = obs.poi.clone().requires_grad_(True)
    obs = ReconObs(obs.uav, poi, obs.obs_uav, obs.obs_poi, obs.comm)
    action, log_prob, _ = actor.act(
        obs, actor.initial_state(2, 5), generator=torch.Generator().manual_seed(0)
    )
    assert action is not None and log_prob is not None
    q, _ = critic(obs, action, critic.initial_state(2, 5), torch.zeros(2, 5, 2))
    assert (
        torch.isfinite(action).all() and torch.isfinite(log_prob).all() and torch.isfinite(q).all()
    )
    (q.sum() + log_prob.sum()).backward()
    poi_only = ("poi_encoder", "observe.keys.1", "observe.values.1")  # PoI group parameters
    for net in (actor, critic):
        for name, p in net.named_parameters():
            if num_pois == 0 and any(part in name for part in poi_only):
                assert p.grad is None, "with no PoI the PoI encoder takes no part"
                continue
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    if num_pois:
        assert poi.grad is not None and torch.isfinite(poi.grad).all()
        assert poi.grad[1].abs().max() == 0, "unobserved PoIs must get no gradient"
        assert poi.grad[0, 3].abs().max() > 0


def test_dense_attention_is_masked_attention_with_empty_rows_zeroed() -> None:
    """The written-out attention of a shared group equals torch's masked SDPA on every query
    with a neighbour (up to rounding), is exactly zero on a query without one, and gives
    finite gradients there (a fully masked row of the textbook softmax would be NaN)."""
    from ehcama.nn.hgat import attention_mask

    torch.manual_seed(0)
    layer = HGATLayer(8, [8], 8, heads=2)
    x, e = torch.randn(2, 3, 8, requires_grad=True), torch.randn(2, 5, 8, requires_grad=True)
    mask = torch.rand(2, 3, 5, generator=torch.Generator().manual_seed(1)) < 0.5
    mask[0, 1] = False  # a query that sees nothing
    mask[1, 2] = True
    q = layer._split_heads(layer.query(x))
    out = layer._aggregate(q, e, attention_mask(mask, 2), 0)
    k, v = layer._split_heads(layer.keys[0](e)), layer._split_heads(layer.values[0](e))
    has = mask.any(-1)
    reference = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=(mask | ~has[..., None]).unsqueeze(1))
    reference = reference.transpose(1, 2).reshape(2, 3, 8)
    torch.testing.assert_close(out[has], reference[has])
    assert torch.equal(out[0, 1], torch.zeros(8))
    out.square().sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(e.grad).all()
    for name, p in layer.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name


def test_empty_rows_give_finite_encodings_and_gradients() -> None:
    torch.manual_seed(0)
    encoder = GraphEncoder(hidden=HIDDEN)
    obs = random_obs(2, 5, 6, seed=2)
    obs.obs_poi[:] = False
    out = encoder(obs)
    out.sum().backward()
    assert torch.isfinite(out).all()
    for name, p in encoder.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_empty_group_aggregate_is_zero() -> None:
    torch.manual_seed(0)
    layer = HGATLayer(8, [8], 8, heads=2)
    x, e = torch.randn(1, 3, 8), torch.randn(1, 4, 8)
    empty = torch.zeros(1, 3, 4, dtype=torch.bool)
    no_group = torch.relu(layer.out(torch.cat([x, torch.zeros(1, 3, 8)], dim=-1)))
    torch.testing.assert_close(layer(x, [e], [empty]), no_group)
    torch.testing.assert_close(layer(x, [e[:, :0]], [empty[:, :, :0]]), no_group)


# --------------------------------------------------------------------------- squashed Gaussian


def test_log_prob_matches_transformed_distribution() -> None:
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(64, 3, 2, generator=g, dtype=torch.float64)
    log_std = torch.rand(64, 3, 2, generator=g, dtype=torch.float64) * 2 - 1.5
    action, log_prob = squashed_gaussian_sample(mu, log_std, generator=g)
    assert action.shape == (64, 3, 2) and log_prob.shape == (64, 3)
    reference = squashed_gaussian_distribution(mu, log_std).log_prob(action).sum(-1)
    torch.testing.assert_close(log_prob, reference, rtol=1e-7, atol=1e-7)
    torch.testing.assert_close(
        squashed_gaussian_log_prob(mu, log_std, action), log_prob, rtol=1e-7, atol=1e-7
    )


def test_log_prob_is_the_change_of_variables_density() -> None:
    """1-D: p(a) = N(atanh a; mu, s) * d atanh(a) / da, the derivative by finite differences."""
    mu, log_std = (
        torch.tensor([[0.3]], dtype=torch.float64),
        torch.tensor([[-0.2]], dtype=torch.float64),
    )
    a = torch.linspace(-0.995, 0.995, 2001, dtype=torch.float64)[:, None]
    step = 1e-6
    d_atanh = (torch.atanh(a + step) - torch.atanh(a - step)) / (2 * step)
    density = torch.distributions.Normal(mu, log_std.exp()).log_prob(torch.atanh(a)).exp() * d_atanh
    ours = squashed_gaussian_log_prob(mu.expand_as(a), log_std.expand_as(a), a).exp()
    torch.testing.assert_close(ours, density[:, 0], rtol=1e-6, atol=1e-9)
    assert abs(torch.trapezoid(ours, a[:, 0]).item() - 1.0) < 1e-3


def test_samples_follow_the_density() -> None:
    """Monte-Carlo histogram of generator samples against the integral of exp(log_prob)."""
    mu, log_std = torch.full((200_000, 1), -0.4), torch.full((200_000, 1), 0.1)
    action, _ = squashed_gaussian_sample(mu, log_std, generator=torch.Generator().manual_seed(3))
    edges = torch.linspace(-1, 1, 21)
    freq = torch.histc(action[:, 0], bins=20, min=-1, max=1) / action.shape[0]
    fine = torch.linspace(-1 + 1e-6, 1 - 1e-6, 20_001, dtype=torch.float64)[:, None]
    dens = squashed_gaussian_log_prob(
        torch.full_like(fine, -0.4), torch.full_like(fine, 0.1), fine
    ).exp()
    in_bin = [
        (fine[:, 0] >= lo) & (fine[:, 0] <= hi)
        for lo, hi in zip(edges[:-1], edges[1:], strict=True)
    ]
    expected = torch.stack([torch.trapezoid(dens[m], fine[m, 0]) for m in in_bin])
    assert (freq.double() - expected).abs().max() < 5e-3


def test_sample_is_reproducible_and_reparameterised() -> None:
    mu = torch.zeros(4, 2, requires_grad=True)
    log_std = torch.zeros(4, 2)
    a1, _ = squashed_gaussian_sample(mu, log_std, generator=torch.Generator().manual_seed(11))
    a2, _ = squashed_gaussian_sample(mu, log_std, generator=torch.Generator().manual_seed(11))
    a3, _ = squashed_gaussian_sample(mu, log_std, generator=torch.Generator().manual_seed(12))
    torch.testing.assert_close(a1, a2)
    assert not torch.allclose(a1, a3)
    a1.sum().backward()
    assert mu.grad is not None and (mu.grad > 0).all()  # d tanh(mu + s eps) / d mu = 1 - a^2 > 0


def test_deterministic_sample_and_extreme_means() -> None:
    mu = torch.tensor([[0.5, -1.0], [30.0, -30.0]])
    log_std = torch.tensor([[-1.0, 0.0], [-2.0, -2.0]])
    action, log_prob = squashed_gaussian_sample(mu, log_std, deterministic=True)
    torch.testing.assert_close(action, torch.tanh(mu))
    torch.testing.assert_close(log_prob[0], squashed_gaussian_log_prob(mu, log_std, action)[0])
    assert torch.isfinite(log_prob).all()  # tanh(30) == 1 in float32, the closed form stays finite


def test_log_std_is_bounded() -> None:
    torch.manual_seed(0)
    head = SquashedGaussianHead(4, 2, log_std_min=-5.0, log_std_max=2.0)
    _, log_std = head(torch.randn(100, 4) * 1e3)
    assert (log_std >= -5.0).all() and (log_std <= 2.0).all()
    assert log_std.min() < -4.9 and log_std.max() > 1.9


# --------------------------------------------------------------------------- recurrent core


def test_gru_core_is_per_agent_and_reset_by_mask() -> None:
    torch.manual_seed(0)
    core = RecurrentCore(6, 5)
    h0 = core.initial_state(3, 4, "cpu")
    assert h0.shape == (3, 4, 5) and (h0 == 0).all()
    x, h = torch.randn(3, 4, 6), torch.randn(3, 4, 5)
    out, h_new = core(x, h)
    torch.testing.assert_close(out, h_new)
    assert core.cell is not None
    torch.testing.assert_close(h_new[2, 1], core.cell(x[2, 1:2], h[2, 1:2])[0])
    reset = reset_hidden(h_new, torch.tensor([False, True, False]))
    assert (reset[1] == 0).all()
    torch.testing.assert_close(reset[[0, 2]], h_new[[0, 2]])


def test_actor_depends_on_hidden_state_only_when_recurrent() -> None:
    obs = random_obs(2, 4, 6, seed=1)
    actor, _ = _nets("graph", recurrent=True)
    with torch.no_grad():
        zero = actor(obs, actor.initial_state(2, 4))
        other = actor(obs, torch.randn(2, 4, actor.hidden_size))
    assert zero.mu is not None and other.mu is not None
    assert (zero.mu - other.mu).abs().max() > 1e-4

    flat_actor, _ = _nets("graph", recurrent=False)
    assert flat_actor.hidden_size == 0
    h = flat_actor.initial_state(2, 4)
    assert h.shape == (2, 4, 0)
    action, log_prob, h_new = flat_actor.act(obs, h)
    assert action.shape == (2, 4, 2) and log_prob is not None and h_new.shape == (2, 4, 0)
    with pytest.raises(AssertionError, match="h must be"):
        flat_actor(obs, torch.zeros(2, 4, 3))


# --------------------------------------------------------------------------- scale


@pytest.mark.parametrize("num_uavs", [1, 1000])
def test_one_network_any_number_of_uavs(num_uavs: int) -> None:
    actor, critic = _nets("graph")
    obs = random_obs(1, num_uavs, 120, obs_range=0.05, comm_range=0.1, flat_dim=None, seed=4)
    with torch.no_grad():
        action, log_prob, h_pi = actor.act(obs, actor.initial_state(1, num_uavs))
        q, h_q = critic(obs, action, critic.initial_state(1, num_uavs), torch.zeros(1, num_uavs, 2))
    assert (
        action.shape == (1, num_uavs, 2)
        and log_prob is not None
        and log_prob.shape == (1, num_uavs)
    )
    assert (
        h_pi.shape == (1, num_uavs, HIDDEN)
        and q.shape == (1, num_uavs)
        and h_q.shape == (1, num_uavs, HIDDEN)
    )
    assert torch.isfinite(q).all() and torch.isfinite(log_prob).all()
    assert (action.abs() <= 1).all()


# --------------------------------------------------------------------------- deterministic head


def test_deterministic_actor_is_bounded_and_generator_free() -> None:
    torch.manual_seed(0)
    actor = build_actor("graph", hidden=HIDDEN, policy="deterministic")
    assert isinstance(actor.head, DeterministicHead) and not actor.stochastic
    obs = random_obs(2, 6, 8, seed=9)
    h = actor.initial_state(2, 6)
    with torch.no_grad():
        a1, lp1, _ = actor.act(obs, h, generator=torch.Generator().manual_seed(1))
        a2, lp2, _ = actor.act(obs, h, generator=torch.Generator().manual_seed(2))
        huge = actor.head(torch.randn(50, HIDDEN) * 1e4)
    torch.testing.assert_close(a1, a2)
    assert lp1 is None and lp2 is None
    assert (a1.abs() <= 1).all() and (huge.abs() <= 1).all() and (huge.abs() > 0.999).any()


def test_gaussian_exploration_is_clipped_and_seeded() -> None:
    action = torch.tensor([[0.95, -0.95]]).expand(1000, 2)
    noisy = gaussian_exploration(action, 0.5, torch.Generator().manual_seed(0))
    again = gaussian_exploration(action, 0.5, torch.Generator().manual_seed(0))
    torch.testing.assert_close(noisy, again)
    assert (noisy.abs() <= 1).all() and (noisy == 1).any() and (noisy == -1).any()
    assert math.isclose((noisy[:, 0] < 0.95).float().mean().item(), 0.5, abs_tol=0.06)


def test_relative_encoder_sees_own_position_and_ignores_unobserved_entities() -> None:
    torch.manual_seed(0)
    encoder = GraphEncoder(hidden=HIDDEN, communication=False, relative=True, relative_scale=5.0)
    obs = random_obs(1, 6, 10, seed=4)
    shift = torch.tensor([0.01, -0.02])
    moved = ReconObs(
        torch.cat([obs.uav[..., :2] + shift, obs.uav[..., 2:]], -1), obs.poi + shift,
        obs.obs_uav, obs.obs_poi, obs.comm,
    )
    padded = ReconObs(
        obs.uav, torch.cat([obs.poi, torch.full((1, 1, 2), 5.0)], 1),
        obs.obs_uav, torch.cat([obs.obs_poi, torch.zeros(1, 6, 1, dtype=torch.bool)], -1), obs.comm,
    )
    with torch.no_grad():
        base = encoder(obs)
        # same neighbourhood geometry, other place: only the own absolute state differs
        assert not torch.allclose(base, encoder(moved))
        torch.testing.assert_close(encoder(padded), base)  # an unobserved PoI never matters


def test_relative_pairs_are_the_observed_pairs_and_are_shared_until_the_observation_changes() -> None:
    from ehcama.nn.hgat import relative_edges

    obs = random_obs(3, 7, 9, seed=2)
    pairs = relative_edges(obs, obs.obs_uav, obs.uav, 5.0)
    b, i, j = obs.obs_uav.nonzero(as_tuple=True)  # the dense reference, row-major
    pos = obs.uav[..., :2]
    assert torch.equal(pairs.uav_row, b * 7 + i)
    assert torch.equal(pairs.uav, torch.cat([(pos[b, j] - pos[b, i]) * 5.0, obs.uav[b, j, 2:]], -1))
    b, i, k = obs.obs_poi.nonzero(as_tuple=True)
    assert torch.equal(pairs.poi_row, b * 7 + i)
    assert torch.equal(pairs.poi, (obs.poi[b, k] - pos[b, i]) * 5.0)

    torch.manual_seed(0)
    actor = GraphEncoder(hidden=HIDDEN, relative=True, relative_scale=5.0)
    critic = GraphEncoder(hidden=HIDDEN, relative=True, relative_scale=5.0)
    with torch.no_grad():
        out = actor(obs)
        shared = obs.__dict__["_relative_edges"][-1]
        critic(obs)
        assert obs.__dict__["_relative_edges"][-1] is shared  # one computation for every network
        obs.uav[0, 0, :2] += 0.05  # an in-place change of the observation: computed again
        moved = actor(obs)
        assert obs.__dict__["_relative_edges"][-1] is not shared
        fresh = ReconObs(obs.uav.clone(), obs.poi, obs.obs_uav, obs.obs_poi, obs.comm)
        assert torch.equal(moved, actor(fresh)) and not torch.equal(moved, out)


@pytest.mark.parametrize("relative", [True, False])
def test_prepared_masks_are_shared_until_the_mask_changes(relative: bool) -> None:
    """Each mask the attention reads as a whole (the communication graph; the observation
    graph too with absolute positions) is prepared once per observation for every network,
    and again after an in-place change."""
    obs = random_obs(3, 7, 9, seed=4)
    torch.manual_seed(0)
    actor, critic = GraphEncoder(hidden=HIDDEN, relative=relative), GraphEncoder(hidden=HIDDEN, relative=relative)
    fields = ["comm"] if relative else ["comm", "obs_uav", "obs_poi"]
    with torch.no_grad():
        out = actor(obs)
        prepared = {f: obs.__dict__[f"_attention_mask_{f}"][-1] for f in fields}
        critic(obs)
        for f in fields:
            assert obs.__dict__[f"_attention_mask_{f}"][-1] is prepared[f]
        obs.comm[0, 0, 1] = ~obs.comm[0, 0, 1]  # in place: prepared again, the others kept
        obs.comm[0, 1, 0] = ~obs.comm[0, 1, 0]
        changed = actor(obs)
        assert obs.__dict__["_attention_mask_comm"][-1] is not prepared["comm"]
        for f in fields[1:]:
            assert obs.__dict__[f"_attention_mask_{f}"][-1] is prepared[f]
        fresh = ReconObs(obs.uav, obs.poi, obs.obs_uav, obs.obs_poi, obs.comm.clone())
        assert torch.equal(changed, actor(fresh)) and not torch.equal(changed, out)


@pytest.mark.parametrize("core", ["gru", "linear", "per-agent"])
def test_core_prefix_then_rest_is_the_step_on_the_concatenation(core: str) -> None:
    """A critic's step split at its action (the observation's part once, each action's part
    after it) equals the step on the concatenated input, values and gradients, up to rounding."""
    from ehcama.nn import RecurrentCore

    torch.manual_seed(0)
    num_agents = 3 if core == "per-agent" else None
    net = RecurrentCore(10, 6, recurrent=core == "gru", num_agents=num_agents)
    x = torch.randn(4, 3, 7, dtype=torch.float64, requires_grad=True)
    rest = torch.randn(4, 3, 3, dtype=torch.float64, requires_grad=True)
    h = torch.randn(4, 3, net.hidden_size, dtype=torch.float64)
    net = net.double()
    out, h_new = net(torch.cat([x, rest], -1), h)
    split_out, split_h = net.from_prefix(net.prefix(x, h), rest, h)
    torch.testing.assert_close(split_out, out)
    torch.testing.assert_close(split_h, h_new)
    g = torch.randn_like(out)
    want = torch.autograd.grad(out, [x, rest, *net.parameters()], g)
    got = torch.autograd.grad(split_out, [x, rest, *net.parameters()], g)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b)



def test_log_std_bounds_clamp_and_tanh():
    from ehcama.nn import SquashedGaussianHead

    x = torch.randn(64, 8, generator=torch.Generator().manual_seed(0))
    clamp = SquashedGaussianHead(8, 2, bound="clamp")
    with torch.no_grad():
        clamp.log_std.weight.mul_(40.0)  # raw values far beyond [-5, 2] both ways
    raw = clamp.log_std(x)
    _, log_std = clamp(x)
    assert torch.equal(log_std, raw.clamp(-5.0, 2.0))
    assert (raw > 2.0).any() and (raw < -5.0).any()
    (grad,) = torch.autograd.grad(log_std.sum(), clamp.log_std.bias)
    inside = ((raw > -5.0) & (raw < 2.0)).float().sum(0)
    torch.testing.assert_close(grad, inside)  # zero gradient where clamped
    smooth = SquashedGaussianHead(8, 2, bound="tanh")
    smooth.load_state_dict(clamp.state_dict())
    _, smooth_std = smooth(x)
    assert (smooth_std >= -5.0).all() and (smooth_std <= 2.0).all()
    expected = -5.0 + 3.5 * (torch.tanh(raw) + 1.0)
    torch.testing.assert_close(smooth_std, expected)
    assert not torch.equal(smooth_std, log_std)
    with pytest.raises(ValueError, match="bound must be 'clamp' or 'tanh'"):
        SquashedGaussianHead(8, 2, bound="hard")  # type: ignore[arg-type]
