"""Every registered method (SPEC section 3): trains, round-trips, keeps its losses to their own
parameters, and has the parts that make it itself. Parametrized over the registry, so a newly
registered method is covered by the generic tests and by every part-specific test that applies."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from test_maxent import collected_trainer

from ehcama.agent import load_learner
from ehcama.algos import LEARNERS, METHODS, build_learner, register
from ehcama.algos.a2c import ValueNetwork
from ehcama.algos.registry import ON_POLICY_LEARNERS
from ehcama.cli import main
from ehcama.config import preset
from ehcama.envs import ReconEnv
from ehcama.nn import gaussian_exploration
from ehcama.train import Trainer

ALL = sorted(METHODS)
DETERMINISTIC = sorted(m for m, s in METHODS.items() if s.policy == "deterministic")
DDPG = sorted(m for m, s in METHODS.items() if s.learner == "ddpg")
FLAT = sorted(m for m, s in METHODS.items() if s.encoder == "flat")
HGAT = sorted(m for m, s in METHODS.items() if s.encoder == "hgat")
# critics with an action input Q(o, a, h); the a2c learner's critic is a state value V(o, h)
Q_CRITICS = sorted(m for m, s in METHODS.items() if s.learner not in ON_POLICY_LEARNERS)

# Table 1 of SPEC section 3, written out (policy, E, H, S, R, C)
TABLE_1 = {
    "ehcama": ("stochastic", True, True, True, True, True, "target_actor"),
    "dhcama": ("deterministic", False, True, True, True, True, "target_actor"),
    "ddpg": ("deterministic", False, False, True, False, False, "target_actor"),
    "sac": ("stochastic", True, False, True, False, False, "current_policy"),
    "hama": ("deterministic", False, True, True, False, False, "target_actor"),
    "variant-a": ("stochastic", False, True, True, True, True, "target_actor"),
}
"""Table 1's flags, and the policy of each method's critic target (EHCAMA's paper: the target
actor; Haarnoja et al.'s SAC: the current policy)."""
COLUMNS = ("policy", "entropy", "hgat", "sharing", "recurrent", "communication", "critic_target")
FLAGS = COLUMNS[1:-1]


def learner_and_obs(method, num_envs=2):
    """A fresh smoke-sized learner of ``method`` and a first observation of its env
    (graphs and flat vector both present, whatever the method reads)."""
    torch.manual_seed(0)
    cfg = replace(preset("smoke", method=method), device="cpu")
    learner = build_learner(cfg)
    env = ReconEnv(cfg.env, num_envs=num_envs, seed=0, obs_mode="both")
    obs = env.reset()
    return cfg, learner, obs, learner.initial_hidden(num_envs, cfg.env.num_uavs, torch.device("cpu"))


def actor_output(learner, obs, hidden):
    out = learner.actor(obs, hidden["actor"])
    return torch.cat([t for t in (out.mu, out.log_std, out.action) if t is not None], dim=-1)


def critic_output(learner, obs, action, hidden):
    if isinstance(learner.critics[0], ValueNetwork):  # V(o, h): no action input
        return torch.stack([c(obs, hidden[f"critic{i + 1}"])[0] for i, c in enumerate(learner.critics)])
    return torch.stack([c(obs, action, hidden[f"critic{i + 1}"], learner.critic_extra(action))[0]
                        for i, c in enumerate(learner.critics)])  # fmt: skip


# ---------------------------------------------------------------------------- every method


@pytest.mark.parametrize("method", ALL)
def test_smoke_train_checkpoint_round_trip_and_finite_evaluation(tmp_path, method):
    cfg = replace(preset("smoke", method=method), device="cpu", episodes=8, eval_every=0, final_eval_episodes=2)
    trainer = Trainer(cfg, tmp_path / method, progress=False)
    result = trainer.train()
    assert result["updates"] > 0
    for mode in ("mean action", "sampled"):
        means = [v["mean"] for v in result["results"][f"{method} ({mode})"].values()]
        assert torch.isfinite(torch.tensor(means)).all(), (mode, means)
    loaded_cfg, learner, _ = load_learner(tmp_path / method)
    assert loaded_cfg == cfg and type(learner) is type(trainer.learner)
    ours, theirs = trainer.learner.state_dict(), learner.state_dict()
    assert ours.keys() == theirs.keys()
    for key in ours:
        torch.testing.assert_close(theirs[key], ours[key], rtol=0, atol=0, msg=key)


@pytest.mark.parametrize("method", ALL)
def test_each_loss_reaches_only_its_own_parameter_group(tmp_path, method):
    # a rollout longer than the collection: an on-policy learner makes no update in between
    trainer = collected_trainer(tmp_path, method=method, steps=5, rollout_length=6)
    learner = trainer.learner
    groups = learner.param_groups()
    owned = [id(p) for ps in groups.values() for p in ps]
    assert len(owned) == len(set(owned)), "parameter groups overlap"
    assert set(owned) == {id(p) for p in learner.parameters() if p.requires_grad}, "a trainable parameter has no group"
    if learner.off_policy:
        batch = trainer.buffer.sample(8, generator=torch.Generator().manual_seed(0))
    else:
        batch = trainer.rollout.batch()
    losses, _ = learner.losses(batch, generator=torch.Generator().manual_seed(1))
    assert set(losses) == set(groups)
    for name in groups:
        learner.zero_grad(set_to_none=True)
        losses, _ = learner.losses(batch, generator=torch.Generator().manual_seed(1))
        losses[name].backward()
        own = {id(p) for p in groups[name]}
        strays = [n for n, p in learner.named_parameters() if id(p) not in own and p.grad is not None and p.grad.abs().any()]
        assert not strays, f"loss {name} reached {strays[:3]}"
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in groups[name]), f"loss {name} reaches nothing"
    if learner.off_policy:  # on-policy learners have no target networks
        assert not any(p.requires_grad for p in [*learner.target_actor.parameters(), *learner.target_critics.parameters()])


@pytest.mark.parametrize("method", ALL)
def test_recurrent_state_exactly_when_the_spec_has_recurrence(method):
    spec = METHODS[method]
    _, learner, _, _ = learner_and_obs(method)
    sizes = learner.hidden_sizes
    assert set(sizes) == {"actor", *(f"critic{i + 1}" for i in range(len(learner.critics)))}
    assert all((s > 0) == spec.recurrent for s in sizes.values()), sizes


@pytest.mark.parametrize("method", Q_CRITICS)
def test_critic_sees_an_observed_neighbours_action_exactly_when_the_spec_says(method):
    spec = METHODS[method]
    _, learner, obs, hidden = learner_and_obs(method, num_envs=1)
    n = obs.num_uavs
    eye = torch.eye(n, dtype=torch.bool).unsqueeze(0)
    seen = eye.clone()
    seen[0, 0, 1] = True  # UAV 0 observes UAV 1, not UAV 2
    obs = replace(obs, obs_uav=seen, comm=eye)
    action = torch.zeros(1, n, 2)
    q = critic_output(learner, obs, action, hidden)
    neighbour, stranger = action.clone(), action.clone()
    neighbour[0, 1] = torch.tensor([1.0, -1.0])
    stranger[0, 2] = torch.tensor([1.0, -1.0])
    q_neighbour = critic_output(learner, obs, neighbour, hidden)
    q_stranger = critic_output(learner, obs, stranger, hidden)
    centralised = learner.centralised_critic  # MADDPG: Q_i reads every UAV's action, observed or not
    if centralised:
        assert not torch.allclose(q_stranger[:, 0, 0], q[:, 0, 0], rtol=0, atol=1e-7)
    else:
        torch.testing.assert_close(q_stranger[:, 0, 0], q[:, 0, 0])
    changed = not torch.allclose(q_neighbour[:, 0, 0], q[:, 0, 0], rtol=0, atol=1e-7)
    assert changed == (spec.critic_sees_actions or centralised)
    assert not torch.allclose(q_neighbour[:, 0, 1], q[:, 0, 1])  # positive control: its own action


@pytest.mark.parametrize("relative", [True, False])
def test_hama_critic_sees_its_own_action_only_through_its_action_input(relative):
    """The encoder gives each UAV's action to its observers, not to itself: otherwise the critic
    can read its own action from the (detached) encoder copy and the actor gets no gradient."""
    _, learner, obs, hidden = learner_and_obs("hama", num_envs=1)
    critic = learner.critics[0]
    critic.encoder.relative = relative
    n = obs.num_uavs
    seen = torch.ones(1, n, n, dtype=torch.bool)  # everyone observes everyone
    obs = replace(obs, obs_uav=seen)
    action = torch.rand(1, n, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    extra = action.clone()
    extra[0, 0] = -extra[0, 0]  # UAV 0's action as its observers see it
    with torch.no_grad():
        q = critic(obs, action, hidden["critic1"], action)[0]
        q_moved = critic(obs, action, hidden["critic1"], extra)[0]
    torch.testing.assert_close(q_moved[0, 0], q[0, 0])  # not through its own encoder input
    assert not torch.allclose(q_moved[0, 1:], q[0, 1:])  # its observers do see it
    own = action.clone().requires_grad_(True)
    critic(obs, own, hidden["critic1"], action)[0][0, 0].backward()
    assert own.grad[0, 0].abs().sum() > 0  # the actor's gradient path: the action input


# ---------------------------------------------------------------------------- parts


@pytest.mark.parametrize("method", DETERMINISTIC)
def test_deterministic_actor_and_noisy_collection(method):
    cfg, learner, obs, hidden = learner_and_obs(method)
    h = hidden["actor"]
    a1, logp, _ = learner.actor.act(obs, h, generator=torch.Generator().manual_seed(1))
    a2, _, _ = learner.actor.act(obs, h, generator=torch.Generator().manual_seed(2))
    a3, _, _ = learner.actor.act(obs, h, deterministic=True)
    assert logp is None
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    torch.testing.assert_close(a1, a3, rtol=0, atol=0)
    collected, _ = learner.collect(obs, hidden, torch.Generator().manual_seed(3))
    expected = gaussian_exploration(a1, cfg.exploration_noise, torch.Generator().manual_seed(3))
    torch.testing.assert_close(collected, expected)
    assert collected.abs().max() <= 1.0
    noise = collected - a1
    assert noise.abs().min() < noise.abs().max() and 0.5 * cfg.exploration_noise < noise.std() < 1.5 * cfg.exploration_noise
    other, _ = learner.collect(obs, hidden, torch.Generator().manual_seed(4))
    assert not torch.allclose(other, collected)


@pytest.mark.parametrize("method", DDPG)
def test_ddpg_critic_target_by_hand(tmp_path, method):
    trainer = collected_trainer(tmp_path, method=method, steps=5)
    learner = trainer.learner
    spec = METHODS[method]
    assert len(learner.critics) == 1  # DDPG, not TD3
    with torch.no_grad():  # the target must come from the target networks only
        for p in [*learner.actor.parameters(), *learner.critics.parameters()]:
            p.add_(0.3 * torch.randn_like(p))
    batch = trainer.buffer.sample(4, generator=torch.Generator().manual_seed(0))
    y = learner.critic_target(batch)
    nh = batch.next_hidden
    with torch.no_grad():
        next_action = learner.target_actor(batch.next_obs, nh["actor"]).action
        extra = next_action if spec.critic_sees_actions else None
        q_next = learner.target_critics[0](batch.next_obs, next_action, nh["critic1"], extra)[0]
    expected = batch.reward + trainer.cfg.gamma * q_next
    torch.testing.assert_close(y, expected)
    assert not torch.allclose(q_next, learner.critics[0](batch.next_obs, next_action, nh["critic1"], extra)[0])


@pytest.mark.parametrize("method", FLAT)
def test_flat_methods_see_only_the_flat_vector(tmp_path, method):
    _, learner, obs, hidden = learner_and_obs(method)
    gen = torch.Generator().manual_seed(0)
    other = replace(
        obs,
        uav=torch.rand(obs.uav.shape, generator=gen),
        poi=torch.rand(obs.poi.shape, generator=gen),
        obs_uav=torch.ones_like(obs.obs_uav),
        obs_poi=torch.ones_like(obs.obs_poi),
        comm=torch.ones_like(obs.comm),
    )
    action = torch.rand(obs.uav.shape[:2] + (2,), generator=gen) * 2 - 1
    torch.testing.assert_close(actor_output(learner, other, hidden), actor_output(learner, obs, hidden), rtol=0, atol=0)
    torch.testing.assert_close(critic_output(learner, other, action, hidden), critic_output(learner, obs, action, hidden), rtol=0, atol=0)
    changed = replace(obs, flat=obs.flat + 0.5)  # positive control
    assert not torch.allclose(actor_output(learner, changed, hidden), actor_output(learner, obs, hidden))
    trainer = collected_trainer(tmp_path, method=method, steps=2)
    assert not trainer.buffer.graphs
    batch = trainer.buffer.sample(4, generator=gen)
    assert batch.obs.obs_uav is None and batch.obs.obs_poi is None and batch.obs.comm is None
    assert batch.obs.flat is not None


@pytest.mark.parametrize("method", HGAT)
def test_communication_graph_matters_exactly_when_the_spec_communicates(method):
    spec = METHODS[method]
    _, learner, obs, hidden = learner_and_obs(method)
    talk = replace(obs, comm=torch.ones_like(obs.comm))
    action = torch.zeros(obs.uav.shape[:2] + (2,))
    actor_changed = not torch.allclose(actor_output(learner, talk, hidden), actor_output(learner, obs, hidden), rtol=0, atol=0)
    critic_changed = not torch.allclose(critic_output(learner, talk, action, hidden), critic_output(learner, obs, action, hidden), rtol=0, atol=0)
    assert actor_changed == critic_changed == spec.communication


# ---------------------------------------------------------------------------- Table 1


def test_learning_parts_of_the_named_baselines():
    """What Table 1's learning column asks beyond its flags: the learner, the number of critics,
    SAC's temperature and HAMA's action-aware critic."""
    parts = {name: (METHODS[name].learner, METHODS[name].critic_sees_actions) for name in TABLE_1}
    assert parts == {
        "ehcama": ("maxent", False), "variant-a": ("maxent", False), "sac": ("maxent", False),
        "dhcama": ("ddpg", False), "ddpg": ("ddpg", False), "hama": ("ddpg", True),
    }  # fmt: skip
    for name in TABLE_1:
        _, learner, _, _ = learner_and_obs(name)
        assert len(learner.critics) == (2 if METHODS[name].learner == "maxent" else 1), name
    _, sac, _, _ = learner_and_obs("sac")
    assert float(sac.alpha) == pytest.approx(2.5)


def test_methods_json_is_table_1(capsys):
    assert main(["methods", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data) == set(METHODS)
    for name, row in data.items():
        assert list(row) == list(COLUMNS), name
    assert {name: data[name] for name in TABLE_1} == {name: dict(zip(COLUMNS, row, strict=True)) for name, row in TABLE_1.items()}


def test_methods_table_lists_every_method_with_its_summary(capsys):
    assert main(["methods"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() == ["method", "policy", "E", "H", "S", "R", "C", "critic", "target"]
    for name, spec in METHODS.items():
        row = next(line for line in lines if line.split()[:1] == [name])
        table = spec.table_row()
        expected = [name, table["policy"], *("yes" if table[c] else "-" for c in FLAGS), table["critic_target"] or "-"]
        assert row.split() == expected
        assert spec.summary and f"{name}: {spec.summary}" in lines


def test_critic_target_is_checked_at_registration():
    with pytest.raises(ValueError, match="critic_target must be 'target_actor', 'current_policy'"):
        register(replace(METHODS["sac"], name="sac-bad", critic_target="bogus"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="on-policy learner has no critic target"):
        register(replace(METHODS["variant-b"], name="variant-b-bad", critic_target="target_actor"))
    assert "sac-bad" not in METHODS and "variant-b-bad" not in METHODS


def test_the_registry_knows_which_learners_are_on_policy():
    # the registry checks critic targets by ON_POLICY_LEARNERS: it must agree with the classes
    assert {kind for kind, cls in LEARNERS.items() if not cls.off_policy} == ON_POLICY_LEARNERS
