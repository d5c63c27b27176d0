"""The BenchMARL task and the peer methods (benchmarl-mappo, -ippo, -masac) in the experiment grid:
smoke runs, the result files, ``ehcama evaluate`` on a peer trial, and a learning check."""

from __future__ import annotations

import json
from dataclasses import asdict, fields

import numpy as np
import pytest
import torch

pytest.importorskip("benchmarl")

from ehcama.cli import app  # noqa: E402
from ehcama.envs import ReconConfig  # noqa: E402
from ehcama.envs.benchmarl import ReconTask, TaskConfig  # noqa: E402
from ehcama.envs.policies import make_policy  # noqa: E402
from ehcama.evaluation import run_episodes  # noqa: E402
from ehcama.experiments import make_plan, run_experiment  # noqa: E402
from ehcama.experiments.peers import (  # noqa: E402
    PEERS,
    PeerController,
    env_steps,
    load_peer_controller,
    train_peer,
)
from ehcama.experiments.plan import train_config  # noqa: E402
from ehcama.train import EVAL_SEED_OFFSET  # noqa: E402


def test_task_config_mirrors_recon_config_and_builds_the_env() -> None:
    assert [f.name for f in fields(TaskConfig)] == [f.name for f in fields(ReconConfig)]
    assert TaskConfig().recon_config() == ReconConfig()
    task = ReconTask.RECON.get_task(config={"num_uavs": 3, "num_pois": 9, "horizon": 7})
    env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    assert env.batch_size == (2,) and task.max_steps(env) == 7 and task.group_map(env) == {"agents": ["uav_0", "uav_1", "uav_2"]}
    assert task.observation_spec(env)["agents", "observation"].shape == (3, ReconConfig().flat_dim)
    assert ReconTask.RECON.get_from_yaml().config == asdict(TaskConfig())
    with pytest.raises(ValueError, match="num_uavs must be an integer >= 1"):
        ReconTask.RECON.get_task(config={"num_uavs": 0}).get_env_fun(1, True, 0, "cpu")
    with pytest.raises(ValueError, match="continuous actions only"):
        task.get_env_fun(1, False, 0, "cpu")


@pytest.mark.parametrize("peer", sorted(PEERS))
def test_smoke_run_of_each_peer_trains_saves_and_evaluates(peer: str, tmp_path) -> None:
    cfg = train_config("smoke", "sac", 3, 0)
    config = {**cfg.to_dict(), "method": peer}
    run_dir = tmp_path / "run"
    result = train_peer(peer, config, run_dir)
    assert result["train_env_steps"] == env_steps(cfg) == 12 * 25 and result["train_episodes"] == 12
    record = json.loads((run_dir / "peer.json").read_text())
    assert (run_dir / "policy.pt").is_file() and record["peer"] == peer
    assert record["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()  # where it ran
    assert train_peer(peer, config, run_dir) == result  # a finished run is reused
    scenario, controller, name = load_peer_controller(run_dir)
    assert name == peer and scenario.env == cfg.env
    per_episode = run_episodes(controller, scenario.env, 3, seed=5)
    assert all(np.isfinite(v).all() and v.shape == (3,) for v in per_episode.values())


def test_experiment_writes_peer_rows_marl_eval_and_evaluate_reads_the_trial(tmp_path, capsys) -> None:
    plan = make_plan("scalability", "smoke", methods=("ehcama", "benchmarl-mappo"), uavs=(4,))
    summary = run_experiment(plan, tmp_path, backend="local", echo=lambda *_: None)
    assert not summary["errors"]
    lines = (tmp_path / "scalability.csv").read_text().splitlines()
    assert [line.split(",")[0] for line in lines[1:]] == ["ehcama", "benchmarl-mappo"]
    assert "| benchmarl-mappo (peer) |" in (tmp_path / "scalability.md").read_text()
    marl = json.loads((tmp_path / "marl_eval.json").read_text())
    seeds = marl["ehcama"]["recon_n4"]
    assert set(seeds) == {"ehcama", "benchmarl-mappo"}
    run = seeds["benchmarl-mappo"]["seed_0"]
    assert run["step_0"]["step_count"] == 12 * 25 and len(run["absolute_metrics"]["cfe"]) == 4
    # `ehcama evaluate` on the peer trial: the same episodes and numbers as the grid's evaluation
    peer_trial = next(p for p in (tmp_path / "trials").iterdir() if p.name.startswith("benchmarl-mappo"))
    row = dict(zip(lines[0].split(","), lines[2].split(","), strict=True))
    with pytest.raises(SystemExit) as stop:
        app.main(["evaluate", str(peer_trial), "--episodes", "4", "--seed", str(EVAL_SEED_OFFSET), "--json"], standalone_mode=True)
    assert stop.value.code == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for m in ("coverage", "cfe", "return"):
        assert out[m] == pytest.approx(float(row[m]), rel=1e-5)


def test_peers_are_refused_where_they_cannot_run() -> None:
    with pytest.raises(ValueError, match="accepted: .* and the peers benchmarl-mappo"):
        make_plan("scalability", "smoke", methods=("benchmarl-qmix",))
    with pytest.raises(ValueError, match="benchmarl-ippo: the peer methods run only at their trained team size"):
        make_plan("transfer", "smoke", methods=("benchmarl-ippo",))


@pytest.mark.slow
def test_benchmarl_mappo_through_the_task_beats_random_on_6_uavs(tmp_path) -> None:
    """The README's lines: BenchMARL's default MAPPO and MLPs on the task, one batch of 2,000
    frames (20 episodes), then the mean action on 32 evaluation episodes."""
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = config.on_policy_collected_frames_per_batch = 2_000
    config.loggers, config.create_json, config.evaluation, config.render = [], False, False, False
    config.save_folder = str(tmp_path)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        experiment = Experiment(task=ReconTask.RECON.get_task(config={"num_uavs": 6}), algorithm_config=MappoConfig.get_from_yaml(),
                                model_config=MlpConfig.get_from_yaml(), critic_model_config=MlpConfig.get_from_yaml(),
                                seed=0, config=config)  # fmt: skip
        experiment.run()
    finally:
        torch.set_num_threads(previous)
    scenario = ReconConfig(num_uavs=6)
    mappo = run_episodes(PeerController(experiment.policy, 6), scenario, 32, seed=EVAL_SEED_OFFSET)["return"].mean()
    random = run_episodes(make_policy("random", seed=0), scenario, 32, seed=EVAL_SEED_OFFSET)["return"].mean()
    assert mappo > random + 20, (mappo, random)
