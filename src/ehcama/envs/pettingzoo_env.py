"""PettingZoo ``ParallelEnv`` adapter over one :class:`ReconEnv` (the public, per-agent API).

The batched :class:`ReconEnv` is what training uses; this adapter exists so that the scenario
can be driven by any PettingZoo-compatible tool. It runs one environment on the CPU and converts
tensors to NumPy per agent; it is not meant to be fast.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Literal

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ehcama.envs.config import ReconConfig
from ehcama.envs.obs import ReconObs
from ehcama.envs.recon import ReconEnv
from ehcama.envs.render import FrameState, render_state
from ehcama.envs.spaces import action_space as uav_action_space
from ehcama.envs.spaces import agent_observation_space, uav_bounds

AgentObsMode = Literal["flat", "graph"]
_AGENT_OBS_MODES = ("flat", "graph")
_TRAIL = 8


class ReconParallelEnv(ParallelEnv):
    """The reconnaissance scenario as a PettingZoo parallel environment.

    Agents are ``"uav_0" .. "uav_{N-1}"``; every agent acts each timeslot with an action in
    ``Box(-1, 1, (2,))`` (the acceleration as a fraction of ``acc`` per axis). Episodes last
    ``config.horizon`` timeslots and end by truncation (``terminations`` are always False);
    after the last step ``agents`` is empty and ``reset`` must be called.

    Observations (``obs_mode``):
        "flat": the agent's row of the flat vector, ``Box((config.flat_dim,))``; layout in
            :meth:`ReconEnv.flat_layout`.
        "graph": a ``Dict`` with ``own`` (4,) the agent's local state; ``uav`` (N, 4) and
            ``poi`` (n, 2) the local states of every entity; and the agent's rows of the
            graphs as ``MultiBinary``: ``obs_uav`` (N,), ``obs_poi`` (n,), ``comm`` (N,). The
            entity arrays are global: a decentralised policy must use only the entries its
            mask rows select (that is what the graph-attention networks do).

    Rewards are the per-UAV rewards of the paper's Section 5.1. Each step's info holds the agent's
    ``energy`` and ``penalty``; on the last step also ``episode``, the episode metrics
    (coverage, fairness, energy, cfe, return) as floats, the same for every agent.

    Args:
        config: the scenario; ``ReconConfig()`` when None.
        render_mode: None or "rgb_array".
        obs_mode: "flat" or "graph".
        render_size: side of the rendered map in pixels.
    """

    metadata = {
        "name": "ehcama_recon_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(
        self,
        config: ReconConfig | None = None,
        render_mode: str | None = None,
        obs_mode: AgentObsMode = "flat",
        render_size: int = 480,
    ) -> None:
        if obs_mode not in _AGENT_OBS_MODES:
            raise ValueError(f"obs_mode must be 'flat' or 'graph', got {obs_mode!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config if config is not None else ReconConfig()
        self.render_mode = render_mode
        self.obs_mode: AgentObsMode = obs_mode
        self.render_size = render_size
        self.env = ReconEnv(self.config, num_envs=1, device="cpu", obs_mode="flat" if obs_mode == "flat" else "graph")
        n_uav = self.config.num_uavs
        self.possible_agents: list[str] = [f"uav_{i}" for i in range(n_uav)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self._action_spaces = {a: uav_action_space() for a in self.possible_agents}
        self._observation_spaces = {a: self._make_observation_space() for a in self.possible_agents}
        self.state_space = spaces.Box(
            np.concatenate([np.tile(self._uav_bounds()[0], n_uav), np.zeros(2 * self.config.num_pois, np.float32)]),
            np.concatenate([np.tile(self._uav_bounds()[1], n_uav), np.ones(2 * self.config.num_pois, np.float32)]),
            dtype=np.float32,
        )
        self._frame: FrameState | None = None
        self._obs: ReconObs | None = None  # the latest observation, final one included
        self._trail: deque[torch.Tensor] = deque(maxlen=_TRAIL)

    # ------------------------------------------------------------------ spaces
    def _uav_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of a UAV's local state (pos / area, vel / v_max)."""
        return uav_bounds(self.config)

    def _make_observation_space(self) -> spaces.Space[Any]:
        return agent_observation_space(self.config, self.obs_mode)

    def observation_space(self, agent: str) -> spaces.Space[Any]:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space[Any]:
        return self._action_spaces[agent]

    # ------------------------------------------------------------------ conversions
    def _agent_obs(self, obs: ReconObs) -> dict[str, Any]:
        if self.obs_mode == "flat":
            assert obs.flat is not None
            flat = obs.flat[0].numpy()
            return {a: flat[i].copy() for a, i in self._index.items()}
        uav = obs.uav[0].numpy()
        poi = obs.poi[0].numpy()
        obs_uav = obs.obs_uav[0].numpy().astype(np.int8)
        obs_poi = obs.obs_poi[0].numpy().astype(np.int8)
        comm = obs.comm[0].numpy().astype(np.int8)
        return {
            a: {
                "own": uav[i].copy(),
                "uav": uav.copy(),
                "poi": poi.copy(),
                "obs_uav": obs_uav[i].copy(),
                "obs_poi": obs_poi[i].copy(),
                "comm": comm[i].copy(),
            }
            for a, i in self._index.items()
        }

    def _actions_tensor(self, actions: dict[str, Any]) -> torch.Tensor:
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self._index]
        if missing or unknown:
            raise ValueError(f"actions must give every live agent: missing {missing}, unknown {unknown}")
        rows = []
        for agent in self.possible_agents:
            action = np.asarray(actions[agent], dtype=np.float32)
            if action.shape != (2,):
                raise ValueError(f"action of {agent} must have shape (2,), got {action.shape}")
            rows.append(action)
        return torch.from_numpy(np.stack(rows)).unsqueeze(0)

    # ------------------------------------------------------------------ the API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        """Start an episode. ``seed`` seeds the env's generator and, with ``seed + i``, the
        spaces of agent i (so that their ``sample()`` is reproducible too). ``options`` may
        hold ``state``, an exact start accepted by :meth:`ReconEnv.reset`."""
        state = (options or {}).get("state")
        obs = self.env.reset(seed=seed, state=state)
        if seed is not None:
            for i, agent in enumerate(self.possible_agents):
                self._action_spaces[agent].seed(seed + i)
                self._observation_spaces[agent].seed(seed + i)
        self.agents = self.possible_agents[:]
        self._obs = obs
        self._frame = FrameState.from_env(self.env)
        self._trail.clear()
        self._trail.append(self._frame.uav_pos)
        return self._agent_obs(obs), {a: {} for a in self.agents}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, Any], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]
    ]:
        if not self.agents:
            raise RuntimeError("the episode is over (or was never started): call reset() first")
        obs, reward, done, info = self.env.step(self._actions_tensor(actions))
        assert self._frame is not None
        last = bool(done[0])
        if last:
            # The batched env has already reset itself; report the last timeslot instead.
            obs = info["final_obs"]
            self._frame = FrameState.after_final_step(self._frame, info)
        else:
            self._frame = FrameState.from_env(self.env)
        self._obs = obs
        self._trail.append(self._frame.uav_pos)
        agents = self.agents
        rewards = {a: float(reward[0, self._index[a]]) for a in agents}
        energy, penalty = info["energy"][0], info["penalty"][0]
        infos: dict[str, dict[str, Any]] = {
            a: {"energy": float(energy[self._index[a]]), "penalty": bool(penalty[self._index[a]])} for a in agents
        }
        if last:
            episode = {k: float(v[0]) for k, v in info["episode"].items()}
            for a in agents:
                infos[a]["episode"] = dict(episode)
        terminations = dict.fromkeys(agents, False)
        truncations = dict.fromkeys(agents, last)
        observations = self._agent_obs(obs)
        if last:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The global state: every UAV's local state, then every PoI's, flattened (float32)."""
        if self._obs is None:
            raise RuntimeError("call reset() first")
        obs = self._obs
        return np.concatenate([obs.uav[0].numpy().ravel(), obs.poi[0].numpy().ravel()]).astype(np.float32)

    def render(self) -> np.ndarray | None:
        """An RGB ``(H, W, 3)`` uint8 picture of the current timeslot (the last one of a
        finished episode until the next ``reset``)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._frame is None:
            raise RuntimeError("call reset() before render()")
        trails = torch.stack(list(self._trail)) if len(self._trail) >= 2 else None
        return render_state(self._frame, size=self.render_size, trails=trails)

    def close(self) -> None:
        self._frame = None
        self._obs = None
        self._trail.clear()
