"""On-policy rollout storage: the last ``rollout_length`` timeslots of every collection env.

The on-policy counterpart of :mod:`ehcama.buffer` (Variant B, the paper's Table 1). Each timeslot
keeps ``(s, h, a, u, r, done, s', h')`` of all UAVs of every env (``u`` the pre-tanh sample of
the action ``a = tanh(u)``, so that the update recomputes its exact density), where ``h`` holds the hidden
states (actor and critics) that the step was taken with and ``s'``, ``h'`` what follows it
*within the episode*: at an episode end ``s'`` is the env's ``info["final_obs"]`` and ``h'`` the
hidden state before the reset, so a bootstrap never reaches into the next episode. Hidden states
are kept detached in float32 (a rollout is small; the recomputed log-probabilities then use
exactly the hidden states the actions were sampled with).

Consecutive timeslots share tensors (``s'[t]`` is ``s[t + 1]`` when the episode goes on), so
nothing is copied until :meth:`Rollout.batch` concatenates the timeslots.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor

from ehcama.envs.obs import ReconObs

_OBS_FIELDS = tuple(f.name for f in fields(ReconObs))


@dataclass
class RolloutBatch:
    """``T`` timeslots of ``B`` envs, time-major: row ``t * B + b`` is env ``b`` at timeslot ``t``.

    Attributes:
        obs: observations ``s`` with ``T * B`` rows.
        hidden: ``{name: (T * B, N, H)}`` hidden states the actions were taken with.
        action: ``(T * B, N, A)`` the actions taken.
        pre_tanh: ``(T * B, N, A)`` their pre-tanh samples ``u`` (``action = tanh(u)``).
        next_obs: ``s'`` with ``T * B`` rows (the final observation where the episode ended).
        next_hidden: ``{name: (T * B, N, H)}`` hidden states after the step (before any reset).
        reward: ``(T, B, N)``.
        done: ``(T, B)`` bool, True where the episode ended with that timeslot (the horizon
            truncates: ``s'`` is still bootstrapped from, only the advantage recursion stops).
    """

    obs: ReconObs
    hidden: dict[str, Tensor]
    action: Tensor
    pre_tanh: Tensor
    next_obs: ReconObs
    next_hidden: dict[str, Tensor]
    reward: Tensor
    done: Tensor

    @property
    def steps(self) -> int:
        return self.done.shape[0]

    @property
    def num_envs(self) -> int:
        return self.done.shape[1]


def _cat_obs(items: list[ReconObs]) -> ReconObs:
    def cat(name: str) -> Tensor | None:
        parts = [o.tensors().get(name) for o in items]  # a pending on-demand flat stays pending
        return None if parts[0] is None else torch.cat(parts)

    return ReconObs(**{name: cat(name) for name in _OBS_FIELDS})  # type: ignore[arg-type]


def _obs_state(obs: ReconObs) -> dict[str, Tensor]:
    return obs.tensors()


class Rollout:
    """The timeslots collected since the last on-policy update.

    Args:
        length: timeslots per update (``TrainConfig.rollout_length``).
    """

    def __init__(self, length: int) -> None:
        self.length = length
        self.steps: list[dict[str, Any]] = []

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def full(self) -> bool:
        return len(self.steps) >= self.length

    def add(
        self,
        obs: ReconObs,
        hidden: Mapping[str, Tensor],
        action: Tensor,
        pre_tanh: Tensor,
        reward: Tensor,
        done: Tensor,
        next_obs: ReconObs,
        next_hidden: Mapping[str, Tensor],
    ) -> None:
        """Append one timeslot of every env (shapes as in :class:`RolloutBatch`, ``B`` rows)."""
        if self.full:
            raise RuntimeError(f"the rollout holds {self.length} timeslots already: update and clear it first")
        b = reward.shape[0]
        assert done.shape == (b,) and action.shape[:2] == reward.shape and next_obs.batch_size == obs.batch_size == b
        assert pre_tanh.shape == action.shape
        self.steps.append({
            "obs": obs, "hidden": {k: v.detach().float() for k, v in hidden.items()}, "action": action.detach(),
            "pre_tanh": pre_tanh.detach(), "reward": reward, "done": done.bool(), "next_obs": next_obs,
            "next_hidden": {k: v.detach().float() for k, v in next_hidden.items()},
        })  # fmt: skip

    def clear(self) -> None:
        self.steps = []

    def batch(self) -> RolloutBatch:
        """The stored timeslots, concatenated (time-major)."""
        if not self.steps:
            raise RuntimeError("the rollout is empty")
        s = self.steps
        return RolloutBatch(
            obs=_cat_obs([x["obs"] for x in s]),
            hidden={k: torch.cat([x["hidden"][k] for x in s]) for k in s[0]["hidden"]},
            action=torch.cat([x["action"] for x in s]),
            pre_tanh=torch.cat([x["pre_tanh"] for x in s]),
            next_obs=_cat_obs([x["next_obs"] for x in s]),
            next_hidden={k: torch.cat([x["next_hidden"][k] for x in s]) for k in s[0]["next_hidden"]},
            reward=torch.stack([x["reward"] for x in s]),
            done=torch.stack([x["done"] for x in s]),
        )

    def state_dict(self) -> dict[str, Any]:
        """Plain containers of tensors (a checkpoint taken between two updates carries them)."""
        return {
            "length": self.length,
            "steps": [
                {**{k: v for k, v in x.items() if k not in ("obs", "next_obs")},
                 "obs": _obs_state(x["obs"]), "next_obs": _obs_state(x["next_obs"])}
                for x in self.steps
            ],
        }  # fmt: skip

    def load_state_dict(self, state: Mapping[str, Any], device: torch.device | str | None = None) -> None:
        if int(state["length"]) != self.length:
            raise ValueError(f"rollout of length {state['length']} cannot be loaded into one of length {self.length}")
        steps = []
        for x in state["steps"]:
            step = {k: v for k, v in x.items() if k not in ("obs", "next_obs")}
            step["obs"] = ReconObs(**x["obs"])
            step["next_obs"] = ReconObs(**x["next_obs"])
            if device is not None:
                step = {k: _to(v, device) for k, v in step.items()}
            steps.append(step)
        self.steps = steps


def _to(value: Any, device: torch.device | str) -> Any:
    if isinstance(value, Tensor):
        return value.to(device)
    if isinstance(value, ReconObs):
        return value.to(device)
    if isinstance(value, dict):
        return {k: _to(v, device) for k, v in value.items()}
    return value
