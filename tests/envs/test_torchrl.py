"""The TorchRL wrapper: specs, step-by-step agreement with the raw env across resets, partial
resets, and evaluation through it giving the numbers of ``ehcama evaluate``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from ehcama.envs import ReconConfig, ReconEnv  # noqa: E402
from ehcama.envs.torchrl import EPISODE_METRICS, ReconTorchRLEnv  # noqa: E402
from ehcama.evaluation import run_episodes  # noqa: E402


@pytest.mark.parametrize("num_uavs", [1, 20, 100])
def test_check_env_specs(num_uavs: int) -> None:
    env = ReconTorchRLEnv(ReconConfig(num_uavs=num_uavs, horizon=4), num_envs=2, seed=0, graph_obs=num_uavs == 20)
    check_env_specs(env, seed=0)
    assert env.full_action_spec["agents", "action"].shape == (2, num_uavs, 2)
    assert env.full_observation_spec["agents", "observation"].shape == (2, num_uavs, env.config.flat_dim)


def test_every_step_equals_the_raw_env_across_resets() -> None:
    cfg = ReconConfig(num_uavs=4, num_pois=15, horizon=5)
    wrapped = ReconTorchRLEnv(cfg, num_envs=3, seed=7, graph_obs=True)
    raw = ReconEnv(cfg, num_envs=3, seed=7, obs_mode="both")
    obs = raw.reset()
    td = wrapped.reset()
    gen = torch.Generator().manual_seed(0)
    resets = 0
    for _ in range(3 * cfg.horizon + 2):
        torch.testing.assert_close(td["agents", "observation"], obs.flat, rtol=0, atol=0)
        assert torch.equal(td["agents", "obs_uav"], obs.obs_uav) and torch.equal(td["poi"], obs.poi)
        assert torch.equal(td["episode", "index"].squeeze(-1), raw.episode_index)
        action = torch.rand(3, 4, 2, generator=gen) * 2 - 1
        td["agents", "action"] = action
        out, td = wrapped.step_and_maybe_reset(td)
        obs, reward, done, info = raw.step(action)
        nxt = out["next"]
        assert torch.equal(nxt["agents", "reward"].squeeze(-1), reward)
        assert torch.equal(nxt["done"].squeeze(-1), done) and torch.equal(nxt["truncated"].squeeze(-1), done)
        assert not nxt["terminated"].any()
        last = info.get("final_obs", obs)  # the real last observation
        assert torch.equal(nxt["agents", "observation"], last.flat) and torch.equal(nxt["agents", "state"], last.uav)
        if bool(done.any()):
            resets += 1
            for m in EPISODE_METRICS:
                assert torch.equal(nxt["episode", m].squeeze(-1), info["episode"][m])
    assert resets == 3


def test_partial_reset_restarts_only_the_masked_envs() -> None:
    cfg = ReconConfig(num_uavs=3, num_pois=10, horizon=6)
    env = ReconTorchRLEnv(cfg, num_envs=3, seed=1)
    td = env.reset()
    td["agents", "action"] = torch.ones(3, 3, 2)
    td = env.step(td)
    before = env.env.uav_pos.clone()
    reset = env.reset(td.empty().set("_reset", torch.tensor([[False], [True], [False]])))
    assert env.env.t.tolist() == [1, 0, 1] and env.env.episode_index.tolist() == [0, 3, 2]
    assert torch.equal(env.env.uav_pos[0], before[0]) and not torch.equal(env.env.uav_pos[1], before[1])
    assert torch.equal(reset["agents", "observation"][1], env.env.observation.flat[1])


class _ElementwisePolicy:
    """A fixed controller on the flat vector with element-wise arithmetic only (no matmul), so its
    actions are exactly the same whatever the batch it runs in."""

    obs_mode = "flat"

    @staticmethod
    def action(flat: torch.Tensor) -> torch.Tensor:
        return torch.tanh(3.0 * flat[..., 14:16] + flat[..., 2:4] - 0.5 * (flat[..., 0:2] - 0.5))

    def reset(self, env: ReconEnv) -> None:
        return None

    def act(self, obs, env: ReconEnv) -> torch.Tensor:
        return self.action(obs.flat)


def test_evaluation_through_the_wrapper_equals_ehcama_evaluate() -> None:
    cfg = ReconConfig(num_uavs=5, num_pois=20, horizon=10)
    episodes, seed = 6, 99
    ours = run_episodes(_ElementwisePolicy(), cfg, episodes, seed=seed, num_envs=4)  # two rounds
    env = ReconTorchRLEnv(cfg, num_envs=episodes, seed=seed)

    def policy(td):
        td["agents", "action"] = _ElementwisePolicy.action(td["agents", "observation"])
        return td

    rollout = env.rollout(cfg.horizon, policy=policy, break_when_any_done=False)
    final = rollout[:, -1]["next"]
    assert final["done"].all() and final["episode", "index"].squeeze(-1).tolist() == list(range(episodes))
    for m in EPISODE_METRICS:
        np.testing.assert_array_equal(final["episode", m].squeeze(-1).numpy(), ours[m])


def test_ehcama_evaluate_and_the_wrapper_on_the_same_seed_give_the_same_numbers(capsys) -> None:
    import json

    from ehcama.cli import app
    from ehcama.envs.policies import HeuristicPolicy

    with pytest.raises(SystemExit) as stop:
        app.main(["evaluate", "--policy", "heuristic", "--uavs", "5", "--episodes", "6", "--seed", "99", "--json"])
    assert stop.value.code == 0
    cli = json.loads(capsys.readouterr().out)
    env = ReconTorchRLEnv(ReconConfig(num_uavs=5), num_envs=6, seed=99)
    heuristic = HeuristicPolicy()

    def policy(td):  # the reference policy reads the inner env's state, as it does under `evaluate`
        td["agents", "action"] = heuristic.act(env.env.observation, env.env)
        return td

    final = env.rollout(env.config.horizon, policy=policy, break_when_any_done=False)[:, -1]["next"]
    for m in EPISODE_METRICS:
        assert float(final["episode", m].double().mean()) == pytest.approx(cli[m], rel=1e-6)


def test_a_reset_restarts_an_auto_started_episode_once_it_was_stepped() -> None:
    from torchrl.envs.utils import step_mdp

    env = ReconTorchRLEnv(ReconConfig(num_uavs=2, num_pois=5, horizon=2), num_envs=2, seed=0)
    td = env.reset()
    for _ in range(3):  # episodes 0 and 1 end at step 2; the inner env starts 2 and 3; step 3 plays them
        td["agents", "action"] = torch.zeros(2, 2, 2)
        td = step_mdp(env.step(td))
    assert env.env.episode_index.tolist() == [2, 3] and env.env.t.tolist() == [1, 1]
    env.reset()
    assert env.env.episode_index.tolist() == [4, 5] and env.env.t.tolist() == [0, 0]
