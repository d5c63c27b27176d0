"""Rendering: frames show what the env holds, episodes record to the end, files are written
atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch import Tensor

from ehcama.envs import ReconConfig, ReconEnv, ReconObs
from ehcama.envs.render import (
    FrameState,
    record_episode,
    render_frame,
    render_state,
    save_gif,
    save_png,
    strip_height,
    to_pixel,
)

CONFIG = ReconConfig(num_uavs=3, num_pois=10, horizon=20)
SIZE = 120


class ZeroController:
    def reset(self, env: ReconEnv) -> None:
        self.calls = 0

    def act(self, obs: ReconObs, env: ReconEnv) -> Tensor:
        self.calls += 1
        return torch.zeros(env.num_envs, env.config.num_uavs, 2)


class SeededController:
    def __init__(self, seed: int) -> None:
        self.seed = seed

    def reset(self, env: ReconEnv) -> None:
        self.generator = torch.Generator().manual_seed(self.seed)

    def act(self, obs: ReconObs, env: ReconEnv) -> Tensor:
        return torch.rand(env.num_envs, env.config.num_uavs, 2, generator=self.generator) * 2 - 1


def test_frame_shape_and_not_blank() -> None:
    env = ReconEnv(CONFIG, seed=0)
    env.reset()
    frame = render_frame(env, size=SIZE)
    assert frame.dtype == np.uint8
    assert frame.shape == (SIZE + strip_height(SIZE), SIZE, 3)
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3


def test_uav_drawn_where_it_is() -> None:
    env = ReconEnv(CONFIG, seed=0)
    pois = torch.full((CONFIG.num_pois, 2), 190.0)  # all PoIs in a far corner
    here, there = torch.tensor([50.0, 60.0]), torch.tensor([150.0, 140.0])
    others = torch.tensor([[100.0, 180.0], [20.0, 180.0]])

    def frame_with(first: Tensor) -> np.ndarray:
        env.reset(state={"uav_pos": torch.cat([first[None], others]), "poi_pos": pois})
        return render_frame(env, size=SIZE)

    a, b = frame_with(here), frame_with(there)
    for pos in (here, there):
        x, y = np.round(to_pixel(pos, CONFIG.area, SIZE)).astype(int)
        assert not np.array_equal(a[y, x], b[y, x]), pos
    # the y axis points up: a UAV low in the area is drawn low in the picture
    assert to_pixel(torch.tensor([0.0, 0.0]), CONFIG.area, SIZE)[1] == SIZE - 1


def test_poi_shading_follows_cover_time() -> None:
    env = ReconEnv(CONFIG, seed=0)
    env.reset()
    state = FrameState.from_env(env)
    never = state.poi_pos[0]
    x, y = np.round(to_pixel(never, CONFIG.area, SIZE)).astype(int)
    grey = render_state(state, size=SIZE)[y, x].astype(int)
    state.cover_time[0] = 2.0
    light = render_state(state, size=SIZE)[y, x].astype(int)
    state.cover_time[0] = float(CONFIG.horizon)
    dark = render_state(state, size=SIZE)[y, x].astype(int)
    assert light[1] > light[0] and dark[1] > dark[0]  # green
    assert grey.sum() > light.sum() > dark.sum()


def test_record_episode_matches_env() -> None:
    frames, metrics = record_episode(ReconEnv(CONFIG), SeededController(4), seed=9, size=SIZE)
    assert len(frames) == CONFIG.horizon + 1
    assert all(f.shape == frames[0].shape and f.dtype == np.uint8 for f in frames)
    direct = ReconEnv(CONFIG, seed=9)
    controller = SeededController(4)
    obs = direct.reset()
    controller.reset(direct)
    for _ in range(CONFIG.horizon):
        obs, _, done, info = direct.step(controller.act(obs, direct))
    assert bool(done[0])
    assert metrics == {k: float(v[0]) for k, v in info["episode"].items()}


def test_final_state_is_the_finished_episode() -> None:
    """Hovering UAVs never move, so the last frame's state must hold the start positions, not
    those of the auto-reset episode; its running metrics are the episode's."""
    env = ReconEnv(CONFIG, seed=1)
    obs = env.reset()
    start = env.uav_pos[0].clone()
    state = FrameState.from_env(env)
    assert all(np.isnan(v) for v in state.metrics().values())
    for _ in range(CONFIG.horizon):
        previous = state
        obs, _, done, info = env.step(torch.zeros(1, CONFIG.num_uavs, 2))
        state = FrameState.after_final_step(previous, info) if done[0] else FrameState.from_env(env)
    assert state.t == CONFIG.horizon
    torch.testing.assert_close(state.uav_pos, start)
    assert not torch.allclose(env.uav_pos[0], start)
    episode = {k: float(v[0]) for k, v in info["episode"].items()}
    assert state.metrics() == {k: episode[k] for k in ("coverage", "fairness", "energy", "cfe")}
    with pytest.raises(ValueError, match="final_obs"):
        FrameState.after_final_step(state, {"cover": info["cover"]})


def test_save_gif_and_png(tmp_path: Path) -> None:
    controller = ZeroController()
    frames, _ = record_episode(ReconEnv(CONFIG), controller, seed=0, size=SIZE)
    assert controller.calls == CONFIG.horizon
    gif = save_gif(frames, tmp_path / "episode.gif", fps=5)
    with Image.open(gif) as image:
        assert image.n_frames == len(frames)
        assert image.size == (SIZE, frames[0].shape[0])
        assert image.info.get("loop") == 0
    png = save_png(frames[-1], tmp_path / "last.png")
    with Image.open(png) as image:
        np.testing.assert_array_equal(np.asarray(image.convert("RGB")), frames[-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif", "last.png"]  # no temp file left


def test_save_errors(tmp_path: Path) -> None:
    frame = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="does not exist"):
        save_gif([frame], tmp_path / "missing" / "a.gif")
    with pytest.raises(ValueError, match=".gif"):
        save_gif([frame], tmp_path / "a.png")
    with pytest.raises(ValueError, match=".png"):
        save_png(frame, tmp_path / "a.gif")
    with pytest.raises(ValueError, match="at least one"):
        save_gif([], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="uint8"):
        save_png(frame.astype(np.float32), tmp_path / "a.png")
    assert list(tmp_path.iterdir()) == []


def test_record_episode_last_frame_is_not_the_next_episode() -> None:
    """Hovering UAVs stay at their start: the last frame must show them there, not where the
    env's auto-reset put the next episode's UAVs."""
    probe = ReconEnv(CONFIG)
    probe.reset(seed=6)
    start = to_pixel(probe.uav_pos[0], CONFIG.area, SIZE)
    frames, _ = record_episode(ReconEnv(CONFIG), ZeroController(), seed=6, size=SIZE)
    first_colour = {tuple(frames[0][int(round(y)), int(round(x))]) for x, y in start}
    assert len(first_colour) == 1  # every UAV dot has the same colour
    for x, y in start:
        assert tuple(frames[-1][int(round(y)), int(round(x))]) in first_colour
