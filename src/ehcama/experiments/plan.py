"""The paper's experiments (the paper's Section 5) as grids of trials.

A *trial* is one training run (method, team size N, seed, resolved :class:`TrainConfig`) plus the
team sizes it is evaluated at. Its key is derived from the training config, so two experiments
that need the same training run share one trial directory: ``transfer`` reuses the runs of
``scalability`` trained into the same ``--out``, and ``ablation`` reuses EHCAMA's and DHCAMA's
runs at N = 20. A trial that is asked for more evaluations than it has only runs those.

Presets (the per-run budget of ``quick`` is smaller than ``ehcama train --preset quick``, so
that the whole scalability grid fits a 2-core CPU):

- ``paper``: the paper's training preset per run, 5 seeds (3 for the ablation), 10K evaluation
  episodes per point (1K at the large teams); GPU or cluster scale.
- ``quick``: the ``quick`` training preset at 120 training episodes per run (1K warm-up
  timeslots, the paper's value) and minibatches of 64 timeslots (the paper's 128 halved: the
  updates dominate a run's time), 2 seeds (3 for the ablation), 32 evaluation episodes per point
  and one at the large teams (one episode of 100 to 1000 UAVs already averages over many UAVs;
  DHCAMA's swarm gathers, so its graphs at 1000 UAVs are near complete and an episode costs
  about two minutes); in transfer, the reference runs trained at each other N use the first seed only
  (the transferred policies use both), so that transfer alone fits its time.
- ``converged``: the ``converged`` training preset (``quick`` trained until the learning curves
  level off; ``docs/converged-curves.md``), 100 evaluation episodes per point (4 at the large
  teams). Only N = 20 has every method, 5 seeds (the peers 3); N = 50 trains EHCAMA, DHCAMA, HAMA
  and SAC with 3 seeds; transfer evaluates the N = 20 policies at 10 to 1000 UAVs, next to the
  N = 50 ones trained there. Several hours of 2 cores: run it in pieces (``--methods``,
  ``--seeds``, ``--uavs``) into one ``--out``; the whole plan then skips what is finished, and
  each piece's result files cover every piece run there (:func:`merge_plans`).
- ``smoke``: the ``smoke`` training preset, N in {4, 6}, transfer to 12, one seed (two for the
  ablation band); seconds per trial, for tests.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from typing import Any

from ehcama.algos import METHODS, get_method
from ehcama.config import PRESETS, TrainConfig, check_trainable, fit_intervals, preset
from ehcama.experiments.peers import PEERS, is_peer
from ehcama.train import is_off_policy

EXPERIMENTS: tuple[str, ...] = ("scalability", "transfer", "ablation")

DEFAULT_METHODS: dict[str, tuple[str, ...]] = {
    "scalability": ("ehcama", "dhcama", "ddpg", "sac", "hama", "maddpg"),
    "transfer": ("ehcama", "dhcama", "hama"),
    "ablation": ("ehcama", "dhcama", "variant-a", "variant-b"),
}
"""The methods of Figures 4, 5 and 6."""


@dataclass(frozen=True)
class Budget:
    """What a preset of the experiments costs: seeds, team sizes and evaluation episodes."""

    seeds: tuple[int, ...]
    ablation_seeds: tuple[int, ...]
    uavs: tuple[int, ...]
    """Team sizes trained at (scalability) and compared against in transfer."""
    large: tuple[int, ...]
    """Team sizes beyond the paper that transfer evaluates at (never trained at)."""
    transfer_from: int
    """The team size the transferred models are trained at (paper: 20); also the ablation's N."""
    eval_episodes: int
    large_eval_episodes: int
    overrides: dict[str, Any] = field(default_factory=dict)
    """TrainConfig fields replaced in the training preset of the same name."""
    native_seeds: int | None = None
    """transfer: how many of the seeds (the first ones) the runs trained at each other N use,
    the reference lines next to the transferred policies (None: all of them)."""
    only: dict[int, tuple[str, ...]] = field(default_factory=dict)
    """Team sizes at which only these methods are trained (an empty tuple: none; transfer still
    evaluates there); a team size not named trains every method of the plan."""
    seed_count: dict[int | str, int] = field(default_factory=dict)
    """A team size or a method that uses only the first this many of the seeds."""
    extra_methods: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """Methods an experiment runs besides its default ones (DEFAULT_METHODS)."""

    def trains(self, method: str, uavs: int, seeds: tuple[int, ...]) -> tuple[int, ...]:
        """The seeds of ``seeds`` that train ``method`` at ``uavs`` UAVs (none: not trained
        there). A seed count keeps the first seeds of the budget's own list, whatever ``seeds``
        holds, so that a piece of the grid run with ``--seeds`` never trains outside the grid."""
        if uavs in self.only and method not in self.only[uavs]:
            return ()
        counts = [self.seed_count[k] for k in (uavs, method) if k in self.seed_count]
        if not counts:
            return seeds
        allowed = set(self.seeds[: min(counts)])
        return tuple(s for s in seeds if s in allowed)


BUDGETS: dict[str, Budget] = {
    "paper": Budget(
        seeds=(0, 1, 2, 3, 4), ablation_seeds=(0, 1, 2), uavs=(10, 20, 30, 40, 50),
        large=(100, 200, 500, 1000), transfer_from=20, eval_episodes=10_000, large_eval_episodes=1_000,
        overrides={"eval_every": 1_000, "eval_episodes": 50, "final_eval_episodes": 100, "gif": False},
    ),
    "quick": Budget(
        seeds=(0, 1), ablation_seeds=(0, 1, 2), uavs=(10, 20, 30, 40, 50),
        large=(100, 200, 500, 1000), transfer_from=20, eval_episodes=32, large_eval_episodes=1,
        overrides={"episodes": 120, "warmup_timeslots": 1_000, "batch_size": 64, "eval_every": 20, "eval_episodes": 16,
                   "final_eval_episodes": 16, "checkpoint_every": 40, "gif": False},
        native_seeds=1,
    ),
    "converged": Budget(
        seeds=(0, 1, 2, 3, 4), ablation_seeds=(0, 1, 2, 3, 4), uavs=(10, 20, 30, 50),
        large=(100, 200, 500, 1000), transfer_from=20, eval_episodes=100, large_eval_episodes=4,
        overrides={"eval_episodes": 16, "final_eval_episodes": 16, "gif": False},
        only={10: (), 30: (), 50: ("ehcama", "dhcama", "hama", "sac")},
        seed_count={50: 3, **{peer: 3 for peer in PEERS}},
        extra_methods={"scalability": tuple(PEERS)},
    ),
    "smoke": Budget(
        seeds=(0,), ablation_seeds=(0, 1), uavs=(4, 6), large=(12,), transfer_from=4,
        eval_episodes=4, large_eval_episodes=2, overrides={"eval_every": 4, "checkpoint_every": 4},
    ),
}  # fmt: skip


def config_digest(config: dict[str, Any]) -> str:
    """8 hex digits that change with any value of a config dict (a trial's key, a cached file's name)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:8]


@dataclass(frozen=True)
class TrialSpec:
    """One training run and the team sizes its policy is evaluated at."""

    method: str
    uavs: int
    seed: int
    config: dict[str, Any]
    """The resolved TrainConfig (``TrainConfig.to_dict``); threads and device are chosen where
    the trial runs, not here, so a trial is the same trial on any machine."""
    evals: tuple[int, ...]
    eval_episodes: tuple[int, ...]
    """Evaluation episodes at each of ``evals``."""

    @property
    def key(self) -> str:
        return f"{self.method}-n{self.uavs}-s{self.seed}-{config_digest(self.config)}"

    def train_config(self) -> TrainConfig:
        """The training config (for a peer method: its scenario, seed and budget)."""
        if is_peer(self.method):
            from ehcama.experiments.peers import base_config

            return base_config(self.config)
        return TrainConfig.from_dict(self.config)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "uavs": self.uavs, "seed": self.seed, "config": self.config,
                "evals": list(self.evals), "eval_episodes": list(self.eval_episodes)}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrialSpec:
        return cls(data["method"], int(data["uavs"]), int(data["seed"]), data["config"],
                   tuple(int(n) for n in data["evals"]), tuple(int(e) for e in data["eval_episodes"]))  # fmt: skip


@dataclass(frozen=True)
class ExperimentPlan:
    """The trials of one experiment and what its results and figure are made of."""

    experiment: str
    preset: str
    methods: tuple[str, ...]
    uavs: tuple[int, ...]
    large: tuple[int, ...]
    seeds: tuple[int, ...]
    transfer_from: int
    trials: tuple[TrialSpec, ...]
    overrides: dict[str, Any] = field(default_factory=dict)
    """The ``--set`` fields every trial's config takes (already in the trials' configs)."""

    def to_dict(self) -> dict[str, Any]:
        return {"experiment": self.experiment, "preset": self.preset, "methods": list(self.methods),
                "uavs": list(self.uavs), "large": list(self.large), "seeds": list(self.seeds),
                "transfer_from": self.transfer_from, "overrides": dict(self.overrides),
                "trials": [t.key for t in self.trials]}  # fmt: skip


def _ints(name: str, values: Any, low: int) -> tuple[int, ...]:
    out = tuple(values)
    if not out or any(isinstance(v, bool) or not isinstance(v, int) or v < low for v in out):
        raise ValueError(f"{name} must be a non-empty list of integers >= {low}, got {','.join(map(str, out)) or 'nothing'}")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} lists a value twice: {','.join(map(str, out))}")
    return out


def train_config(preset_name: str, method: str, uavs: int, seed: int, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The training config of one trial: the training preset with the experiment budget's
    overrides, then the user's."""
    cfg = preset(preset_name, method=method, num_uavs=uavs, seed=seed)
    cfg = cfg.with_overrides(BUDGETS[preset_name].overrides)
    cfg = fit_intervals(cfg.with_overrides(overrides), overrides) if overrides else cfg
    check_trainable(cfg, off_policy=is_off_policy(method))  # refused before any trial starts
    return cfg


def make_plan(
    experiment: str,
    preset_name: str = "quick",
    methods: tuple[str, ...] | None = None,
    uavs: tuple[int, ...] | None = None,
    large: tuple[int, ...] | None = None,
    seeds: tuple[int, ...] | None = None,
    transfer_from: int | None = None,
    overrides: dict[str, Any] | None = None,
    strict: bool = True,
) -> ExperimentPlan:
    """The trials of ``experiment`` at ``preset_name``; ``None`` takes the preset's value.

    ``strict=False`` drops, instead of refusing, what the options name and the budget does not
    train (a method at a team size where the budget trains others): :func:`merge_plans` builds
    the union of pieces that were each valid on their own.

    Raises:
        ValueError: one line naming the bad option and the accepted values.
    """
    if experiment not in EXPERIMENTS:
        raise ValueError(f"experiment must be one of {', '.join(EXPERIMENTS)}, got {experiment!r}")
    if preset_name not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {preset_name!r}")
    fixed = sorted(set(overrides or {}) & {"method", "seed", "preset", "env.num_uavs"})
    if fixed:
        raise ValueError(f"--set {', '.join(fixed)}: the grid sets these itself; use --methods, --seeds and --uavs")
    if experiment != "transfer" and large is not None:
        raise ValueError("--large applies to transfer only")
    if experiment == "scalability" and transfer_from is not None:
        raise ValueError("--transfer-from applies to transfer and ablation only")
    if experiment == "ablation" and uavs is not None:
        raise ValueError("ablation runs at one team size: give it with --transfer-from, not --uavs")
    budget = BUDGETS[preset_name]
    given_methods, given_uavs = bool(methods), uavs is not None
    methods = tuple(methods) if methods else DEFAULT_METHODS[experiment] + budget.extra_methods.get(experiment, ())
    for m in methods:
        if m not in METHODS and not is_peer(m):
            raise ValueError(f"unknown method {m!r}; accepted: {', '.join(METHODS)} and the peers {', '.join(PEERS)}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"methods lists a method twice: {','.join(methods)}")
    if experiment == "transfer":
        peers = [m for m in methods if is_peer(m)]
        if peers:
            raise ValueError(f"{', '.join(peers)}: the peer methods run only at their trained team size; "
                             f"transfer accepts parameter-sharing methods: {', '.join(m for m in METHODS if get_method(m).sharing)}")
        fixed = [m for m in methods if not get_method(m).sharing]
        if fixed:
            raise ValueError(f"{', '.join(fixed)} has one network per UAV and cannot run at another team size; "
                             f"transfer accepts parameter-sharing methods: {', '.join(m for m in METHODS if get_method(m).sharing)}")
    default_seeds = budget.ablation_seeds if experiment == "ablation" else budget.seeds
    seeds = _ints("seeds", seeds if seeds is not None else default_seeds, 0)
    uavs = _ints("uavs", uavs if uavs is not None else budget.uavs, 1)
    large = _ints("large", large if large is not None else budget.large, 1) if experiment == "transfer" else ()
    source = transfer_from if transfer_from is not None else budget.transfer_from
    _ints("transfer-from", (source,), 1)
    if experiment == "ablation":
        uavs = (source,)

    def spec(method: str, n: int, seed: int, evals: tuple[int, ...]) -> TrialSpec:
        # a peer trial takes the scenario, seed and budget of a flat-observation method's config
        cfg = train_config(preset_name, "sac" if is_peer(method) else method, n, seed, overrides)
        config = {**cfg.to_dict(), "method": method} if is_peer(method) else cfg.to_dict()
        episodes = tuple(budget.large_eval_episodes if e in large and e not in uavs else budget.eval_episodes for e in evals)
        return TrialSpec(method, n, seed, config, evals, episodes)

    trials: list[TrialSpec] = []
    native = seeds[: budget.native_seeds] if budget.native_seeds else seeds
    for method in methods:
        for seed in seeds:
            if experiment == "transfer":
                targets = tuple(sorted({source, *uavs, *large}))
                trials.append(spec(method, source, seed, targets))
                if seed in native:
                    trials += [spec(method, n, seed, (n,)) for n in uavs if n != source and seed in budget.trains(method, n, seeds)]
            else:
                trials += [spec(method, n, seed, (n,)) for n in uavs if seed in budget.trains(method, n, seeds)]
    # What the user named and the budget does not train is refused, not dropped: a team size with
    # no trial, a method named with --methods, and any method of an ablation or transfer at its
    # source N (the budget's own team sizes are filtered silently: that is the budget's grid).
    trained = {(t.method, t.uavs) for t in trials}
    if experiment == "scalability":
        named = uavs if given_uavs else ()
        missing = [(m, n) for n in named for m in methods
                   if (m, n) not in trained and (given_methods or not any(k == n for _, k in trained))]  # fmt: skip
    else:  # ablation and transfer train at the source N only (transfer's other N are evaluations)
        missing = [(m, source) for m in methods if (m, source) not in trained] if transfer_from is not None else []
    if missing and strict:
        at = "; ".join(f"at N = {n} it trains {', '.join(budget.only[n]) or 'nothing'}" for n in sorted({n for _, n in missing}) if n in budget.only)
        raise ValueError(f"the {preset_name} budget does not train {', '.join(f'{m} at N = {n}' for m, n in missing)} "
                         f"({at or 'with these seeds'}); choose other --methods, --uavs, --transfer-from or --seeds")
    return ExperimentPlan(experiment, preset_name, methods, uavs, large, seeds, source, tuple(trials), dict(overrides or {}))


def _union(new: tuple[Any, ...], recorded: tuple[Any, ...]) -> tuple[Any, ...]:
    """Both tuples' values once each: in ``new``'s order when it holds all of ``recorded``, else
    in ``recorded``'s followed by what only ``new`` has (a piece adds to the end of the tables)."""
    base, rest = (new, recorded) if set(new) >= set(recorded) else (recorded, new)
    return (*base, *(v for v in rest if v not in base))


def merge_plans(recorded: dict[str, Any], plan: ExperimentPlan) -> ExperimentPlan | None:
    """The plan of everything an experiment has run into one directory: ``plan`` and
    ``recorded`` (an earlier plan of the same experiment there, as :meth:`ExperimentPlan.to_dict`
    wrote it in the experiment's record) merged, so that a grid run in pieces (``--methods``,
    ``--uavs``, ``--seeds``) has result files of the whole grid after each piece.

    The recorded plan is rebuilt from its own methods, team sizes and seeds under ``plan``'s
    preset and ``--set`` overrides; its trials must be the recorded ones (the same keys). The
    merged plan holds the trials of both, each once, evaluated at every team size either asks
    of it, ordered by method (the union of both plans' methods), seed and team size. None when
    the two are not pieces of one grid: another experiment, preset or transfer source, other
    overrides (the rebuilt keys are then not the recorded ones), or a record that is not a plan.
    """
    try:
        same = (recorded["experiment"], recorded["preset"], int(recorded["transfer_from"])) == (
            plan.experiment, plan.preset, plan.transfer_from)  # fmt: skip
        methods, keys = tuple(str(m) for m in recorded["methods"]), {str(k) for k in recorded["trials"]}
        uavs, large, seeds = (tuple(int(v) for v in recorded[k]) for k in ("uavs", "large", "seeds"))
    except (KeyError, TypeError, ValueError):
        return None
    if not same:
        return None
    try:
        old = make_plan(
            plan.experiment, plan.preset, methods=methods, uavs=None if plan.experiment == "ablation" else uavs,
            large=large if plan.experiment == "transfer" else None, seeds=seeds,
            transfer_from=None if plan.experiment == "scalability" else plan.transfer_from,
            overrides=plan.overrides or None, strict=False,
        )  # fmt: skip
    except ValueError:  # e.g. a method no longer registered
        return None
    trials = {t.key: t for t in old.trials if t.key in keys}
    if set(trials) != keys:
        return None
    for t in plan.trials:
        if t.key in trials:  # asked by both: every evaluation either asks (this plan's episodes where both ask one)
            episodes = {**dict(zip(trials[t.key].evals, trials[t.key].eval_episodes, strict=True)),
                        **dict(zip(t.evals, t.eval_episodes, strict=True))}  # fmt: skip
            t = replace(t, evals=tuple(sorted(episodes)), eval_episodes=tuple(episodes[n] for n in sorted(episodes)))
        trials[t.key] = t
    methods = _union(plan.methods, methods)
    order = {m: i for i, m in enumerate(methods)}
    return ExperimentPlan(plan.experiment, plan.preset, methods, _union(plan.uavs, uavs), _union(plan.large, large),
                          _union(plan.seeds, seeds), plan.transfer_from,
                          tuple(sorted(trials.values(), key=lambda t: (order[t.method], t.seed, t.uavs))), dict(plan.overrides))  # fmt: skip
