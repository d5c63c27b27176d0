"""Check an experiment directory again: every result file against its schema, and every trial's
saved policy against the numbers its files hold (``ehcama check DIR``).

For each trial directory under ``DIR/trials`` it validates ``spec.json``, ``result.json`` and
``evals/n<N>.json``, then loads ``run/policy.pt`` (the trained actor; a peer method's saved
policy) and runs it again on the recorded evaluation episodes of each evaluated N (the same
episodes as the trial: :func:`ehcama.experiments.trial.trial_episodes`), comparing the
per-episode metrics with ``evals/n<N>.json``:

- ``exact``: every per-episode value the same to the last bit (what the machine kind that
  evaluated it gives, with one thread);
- ``close``: some episodes differ, but every metric's mean over the episodes is within
  ``tolerance`` standard errors of the recorded mean, the standard error being that of the
  difference between two independent evaluations of the same policy (sqrt(2) times the recorded
  mean's). This is what another processor gives: its matrix kernels round the last bits
  differently, and 100 steps of clipped, thresholded dynamics amplify that until some episodes
  (a deterministic actor's, often all of them) take other paths, while the run's score stays
  within its evaluation noise;
- ``differs``: beyond it (another policy, other episodes, or a change that moved the numbers).

A trial without ``policy.pt`` is listed as not checkable. The reference policies' evaluations
(``references/*.json``) are validated too.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ehcama.evaluation import METRICS

DEFAULT_TOLERANCE = 4.0
"""The largest shift of a metric's mean, in standard errors of the difference of two independent
evaluations, that counts as ``close``: 4 keeps the chance that a policy re-evaluated on another
processor is flagged by chance below 1e-4 per metric (a check of a grid makes thousands of these
comparisons), while a policy on other episodes or with other weights shifts some metric by
more."""


@dataclass
class TrialCheck:
    key: str
    status: str  # "exact", "close", "differs", "no policy", "invalid", "not evaluated"
    detail: str = ""
    evaluations: dict[int, tuple[str, float, int, int]] = field(default_factory=dict)
    """N -> (status, largest mean shift in standard errors, episodes exact, episodes)."""


def _load(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None


def eval_problem(data: Any) -> str | None:
    """What is wrong with an ``evals/n<N>.json`` (None: nothing)."""
    if not isinstance(data, dict):
        return "not an object"
    for name in ("uavs", "episodes"):
        if not isinstance(data.get(name), int) or isinstance(data.get(name), bool):
            return f"the field {name!r} must be a whole number, got {data.get(name)!r}"
    per_episode = data.get("per_episode")
    if not isinstance(per_episode, dict):
        return "lacks the field 'per_episode'"
    for m in METRICS:
        values = per_episode.get(m)
        if not isinstance(values, list) or len(values) != data["episodes"] or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in values):  # fmt: skip
            return f"per_episode[{m!r}] must be a list of {data['episodes']} numbers"
    return None


def spec_problem(data: Any) -> str | None:
    """What is wrong with a ``spec.json`` (None: nothing)."""
    from ehcama.experiments.plan import TrialSpec

    if not isinstance(data, dict):
        return "not an object"
    for name in ("method", "uavs", "seed", "config", "evals", "eval_episodes"):
        if name not in data:
            return f"lacks the field {name!r}"
    try:
        spec = TrialSpec.from_dict(data)
    except (TypeError, ValueError) as exc:
        return f"not a trial spec ({exc})"
    if len(spec.evals) != len(spec.eval_episodes):
        return "'evals' and 'eval_episodes' differ in length"
    return None


def reference_problem(data: Any) -> str | None:
    """What is wrong with a ``references/*.json`` (None: nothing)."""
    if not isinstance(data, dict):
        return "not an object"
    for name in ("policy", "uavs", "seed", "episodes", "per_episode"):
        if name not in data:
            return f"lacks the field {name!r}"
    return eval_problem(data)


def compare_values(recorded: dict[str, list[float]], fresh: dict[str, list[float]],
                   tolerance: float) -> tuple[str, float, int, int]:  # fmt: skip
    """``(status, largest mean shift in standard errors of a difference, episodes exact in every
    metric, episodes)`` of two per-episode tables (the module's statuses)."""
    shift, same = 0.0, None
    for m in METRICS:
        a, b = np.asarray(recorded[m], dtype=np.float64), np.asarray(fresh[m], dtype=np.float64)
        if a.shape != b.shape:
            return "differs", float("inf"), 0, a.size
        same = (a == b) if same is None else same & (a == b)
        error = np.sqrt(2.0) * a.std(ddof=1) / np.sqrt(a.size) if a.size > 1 else 0.0
        gap = abs(float(b.mean() - a.mean()))
        shift = max(shift, 0.0 if gap == 0 else gap / error if error > 0 else float("inf"))
    assert same is not None
    exact, episodes = int(same.sum()), int(same.size)
    return ("exact" if exact == episodes else "close" if shift <= tolerance else "differs"), shift, exact, episodes


def check_trial(trial: Path, evaluate: bool = True, uavs: Iterable[int] | None = None,
                tolerance: float = DEFAULT_TOLERANCE) -> TrialCheck:  # fmt: skip
    """Validate one trial directory and, with ``evaluate``, run its policy again at each
    evaluated N (``uavs``: only those) and compare with its files."""
    from ehcama.experiments.plan import TrialSpec
    from ehcama.experiments.trial import read_result

    key = trial.name
    try:
        spec_data = _load(trial / "spec.json")
        problem = spec_problem(spec_data)
        if problem is not None:
            raise ValueError(f"{trial / 'spec.json'}: {problem}")
        result = read_result(trial)  # raises on a schema problem
        if result is None:
            raise ValueError(f"{trial / 'result.json'}: missing or not a result")
        evals = {}
        for row in result["rows"]:
            n = int(row["eval_uavs"])
            path = trial / "evals" / f"n{n}.json"
            data = _load(path)
            problem = eval_problem(data)
            if problem is not None:
                raise ValueError(f"{path}: {problem}")
            if "per_episode" in row and row["per_episode"] != data["per_episode"]:
                raise ValueError(f"{trial / 'result.json'}: its row at N = {n} differs from {path}")
            evals[n] = data
    except ValueError as exc:
        return TrialCheck(key, "invalid", str(exc))
    if not evaluate:
        return TrialCheck(key, "not evaluated", "the files are valid")
    if not (trial / "run" / "policy.pt").is_file():
        return TrialCheck(key, "no policy", "run/policy.pt is missing: the files are valid, the numbers cannot be checked")
    from ehcama.experiments.trial import _evaluate

    spec = TrialSpec.from_dict(spec_data)
    wanted = set(uavs) if uavs is not None else None
    check = TrialCheck(key, "exact")
    import torch

    from ehcama.train import use_threads

    previous = torch.get_num_threads()
    use_threads(1)  # as the trials evaluate: one thread, so that this machine's numbers are reproducible
    for n, data in sorted(evals.items()):
        if wanted is not None and n not in wanted:
            continue
        try:
            fresh = _evaluate(spec, trial / "run", n, int(data["episodes"]), torch.device("cpu"))
        except (ValueError, RuntimeError, OSError) as exc:
            torch.set_num_threads(previous)
            return TrialCheck(key, "invalid", f"its policy cannot be evaluated at N = {n}: {str(exc).splitlines()[0]}")
        check.evaluations[n] = compare_values(data["per_episode"], fresh["per_episode"], tolerance)
    torch.set_num_threads(previous)
    statuses = [e[0] for e in check.evaluations.values()]
    if not statuses:
        return TrialCheck(key, "not evaluated", "no evaluated N among those asked for")
    check.status = "differs" if "differs" in statuses else "close" if "close" in statuses else "exact"
    check.detail = "; ".join(f"N = {n}: {s}, {e} of {k} episodes exact, means within {d:.2f} standard errors"
                             for n, (s, d, e, k) in check.evaluations.items())  # fmt: skip
    return check


def check_directory(out: Path, evaluate: bool = True, uavs: Iterable[int] | None = None,
                    tolerance: float = DEFAULT_TOLERANCE, echo: Callable[[str], None] | None = None,
                    only: Iterable[str] | None = None) -> list[TrialCheck]:  # fmt: skip
    """:func:`check_trial` of every trial of ``out`` (``only``: those whose key starts with one
    of them), and the reference files' schema; ``echo`` gets one line per trial as it is done."""
    out = Path(out)
    trials = sorted(p for p in (out / "trials").glob("*") if p.is_dir())
    if not trials:
        raise ValueError(f"{out} holds no trial directories (trials/*)")
    prefixes = tuple(only) if only else None
    checks = []
    for path in sorted((out / "references").glob("*.json")):
        try:
            problem = reference_problem(_load(path))
        except ValueError as exc:
            problem = str(exc)
        if problem is not None:
            checks.append(TrialCheck(f"references/{path.name}", "invalid", f"{path}: {problem}"))
            if echo:
                echo(f"invalid  references/{path.name}: {problem}")
    for trial in trials:
        if prefixes is not None and not trial.name.startswith(prefixes):
            continue
        c = check_trial(trial, evaluate, uavs, tolerance)
        checks.append(c)
        if echo:
            echo(f"{c.status:<13} {c.key}: {c.detail}")
    return checks
