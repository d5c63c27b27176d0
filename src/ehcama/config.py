"""Typed training configuration and its presets: the single source of truth for every default.

``TrainConfig()`` holds the paper's numbers (Section 5.2, the paper's Section 4). The presets scale
the same configuration to a budget:

- ``paper``: the paper to the letter, ``TrainConfig()`` itself (100K training episodes, d = 256,
  50K-timeslot replay, absolute local states, exact hidden states); GPU or cluster.
- ``quick``: fits a 2-core CPU (EHCAMA at 20 UAVs in at most 15 minutes) and learns the task;
  besides the budget it departs from the paper in relative positions and float16 hidden states.
- ``converged``: ``quick`` trained until EHCAMA's learning curve levels off (``CONVERGED_EPISODES``,
  chosen from measured curves: ``docs/converged-curves.md``); about half an hour per EHCAMA run
  at N = 20 on one core.
- ``smoke``: seconds, for tests; it exercises every code path, it does not learn much.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

from ehcama.envs.config import ReconConfig
from ehcama.nn.heads import LogStdBound

Preset = Literal["paper", "quick", "converged", "smoke"]
PRESETS: tuple[str, ...] = ("paper", "quick", "converged", "smoke")

CONVERGED_EPISODES = 1_600
"""The training budget of ``converged``: EHCAMA's learning curve at N = 20 levels off at 1,120
episodes, and 1,600 confirms it with three more evaluations; DHCAMA and SAC still rise there
(``docs/converged-curves.md`` and ``.png``; the criterion is ``ehcama.experiments.levelling``;
the README gives the choice and what longer runs of DHCAMA and SAC reach)."""
HiddenDtype = Literal["float16", "bfloat16", "float32"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs besides the method's parts (see ``ehcama.algos``)."""

    method: str = "ehcama"
    """Name of the method in the registry (``ehcama methods`` lists them)."""
    preset: str = "paper"
    """Preset these values came from (recorded for the run directory)."""
    seed: int = 0
    """Seeds torch, the environments and the replay sampling; same seed, same run on the CPU."""
    device: str = "auto"
    """"auto" (CUDA when available), "cpu", "cuda" or "cuda:K"."""
    env: ReconConfig = field(default_factory=ReconConfig)
    """The scenario trained on."""
    episodes: int = 100_000
    """Training budget in episodes (all collection environments together); paper: 100K."""
    num_envs: int = 16
    """Environments collected in parallel (one batched ReconEnv)."""
    hidden: int = 256
    """d, the width of every FC and GRU layer (paper: 256)."""
    heads: int = 4
    """Attention heads per HGAT layer (paper: 4)."""
    relative_positions: bool = False
    """HGAT encoders see observed UAVs and PoIs relative to the observing UAV (translation
    invariant; the UAV's own state stays absolute; ``quick`` and ``smoke`` turn it on, it learns
    much faster there). False: the paper's absolute local states (position / area)."""
    log_std_bound: LogStdBound = "clamp"
    """How the Gaussian actor bounds ``log sigma`` to [-5, 2]: "clamp" (the paper's "clamped"; zero
    gradient outside) or "tanh" (a smooth rescale whose gradient never vanishes; ``quick``)."""
    lr: float = 1e-3
    """Adam learning rate of the actor, the critics and the temperature (paper: 1e-3)."""
    gamma: float = 0.95
    """Discount (paper: 0.95)."""
    tau: float = 0.01
    """Soft-update rate of the target networks (paper: 0.01)."""
    batch_size: int = 128
    """Timeslots per minibatch (paper: 128); each holds all N UAVs."""
    buffer_capacity: int = 50_000
    """Replay capacity in timeslots (paper: 50K)."""
    updates_per_timeslot: float = 0.04
    """Gradient updates per collected timeslot (paper: 4 updates every 100 timeslots)."""
    warmup_timeslots: int = 1_000
    """Timeslots collected before the first update."""
    alpha: float = 2.5
    """Entropy temperature (paper: 2.5 for EHCAMA and SAC); the initial value when adaptive."""
    adaptive_alpha: bool = False
    """Learn alpha toward ``target_entropy`` (the paper's future work); fixed when False."""
    target_entropy: float | None = None
    """Target entropy per UAV for the adaptive temperature; None means -action_dim."""
    exploration_noise: float = 0.1
    """Std of the Gaussian exploration noise of deterministic policies (DDPG-style methods)."""
    grad_clip: float = 10.0
    """Max global gradient norm per parameter group (0 disables; the paper is silent)."""
    rollout_length: int = 20
    """On-policy methods (Variant B): timeslots per update, with GAE."""
    gae_lambda: float = 0.95
    """On-policy methods: GAE lambda (1: the rollout's discounted returns minus V, plain A2C)."""
    normalize_advantages: bool = True
    """On-policy methods: advantages normalised to zero mean and unit std over the rollout."""
    hidden_dtype: HiddenDtype = "float32"
    """Storage dtype of hidden states in the replay: float32 stores them exactly, as the paper
    does; float16 (``quick`` and ``smoke``) halves the replay's memory with an absolute error
    below 2.5e-4 (GRU states lie in (-1, 1))."""
    eval_every: int = 200
    """Evaluate every this many training episodes (0: only at the end)."""
    eval_episodes: int = 20
    """Episodes of each periodic evaluation (mean action and sampled)."""
    final_eval_episodes: int = 10_000
    """Episodes of the final evaluation (paper: 10K test episodes)."""
    checkpoint_every: int = 200
    """Write a checkpoint every this many training episodes (0: only at the end)."""
    checkpoint_replay: bool = True
    """Checkpoints hold the replay buffer, so that a resumed run continues exactly; False keeps
    them small and a resumed run refills its replay."""
    threads: int = 0
    """torch intra-op threads (0: one, so that a seed gives the same run on the CPU; more are
    faster and reproduce only up to rounding, see ``ehcama.train.use_threads``)."""
    gif: bool = True
    """Render a GIF of the trained swarm at the end of the run."""

    def __post_init__(self) -> None:
        ints = {
            "seed": 0, "episodes": 1, "num_envs": 1, "hidden": 1, "heads": 1, "batch_size": 1,
            "buffer_capacity": 1, "warmup_timeslots": 0, "rollout_length": 1, "eval_every": 0,
            "eval_episodes": 1, "final_eval_episodes": 1, "checkpoint_every": 0, "threads": 0,
        }  # fmt: skip
        for name, low in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"TrainConfig.{name} must be an integer >= {low}, got {value!r}")
        if self.hidden % self.heads:
            raise ValueError(f"TrainConfig.hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        floats = {
            "lr": (0.0, False), "gamma": (0.0, True), "tau": (0.0, False), "updates_per_timeslot": (0.0, False),
            "alpha": (0.0, True), "exploration_noise": (0.0, True), "grad_clip": (0.0, True),
            "gae_lambda": (0.0, True),
        }  # fmt: skip
        for name, (low, inclusive) in floats.items():
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
            ok = ok and (value >= low if inclusive else value > low)
            if not ok:
                bound = f">= {low:g}" if inclusive else f"> {low:g}"
                raise ValueError(f"TrainConfig.{name} must be a finite number {bound}, got {value!r}")
        for name in ("gamma", "tau", "gae_lambda"):
            if getattr(self, name) > 1:
                raise ValueError(f"TrainConfig.{name} must be <= 1, got {getattr(self, name)!r}")
        for name in ("relative_positions", "adaptive_alpha", "normalize_advantages", "checkpoint_replay", "gif"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TrainConfig.{name} must be true or false, got {getattr(self, name)!r}")
        if self.log_std_bound not in ("clamp", "tanh"):
            raise ValueError(f"TrainConfig.log_std_bound must be one of 'clamp', 'tanh', got {self.log_std_bound!r}")
        if self.hidden_dtype not in ("float16", "bfloat16", "float32"):
            raise ValueError(f"TrainConfig.hidden_dtype must be one of 'float16', 'bfloat16', 'float32', got {self.hidden_dtype!r}")
        if self.buffer_capacity < self.num_envs * self.env.horizon:
            raise ValueError(
                f"TrainConfig.buffer_capacity ({self.buffer_capacity}) must hold at least one episode per "
                f"environment: >= num_envs * horizon = {self.num_envs * self.env.horizon}"
            )
        if not isinstance(self.env, ReconConfig):
            raise ValueError("TrainConfig.env must be a ReconConfig")

    @property
    def timeslots(self) -> int:
        """Training budget in timeslots."""
        return self.episodes * self.env.horizon

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def same_run(self, config: dict[str, Any] | None) -> bool:
        """Whether ``config`` (a :meth:`to_dict`, as a checkpoint stores it) is this run's, up to
        where it runs: ``device`` says where, not what, so a run moved to another device with
        ``ehcama train --resume DIR --device D`` keeps its checkpoints."""
        if not isinstance(config, dict):
            return False
        return {**config, "device": None} == {**self.to_dict(), "device": None}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`; unknown keys are rejected with the accepted ones."""
        data = dict(data)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {', '.join(unknown)}; accepted: {', '.join(sorted(known))}")
        if isinstance(data.get("env"), dict):
            data["env"] = ReconConfig.from_dict(data["env"])
        return cls(**data)

    def with_overrides(self, overrides: dict[str, Any]) -> TrainConfig:
        """A copy with fields replaced; ``env.NAME`` keys reach the scenario."""
        top = {k: v for k, v in overrides.items() if not k.startswith("env.")}
        env = {k[4:]: v for k, v in overrides.items() if k.startswith("env.")}
        known = {f.name for f in fields(self)}
        unknown = sorted(set(top) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {', '.join(unknown)}; accepted: {', '.join(sorted(known))}")
        new_env = ReconConfig.from_dict({**self.env.to_dict(), **env}) if env else self.env
        return replace(self, env=new_env, **top)


def preset(name: str, method: str = "ehcama", num_uavs: int = 20, seed: int = 0) -> TrainConfig:
    """The configuration of a preset for a method and a team size."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {name!r}")
    env = ReconConfig(num_uavs=num_uavs)
    base = TrainConfig(method=method, preset=name, seed=seed, env=env)
    if name == "paper":
        return base
    # The departures from the paper that `quick` and `smoke` make besides their budget (the
    # README's departures table): relative positions in the HGAT encoders, float16 hidden
    # states, a smooth bound on log sigma.
    base = replace(base, relative_positions=True, hidden_dtype="float16", log_std_bound="tanh")
    if name in ("quick", "converged"):
        # The paper's learning hyper-parameters (lr, gamma, tau, alpha 2.5, minibatch 128,
        # 4 updates per 100 timeslots, 50K replay) on a budget: d = 64 and 640 episodes
        # (`converged`: until the learning curves level off, the same configuration otherwise).
        quick = replace(
            base,
            episodes=640,
            num_envs=16,
            hidden=64,
            warmup_timeslots=2_000,
            eval_every=160,
            eval_episodes=16,
            final_eval_episodes=100,
            checkpoint_every=160,
        )
        return quick if name == "quick" else replace(quick, episodes=CONVERGED_EPISODES)
    return replace(
        base,
        env=replace(env, horizon=25),
        episodes=12,
        num_envs=4,
        hidden=16,
        heads=2,
        batch_size=16,
        buffer_capacity=400,
        updates_per_timeslot=0.1,
        warmup_timeslots=100,
        rollout_length=5,
        eval_every=8,
        eval_episodes=4,
        final_eval_episodes=8,
        checkpoint_every=8,
        gif=False,
    )


# ---------------------------------------------------------------------------- what a run will do
# The rules below mirror the training loop (ehcama.train.Trainer.step and the replay's slot
# ring, ehcama.buffer); tests/test_properties.py compares them with real runs.


def run_rounds(cfg: TrainConfig) -> int:
    """Collection rounds of a run: the ``num_envs`` environments run in lockstep, so each round
    of ``env.horizon`` timeslots finishes ``num_envs`` episodes and the run stops at
    ``ceil(episodes / num_envs)`` rounds."""
    return math.ceil(cfg.episodes / cfg.num_envs)


def run_timeslots(cfg: TrainConfig) -> int:
    """Timeslots a run collects (all environments together)."""
    return run_rounds(cfg) * cfg.env.horizon * cfg.num_envs


def replay_max(cfg: TrainConfig) -> int:
    """The most timeslots the replay ever holds ready to sample: ``buffer_capacity`` rounded up
    to whole episodes, less one timeslot of each environment's episode being written (the
    successor row of its latest timeslot is not there yet)."""
    return math.ceil(cfg.buffer_capacity / cfg.env.horizon) * cfg.env.horizon - cfg.num_envs


def _eligible_steps(cfg: TrainConfig) -> tuple[int, int]:
    """(env steps after which an off-policy run pays updates, the largest replay size of the
    run): the steps with ``timeslots >= warmup_timeslots`` and at least ``batch_size`` sampleable
    timeslots in the replay."""
    T, E, B = cfg.env.horizon, cfg.num_envs, cfg.batch_size
    free = math.ceil(cfg.buffer_capacity / T) - E  # finished episodes the ring keeps beside the E being written
    first = -(-cfg.warmup_timeslots // E)  # first step whose cumulative timeslots reach the warm-up
    rounds = run_rounds(cfg)
    steady = max(-(-free // E), -(-first // T))  # from this round on, every round is the same
    total, largest, r = 0, 0, 0
    while r < rounds:
        base = min(r * E, free) * T  # sampleable rows of the finished episodes during round r
        low = max(1, -(-(B - base) // E), first - r * T)  # steps t = 1 .. T - 1 inside the round
        count = max(0, T - low)
        ends = min((r + 1) * E, free) * T  # at the round's last step the finished episodes move on
        count += int(ends >= B and (r + 1) * T >= first)
        largest = max(largest, base + E * (T - 1), ends)
        if r >= steady:  # the remaining rounds repeat this one
            return total + count * (rounds - r), largest
        total += count
        r += 1
    return total, largest


def planned_updates(cfg: TrainConfig, off_policy: bool = True) -> int:
    """Gradient updates the run of ``cfg`` will make.

    Off-policy: ``updates_per_timeslot * num_envs`` is added to a debt after every env step with
    the warm-up passed and a minibatch in the replay, and each whole unit is paid as an update.
    On-policy: one update per ``rollout_length`` env steps (a rollout runs across episode ends).
    """
    steps = run_rounds(cfg) * cfg.env.horizon
    if not off_policy:
        return steps // cfg.rollout_length
    eligible, _ = _eligible_steps(cfg)
    per_step = cfg.updates_per_timeslot * cfg.num_envs
    if eligible * per_step >= 2:
        return math.floor(eligible * per_step)  # the trainer's running float sum; exact up to rounding at integers
    debt, updates = 0.0, 0
    for _ in range(eligible):  # few updates: replay the trainer's sum, whose rounding decides 0 or 1
        debt += per_step
        while debt >= 1.0:
            updates += 1
            debt -= 1.0
    return updates


INTERVALS: tuple[str, ...] = ("eval_every", "checkpoint_every")
"""Fields that are intervals in training episodes (0: only at the end of the run)."""


def fit_intervals(cfg: TrainConfig, given: Collection[str]) -> TrainConfig:
    """``cfg`` with each interval that the user did not give (a preset's or a budget's) shortened
    to the run when it is longer: ``--episodes 100`` on a preset that evaluates every 160 then
    evaluates once, at the end. An interval the user gave (``given``) is left for
    :func:`check_trainable` to refuse."""
    fitted = {name: cfg.episodes for name in INTERVALS if name not in given and getattr(cfg, name) > cfg.episodes}
    return replace(cfg, **fitted) if fitted else cfg


def check_trainable(cfg: TrainConfig, off_policy: bool = True) -> None:
    """Refuse a config whose run could not do what it says: no periodic evaluation or checkpoint
    although one was asked for, or a learner that would never update.

    Args:
        cfg: the resolved configuration.
        off_policy: whether the method learns from the replay (False: on-policy rollouts, for
            which the replay's fields do not apply).

    Raises:
        ValueError: one line naming the fields and what would happen.
    """
    for name, what in zip(INTERVALS, ("no periodic evaluation", "no periodic checkpoint"), strict=True):
        every = getattr(cfg, name)
        if every > cfg.episodes:
            raise ValueError(
                f"TrainConfig.{name} ({every}) is longer than the run (episodes {cfg.episodes}): {what} would "
                f"happen; set {name} <= episodes, or 0 for only the one at the end"
            )
    rounds, T, E = run_rounds(cfg), cfg.env.horizon, cfg.num_envs
    run = f"episodes {cfg.episodes} in {rounds} round(s) of num_envs {E} x env.horizon {T}"
    if not off_policy:
        if cfg.rollout_length > rounds * T:
            raise ValueError(
                f"TrainConfig.rollout_length ({cfg.rollout_length}) is longer than the run: each environment "
                f"collects {rounds * T} timeslots ({run}), so the on-policy learner would never update; "
                f"lower rollout_length or raise episodes"
            )
        return
    if cfg.batch_size > replay_max(cfg):
        raise ValueError(
            f"TrainConfig.batch_size ({cfg.batch_size}) is larger than the replay: buffer_capacity "
            f"{cfg.buffer_capacity} holds at most {replay_max(cfg)} sampleable timeslots, so no minibatch "
            f"could ever be drawn; lower batch_size or raise buffer_capacity"
        )
    if cfg.warmup_timeslots > run_timeslots(cfg):
        raise ValueError(
            f"TrainConfig.warmup_timeslots ({cfg.warmup_timeslots}) is longer than the whole run: "
            f"{run_timeslots(cfg)} timeslots ({run}), so the learner would never update; lower "
            f"warmup_timeslots or raise episodes"
        )
    eligible, largest = _eligible_steps(cfg)
    if cfg.batch_size > largest:
        raise ValueError(
            f"TrainConfig.batch_size ({cfg.batch_size}) is more than the replay ever holds in this run "
            f"({largest} sampleable timeslots; {run}), so no minibatch could be drawn; lower batch_size or "
            f"raise episodes"
        )
    if planned_updates(cfg) < 1:
        raise ValueError(
            f"TrainConfig.updates_per_timeslot ({cfg.updates_per_timeslot:g}) with warmup_timeslots "
            f"{cfg.warmup_timeslots} and batch_size {cfg.batch_size} makes no update in this run: "
            f"{eligible * E} timeslots are collected after the warm-up with a minibatch in the replay "
            f"({run}); raise updates_per_timeslot or episodes, or lower warmup_timeslots"
        )
