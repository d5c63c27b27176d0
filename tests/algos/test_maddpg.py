"""MADDPG (SPEC section 3): per-agent layers, one actor and one centralised critic per UAV, the
actor loss's joint actions, the critic target, and running only at the trained team size."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch
from test_maxent import collected_trainer
from torch import nn

from ehcama.agent import load_learner
from ehcama.algos import METHODS, build_learner
from ehcama.algos.maddpg import MADDPGLearner, policy_joint_actions
from ehcama.cli import main
from ehcama.config import preset
from ehcama.envs import ReconEnv
from ehcama.nn import PerAgentLinear
from ehcama.train import Trainer


def learner_and_obs(method="maddpg", num_uavs=20, num_envs=2):
    torch.manual_seed(0)
    cfg = replace(preset("smoke", method=method, num_uavs=num_uavs), device="cpu")
    learner = build_learner(cfg)
    obs = ReconEnv(cfg.env, num_envs=num_envs, seed=0, obs_mode="both").reset()
    return cfg, learner, obs, learner.initial_hidden(num_envs, num_uavs, torch.device("cpu"))


def affine(layer: PerAgentLinear, k: int, x: torch.Tensor) -> torch.Tensor:
    """Agent k's layer written out: ``x @ W_k + b_k``."""
    return x @ layer.weight[k] + layer.bias[k]


# ---------------------------------------------------------------------------- PerAgentLinear


def test_per_agent_linear_is_n_separate_linear_layers():
    torch.manual_seed(0)
    n, d_in, d_out = 5, 7, 3
    layer = PerAgentLinear(n, d_in, d_out)
    linears = [nn.Linear(d_in, d_out) for _ in range(n)]
    with torch.no_grad():
        for k, lin in enumerate(linears):
            lin.weight.copy_(layer.weight[k].T)
            lin.bias.copy_(layer.bias[k])
    x = torch.randn(4, n, d_in)
    expected = torch.stack([lin(x[:, k]) for k, lin in enumerate(linears)], dim=1)
    torch.testing.assert_close(layer(x), expected, rtol=0, atol=1e-6)
    # agent k's output depends on its own input row only
    for k in range(n):
        moved = x.clone()
        moved[:, k] += 1.0
        changed = (layer(moved) - layer(x)).abs().amax(dim=(0, 2)) > 0
        assert changed.tolist() == [j == k for j in range(n)]
    # initialised like nn.Linear per agent: U(+-1/sqrt(in)), a different draw for every agent
    bound = 1 / math.sqrt(d_in)
    assert layer.weight.abs().max() <= bound and layer.bias.abs().max() <= bound
    assert layer.weight.std() > 0.4 * bound  # uniform in +-bound has std bound / sqrt(3)
    assert all(not torch.equal(layer.weight[0], layer.weight[k]) for k in range(1, n))
    with pytest.raises(AssertionError, match="built for"):
        layer(torch.randn(4, n + 1, d_in))


def test_each_uav_has_its_own_actor():
    _, learner, obs, hidden = learner_and_obs()
    assert not any(type(m) is nn.Linear for m in learner.modules()), "a layer is shared by all UAVs"
    action = learner.actor.act(obs, hidden["actor"])[0]
    with torch.no_grad():
        for m in learner.actor.modules():
            if isinstance(m, PerAgentLinear):
                m.weight[3] += 0.5 * torch.randn_like(m.weight[3])
    changed = (learner.actor.act(obs, hidden["actor"])[0] - action).abs().amax(dim=(0, 2)) > 0
    assert changed.tolist() == [k == 3 for k in range(obs.num_uavs)]


# ---------------------------------------------------------------------------- the critic


def test_critic_input_grows_with_n_and_is_centralised():
    flat_dim = preset("smoke").env.flat_dim
    hidden = preset("smoke").hidden
    firsts = {}
    for n in (3, 6):
        _, learner, _, _ = learner_and_obs(num_uavs=n)
        critic = learner.critics[0]
        obs_layer, action_layer = critic.encoder.mlp[0], critic.action_encoder[0]
        assert (obs_layer.in_features + action_layer.in_features) == n * (flat_dim + 2)
        firsts[n] = obs_layer.weight.numel() + action_layer.weight.numel()
        assert firsts[n] == n * n * (flat_dim + 2) * hidden  # N critics, each on N UAVs' inputs
    assert firsts[6] == 4 * firsts[3]

    # UAV 0 observes nobody, yet its Q moves with a far-away UAV's action and observation;
    # HAMA's local critic does not move with the action of a UAV it does not observe
    for method, centralised in (("maddpg", True), ("hama", False)):
        _, learner, obs, hidden = learner_and_obs(method, num_envs=1)
        n = obs.num_uavs
        eye = torch.eye(n, dtype=torch.bool).unsqueeze(0)
        obs = replace(obs, obs_uav=eye, comm=eye)
        critic = learner.critics[0]
        action = torch.zeros(1, n, 2)
        far = action.clone()
        far[0, n - 1] = torch.tensor([1.0, -1.0])
        q = critic(obs, action, hidden["critic1"], learner.critic_extra(action))[0]
        q_far = critic(obs, far, hidden["critic1"], learner.critic_extra(far))[0]
        assert (not torch.allclose(q_far[0, 0], q[0, 0], rtol=0, atol=1e-7)) == centralised, method
        if centralised:
            flat = obs.flat.clone()
            flat[0, n - 1] += 0.5
            q_obs = critic(replace(obs, flat=flat), action, hidden["critic1"])[0]
            assert not torch.allclose(q_obs[0, 0], q[0, 0], rtol=0, atol=1e-7)


def test_policy_joint_actions_take_the_own_action_from_the_policy():
    gen = torch.Generator().manual_seed(0)
    replay = torch.randn(3, 4, 2, generator=gen)
    policy = torch.randn(3, 4, 2, generator=gen, requires_grad=True)
    joint = policy_joint_actions(replay, policy)
    assert joint.shape == (3, 4, 4, 2)
    for i in range(4):
        for j in range(4):
            torch.testing.assert_close(joint[:, i, j], (policy if i == j else replay)[:, j], rtol=0, atol=0)
    joint[:, 2].sum().backward()  # critic 2's input reaches UAV 2's policy action only
    assert policy.grad is not None
    assert (policy.grad.abs().sum(dim=(0, 2)) > 0).tolist() == [False, False, True, False]


def test_actor_loss_evaluates_critic_i_on_the_replay_actions_but_its_own(tmp_path):
    trainer = collected_trainer(tmp_path, method="maddpg", steps=5)
    learner = trainer.learner
    batch = trainer.buffer.sample(4, generator=torch.Generator().manual_seed(0))
    _, _, features = learner.critic_loss(batch, torch.zeros_like(batch.reward))
    policy = learner.actor.act(batch.obs, batch.hidden["actor"])[0]
    q = learner.policy_q(batch, policy, features)
    for i in (0, 7):
        joint = batch.action.clone()
        joint[:, i] = policy[:, i]
        by_hand = learner.critics[0](batch.obs, joint, batch.hidden["critic1"])[0][:, i]
        torch.testing.assert_close(q[:, i], by_hand)


def test_critic_target_by_hand(tmp_path):
    trainer = collected_trainer(tmp_path, method="maddpg", steps=5)
    learner = trainer.learner
    assert isinstance(learner, MADDPGLearner) and len(learner.critics) == 1
    with torch.no_grad():  # the target must come from the target networks only
        for p in [*learner.actor.parameters(), *learner.critics.parameters()]:
            p.add_(0.3 * torch.randn_like(p))
    batch = trainer.buffer.sample(3, generator=torch.Generator().manual_seed(0))
    y = learner.critic_target(batch)

    # one UAV at a time, from the weights: mu'_k(o'_k), then Q'_i(o'_1..o'_N, a'_1..a'_N)
    actor, critic = learner.target_actor, learner.target_critics[0]
    o = batch.next_obs.flat
    n = o.shape[1]
    with torch.no_grad():
        relu = torch.relu
        next_action = []
        for k in range(n):
            x = relu(affine(actor.encoder.mlp[0], k, o[:, k]))
            x = relu(affine(actor.encoder.mlp[2], k, x))
            x = relu(affine(actor.core.linear, k, x))
            next_action.append(torch.tanh(affine(actor.head.linear, k, x)))
        joint_obs = o.reshape(o.shape[0], -1)
        joint_action = torch.cat(next_action, dim=-1)
        q = []
        for i in range(n):
            f = relu(affine(critic.encoder.mlp[2], i, relu(affine(critic.encoder.mlp[0], i, joint_obs))))
            a = relu(affine(critic.action_encoder[0], i, joint_action))
            x = relu(affine(critic.core.linear, i, torch.cat([f, a], dim=-1)))
            q.append(affine(critic.q.linear, i, x).squeeze(-1))
    expected = batch.reward + trainer.cfg.gamma * torch.stack(q, dim=1)
    torch.testing.assert_close(y, expected)
    online = learner.critics[0](batch.next_obs, torch.stack(next_action, dim=1), batch.next_hidden["critic1"])[0]
    assert not torch.allclose(online, torch.stack(q, dim=1))


# ---------------------------------------------------------------------------- the method


def test_registry_entry_is_table_1s_maddpg_row():
    spec = METHODS["maddpg"]
    assert spec.table_row() == {
        "policy": "deterministic", "entropy": False, "hgat": False, "sharing": False,
        "recurrent": False, "communication": False, "critic_target": "target_actor",
    }  # fmt: skip
    assert (spec.learner, spec.encoder, spec.critic_sees_actions) == ("maddpg", "flat", False)
    with pytest.raises(ValueError, match="sharing=False"):
        MADDPGLearner(METHODS["ddpg"], preset("smoke", method="ddpg"), preset("smoke").env.flat_dim)


def test_smoke_train_then_evaluate_only_at_the_trained_team_size(tmp_path, capsys):
    cfg = replace(preset("smoke", method="maddpg"), device="cpu", episodes=8, eval_every=0, final_eval_episodes=2)
    run = tmp_path / "maddpg"
    result = Trainer(cfg, run, progress=False).train()
    assert result["updates"] > 0
    _, learner, _ = load_learner(run)
    assert isinstance(learner, MADDPGLearner) and learner.num_agents == cfg.env.num_uavs
    capsys.readouterr()
    n = str(cfg.env.num_uavs)
    assert main(["evaluate", str(run), "--uavs", n, "--episodes", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert all(math.isfinite(v) for k, v in summary.items() if k != "ci95")
    assert main(["evaluate", str(run), "--uavs", "7", "--episodes", "2"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ehcama: error: maddpg has one network per UAV"), err
    assert f"trained {n} UAVs" in err[0] and "--uavs 7" in err[0]


def test_every_uavs_networks_are_clipped_by_their_own_norm(tmp_path):
    """MADDPG's N networks share tensors (one row per UAV), not a gradient norm: one UAV's large
    gradient must not shrink another UAV's step, and clipping one UAV matches torch's clipping of
    that UAV's network alone."""
    from ehcama.train import Trainer

    cfg = replace(preset("smoke", method="maddpg", num_uavs=4), device="cpu", grad_clip=1.0)
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    for module in (trainer.learner.actor, trainer.learner.critics):
        for p in module.parameters():
            p.grad = torch.full_like(p, 1e-3)
            p.grad[0] = 100.0  # UAV 0 alone has a large gradient
    small = [p.grad[1:].clone() for p in trainer.learner.critics.parameters()]
    uav0 = [torch.nn.Parameter(p[0].detach().clone()) for p in trainer.learner.actor.parameters()]
    for q, p in zip(uav0, trainer.learner.actor.parameters(), strict=True):
        q.grad = p.grad[0].clone()
    torch.nn.utils.clip_grad_norm_(uav0, 1.0)  # UAV 0's actor as a network of its own
    trainer.clip_gradients()
    for p, g in zip(trainer.learner.critics.parameters(), small, strict=True):
        assert torch.equal(p.grad[1:], g)  # the other UAVs' steps are untouched
    for q, p in zip(uav0, trainer.learner.actor.parameters(), strict=True):
        torch.testing.assert_close(p.grad[0], q.grad)
    norm = torch.linalg.vector_norm(torch.cat([p.grad[0].flatten() for p in trainer.learner.critics.parameters()]))
    assert float(norm) == pytest.approx(1.0, rel=1e-4)
