"""Variant B: on-policy advantage actor-critic on EHCAMA's backbone (SPEC section 3).

GAE against a hand-written loop, bootstraps at episode ends, the rollout path of the one
trainer (no replay), gradients kept to their own networks, exact resume, and a learning check."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import pytest
import torch

from ehcama.algos import METHODS, AdvantageActorCritic, build_learner
from ehcama.algos.a2c import ValueNetwork, gae
from ehcama.cli import main
from ehcama.config import preset
from ehcama.envs import ReconConfig
from ehcama.io import load_checkpoint
from ehcama.train import Trainer


def smoke(**overrides):
    return replace(preset("smoke", method="variant-b"), device="cpu", **overrides)


def rollout_trainer(tmp_path, steps, rollout_length=10, record=None):
    """A smoke trainer that collected ``steps`` timeslots; with ``steps < rollout_length`` no
    update ran and its rollout holds them all. ``record`` collects each env step's info."""
    trainer = Trainer(smoke(rollout_length=rollout_length), tmp_path / "run", progress=False)
    if record is not None:
        real_step = trainer.env.step

        def step(action):
            out = real_step(action)
            record.append(out)
            return out

        trainer.env.step = step  # type: ignore[method-assign]
    trainer.start_collection()
    for _ in range(steps):
        trainer.step()
    return trainer


def gae_by_hand(reward, value, next_value, done, gamma, lam):
    t_len, b_len, n_len = reward.shape
    adv = torch.zeros_like(reward)
    for b in range(b_len):
        for i in range(n_len):
            running = 0.0
            for t in reversed(range(t_len)):
                if done[t, b]:
                    running = 0.0  # the next timeslot belongs to the next episode
                delta = reward[t, b, i] + gamma * next_value[t, b, i] - value[t, b, i]
                running = delta + gamma * lam * running
                adv[t, b, i] = running
    return adv


def test_gae_matches_a_hand_written_loop_and_stops_at_an_episode_end():
    gen = torch.Generator().manual_seed(0)
    reward, value, next_value = (torch.randn(6, 2, 3, generator=gen) for _ in range(3))
    done = torch.zeros(6, 2, dtype=torch.bool)
    done[2, 0] = True  # env 0: an episode ends after timeslot 2, a new one starts at 3
    adv, ret = gae(reward, value, next_value, done, gamma=0.9, lam=0.8)
    torch.testing.assert_close(adv, gae_by_hand(reward, value, next_value, done, 0.9, 0.8))
    torch.testing.assert_close(ret, adv + value)
    # truncation, not termination: the last timeslot of the episode bootstraps from V(final obs)
    torch.testing.assert_close(adv[2, 0], reward[2, 0] + 0.9 * next_value[2, 0] - value[2, 0])
    bumped = next_value.clone()
    bumped[2, 0] += 1.0
    moved = gae(reward, value, bumped, done, 0.9, 0.8)[0] - adv
    torch.testing.assert_close(moved[:3, 0], torch.tensor([0.9 * 0.72**2, 0.9 * 0.72, 0.9]).unsqueeze(-1).expand(3, 3))
    assert (moved[:, 1] == 0).all() and (moved[3:, 0] == 0).all()
    # nothing of the next episode leaks back across the boundary of env 0; env 1 has none
    later, later_value = reward.clone(), value.clone()
    later[3:] += 10.0
    later_value[3:] -= 5.0
    other = gae(later, later_value, next_value, done, 0.9, 0.8)[0]
    torch.testing.assert_close(other[:3, 0], adv[:3, 0], rtol=0, atol=0)
    assert (other[:3, 1] - adv[:3, 1]).abs().min() > 1.0  # positive control


def test_the_rollout_bootstraps_from_the_final_observation_and_resets_hidden_states(tmp_path):
    """An episode end inside a rollout: ``s'`` is the env's final observation with the hidden
    state before the reset, the next timeslot starts from zero hidden states, the advantages are
    GAE over those values, and the stored hidden states reproduce a step-by-step forward."""
    infos = []
    horizon = preset("smoke").env.horizon
    trainer = rollout_trainer(tmp_path, steps=horizon + 3, rollout_length=horizon + 5, record=infos)
    learner: AdvantageActorCritic = trainer.learner  # type: ignore[assignment]
    assert trainer.updates == 0
    batch = trainer.rollout.batch()
    t_len, b_len = batch.steps, batch.num_envs
    end = horizon - 1
    assert batch.done[end].all() and batch.done.sum() == b_len
    rows = slice(end * b_len, (end + 1) * b_len)
    final = infos[end][3]["final_obs"]
    torch.testing.assert_close(batch.next_obs.uav[rows], final.uav, rtol=0, atol=0)
    assert not torch.allclose(batch.next_obs.uav[rows], batch.obs.uav[(end + 1) * b_len:(end + 2) * b_len])
    for key in ("actor", "critic1"):
        assert batch.next_hidden[key][rows].abs().sum() > 0
        assert (batch.hidden[key][(end + 1) * b_len:(end + 2) * b_len] == 0).all()
    # the batched recomputation equals the values collection saw, step by step
    with torch.no_grad():
        value, adv, ret = learner.advantages(batch)
        h = torch.zeros_like(batch.hidden["critic1"][:b_len])
        stepwise = []
        for t in range(t_len):
            h = torch.where(batch.done[t - 1].view(-1, 1, 1), torch.zeros_like(h), h) if t else h
            v, h_next = learner.value(batch.obs[slice(t * b_len, (t + 1) * b_len)], h)
            stepwise.append(v)
            h = h_next
        next_v = learner.value(batch.next_obs, batch.next_hidden["critic1"])[0].view_as(value)
    torch.testing.assert_close(value, torch.stack(stepwise), atol=1e-5, rtol=1e-5)
    cfg = trainer.cfg
    torch.testing.assert_close(adv, gae_by_hand(batch.reward, value, next_v, batch.done, cfg.gamma, cfg.gae_lambda), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(ret, adv + value)


def test_policy_loss_reaches_only_the_actor_and_value_loss_only_the_critic(tmp_path):
    trainer = rollout_trainer(tmp_path, steps=6)
    learner = trainer.learner
    batch = trainer.rollout.batch()
    groups = learner.param_groups()
    assert set(groups) == {"actor", "critic"}
    assert {id(p) for p in groups["actor"]} == {id(p) for p in learner.actor.parameters()}
    assert {id(p) for p in groups["critic"]} == {id(p) for p in learner.critics.parameters()}
    for name in groups:
        learner.zero_grad(set_to_none=True)
        losses, _ = learner.losses(batch)
        assert set(losses) == {"actor", "critic"}
        losses[name].backward()
        own = {id(p) for p in groups[name]}
        strays = [n for n, p in learner.named_parameters() if id(p) not in own and p.grad is not None and p.grad.abs().any()]
        assert not strays, f"loss {name} reached {strays[:3]}"
        assert all(p.grad is not None for p in groups[name]), f"loss {name} misses part of its network"


def test_no_replay_no_targets_and_one_update_per_rollout(tmp_path):
    cfg = smoke(episodes=8, eval_every=0, final_eval_episodes=2)
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    learner = trainer.learner
    assert trainer.buffer is None and trainer.rollout is not None
    assert not learner.off_policy and isinstance(learner, AdvantageActorCritic)
    assert isinstance(learner.critics[0], ValueNetwork) and len(learner.critics) == 1
    assert not hasattr(learner, "target_actor") and not hasattr(learner, "target_critics")
    assert not any("target" in k for k in learner.state_dict())
    with pytest.raises(RuntimeError, match="on-policy"):
        trainer.update()
    result = trainer.train()
    assert result["updates"] == trainer.timeslots // cfg.num_envs // cfg.rollout_length == 10
    payload = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert payload["buffer"] is None and payload["rollout"]["steps"] == []
    with open(tmp_path / "run" / "metrics.csv") as handle:
        last = list(csv.DictReader(handle))[-1]
    assert float(last["loss_actor"]) == pytest.approx(trainer.last_stats["loss_actor"])


def test_variant_b_parts_and_table_1_row(capsys):
    spec = METHODS["variant-b"]
    assert (spec.encoder, spec.recurrent, spec.communication, spec.policy, spec.learner) == ("hgat", True, True, "gaussian", "a2c")
    row = {"policy": "stochastic", "entropy": False, "hgat": True, "sharing": True, "recurrent": True, "communication": True,
           "critic_target": None}
    assert spec.table_row() == row
    assert main(["methods", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["variant-b"] == row
    with pytest.raises(ValueError, match="needs a gaussian policy"):
        AdvantageActorCritic(replace(spec, policy="deterministic"), smoke())
    learner = build_learner(smoke())
    assert learner.actor.stochastic and learner.hidden_sizes == {"actor": 16, "critic1": 16}


def _results(run):
    return json.loads((run / "eval.json").read_text())["results"]


def _rows(path):
    with open(path) as handle:
        return [{k: v for k, v in r.items() if k != "wall"} for r in csv.DictReader(handle)]


@pytest.mark.parametrize("rollout_length", [5, 10], ids=["at-rollout-boundary", "mid-rollout"])
def test_resume_in_process_after_a_checkpoint_is_exact(tmp_path, rollout_length, interrupt_after_checkpoint):
    """Horizon 25: rollouts of 5 end with the episodes, so a checkpoint holds an empty rollout;
    rollouts of 10 do not, so the checkpoint must carry the 5 timeslots collected so far."""
    cfg = smoke(episodes=8, checkpoint_every=4, eval_every=4, eval_episodes=2, final_eval_episodes=4, rollout_length=rollout_length)
    full = tmp_path / "full"
    Trainer(cfg, full, progress=False).train()

    part = tmp_path / "part"
    interrupt_after_checkpoint(cfg, part, 1)
    payload = load_checkpoint(part / "checkpoints" / "last.pt")
    assert payload["counters"]["episodes"] == 4
    assert len(payload["rollout"]["steps"]) == cfg.env.horizon % rollout_length
    resumed = Trainer(cfg, part, progress=False)
    resumed.train(resume=True)
    assert _results(part) == _results(full)
    assert _rows(part / "metrics.csv") == _rows(full / "metrics.csv")
    assert _rows(part / "eval.csv") == _rows(full / "eval.csv")


@pytest.mark.slow
def test_variant_b_learns_beyond_its_untrained_self_and_random(tmp_path):
    """A small run (6 UAVs, 160 episodes, default rollout_length and lr; about 10 s on one
    thread) must clearly beat where it started and the random policy on the mean-action return
    of 32 fresh episodes."""
    from ehcama.envs.policies import make_policy
    from ehcama.evaluation import run_episodes

    cfg = replace(
        preset("quick", method="variant-b"), device="cpu", env=ReconConfig(num_uavs=6), episodes=160, num_envs=8,
        hidden=32, eval_every=0, final_eval_episodes=32, gif=False,
    )  # fmt: skip
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small networks: one thread is as fast and does not thrash on shared cores
    try:
        trainer = Trainer(cfg, tmp_path / "run", progress=False)
        before = trainer.evaluate(32, deterministic=True)["return"]["mean"]
        result = trainer.train()
    finally:
        torch.set_num_threads(threads)
    after = result["results"]["variant-b (mean action)"]["return"]["mean"]
    random_return = run_episodes(make_policy("random", seed=0), cfg.env, 32, seed=result["eval_seed"])["return"].mean()
    assert after > before + 150, (before, after)
    assert after > random_return + 100, (after, random_return)


def test_saturated_actions_keep_the_behaviour_density(tmp_path):
    """The update's log pi of a stored action is the density it was sampled with, even where
    ``tanh(u)`` rounds to +-1 (inverting the action with atanh clamps ``u`` to 7.25)."""
    trainer = Trainer(smoke(rollout_length=10), tmp_path / "run", progress=False)
    learner: AdvantageActorCritic = trainer.learner  # type: ignore[assignment]
    with torch.no_grad():
        learner.actor.head.mu.bias.fill_(12.0)  # pre-tanh means far in the saturated range
    recorded = []
    real_sample = learner.actor.sample

    def sample(*args, **kwargs):
        out = real_sample(*args, **kwargs)
        recorded.append(out[1])
        return out

    learner.actor.sample = sample  # type: ignore[method-assign]
    trainer.start_collection()
    for _ in range(6):  # fewer than rollout_length: no update, the rollout holds them all
        trainer.step()
    batch = trainer.rollout.batch()
    behaviour = torch.cat(recorded)
    assert (batch.action.abs() == 1.0).float().mean() > 0.5  # saturated in float32
    torch.testing.assert_close(torch.tanh(batch.pre_tanh), batch.action)
    exact = learner.actor.log_prob(batch.obs, batch.hidden["actor"], pre_tanh=batch.pre_tanh)[0]
    torch.testing.assert_close(exact, behaviour, atol=1e-4, rtol=1e-5)
    inverted = learner.actor.log_prob(batch.obs, batch.hidden["actor"], action=batch.action)[0]
    assert (inverted - behaviour).abs().max() > 2.0  # what atanh(clamp(a)) would have used
    # the loss uses the exact density
    losses, _ = learner.losses(batch)
    _, adv, _ = learner.advantages(batch)
    norm = (adv - adv.mean()) / (adv.std() + 1e-8)
    expected = -(behaviour.view_as(adv) * norm).mean()
    torch.testing.assert_close(losses["actor"], expected, atol=1e-4, rtol=1e-4)


def test_gradient_of_a_saturated_log_probability_points_to_its_sample():
    """d log pi / d mu = (u - mu) / sigma^2 at mu = 10, u = 10.5 (tanh(u) == 1 in float32):
    +0.5 from the pre-tanh sample; the atanh inversion gives -2.75, the wrong sign."""
    from ehcama.nn import squashed_gaussian_log_prob, squashed_gaussian_log_prob_of_pre_tanh

    mu = torch.tensor([[10.0, 10.0]], requires_grad=True)
    log_std = torch.zeros(1, 2)
    u = torch.tensor([[10.5, 10.5]])
    assert torch.equal(torch.tanh(u), torch.ones(1, 2))
    (grad,) = torch.autograd.grad(squashed_gaussian_log_prob_of_pre_tanh(mu, log_std, u).sum(), mu)
    torch.testing.assert_close(grad, torch.full((1, 2), 0.5))
    (wrong,) = torch.autograd.grad(squashed_gaussian_log_prob(mu, log_std, torch.tanh(u)).sum(), mu)
    assert (wrong < -2.7).all()


def test_advantages_as_they_are_without_normalisation(tmp_path):
    trainer = Trainer(smoke(rollout_length=10, normalize_advantages=False), tmp_path / "run", progress=False)
    trainer.start_collection()
    for _ in range(6):
        trainer.step()
    learner: AdvantageActorCritic = trainer.learner  # type: ignore[assignment]
    batch = trainer.rollout.batch()
    losses, _ = learner.losses(batch)
    _, adv, _ = learner.advantages(batch)
    logp = learner.actor.log_prob(batch.obs, batch.hidden["actor"], pre_tanh=batch.pre_tanh)[0].view_as(adv)
    torch.testing.assert_close(losses["actor"], -(logp * adv).mean())
    assert adv.std() > 2.0  # unnormalised: the loss above differs from the normalised one
