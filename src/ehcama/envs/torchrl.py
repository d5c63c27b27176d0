"""The batched :class:`ReconEnv` as a TorchRL ``EnvBase`` (needs ``pip install 'ehcama[benchmarl]'``).

Laid out like TorchRL's VMAS wrapper: batch size ``[num_envs]``, one agent group ``"agents"``
holding every UAV, so that TorchRL's multi-agent losses and BenchMARL run on it unchanged::

    agents/observation  (B, N, D)  float   the flat vector (ReconEnv.flat_layout)
    agents/action       (B, N, 2)  float   in [-1, 1]
    agents/reward       (B, N, 1)  float
    done, terminated, truncated (B, 1) bool   terminated is never set; truncated at the horizon
    episode/<metric>    (B, 1)  float   coverage, fairness, energy, cfe, return of the episode so
                                        far: at a done step, the finished episode's metrics
    episode/index       (B, 1)  int64   the episode's number under the seed

With ``graph_obs=True`` the group also holds the graph observation: ``agents/state`` (B, N, 4)
each UAV's local state, ``agents/obs_uav`` (B, N, N), ``agents/obs_poi`` (B, N, n) and
``agents/comm`` (B, N, N) (bool rows of the graphs), and ``poi`` (B, n, 2) at the root.

The inner env auto-resets at the horizon; the wrapper hides it: the ``"next"`` observation of
the last step is the real last one (``info["final_obs"]``), and the reset that TorchRL then asks
for (``_reset`` with the done mask) hands over the episode the inner env has already started.
Episode numbering is the inner env's, so a wrapper seeded with S plays episodes 0, 1, ... of S,
the same as ``ReconEnv(seed=S)`` and ``ehcama evaluate --seed S``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ehcama.envs import seeding, spaces
from ehcama.envs.config import ReconConfig
from ehcama.envs.metrics import episode_metrics
from ehcama.envs.obs import ReconObs
from ehcama.envs.recon import ReconEnv, resolve_device

GROUP = "agents"
EPISODE_METRICS: tuple[str, ...] = ("coverage", "fairness", "energy", "cfe", "return")


class ReconTorchRLEnv(EnvBase):
    """TorchRL view of a batched :class:`ReconEnv` (see the module docstring for the keys).

    Args:
        config: the scenario (``ReconConfig()`` when None).
        num_envs: B, the batch size.
        device: "cpu", "cuda", "cuda:K" or "auto"; every tensor lives there.
        seed: the episodes' seed (None: a random one); ``set_seed(s)`` reseeds and restarts at
            episode 0 of s.
        graph_obs: also return the graph observation.
        compile: run the inner env's step through ``torch.compile``.
    """

    batch_locked = True

    def __init__(
        self,
        config: ReconConfig | None = None,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        graph_obs: bool = False,
        compile: bool = False,
    ) -> None:
        dev = resolve_device(device)
        self.config = config if config is not None else ReconConfig()
        # Built before EnvBase so that a bad argument gets ReconEnv's one-line error.
        env = ReconEnv(self.config, num_envs=num_envs, device=dev, seed=seed,
                       obs_mode="both" if graph_obs else "flat", compile=compile)  # fmt: skip
        super().__init__(device=dev, batch_size=torch.Size([num_envs]))
        self.env = env
        self.graph_obs = graph_obs
        self.num_envs = num_envs
        self.n_agents = self.config.num_uavs
        self.group_map = {GROUP: [f"uav_{i}" for i in range(self.n_agents)]}
        # envs whose inner env has started a new episode not stepped yet (auto-reset, set_seed)
        self._fresh = torch.zeros(num_envs, dtype=torch.bool, device=dev)
        self._started = False
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        c, dev, N = self.config, self.device, self.config.num_uavs
        low, high = spaces.flat_bounds(c)
        group_obs: dict[str, Any] = {
            "observation": Bounded(torch.from_numpy(np.tile(low, (N, 1))), torch.from_numpy(np.tile(high, (N, 1))),
                                   shape=(N, c.flat_dim), dtype=torch.float32, device=dev),
        }  # fmt: skip
        root_obs: dict[str, Any] = {
            "episode": Composite(
                {**{m: Unbounded(shape=(1,), dtype=torch.float32, device=dev) for m in EPISODE_METRICS},
                 "index": Unbounded(shape=(1,), dtype=torch.int64, device=dev)}, device=dev),
        }  # fmt: skip
        if self.graph_obs:
            u_low, u_high = spaces.uav_bounds(c)
            group_obs["state"] = Bounded(torch.from_numpy(np.tile(u_low, (N, 1))), torch.from_numpy(np.tile(u_high, (N, 1))),
                                         shape=(N, 4), dtype=torch.float32, device=dev)  # fmt: skip
            for name, width in (("obs_uav", N), ("obs_poi", c.num_pois), ("comm", N)):
                group_obs[name] = Categorical(n=2, shape=(N, width), dtype=torch.bool, device=dev)
            root_obs["poi"] = Bounded(0.0, 1.0, shape=(c.num_pois, 2), dtype=torch.float32, device=dev)
        self.full_observation_spec_unbatched = Composite(
            {GROUP: Composite(group_obs, shape=(N,), device=dev), **root_obs}, device=dev)
        self.full_action_spec_unbatched = Composite(
            {GROUP: Composite({"action": Bounded(-1.0, 1.0, shape=(N, 2), dtype=torch.float32, device=dev)},
                              shape=(N,), device=dev)}, device=dev)  # fmt: skip
        self.full_reward_spec_unbatched = Composite(
            {GROUP: Composite({"reward": Unbounded(shape=(N, 1), dtype=torch.float32, device=dev)},
                              shape=(N,), device=dev)}, device=dev)  # fmt: skip
        self.full_done_spec_unbatched = Composite(
            {k: Categorical(n=2, shape=(1,), dtype=torch.bool, device=dev) for k in ("done", "terminated", "truncated")},
            device=dev)  # fmt: skip

    # ------------------------------------------------------------------ conversion
    def _episode_now(self) -> dict[str, torch.Tensor]:
        """Metrics of the episodes so far (at the horizon: of the finished ones)."""
        e = self.env
        metrics = episode_metrics(coverage_sum=e.coverage_sum, cover_time=e.poi_cover_time, energy_sum=e.energy_sum,
                                  steps=e.t.float().clamp(min=1.0), extra={"return": e.return_sum})  # fmt: skip
        return {m: metrics[m] for m in EPISODE_METRICS}

    def _obs_td(self, obs: ReconObs, episode: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, Any]:
        B, N = self.num_envs, self.n_agents
        group: dict[str, Any] = {"observation": obs.flat}
        out: dict[str, Any] = {}
        if self.graph_obs:
            group.update(state=obs.uav, obs_uav=obs.obs_uav, obs_poi=obs.obs_poi, comm=obs.comm)
            out["poi"] = obs.poi
        out[GROUP] = TensorDict(group, batch_size=(B, N), device=self.device)
        ep = {m: v.unsqueeze(-1) for m, v in episode.items()}
        ep["index"] = index.unsqueeze(-1)
        out["episode"] = TensorDict(ep, batch_size=(B,), device=self.device)
        return out

    # ------------------------------------------------------------------ the API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():  # noqa: SIM118 (a TensorDict)
            mask = tensordict.get("_reset").reshape(self.num_envs).to(self.device, torch.bool)
        if not self._started:
            self.env.reset()
            self._started, self._fresh = True, torch.ones_like(self._fresh)
        want = torch.ones_like(self._fresh) if mask is None else mask
        stale = want & ~self._fresh  # envs to restart that have not restarted on their own
        if bool(stale.any()):
            self.env.reset(mask=stale)
        self._fresh = self._fresh & ~want
        zeros = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        fields = self._obs_td(self.env.observation, self._episode_now(), self.env.episode_index)
        fields.update(done=zeros, terminated=zeros.clone(), truncated=zeros.clone())
        return TensorDict(fields, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        obs, reward, done, info = self.env.step(action)
        if "episode" in info:  # some envs ended: hand back their last observation, not the next first one
            obs = info["final_obs"]  # rows of the envs that go on equal the returned obs
            episode = {m: info["episode"][m] for m in EPISODE_METRICS}  # whole batch, taken before the reset
        else:
            episode = self._episode_now()
        index = info["episode_index"]
        self._fresh = done.clone()  # a fresh episode that was stepped is fresh no more
        fields = self._obs_td(obs, episode, index)
        fields[GROUP]["reward"] = reward.unsqueeze(-1)
        d = done.unsqueeze(-1)
        fields.update(done=d, terminated=info["terminated"].unsqueeze(-1), truncated=info["truncated"].unsqueeze(-1).clone())
        return TensorDict(fields, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        """Reseed: the next reset starts episodes 0 .. B-1 of ``seed`` (None: a fresh seed)."""
        self.env.reset(seed=seeding.fresh_seed() if seed is None else seed)
        self._started, self._fresh = True, torch.ones_like(self._fresh)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_envs={self.num_envs}, n_agents={self.n_agents}, device={self.device})"
