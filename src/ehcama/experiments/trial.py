"""One trial of an experiment: train (or resume, or reuse) a run, then evaluate it at each team size.

A trial directory holds::

    spec.json          the TrialSpec it last finished (before it first finishes: the one it is
                       being trained for; a later run that fails leaves it as it was)
    run/               an ordinary run directory (``ehcama train``'s layout: config, logs,
                       metrics, checkpoints, eval.json, policy.pt: the trained actor, which
                       evaluates the trial at any N once its checkpoints are gone)
    evals/n<N>.json    the policy evaluated on fresh episodes at N UAVs
    result.json        the rows and the learning curve of every evaluation done so far

Every file is written atomically and each step is skipped when its output exists, so a trial
killed at any point continues from its last checkpoint (or its last finished evaluation) when
it runs again, and a finished trial costs nothing.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ehcama.evaluation import METRICS, run_episodes
from ehcama.experiments.peers import is_peer, load_peer_controller, train_peer
from ehcama.experiments.plan import TrialSpec
from ehcama.io import atomic_write_json
from ehcama.locks import DirectoryLock
from ehcama.train import EVAL_SEED_OFFSET, resume, train, use_threads

log = logging.getLogger("ehcama.experiments")

TRIAL_LOCK_WAIT_S = 120.0
"""How long a trial waits for the process that holds its directory (see :func:`trial_lock`)."""

TRIAL_IN_USE_ADVICE = "run the experiment again once it has ended"

ROW_FIELDS: tuple[str, ...] = (
    "method", "trained_uavs", "eval_uavs", "seed", *METRICS,
    "train_episodes", "train_wall_s", "eval_episodes", "eval_wall_s",
)  # fmt: skip
"""Columns of a results CSV: one row per (method, trained N, evaluated N, seed)."""

CURVE_FIELDS: tuple[str, ...] = ("method", "uavs", "seed", "episode", *METRICS)
"""Columns of a learning-curve CSV: the periodic mean-action evaluations of a run."""


def result_path(trial_dir: Path) -> Path:
    return Path(trial_dir) / "result.json"


def read_result(trial_dir: Path) -> dict[str, Any] | None:
    """The result of a trial directory, or None when it has none (or an unreadable one).

    Raises:
        ValueError: the file is valid JSON but not a result (a field missing or of the wrong
            type, as a bad merge or a hand edit leaves it): one line naming the file and the
            field, so that the directory is refused as a whole rather than read in part.
    """
    path = result_path(trial_dir)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, OSError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        return None
    problem = result_problem(data)
    if problem is not None:
        raise ValueError(f"{path}: {problem}; nothing was changed: restore the file from version control, "
                         "or delete the trial directory to train it again")  # fmt: skip
    return data


_INT_FIELDS = ("trained_uavs", "eval_uavs", "seed", "train_episodes", "eval_episodes")


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def row_problem(row: Any, where: str) -> str | None:
    """What is wrong with one row of a result (None: nothing): every field of ``ROW_FIELDS``,
    the method a string, the team sizes, seed and episode counts whole numbers, the metrics and
    wall times numbers; ``per_episode``, where present, one list of numbers per metric with one
    value per evaluation episode."""
    if not isinstance(row, dict):
        return f"{where} is not an object"
    for name in ROW_FIELDS:
        if name not in row:
            return f"{where} lacks the field {name!r}"
        value = row[name]
        ok = (isinstance(value, str) if name == "method" else
              (_number(value) and float(value).is_integer()) if name in _INT_FIELDS else _number(value))  # fmt: skip
        if not ok:
            kind = "a string" if name == "method" else "a whole number" if name in _INT_FIELDS else "a number"
            return f"{where}: the field {name!r} must be {kind}, got {value!r}"
    per_episode = row.get("per_episode")
    if per_episode is not None:
        if not isinstance(per_episode, dict):
            return f"{where}: the field 'per_episode' must be an object of metric lists"
        for m in METRICS:
            values = per_episode.get(m)
            if not isinstance(values, list) or not all(_number(v) for v in values):
                return f"{where}: per_episode[{m!r}] must be a list of numbers"
            if len(values) != int(row["eval_episodes"]):
                return f"{where}: per_episode[{m!r}] holds {len(values)} values for {int(row['eval_episodes'])} episodes"
    return None


def result_problem(data: dict[str, Any]) -> str | None:
    """What is wrong with a result (None: nothing): its rows (:func:`row_problem`) and its
    learning curve (every field of ``CURVE_FIELDS``, numbers but the method)."""
    for i, row in enumerate(data["rows"]):
        problem = row_problem(row, f"rows[{i}]")
        if problem is not None:
            return problem
    curve = data.get("curve", [])
    if not isinstance(curve, list):
        return "the field 'curve' must be a list"
    for i, point in enumerate(curve):
        if not isinstance(point, dict):
            return f"curve[{i}] is not an object"
        for name in CURVE_FIELDS:
            if name not in point:
                return f"curve[{i}] lacks the field {name!r}"
            if not (isinstance(point[name], str) if name == "method" else _number(point[name])):
                return f"curve[{i}]: the field {name!r} must be {'a string' if name == 'method' else 'a number'}, got {point[name]!r}"
    return None


def is_finished(spec: TrialSpec, trial_dir: Path) -> bool:
    """True when the trial directory already holds every evaluation ``spec`` asks for."""
    result = read_result(trial_dir)
    if result is None:
        return False
    done = {(int(r["eval_uavs"]), int(r["eval_episodes"])) for r in result["rows"]}
    return all((n, e) in done for n, e in zip(spec.evals, spec.eval_episodes, strict=True))


def _train(spec: TrialSpec, run_dir: Path) -> dict[str, Any]:
    """Train the run, resume it from its last checkpoint, or reuse it when it is finished."""
    if is_peer(spec.method):
        return train_peer(spec.method, spec.config, run_dir)
    # a thread count the config asks for (--set threads=N), else the trial's (execute_trial's)
    threads = spec.train_config().threads or torch.get_num_threads()
    if (run_dir / "config.json").is_file():
        return resume(run_dir, progress=False, threads=threads)
    return train(spec.train_config(), run_dir, progress=False, threads=threads)


def _curve(spec: TrialSpec, run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "eval.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["mode"] == "mean"]
    return [{"method": spec.method, "uavs": spec.uavs, "seed": spec.seed, "episode": int(float(r["episode"])),
             **{m: float(r[m]) for m in METRICS}} for r in rows]  # fmt: skip


def trial_episodes(policy: Any, scenario: Any, episodes: int, seed: int, device: torch.device | None = None) -> dict[str, np.ndarray]:
    """``policy`` on the evaluation episodes of a trial of ``seed`` (``run_episodes``' per-episode
    metrics): episodes 0 to ``episodes - 1`` of ``seed + EVAL_SEED_OFFSET``, the run's own
    evaluation episodes, so that every method (and every reference policy) at a seed sees the same
    PoI layouts and starts. At most 64 envs at a time, fewer at large N to bound the memory (a swarm
    that gathers makes the observation graph's edge list grow as N^2 per env); episode k does not
    depend on the width."""
    width = max(1, min(episodes, 64, 2048 // scenario.num_uavs))
    on = {} if device is None else {"device": device}  # None: run_episodes' own default
    return run_episodes(policy, scenario, episodes, seed=seed + EVAL_SEED_OFFSET, num_envs=width, **on)


def _evaluate(spec: TrialSpec, run_dir: Path, uavs: int, episodes: int, device: torch.device) -> dict[str, Any]:
    from ehcama.agent import NoTrainedPolicy, load_controller

    controller: Any
    if is_peer(spec.method):
        cfg, controller, _ = load_peer_controller(run_dir, device=device)
    else:
        try:
            cfg, controller = load_controller(run_dir, deterministic=True, seed=spec.seed, device=device)
        except NoTrainedPolicy as exc:
            # a trial finished before runs wrote policy.pt, whose checkpoints stayed on another
            # machine: its rows stand, but it cannot be evaluated at a new N without training again
            raise ValueError(f"{exc}: it cannot be evaluated at {uavs} UAVs; delete {run_dir.parent} to train it again") from None
    scenario = replace(cfg.env, num_uavs=uavs)
    start = time.perf_counter()
    per_episode = trial_episodes(controller, scenario, episodes, spec.seed, device)
    return {"uavs": uavs, "episodes": episodes, "wall_s": round(time.perf_counter() - start, 2),
            **{m: float(np.mean(per_episode[m])) for m in METRICS},
            "per_episode": {m: [float(v) for v in per_episode[m]] for m in METRICS}}  # fmt: skip


def execute_trial(spec: TrialSpec, trial_dir: Path, threads: int = 0, wait: float = TRIAL_LOCK_WAIT_S) -> dict[str, Any]:
    """Run what is missing of ``spec`` in ``trial_dir`` and return its result (also written to
    ``result.json``): ``{"key", "rows": [ROW_FIELDS dicts], "curve": [CURVE_FIELDS dicts]}``.

    ``threads`` sets torch's intra-op threads for the trial (0: one, see
    :func:`ehcama.train.use_threads`) and restores them after, so that a trial run in the
    caller's process leaves its numerics unchanged. The trial
    directory's lock is held throughout (see :func:`trial_lock`; ``wait`` seconds to get it), and
    the run's own lock while it trains, both in the process that runs the trial."""
    trial_dir = Path(trial_dir)
    try:
        trial_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot write the trial directory {trial_dir}: {exc.strerror}") from None
    previous = torch.get_num_threads()
    use_threads(threads)
    try:
        with trial_lock(trial_dir, wait):
            return _execute(spec, trial_dir)
    finally:
        torch.set_num_threads(previous)


def trial_lock(trial_dir: Path, wait: float = TRIAL_LOCK_WAIT_S) -> DirectoryLock:
    """The held lock of a trial directory (its owner trains and evaluates it), taken within
    ``wait`` seconds.

    Only one driver runs an experiment directory at a time, so the trial lock is held elsewhere
    only by a worker that outlived its driver (killed; Ray ends its workers within seconds) or a
    first attempt that still runs when Ray retries a trial: waiting for it, then continuing from
    what it left (its checkpoint, its result), never trains a trial twice.

    Raises:
        ehcama.locks.DirectoryInUse: still held after ``wait`` seconds.
    """
    return DirectoryLock(trial_dir, "trial directory", advice=TRIAL_IN_USE_ADVICE).acquire(wait=wait)


def _execute(spec: TrialSpec, trial_dir: Path) -> dict[str, Any]:
    (trial_dir / "evals").mkdir(parents=True, exist_ok=True)
    if not (trial_dir / "spec.json").is_file():  # a new trial says what it is being trained for
        atomic_write_json(trial_dir / "spec.json", spec.to_dict())
    run_dir = trial_dir / "run"
    trained = _train(spec, run_dir)
    from ehcama.agent import read_run_config
    from ehcama.envs import resolve_device

    # evaluated where the run now lives: `ehcama train --resume RUN --device D` may have moved it
    device = resolve_device(spec.train_config().device if is_peer(spec.method) else read_run_config(run_dir).device)
    rows = []
    for uavs, episodes in zip(spec.evals, spec.eval_episodes, strict=True):
        path = trial_dir / "evals" / f"n{uavs}.json"
        ev = json.loads(path.read_text()) if path.is_file() else None
        if ev is None or ev.get("episodes") != episodes:
            ev = _evaluate(spec, run_dir, uavs, episodes, device)
            atomic_write_json(path, ev)
        rows.append({"method": spec.method, "trained_uavs": spec.uavs, "eval_uavs": uavs, "seed": spec.seed,
                     **{m: ev[m] for m in METRICS}, "train_episodes": trained["train_episodes"],
                     "train_wall_s": trained["train_wall_s"], "eval_episodes": episodes, "eval_wall_s": ev["wall_s"],
                     # the per-episode values travel with the result, so that a driver without the trial
                     # directory (a cluster without shared storage) still has them
                     **({"per_episode": ev["per_episode"]} if "per_episode" in ev else {})})  # fmt: skip
    previous = read_result(trial_dir)
    if previous is not None:  # keep the evaluations an earlier experiment asked this trial for
        rows = merge_rows(previous["rows"], rows)
    result = {"key": spec.key, "rows": rows, "curve": _curve(spec, run_dir)}
    atomic_write_json(result_path(trial_dir), result)
    atomic_write_json(trial_dir / "spec.json", spec.to_dict())  # what it has now finished
    return result


def backfill_policies(plan: Any, out: Path) -> list[str]:
    """Write ``policy.pt`` for the plan's finished trials in ``out`` that have their final
    checkpoint but no policy (trained before runs wrote it), so that the committed small files
    of a trial keep its policy; returns their keys. A trial held by another process, or whose
    checkpoint is not its final one, is left as it is (and logged)."""
    from ehcama.agent import POLICY_FILE, export_policy
    from ehcama.experiments.runner import trial_dir
    from ehcama.locks import DirectoryInUse

    written = []
    for spec in plan.trials:
        path = trial_dir(out, spec)
        run = path / "run"
        if is_peer(spec.method) or (run / POLICY_FILE).is_file() or not (run / "checkpoints" / "last.pt").is_file():
            continue  # (export_policy checks the rest: finished, final checkpoint)
        try:
            with trial_lock(path, wait=0):
                if export_policy(run):
                    written.append(spec.key)
        except (ValueError, DirectoryInUse) as exc:
            log.warning("%s: policy.pt not written: %s", spec.key, exc)
    return written


def merge_rows(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of both, one per evaluated N, the new row where both have one."""
    by_n = {int(r["eval_uavs"]): r for r in old}
    by_n.update({int(r["eval_uavs"]): r for r in new})
    return [by_n[n] for n in sorted(by_n)]


def store_result(trial_dir: Path, result: dict[str, Any], wait: float = TRIAL_LOCK_WAIT_S) -> None:
    """Merge a result that came back from a trial run elsewhere (a cluster node without shared
    storage) into this trial directory's."""
    Path(trial_dir).mkdir(parents=True, exist_ok=True)
    with trial_lock(Path(trial_dir), wait):
        existing = read_result(trial_dir)
        if existing is not None:
            result = {**result, "rows": merge_rows(existing["rows"], result["rows"])}
            if existing == result:
                return
        atomic_write_json(result_path(trial_dir), result)
