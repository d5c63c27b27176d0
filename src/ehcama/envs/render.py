"""Headless rendering of the reconnaissance environment with Pillow, and GIF / PNG writers.

A frame is drawn from a :class:`FrameState`, a small snapshot of one environment of a batch,
rather than from the live :class:`ReconEnv`: the env resets itself inside ``step`` at the
horizon, so the last timeslot of an episode survives only in ``info`` (``final_obs``, ``cover``,
``energy``), and :meth:`FrameState.after_final_step` rebuilds it from there.

Drawing loops over entities in Python; rendering is not a hot path (a frame of 20 UAVs and
120 PoIs takes a few milliseconds), and Pillow's ``ImageDraw`` has no batched primitives.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from torch import Tensor

from ehcama.envs.metrics import episode_metrics
from ehcama.envs.recon import ReconEnv
from ehcama.io import atomic_write

if TYPE_CHECKING:
    from ehcama.envs.policies import Controller

_BACKGROUND = (255, 255, 255)
_BORDER = (90, 90, 90)
_POI_NEVER = (205, 205, 205)  # light grey: never covered
_POI_LIGHT = np.array([186, 228, 179], dtype=np.float64)  # covered briefly
_POI_DARK = np.array([0, 90, 30], dtype=np.float64)  # covered for the whole horizon
_UAV = (31, 87, 180)
_RECON = (120, 160, 230)
_COMM = (175, 190, 215)
_TRAIL = (235, 140, 45)  # orange, apart from the blue-grey links
_TEXT = (20, 20, 20)
_STRIP_BG = (240, 240, 240)
_METRIC_KEYS = ("coverage", "fairness", "energy", "cfe")
_METRIC_LABELS = {"coverage": "C", "fairness": "F", "energy": "E", "cfe": "CFE"}


@dataclass
class FrameState:
    """What one frame shows, for one environment (CPU tensors, area units).

    Attributes:
        uav_pos: ``(N, 2)`` UAV positions.
        poi_pos: ``(n, 2)`` PoI positions.
        cover_time: ``(n,)`` float32, timeslots each PoI has been covered so far (``c_j``).
        comm: ``(N, N)`` bool, the communication graph at these positions.
        coverage_sum: ``()`` float32, running sum of ``n_C(t) / n``.
        energy_sum: ``()`` float32, running sum of the UAV-mean energy.
        t: timeslots elapsed in the episode.
        horizon: T.
        area: side of the target area.
        recon_range: radius of the recon circles.
    """

    uav_pos: Tensor
    poi_pos: Tensor
    cover_time: Tensor
    comm: Tensor
    coverage_sum: Tensor
    energy_sum: Tensor
    t: int
    horizon: int
    area: float
    recon_range: float

    @classmethod
    def from_env(cls, env: ReconEnv, index: int = 0) -> FrameState:
        """The current state of environment ``index`` (valid after ``reset`` and after any
        ``step`` that did not end the episode of that environment)."""
        _check_index(env, index)
        c = env.config
        return cls(
            uav_pos=env.uav_pos[index].detach().cpu().clone(),
            poi_pos=env.poi_pos[index].detach().cpu().clone(),
            cover_time=env.poi_cover_time[index].detach().cpu().clone(),
            comm=env.observation.comm[index].detach().cpu().clone(),
            coverage_sum=env.coverage_sum[index].detach().cpu().clone(),
            energy_sum=env.energy_sum[index].detach().cpu().clone(),
            t=int(env.t[index]),
            horizon=c.horizon,
            area=c.area,
            recon_range=c.recon_range,
        )

    @classmethod
    def after_final_step(cls, previous: FrameState, info: dict[str, Any], index: int = 0) -> FrameState:
        """The last timeslot of an episode, from the state before the step that ended it and
        that step's ``info`` (the env itself has already reset).

        The running sums are advanced exactly as :meth:`ReconEnv.step` does, so
        :meth:`metrics` of the result equals ``info["episode"]``. Positions come from
        ``final_obs`` (``position / area``, scaled back).
        """
        if "final_obs" not in info:
            raise ValueError("info has no 'final_obs': this step did not end an episode")
        final = info["final_obs"]
        covered = info["cover"][index].detach().cpu().any(0).float()  # (n,)
        energy = info["energy"][index].detach().cpu()
        return cls(
            uav_pos=final.uav[index, :, :2].detach().cpu() * previous.area,
            poi_pos=final.poi[index].detach().cpu() * previous.area,
            cover_time=previous.cover_time + covered,
            comm=final.comm[index].detach().cpu().clone(),
            coverage_sum=previous.coverage_sum + covered.mean(-1),
            energy_sum=previous.energy_sum + energy.mean(-1),
            t=previous.t + 1,
            horizon=previous.horizon,
            area=previous.area,
            recon_range=previous.recon_range,
        )

    def metrics(self) -> dict[str, float]:
        """Running coverage, fairness, energy and CFE so far (NaN before the first step)."""
        if self.t == 0:
            return dict.fromkeys(_METRIC_KEYS, math.nan)
        out = episode_metrics(
            coverage_sum=self.coverage_sum.reshape(1),
            cover_time=self.cover_time.unsqueeze(0),
            energy_sum=self.energy_sum.reshape(1),
            steps=torch.tensor([float(self.t)]),
        )
        return {k: float(v[0]) for k, v in out.items()}


def _check_index(env: ReconEnv, index: int) -> None:
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < env.num_envs:
        raise ValueError(f"index must be an integer in [0, {env.num_envs}), got {index!r}")


def to_pixel(pos: Tensor | np.ndarray, area: float, size: int) -> np.ndarray:
    """Pixel coordinates ``(..., 2)`` (x right, y down) of area positions ``(..., 2)``.

    The area ``[0, area]^2`` maps onto the ``size x size`` map with y pointing up.
    """
    p = np.asarray(pos.detach().cpu() if isinstance(pos, Tensor) else pos, dtype=np.float64)
    scale = (size - 1) / area
    return np.stack([p[..., 0] * scale, (area - p[..., 1]) * scale], axis=-1)


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=max(8, size // 36))


def strip_height(size: int) -> int:
    """Height in pixels of the text strip under a map of ``size`` pixels."""
    return max(12, size // 36) + 8


def _format(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{value:.3f}"


def render_state(
    state: FrameState,
    size: int = 480,
    trails: Tensor | np.ndarray | None = None,
    metrics: dict[str, float] | None = None,
) -> np.ndarray:
    """Draw a :class:`FrameState`; see :func:`render_frame` for the arguments and the result."""
    if isinstance(size, bool) or not isinstance(size, int) or size < 32:
        raise ValueError(f"size must be an integer >= 32 pixels, got {size!r}")
    strip = strip_height(size)
    image = Image.new("RGB", (size, size + strip), _BACKGROUND)
    draw = ImageDraw.Draw(image)
    area = state.area
    scale = (size - 1) / area

    # PoIs: shade by c_j / T, with a square root so that a few timeslots already show.
    poi_px = to_pixel(state.poi_pos, area, size)
    half = max(1, size // 160)
    fraction = np.sqrt(np.clip(state.cover_time.numpy().astype(np.float64) / state.horizon, 0.0, 1.0))
    for (x, y), frac, count in zip(poi_px, fraction, state.cover_time.numpy(), strict=True):
        if count > 0:
            colour = tuple(int(round(v)) for v in _POI_LIGHT + (_POI_DARK - _POI_LIGHT) * frac)
        else:
            colour = _POI_NEVER
        draw.rectangle([x - half, y - half, x + half, y + half], fill=colour)

    uav_px = to_pixel(state.uav_pos, area, size)
    # Communication links, each once (upper triangle).
    links = torch.triu(state.comm, diagonal=1).nonzero().numpy()
    for i, j in links:
        draw.line([tuple(uav_px[i]), tuple(uav_px[j])], fill=_COMM, width=1)

    if trails is not None:
        trail_px = to_pixel(trails, area, size)  # (L, N, 2)
        if trail_px.ndim != 3 or trail_px.shape[1:] != uav_px.shape:
            raise ValueError(f"trails must have shape (L, {uav_px.shape[0]}, 2), got {tuple(trail_px.shape)}")
        if trail_px.shape[0] >= 2:
            for k in range(trail_px.shape[1]):
                draw.line([tuple(p) for p in trail_px[:, k]], fill=_TRAIL, width=max(1, size // 320))

    radius = state.recon_range * scale
    dot = max(2, size // 120)
    for x, y in uav_px:
        draw.ellipse([x - radius, y - radius, x + radius, y + radius], outline=_RECON, width=1)
    for x, y in uav_px:
        draw.ellipse([x - dot, y - dot, x + dot, y + dot], fill=_UAV)
    draw.rectangle([0, 0, size - 1, size - 1], outline=_BORDER, width=1)

    shown = state.metrics()
    if metrics:
        shown.update(metrics)
    parts = [f"t {state.t}/{state.horizon}"]
    parts += [f"{_METRIC_LABELS.get(k, k)} {_format(float(v))}" for k, v in shown.items()]
    draw.rectangle([0, size, size - 1, size + strip - 1], fill=_STRIP_BG)
    draw.text((4, size + 3), "  ".join(parts), fill=_TEXT, font=_font(size))
    return np.asarray(image, dtype=np.uint8)


def render_frame(
    env: ReconEnv,
    index: int = 0,
    size: int = 480,
    trails: Tensor | None = None,
    metrics: dict[str, float] | None = None,
) -> np.ndarray:
    """An RGB picture of environment ``index`` of a batch, as it is now.

    PoIs are squares, light grey when never covered, green darkening with the timeslots covered
    so far; UAVs are blue dots inside their recon circle (radius ``recon_range``), joined by
    thin lines where they can communicate. A strip under the map shows ``t / T`` and the
    running coverage, fairness, energy and CFE ("-" before the first step).

    Args:
        env: the batched environment (after ``reset``).
        index: which environment of the batch.
        size: side of the square map in pixels.
        trails: ``(L, N, 2)`` past positions in area units, oldest first, drawn as polylines.
        metrics: further values for the strip; a key among coverage / fairness / energy / cfe
            replaces the running value.

    Returns:
        ``(size + strip_height(size), size, 3)`` uint8.

    Note:
        Right after the ``step`` that ends an episode the env has already reset; draw that last
        timeslot with ``render_state(FrameState.after_final_step(previous, info))``.
    """
    return render_state(FrameState.from_env(env, index), size=size, trails=trails, metrics=metrics)


def record_episode(
    env: ReconEnv,
    controller: Controller,
    seed: int | None = None,
    index: int = 0,
    trail: int = 8,
    size: int = 480,
) -> tuple[list[np.ndarray], dict[str, float]]:
    """Reset ``env`` and run one whole episode with ``controller``, drawing every timeslot.

    Args:
        env: the batched environment (all its envs are reset; ``index`` is drawn).
        controller: ``reset(env)`` then ``act(obs, env) -> (B, N, 2)``.
        seed: passed to ``env.reset`` (None continues the env's generator).
        index: the environment of the batch to draw.
        trail: positions kept in each UAV's trail (0 or 1: no trail).
        size: side of the map in pixels.

    Returns:
        ``horizon + 1`` frames (the first observation, then one per timeslot, the last one
        drawn before the auto-reset) and the episode metrics of env ``index`` as floats.
    """
    _check_index(env, index)
    if isinstance(trail, bool) or not isinstance(trail, int) or trail < 0:
        raise ValueError(f"trail must be an integer >= 0, got {trail!r}")
    obs = env.reset(seed=seed)
    controller.reset(env)
    state = FrameState.from_env(env, index)
    history: deque[Tensor] = deque(maxlen=max(trail, 1))

    def draw(s: FrameState) -> np.ndarray:
        history.append(s.uav_pos)
        trails = torch.stack(list(history)) if trail >= 2 and len(history) >= 2 else None
        return render_state(s, size=size, trails=trails)

    frames = [draw(state)]
    episode: dict[str, float] | None = None
    for _ in range(env.config.horizon):
        actions = controller.act(obs, env)
        obs, _, done, info = env.step(actions)
        if bool(done[index]):
            state = FrameState.after_final_step(state, info, index)
            episode = {k: float(v[index]) for k, v in info["episode"].items()}
        else:
            state = FrameState.from_env(env, index)
        frames.append(draw(state))
    if episode is None:
        raise RuntimeError("the episode did not end at the horizon; was the env reset by index meanwhile?")
    return frames, episode


def _checked_target(path: str | os.PathLike[str], suffix: str) -> Path:
    target = Path(path)
    if target.suffix.lower() != suffix:
        raise ValueError(f"path must end in {suffix!r}, got {str(target)!r}")
    if not target.parent.is_dir():
        raise ValueError(f"the folder {str(target.parent)!r} does not exist; create it first")
    return target


def _checked_frame(frame: np.ndarray) -> np.ndarray:
    array = np.asarray(frame)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"a frame must be a (H, W, 3) uint8 array, got {array.shape} {array.dtype}")
    return array


def save_gif(frames: Sequence[np.ndarray], path: str | os.PathLike[str], fps: float = 10) -> Path:
    """Write ``frames`` as a looping, optimised GIF at ``path`` (atomically).

    Pillow merges consecutive identical frames into one longer frame; frames drawn by
    :func:`record_episode` always differ (the strip shows t).

    Raises:
        ValueError: no frames, frames of different shapes or not uint8 RGB, ``fps <= 0``, a
            suffix other than ``.gif`` or a missing parent folder.
    """
    target = _checked_target(path, ".gif")
    if len(frames) == 0:
        raise ValueError("save_gif needs at least one frame")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
    arrays = [_checked_frame(f) for f in frames]
    if any(a.shape != arrays[0].shape for a in arrays):
        raise ValueError("all frames must have the same shape")
    images = [Image.fromarray(a) for a in arrays]
    duration = max(1, int(round(1000 / fps)))

    def write(handle: IO[bytes]) -> None:
        images[0].save(
            handle, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0, optimize=True
        )

    atomic_write(target, write)
    return target


def save_png(frame: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write one frame as a PNG at ``path`` (atomically); ValueError on a bad suffix or folder."""
    target = _checked_target(path, ".png")
    image = Image.fromarray(_checked_frame(frame))
    atomic_write(target, lambda handle: image.save(handle, format="PNG"))
    return target
