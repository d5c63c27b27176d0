"""The presets against the paper: ``paper`` is the paper to the letter, the others list their
departures, and ``ehcama train --print-config`` shows what a command would train."""

from __future__ import annotations

import json
from dataclasses import fields

import pytest

from ehcama.cli import main
from ehcama.config import TrainConfig, preset
from ehcama.experiments import make_plan

# Each departure of `quick` from the paper besides its budget, as (field, paper's value).
DEPARTURES = {"relative_positions": False, "hidden_dtype": "float32", "log_std_bound": "clamp"}
BUDGET = {"episodes", "num_envs", "hidden", "heads", "batch_size", "buffer_capacity", "updates_per_timeslot",
          "warmup_timeslots", "rollout_length", "eval_every", "eval_episodes", "final_eval_episodes",
          "checkpoint_every", "gif", "env", "preset"}  # fmt: skip


def test_paper_preset_is_the_paper_to_the_letter():
    paper = preset("paper")
    assert paper.relative_positions is False  # SPEC section 1: local states are position / 200
    assert paper.hidden_dtype == "float32"  # stored hidden states exact
    assert (paper.hidden, paper.heads, paper.lr, paper.gamma, paper.tau) == (256, 4, 1e-3, 0.95, 0.01)
    assert (paper.batch_size, paper.buffer_capacity, paper.updates_per_timeslot, paper.alpha) == (128, 50_000, 0.04, 2.5)
    assert (paper.episodes, paper.final_eval_episodes) == (100_000, 10_000)
    assert {f.name: getattr(paper, f.name) for f in fields(TrainConfig) if f.name != "preset"} == {
        f.name: getattr(TrainConfig(), f.name) for f in fields(TrainConfig) if f.name != "preset"
    }


@pytest.mark.parametrize("name", ["quick", "converged", "smoke"])
def test_the_other_presets_depart_only_where_the_readme_says(name):
    cfg, paper = preset(name), preset("paper")
    differ = {f.name for f in fields(TrainConfig) if getattr(cfg, f.name) != getattr(paper, f.name)}
    assert differ - BUDGET == set(DEPARTURES)
    # every departure can be turned off with --set
    off = cfg.with_overrides(DEPARTURES)
    assert all(getattr(off, k) == v for k, v in DEPARTURES.items())


def test_paper_experiment_trials_use_absolute_local_states():
    plan = make_plan("scalability", "paper", methods=("ehcama",), uavs=(20,), seeds=(0,))
    assert all(t.config["relative_positions"] is False for t in plan.trials)
    quick = make_plan("scalability", "quick", methods=("ehcama",), uavs=(20,), seeds=(0,))
    assert all(t.config["relative_positions"] is True for t in quick.trials)


def test_print_config_shows_the_resolved_config_and_writes_nothing(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--preset", "paper", "--print-config"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert TrainConfig.from_dict(data) == preset("paper")
    assert data["relative_positions"] is False
    assert main(["train", "--set", "relative_positions=false", "--episodes", "7", "--print-config"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert (data["preset"], data["relative_positions"], data["episodes"]) == ("quick", False, 7)
    assert list(tmp_path.iterdir()) == []


def test_pettingzoo_view_is_exported():
    from ehcama.envs import ReconParallelEnv
    from ehcama.envs.pettingzoo_env import ReconParallelEnv as direct

    assert ReconParallelEnv is direct


def test_a_shorter_run_shortens_the_presets_intervals_not_the_users(capsys):
    assert main(["train", "--episodes", "100", "--print-config"]) == 0  # quick evaluates every 160
    data = json.loads(capsys.readouterr().out)
    assert (data["episodes"], data["eval_every"], data["checkpoint_every"]) == (100, 100, 100)
    assert main(["train", "--episodes", "100", "--set", "eval_every=160", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["eval_every"] == 160  # given: left to the check, which refuses it
    assert main(["train", "--episodes", "100", "--set", "eval_every=160", "--no-progress"]) == 2
    assert "TrainConfig.eval_every (160) is longer than the run" in capsys.readouterr().err


def test_converged_is_quick_trained_longer():
    from ehcama.config import CONVERGED_EPISODES

    quick, converged = preset("quick"), preset("converged")
    differ = {f.name for f in fields(TrainConfig) if getattr(quick, f.name) != getattr(converged, f.name)}
    assert differ == {"episodes", "preset"}
    assert converged.episodes == CONVERGED_EPISODES > quick.episodes


def test_converged_grid_is_the_one_the_readme_answers_from():
    from collections import Counter

    from ehcama.experiments.peers import PEERS

    scal = make_plan("scalability", "converged")
    cells = Counter((t.method, t.uavs) for t in scal.trials)
    for method in ("ehcama", "dhcama", "ddpg", "sac", "hama", "maddpg"):
        assert cells[method, 20] == 5
    for peer in PEERS:
        assert cells[peer, 20] == 3
    assert {m for m, n in cells if n == 50} == {"ehcama", "dhcama", "hama", "sac"}
    assert all(cells[m, 50] == 3 for m in ("ehcama", "dhcama", "hama", "sac"))
    assert not any(n in (10, 30) for _, n in cells)  # evaluated there by transfer, never trained
    assert all(t.config["episodes"] == preset("converged").episodes and t.eval_episodes == (100,) for t in scal.trials)
    ablation = make_plan("ablation", "converged")
    assert Counter(t.method for t in ablation.trials) == {m: 5 for m in ("ehcama", "dhcama", "variant-a", "variant-b")}
    transfer = make_plan("transfer", "converged")
    moved = [t for t in transfer.trials if t.uavs == 20]
    assert {t.evals for t in moved} == {(10, 20, 30, 50, 100, 200, 500, 1000)}
    assert {t.uavs for t in transfer.trials} == {20, 50}
    # the three experiments share their runs: the same N = 20 EHCAMA trials
    keys = lambda plan: {t.key for t in plan.trials if (t.method, t.uavs) == ("ehcama", 20)}  # noqa: E731
    assert keys(scal) == keys(ablation) == keys(transfer) and len(keys(scal)) == 5
    # a piece of the grid (as the README runs it) is the same trials
    piece = make_plan("scalability", "converged", methods=("ehcama",), uavs=(50,))
    assert [t.key for t in piece.trials] == [t.key for t in scal.trials if (t.method, t.uavs) == ("ehcama", 50)]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"experiment": "scalability", "uavs": (10,)}, "does not train ehcama at N = 10, "),
        ({"experiment": "scalability", "uavs": (50,), "methods": ("ddpg",)}, "does not train ddpg at N = 50 (at N = 50 it trains ehcama, dhcama, hama, sac)"),
        ({"experiment": "scalability", "uavs": (50,), "seeds": (3, 4)}, "does not train ehcama at N = 50"),
        ({"experiment": "ablation", "transfer_from": 50}, "does not train variant-a at N = 50, variant-b at N = 50"),
    ],
)
def test_what_the_converged_budget_does_not_train_is_refused_not_dropped(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make_plan(preset_name="converged", **kwargs)


def test_a_seed_count_keeps_the_budgets_first_seeds_whatever_seeds_are_given():
    whole = {t.key for t in make_plan("scalability", "converged").trials}
    piece = make_plan("scalability", "converged", seeds=(2, 3, 4))
    assert {(t.method, t.seed) for t in piece.trials if t.uavs == 50} == {(m, 2) for m in ("ehcama", "dhcama", "hama", "sac")}
    assert {t.seed for t in piece.trials if t.method == "benchmarl-mappo"} == {2}
    assert {t.key for t in piece.trials} <= whole  # a piece never trains outside the grid
