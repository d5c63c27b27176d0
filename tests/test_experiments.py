"""The experiments: plans, trials that skip and resume, result files, figures, and the real Ray path."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import torch

from ehcama.cli import main
from ehcama.experiments import execute_trial, make_plan, run_experiment
from ehcama.experiments.plan import BUDGETS, DEFAULT_METHODS
from ehcama.experiments.trial import ROW_FIELDS, is_finished, read_result, store_result
from ehcama.train import Trainer


def read(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


# ---------------------------------------------------------------- plans
def test_plans_have_the_papers_grids():
    scal = make_plan("scalability", "quick")
    assert scal.methods == ("ehcama", "dhcama", "ddpg", "sac", "hama", "maddpg")
    assert len(scal.trials) == 6 * 5 * len(BUDGETS["quick"].seeds)
    assert {t.evals for t in scal.trials} == {(n,) for n in (10, 20, 30, 40, 50)}
    transfer = make_plan("transfer", "quick")
    sources = [t for t in transfer.trials if t.uavs == 20]
    assert {t.method for t in sources} == set(DEFAULT_METHODS["transfer"])
    assert all(t.evals == (10, 20, 30, 40, 50, 100, 200, 500, 1000) for t in sources)
    big = dict(zip(sources[0].evals, sources[0].eval_episodes, strict=True))
    assert big[1000] == BUDGETS["quick"].large_eval_episodes and big[20] == BUDGETS["quick"].eval_episodes
    native = [t for t in transfer.trials if t.uavs != 20]
    assert {t.seed for t in native} == {0} and len(native) == 3 * 4  # quick: the reference runs use one seed
    assert {t.seed for t in make_plan("transfer", "paper").trials if t.uavs != 20} == set(BUDGETS["paper"].seeds)
    ablation = make_plan("ablation", "quick")
    assert {t.uavs for t in ablation.trials} == {20} and len(ablation.trials) == 4 * 3


def test_experiments_share_training_runs_by_key():
    scal = {t.key for t in make_plan("scalability", "quick").trials}
    transfer = {t.key for t in make_plan("transfer", "quick").trials}
    ablation = {t.key for t in make_plan("ablation", "quick").trials}
    assert transfer <= scal  # every run transfer needs is one of scalability's
    assert len(ablation & scal) == 2 * 2  # EHCAMA and DHCAMA at N = 20, seeds 0 and 1
    other = {t.key for t in make_plan("scalability", "quick", overrides={"lr": 3e-4}).trials}
    assert not other & scal  # a different config is a different trial


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"experiment": "speed"}, "experiment must be one of scalability, transfer, ablation"),
        ({"experiment": "scalability", "preset_name": "huge"}, "preset must be one of"),
        ({"experiment": "scalability", "methods": ("ehcama", "ppo")}, "unknown method 'ppo'"),
        ({"experiment": "transfer", "methods": ("ehcama", "maddpg")}, "maddpg has one network per UAV"),
        ({"experiment": "scalability", "uavs": (10, -3)}, "uavs must be a non-empty list of integers >= 1"),
        ({"experiment": "scalability", "seeds": (0, 0)}, "seeds lists a value twice"),
        ({"experiment": "scalability", "overrides": {"nope": 1}}, "unknown TrainConfig field(s) nope"),
    ],
)
def test_bad_plans_name_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make_plan(**kwargs)


# ---------------------------------------------------------------- trials
def smoke_spec(method="ehcama", experiment="transfer", **kw):
    plan = make_plan(experiment, "smoke", methods=(method,), **kw)
    return plan.trials[0]


def test_spec_json_says_what_a_trial_last_finished_also_after_a_failed_later_run(tmp_path, monkeypatch):
    import ehcama.experiments.trial as trial

    first, wider = smoke_spec(experiment="scalability", uavs=(4,)), smoke_spec(uavs=(4,), large=(6,))
    assert first.key == wider.key and first.evals == (4,) and wider.evals == (4, 6)
    execute_trial(first, tmp_path / "t")
    finished = (tmp_path / "t" / "spec.json").read_text()
    assert json.loads(finished)["evals"] == [4]

    def fail(*args, **kwargs):
        raise ValueError("no policy")

    monkeypatch.setattr(trial, "_evaluate", fail)
    with pytest.raises(ValueError, match="no policy"):
        execute_trial(wider, tmp_path / "t")
    assert (tmp_path / "t" / "spec.json").read_text() == finished  # not the spec that failed
    monkeypatch.undo()
    execute_trial(wider, tmp_path / "t")
    assert json.loads((tmp_path / "t" / "spec.json").read_text())["evals"] == [4, 6]


def test_a_trial_interrupted_after_a_checkpoint_resumes_to_the_same_result(tmp_path, monkeypatch):
    spec = smoke_spec(uavs=(4,), large=(6,))
    full = execute_trial(spec, tmp_path / "full")
    original = Trainer.checkpoint
    calls = []

    def checkpoint_then_die(self):
        original(self)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "checkpoint", checkpoint_then_die)
    with pytest.raises(KeyboardInterrupt):
        execute_trial(spec, tmp_path / "part")
    monkeypatch.setattr(Trainer, "checkpoint", original)
    assert not is_finished(spec, tmp_path / "part")
    assert (tmp_path / "part" / "run" / "checkpoints" / "last.pt").is_file()
    part = execute_trial(spec, tmp_path / "part")
    log = (tmp_path / "part" / "run" / "train.log").read_text()
    assert "resumed ehcama at 8 episodes from checkpoints/last.pt (in the run directory)" in log
    # the log travels with a trial's committed small files: it names no directory of this machine
    assert "final evaluation written to eval.md (in the run directory)" in log and str(tmp_path) not in log
    assert part["rows"] == [{**r, "train_wall_s": p["train_wall_s"], "eval_wall_s": p["eval_wall_s"]}
                            for r, p in zip(full["rows"], part["rows"], strict=True)]  # fmt: skip
    assert part["curve"] == full["curve"]


def test_a_finished_trial_only_runs_the_evaluations_it_lacks(tmp_path, monkeypatch):
    first = smoke_spec(experiment="scalability", uavs=(4,))
    execute_trial(first, tmp_path / "t")
    assert is_finished(first, tmp_path / "t")
    wider = smoke_spec(uavs=(4,), large=(6, 12))
    assert wider.key == first.key and not is_finished(wider, tmp_path / "t")
    monkeypatch.setattr(Trainer, "train", lambda *a, **k: pytest.fail("a finished run was trained again"))
    # as on another machine, where only the committed small files are: policy.pt, no checkpoints
    shutil.rmtree(tmp_path / "t" / "run" / "checkpoints")
    result = execute_trial(wider, tmp_path / "t")
    assert [r["eval_uavs"] for r in result["rows"]] == [4, 6, 12]
    assert is_finished(wider, tmp_path / "t") and is_finished(first, tmp_path / "t")
    # a trial that has neither (finished before runs wrote policy.pt) says what to do
    (tmp_path / "t" / "run" / "policy.pt").unlink()
    with pytest.raises(ValueError, match=r"holds no trained policy.*cannot be evaluated at 30 UAVs; delete .*t to train it again"):
        execute_trial(smoke_spec(uavs=(4,), large=(30,)), tmp_path / "t")


def test_local_backend_writes_the_result_files_and_skips_finished_trials(tmp_path):
    plan = make_plan("scalability", "smoke", methods=("sac", "ddpg"), uavs=(4,), seeds=(0, 1))
    summary = run_experiment(plan, tmp_path, backend="local", echo=lambda *_: None)
    assert summary["ran"] == 4 and not summary["errors"] and not summary["results"]["missing"]
    rows = read(tmp_path / "scalability.csv")
    assert list(rows[0]) == list(ROW_FIELDS) and len(rows) == 4
    assert {(r["method"], r["seed"]) for r in rows} == {("sac", "0"), ("sac", "1"), ("ddpg", "0"), ("ddpg", "1")}
    md = (tmp_path / "scalability.md").read_text()
    assert "| sac | 4 | 4 | 2 |" in md and "95% bootstrap interval over seeds" in md
    cfe = md.split("| sac | 4 | 4 | 2 | ")[1].split(" |")[0]  # the long table's CFE cell
    assert "CFE against N:" in md and f"| sac | {cfe} |" in md  # the same cell in the method x N table
    again = run_experiment(plan, tmp_path, backend="local", echo=lambda *_: None)
    assert again["ran"] == 0 and again["skipped"] == 4
    assert read(tmp_path / "scalability.csv") == rows
    record = json.loads((tmp_path / "scalability.json").read_text())
    assert [r["ran"] for r in record["runs"]] == [4, 0]


def test_a_grid_run_in_pieces_keeps_the_tables_of_the_whole_grid(tmp_path, capsys, monkeypatch):
    from ehcama.experiments import runner

    common = ["experiment", "scalability", "--preset", "smoke", "--uavs", "4", "--backend", "local", "--out", str(tmp_path)]
    seen = []  # what the tables held when each trial started: they follow the grid as it runs
    real = runner.execute_trial

    def note_tables(spec, trial_dir, threads=0):
        path = tmp_path / "scalability.csv"
        seen.append((spec.method, spec.seed, sorted((r["method"], r["seed"]) for r in read(path)) if path.is_file() else None))
        return real(spec, trial_dir, threads=threads)

    monkeypatch.setattr(runner, "execute_trial", note_tables)
    assert main([*common, "--methods", "sac", "--seeds", "0,1"]) == 0
    assert seen == [("sac", 0, None), ("sac", 1, [("sac", "0")])]
    capsys.readouterr()
    assert main([*common, "--methods", "ddpg", "--seeds", "0"]) == 0  # another piece: the tables keep the first
    out = capsys.readouterr().out
    assert "1 trials, 0 already finished, 1 to run" in out and "2 more trials, 0 of them not finished" in out
    assert sorted((r["method"], r["seed"]) for r in read(tmp_path / "scalability.csv")) == [("ddpg", "0"), ("sac", "0"), ("sac", "1")]
    assert seen[-1][2] == [("sac", "0"), ("sac", "1")]
    md = (tmp_path / "scalability.md").read_text()
    assert "| sac | 4 | 4 | 2 |" in md and "| ddpg | 4 | 4 | 1 |" in md
    record = json.loads((tmp_path / "scalability.json").read_text())
    assert record["plan"]["methods"] == ["sac", "ddpg"] and record["plan"]["seeds"] == [0, 1] and len(record["plan"]["trials"]) == 3
    assert [r["ran"] for r in record["runs"]] == [2, 1]  # every run of the grid, not only the last
    # --no-train of a piece rewrites the whole grid's tables too (ddpg's seed 1 was never asked for: not in them)
    assert main([*common, "--methods", "ddpg", "--seeds", "1", "--no-train"]) == 2
    assert "--no-train: none of the 1 trials" in capsys.readouterr().err
    assert main([*common, "--methods", "sac", "--seeds", "0", "--no-train"]) == 0
    out = capsys.readouterr().out
    assert "2 more trials, 0 of them not finished" in out and "the results of the 1 finished trials of 1; 0 not finished" in out
    assert len(read(tmp_path / "scalability.csv")) == 3
    record = json.loads((tmp_path / "scalability.json").read_text())
    assert [r.get("no_train", False) for r in record["runs"]] == [False, False, True]
    # another configuration into the same directory is refused: it would replace the grid's record and tables
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    assert main([*common, "--methods", "sac", "--seeds", "0", "--set", "lr=0.002"]) == 2
    err = capsys.readouterr().err
    assert "records a scalability of another configuration (preset 'smoke', --set {}" in err and "nothing was changed" in err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before
    assert len(list((tmp_path / "trials").iterdir())) == 3


def test_a_piece_reports_its_own_trials_whatever_the_record_asks_of_them(tmp_path, capsys):
    common = ["experiment", "transfer", "--preset", "smoke", "--methods", "ehcama", "--seeds", "0", "--uavs", "4",
              "--backend", "local", "--out", str(tmp_path)]  # fmt: skip
    assert main([*common, "--large", "12"]) == 0
    assert main([*common, "--large", "12,16", "--no-train"]) == 0  # the record now asks the N = 4 trial for N = 16
    assert "1 not finished" in capsys.readouterr().out
    assert main([*common, "--large", "12", "--no-train"]) == 0  # this piece asks only what the trial has
    out = capsys.readouterr().out
    assert "the results of the 1 finished trials of 1; 0 not finished" in out
    record = json.loads((tmp_path / "transfer.json").read_text())
    assert record["plan"]["large"] == [12, 16] and record["runs"][0]["started"] and not record["runs"][0].get("unfinished")
    # each piece names the driver's machine (trials elsewhere on a cluster name theirs in their run directory)
    assert {run["machine"]["cpu_capability"] for run in record["runs"]} == {torch.backends.cpu.get_cpu_capability()}


def test_merged_plans_are_the_union_of_the_pieces_under_the_budget():
    from ehcama.experiments.plan import merge_plans

    piece = make_plan("scalability", "converged", methods=("hama", "dhcama"), uavs=(50,), seeds=(0, 1, 2))
    grid = make_plan("scalability", "converged", seeds=(0, 1, 2, 3, 4))
    merged = merge_plans(piece.to_dict(), grid)
    assert merged is not None and [t.key for t in merged.trials] == [t.key for t in grid.trials]  # a piece of it: the grid
    both = merge_plans(piece.to_dict(), make_plan("scalability", "converged", methods=("sac",), uavs=(20,), seeds=(0,)))
    assert both is not None and both.methods == ("hama", "dhcama", "sac") and both.uavs == (50, 20)
    # the trials of both pieces, not the grid over their union (SAC at N = 50, HAMA at N = 20: neither asked for them)
    assert [(t.method, t.uavs, t.seed) for t in both.trials] == [
        ("hama", 50, 0), ("hama", 50, 1), ("hama", 50, 2), ("dhcama", 50, 0), ("dhcama", 50, 1), ("dhcama", 50, 2), ("sac", 20, 0)]
    assert [t.key for t in both.trials[:6]] == [t.key for t in piece.trials]
    ablation = make_plan("ablation", "converged", methods=("variant-b",), seeds=(4,))
    full = merge_plans(ablation.to_dict(), make_plan("ablation", "converged"))
    assert full is not None and len(full.trials) == 4 * 5
    other = make_plan("scalability", "converged", methods=("sac",), uavs=(20,), seeds=(0,), overrides={"lr": 3e-4})
    assert merge_plans(piece.to_dict(), other) is None  # other overrides: not pieces of one grid
    assert merge_plans(piece.to_dict(), make_plan("scalability", "quick", methods=("sac",), uavs=(20,), seeds=(0,))) is None
    assert merge_plans({"plan": "not one"}, grid) is None
    # quick transfer trains its reference runs at the other N with the first seed given: pieces by seed still merge
    one, zero = (make_plan("transfer", "quick", methods=("ehcama",), seeds=(s,)) for s in (1, 0))
    both = merge_plans(one.to_dict(), zero)
    assert both is not None and {t.key for t in both.trials} == {t.key for t in one.trials} | {t.key for t in zero.trials}
    assert len(both.trials) == 2 * (1 + 4) and both.seeds == (1, 0)


def test_result_files_hold_the_few_seed_statistics_of_every_episode(tmp_path):
    from scipy import stats

    plan = make_plan("scalability", "smoke", methods=("ehcama", "sac"), uavs=(4,), seeds=(0, 1))
    run_experiment(plan, tmp_path, backend="local", echo=lambda *_: None)
    md = (tmp_path / "scalability.md").read_text()
    assert "Few-seed statistics over training runs (rliable" in md
    per_episode = [json.loads(p.read_text())["per_episode"]["cfe"] for p in sorted(tmp_path.glob("trials/sac-*/evals/n4.json"))]
    assert len(per_episode) == 2 and len(per_episode[0]) == plan.trials[0].eval_episodes[0]
    few, noise = md.split("Few-seed statistics over training runs")[1].split("evaluation noise only")
    sac = next(line for line in few.splitlines() if line.startswith("| sac | 4 | 4 | 2 |"))
    cells = [c.strip() for c in sac.strip("|").split("|")]
    runs = [np.mean(v) for v in per_episode]  # a run's score: its mean over its episodes
    assert float(cells[5].split(" ")[0]) == pytest.approx(stats.trim_mean(runs, 0.25), abs=5e-4)  # IQM over runs
    assert 0.0 <= float(cells[7].split(" ")[0]) <= 1.0 and cells[7].endswith("paired")  # same seeds, same episodes
    ehcama = next(line for line in few.splitlines() if line.startswith("| ehcama | 4 | 4 | 2 |"))
    assert ehcama.rstrip().endswith("|  |  |")  # no probability of EHCAMA against itself
    sac_noise = next(line for line in noise.splitlines() if line.startswith(f"| sac | 4 | 4 | 2 x {len(per_episode[0])} |"))
    assert float(sac_noise.split("|")[5].split()[0]) == pytest.approx(np.mean(runs), abs=5e-4)
    marl = json.loads((tmp_path / "marl_eval.json").read_text())
    assert marl["ehcama"]["recon_n4"]["sac"]["seed_0"]["absolute_metrics"]["cfe"] in per_episode
    # the reference policies on the trials' own episodes, beside the methods and against EHCAMA
    from ehcama.envs.policies import make_policy
    from ehcama.evaluation import run_episodes
    from ehcama.train import EVAL_SEED_OFFSET

    spec = plan.trials[1]
    direct = run_episodes(make_policy("heuristic", seed=spec.seed), spec.train_config().env, spec.eval_episodes[0],
                          seed=spec.seed + EVAL_SEED_OFFSET)  # fmt: skip
    kept = json.loads(next(tmp_path.glob(f"references/heuristic-n4-s{spec.seed}-e*.json")).read_text())
    assert kept["per_episode"]["cfe"] == pytest.approx(direct["cfe"].tolist())
    heuristic = next(line for line in few.splitlines() if line.startswith("| heuristic (reference) | 4 | 4 | 2 |"))
    assert 0.0 <= float(heuristic.strip("|").split("|")[7].split()[0]) <= 1.0  # P(EHCAMA > heuristic)
    assert "| random (reference) | 4 | 4 | 2 |" in md
    assert "reference" not in (tmp_path / "scalability.csv").read_text()  # the CSV holds trained methods only


def test_a_cell_over_one_seed_says_it_has_no_interval():
    """A bootstrap over one seed has no spread: the tables say so rather than print [x, x]."""
    from ehcama.evaluation import METRICS
    from ehcama.experiments.results import (
        TABLE_METRICS,
        markdown,
        per_episode_values,
        rliable_tables,
    )

    plan = make_plan("scalability", "smoke", methods=("ehcama", "sac"), uavs=(4, 6), seeds=(0, 1))
    rng = np.random.default_rng(0)

    def row(method, n, seed):
        per_episode = {m: rng.uniform(size=8).tolist() for m in METRICS}
        return {"method": method, "trained_uavs": n, "eval_uavs": n, "seed": seed,
                **{m: float(np.mean(v)) for m, v in per_episode.items()}, "per_episode": per_episode}  # fmt: skip

    # N = 4: two seeds of each method; N = 6: one seed of EHCAMA, two of SAC
    rows = [row(m, 4, s) for m in ("ehcama", "sac") for s in (0, 1)] + [row("ehcama", 6, 0)] + [row("sac", 6, s) for s in (0, 1)]
    md = markdown(plan, rows, [])
    one = next(line for line in md.splitlines() if line.startswith("| ehcama | 6 | 6 | 1 |"))
    assert one.count("(1 seed: no interval)") == len(TABLE_METRICS) and "[" not in one  # every metric cell
    assert next(line for line in md.splitlines() if line.startswith("| ehcama | 4 | 4 | 2 |")).count("[") == len(TABLE_METRICS)
    by_n = md.split("CFE against N:")[1]
    ehcama = next(line for line in by_n.splitlines() if line.startswith("| ehcama |"))
    assert ehcama.count("[") == 1 and ehcama.endswith("(1 seed: no interval) |")
    stats = rliable_tables(plan, per_episode_values(rows))
    cells = {tuple(c.strip() for c in line.strip("|").split("|")[:4]): [c.strip() for c in line.strip("|").split("|")]
             for line in stats.split("evaluation noise only")[0].splitlines() if line.startswith("| ")}  # fmt: skip
    sac6, ehcama6 = cells[("sac", "6", "6", "2")], cells[("ehcama", "6", "6", "1")]
    assert "[" in sac6[5] and sac6[7].endswith("(1 run: no interval)")  # IQM over 2 runs; P against EHCAMA's 1 run
    assert ehcama6[5].endswith("(1 run: no interval)")
    assert "[" in cells[("sac", "4", "4", "2")][7] and cells[("sac", "4", "4", "2")][7].endswith("paired")  # same seeds
    noise = stats.split("evaluation noise only")[1]
    assert "| ehcama | 6 | 6 | 1 x 8 | " in noise and "[" in noise.split("| ehcama | 6 | 6 | 1 x 8 | ")[1].split("\n")[0]


def test_transfer_puts_the_reference_policies_beside_the_transferred_policy_at_every_n(tmp_path):
    from ehcama.envs.policies import make_policy
    from ehcama.evaluation import run_episodes
    from ehcama.train import EVAL_SEED_OFFSET

    plan = make_plan("transfer", "smoke", methods=("ehcama",), uavs=(4,), large=(6,), seeds=(0,))
    run_experiment(plan, tmp_path, backend="local", echo=lambda *_: None)
    md = (tmp_path / "transfer.md").read_text()
    # at the trained N as before, and at N = 6 with the transferred policy's trained N and episodes
    for policy in ("random", "heuristic"):
        assert f"| {policy} (reference) | 4 | 4 | 1 |" in md and f"| {policy} (reference) | 4 | 6 | 1 |" in md
    few = md.split("Few-seed statistics over training runs")[1].split("evaluation noise only")[0]
    heuristic = next(line for line in few.splitlines() if line.startswith("| heuristic (reference) | 4 | 6 | 1 |"))
    assert 0.0 <= float(heuristic.strip("|").split("|")[7].split()[0]) <= 1.0  # P(EHCAMA from 4 > heuristic) at 6
    transferred = md.split("CFE of the policies trained at N = 4, evaluated at N")[1].split("CFE of the policies trained and")[0]
    assert "| heuristic (reference) |" in transferred
    spec = plan.trials[0]
    scenario = spec.train_config().env
    direct = run_episodes(make_policy("heuristic", seed=0), type(scenario).from_dict({**scenario.to_dict(), "num_uavs": 6}),
                          2, seed=EVAL_SEED_OFFSET)  # fmt: skip
    kept = json.loads(next(tmp_path.glob("references/heuristic-n6-s0-e2-*.json")).read_text())
    assert kept["per_episode"]["cfe"] == pytest.approx(direct["cfe"].tolist())
    assert "reference" not in (tmp_path / "transfer.csv").read_text()
    refs = read(tmp_path / "transfer_references.csv")  # what the figure draws them from
    assert {(r["method"], r["trained_uavs"], r["eval_uavs"]) for r in refs} == {
        (f"{p} (reference)", "4", n) for p in ("random", "heuristic") for n in ("4", "6")}
    row = next(r for r in refs if r["method"] == "heuristic (reference)" and r["eval_uavs"] == "6")
    assert float(row["cfe"]) == pytest.approx(float(np.mean(direct["cfe"])))


def test_trained_only_evaluates_the_trained_trials_at_new_n_and_trains_nothing(tmp_path, capsys):
    common = ["--preset", "smoke", "--out", str(tmp_path), "--seeds", "0", "--methods", "ehcama", "--backend", "local"]
    assert main(["experiment", "scalability", "--uavs", "4", *common]) == 0
    capsys.readouterr()
    transfer = ["experiment", "transfer", "--uavs", "4,6", "--large", "12", *common]
    assert main([*transfer, "--trained-only"]) == 0
    out = capsys.readouterr().out
    assert "2 trials, 0 already finished, 1 to run, 1 not trained yet and 0 finished without a policy to evaluate" in out
    assert "--trained-only: left as they are: 1 not trained yet" in out
    rows = read(tmp_path / "transfer.csv")
    assert {(r["trained_uavs"], r["eval_uavs"]) for r in rows} == {("4", "4"), ("4", "6"), ("4", "12")}
    assert len(list(tmp_path.glob("trials/*"))) == 1  # N = 6 never started
    record = json.loads((tmp_path / "transfer.json").read_text())
    assert record["runs"][-1]["ran"] == 1 and record["runs"][-1]["untrained_left"] == 1
    assert main([*transfer, "--trained-only", "--no-train"]) == 2
    assert "give one of them" in capsys.readouterr().err
    # a trial that finished without its policy (checkpoints gone) is named and left, not retried
    trial = next(tmp_path.glob("trials/*"))
    (trial / "run" / "policy.pt").unlink()
    shutil.rmtree(trial / "run" / "checkpoints")
    assert main([*transfer, "--trained-only", "--large", "20"]) == 0
    out = capsys.readouterr().out
    assert "0 to run, 1 not trained yet and 1 finished without a policy to evaluate" in out
    assert f"{trial.name}: finished, but its policy.pt is gone" in out
    assert main(["experiment", "transfer", *common[:2], "--out", str(tmp_path / "typo"), *common[4:], "--trained-only"]) == 2
    assert "--trained-only works on the trials in --out" in capsys.readouterr().err and not (tmp_path / "typo").exists()


# ---------------------------------------------------------------- the real Ray path, the CLI and the figures
@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray cluster at a time: see tests/test_faults.py
# 100-300 s on 2 cores; a shared host under heavy load once took over the suite's 900 s, so this
# test alone gets 1,800 s before it counts as hung
@pytest.mark.timeout(1800)
def test_smoke_experiments_through_ray_share_runs_and_redraw_from_files(tmp_path, capsys, monkeypatch):
    pytest.importorskip("ray")
    import ehcama.experiments as experiments

    out = tmp_path / "exp"
    common = ["--preset", "smoke", "--out", str(out), "--seeds", "0"]
    real, writes = experiments.write_results, []
    monkeypatch.setattr(experiments, "write_results", lambda plan, where: writes.append(plan.experiment) or real(plan, where))
    assert main(["experiment", "scalability", "--methods", "ehcama,maddpg", "--uavs", "4,6", *common]) == 0
    assert "4 to run" in capsys.readouterr().out
    assert writes == ["scalability"] * 5  # after each of the 4 trials, as Tune reports it, and at the end
    assert main(["experiment", "transfer", "--methods", "ehcama", "--uavs", "4,6", "--large", "12", *common]) == 0
    assert "2 trials, 1 already finished, 1 to run" in capsys.readouterr().out  # N = 6 reused; N = 4 gains evaluations
    rows = read(out / "transfer.csv")
    assert {(r["trained_uavs"], r["eval_uavs"]) for r in rows} == {("4", "4"), ("4", "6"), ("4", "12"), ("6", "6")}
    assert main(["experiment", "ablation", "--methods", "ehcama,variant-b", "--transfer-from", "4", "--preset", "smoke",
                 "--out", str(out), "--seeds", "0,1"]) == 0  # fmt: skip
    assert "4 trials, 1 already finished, 3 to run" in capsys.readouterr().out
    curves = read(out / "ablation_curves.csv")
    assert {r["method"] for r in curves} == {"ehcama", "variant-b"} and len({r["episode"] for r in curves}) >= 2
    # the directory's one marl-eval file holds the evaluations of all three experiments
    marl = json.loads((out / "marl_eval.json").read_text())["ehcama"]
    assert set(marl["recon_n4"]) == {"ehcama", "maddpg", "variant-b"} and set(marl["recon_n4"]["ehcama"]) == {"seed_0", "seed_1"}
    assert set(marl["recon_n6"]) == {"ehcama", "maddpg", "ehcama-from-n4"} and set(marl["recon_n12"]) == {"ehcama-from-n4"}
    assert main(["experiment", "scalability", "--methods", "ehcama,maddpg", "--uavs", "4,6", *common]) == 0
    assert "4 trials, 4 already finished, 0 to run" in capsys.readouterr().out
    # The figures come from the result files alone.
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("scalability.csv", "transfer.csv", "ablation_curves.csv"):
        shutil.copy(out / name, copy / name)
    assert main(["plot", str(copy)]) == 0
    assert sorted(p.name for p in copy.glob("*.png")) == ["ablation.png", "scalability.png", "scalability_cost.png", "transfer.png"]
    # A request no node can hold is refused instead of waiting forever.
    assert main(["experiment", "scalability", *common, "--gpus-per-trial", "1", "--out", str(tmp_path / "gpu")]) == 2
    assert "--gpus-per-trial 1 is more than this machine has" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["experiment", "speed"], "experiment must be one of scalability, transfer, ablation"),
        (["experiment", "scalability", "--uavs", "10,x"], "--uavs must be a comma-separated list of integers"),
        (["experiment", "transfer", "--methods", "maddpg"], "maddpg has one network per UAV"),
        (["experiment", "scalability", "--backend", "slurm"], "backend must be 'ray' or 'local'"),
        (["experiment", "scalability", "--cpus-per-trial", "0"], "cpus-per-trial must be a finite number > 0"),
        (["experiment", "scalability", "--set", "episodes=0"], "TrainConfig.episodes must be an integer >= 1"),
        (["plot", "no/such/dir"], "is not a directory"),
        (["experiment", "scalability", "--set", "seed=3"], "--set seed: the grid sets these itself"),
        (["experiment", "scalability", "--large", "100"], "--large applies to transfer only"),
        (["experiment", "ablation", "--uavs", "10"], "ablation runs at one team size"),
        (["experiment", "scalability", "--cpus-per-trial", "inf"], "cpus-per-trial must be a finite number > 0"),
        (["experiment", "scalability", "--backend", "local", "--address", "x:1"], "--backend local runs in this process"),
        (["experiment", "scalability", "--preset", "smoke", "--set", "batch_size=100000"], "TrainConfig.batch_size (100000) is larger than the replay"),
        (["experiment", "ablation", "--preset", "smoke", "--set", "rollout_length=1000"], "TrainConfig.rollout_length (1000) is longer than the run"),
    ],
)
def test_bad_experiment_input_is_one_line(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("ehcama: error: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "results").exists()  # nothing written for a rejected command


def test_plot_of_a_directory_without_results_says_so(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    assert "holds no experiment results" in capsys.readouterr().err


def test_a_result_from_elsewhere_is_merged_not_swapped(tmp_path):
    row = {"method": "ehcama", "trained_uavs": 4, "seed": 0, "eval_episodes": 4, "coverage": 0.5, "fairness": 0.5,
           "energy": 0.5, "return": 1.0, "train_episodes": 16, "train_wall_s": 1.0, "eval_wall_s": 0.1}  # fmt: skip
    store_result(tmp_path, {"key": "k", "rows": [{**row, "eval_uavs": n, "cfe": 0.1} for n in (4, 6, 12)], "curve": []})
    store_result(tmp_path, {"key": "k", "rows": [{**row, "eval_uavs": n, "cfe": 0.2} for n in (4, 24)], "curve": []})
    rows = read_result(tmp_path)["rows"]
    assert [(r["eval_uavs"], r["cfe"]) for r in rows] == [(4, 0.2), (6, 0.1), (12, 0.1), (24, 0.2)]


def test_a_failed_trial_is_reported_and_the_others_land(tmp_path, capsys, monkeypatch):
    from ehcama.experiments import runner

    real = runner.execute_trial

    def fail_for_ddpg(spec, trial_dir, threads=0):
        if spec.method == "ddpg":
            raise RuntimeError("out of memory\nat the end")
        return real(spec, trial_dir, threads=threads)

    monkeypatch.setattr(runner, "execute_trial", fail_for_ddpg)
    args = ["experiment", "scalability", "--preset", "smoke", "--methods", "sac,ddpg", "--uavs", "4", "--seeds", "0",
            "--backend", "local", "--out", str(tmp_path)]  # fmt: skip
    assert main(args) == 2
    out, err = capsys.readouterr()
    assert "ehcama: trial failed: ddpg-n4-s0-" in err and "RuntimeError: at the end" in err
    assert "1 of 2 trials are incomplete (1 failed this time); run the same command again" in err
    assert [r["method"] for r in read(tmp_path / "scalability.csv")] == ["sac"]
    # --no-train writes the tables of the finished trials and trains nothing
    monkeypatch.setattr(runner, "execute_trial", lambda *a, **k: pytest.fail("--no-train trained a trial"))
    (tmp_path / "scalability.md").unlink()
    (sac_policy := next((tmp_path / "trials").glob("sac-*")) / "run" / "policy.pt").unlink()  # as a trial that predates it
    assert main([*args, "--no-train"]) == 0
    out, err = capsys.readouterr()
    assert "--no-train: the results of the 1 finished trials of 2; 1 not finished, not trained" in out and not err
    assert "| sac | 4 | 4 | 1 |" in (tmp_path / "scalability.md").read_text()
    assert sac_policy.is_file()  # the driver wrote it from the trial's final checkpoint
    assert main([*args, "--no-train", "--cpus-per-trial", "0"]) == 2  # options are still checked
    assert "cpus-per-trial must be a finite number > 0, got 0" in capsys.readouterr().err
    assert main(["experiment", "scalability", "--preset", "smoke", "--methods", "ddpg", "--uavs", "4", "--seeds", "0",
                 "--no-train", "--out", str(tmp_path)]) == 2  # fmt: skip
    assert "--no-train: none of the 1 trials of this scalability has a result in" in capsys.readouterr().err
    assert main(["experiment", "scalability", "--no-train", "--out", str(tmp_path / "none")]) == 2
    assert "holds none" in capsys.readouterr().err and not (tmp_path / "none").exists()
    monkeypatch.setattr(runner, "execute_trial", real)
    assert main(args) == 0  # the retry runs only the failed trial
    assert "2 trials, 1 already finished, 1 to run" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("env", "job", "expected"),
    [({"THP_MEM_ALLOC_ENABLE": "1", "EHCAMA_THP_DEFAULT": "1"}, None, None),  # ehcama's default: each trial sets it
     ({"THP_MEM_ALLOC_ENABLE": "0"}, None, {"env_vars": {"THP_MEM_ALLOC_ENABLE": "0"}}),  # the user's choice travels
     ({"THP_MEM_ALLOC_ENABLE": "0"}, {"runtime_env": {"env_vars": {"THP_MEM_ALLOC_ENABLE": "0"}}}, None),  # the job has it
     ({}, None, None)],
)  # fmt: skip
def test_ray_gets_the_users_huge_page_choice_and_nothing_it_would_refuse(monkeypatch, env, job, expected):
    """``ray.init``'s runtime_env carries THP_MEM_ALLOC_ENABLE only when the user chose it and the
    job's own runtime_env (``ray job submit --runtime-env-json``) does not set it already: Ray
    refuses to merge one key twice, and a cluster node's own value must not be overridden by
    ehcama's default."""
    import ehcama
    from ehcama.experiments import runner

    for key in ("THP_MEM_ALLOC_ENABLE", "EHCAMA_THP_DEFAULT", "RAY_JOB_CONFIG_JSON_ENV_VAR"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    if job is not None:
        monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", json.dumps(job))
    monkeypatch.setattr(ehcama, "huge_pages_by_default", env.get("EHCAMA_THP_DEFAULT") == "1")
    calls = []

    class FakeRay:
        def is_initialized(self) -> bool:
            return False

        def init(self, **kwargs) -> None:
            calls.append(kwargs)

    for address in (None, "ray://head:10001"):
        runner._connect(FakeRay(), address, 0)
    assert [call["runtime_env"] for call in calls] == [expected, expected]
    assert "address" not in calls[0] and calls[1]["address"] == "ray://head:10001"
