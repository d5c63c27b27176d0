"""The result files of an experiment, assembled from its trial directories.

``<experiment>.csv``   tidy rows: method, trained N, evaluated N, seed, the five metrics,
                       training episodes and wall time, evaluation episodes and wall time
``<experiment>.md``    means over seeds with 95% bootstrap intervals, and CFE as a method x N table (scalability, transfer);
                       the reference policies (random, heuristic) on the same episodes beside them
                       (:mod:`.references`)
``ablation_curves.csv`` (ablation only) CFE and the other metrics of the periodic evaluations
                       against training episodes, per method and seed
``marl_eval.json``     every evaluation in marl-eval's format (environment -> task -> algorithm
                       -> seed -> step), to pool with other BenchMARL / marl-eval studies; one
                       file for the directory: each experiment merges its entries into it

Peer methods (``benchmarl-*``, :mod:`.peers`) are rows like any other, marked "(peer)" in the
Markdown tables.
"""

from __future__ import annotations

import csv
import io
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ehcama.evaluation import METRICS
from ehcama.experiments.peers import is_peer
from ehcama.experiments.plan import ExperimentPlan
from ehcama.experiments.references import REFERENCE_POLICIES, reference_label, reference_rows
from ehcama.experiments.rlstats import LEARNED_RULE_SHORT
from ehcama.experiments.runner import trial_dir
from ehcama.experiments.trial import CURVE_FIELDS, ROW_FIELDS, is_finished, read_result
from ehcama.io import atomic_write_text
from ehcama.stats import bootstrap_ci

TABLE_METRICS: tuple[str, ...] = ("cfe", "coverage", "fairness", "energy", "return")


def collect(plan: ExperimentPlan, out: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[str], list[str]]:
    """(rows, curve rows, keys of the trials without every evaluation the plan asks, keys of
    those among them with some rows) of the plan's trials in ``out``; the rows of incomplete
    trials are still returned."""
    rows, curves, missing, partial = [], [], [], []
    for spec in plan.trials:
        result = read_result(trial_dir(out, spec))
        if not is_finished(spec, trial_dir(out, spec)):
            missing.append(spec.key)
            if result is not None:
                partial.append(spec.key)
        if result is None:
            continue
        wanted = set(spec.evals)
        rows += [r for r in result["rows"] if int(r["eval_uavs"]) in wanted]
        curves += result.get("curve", [])
    rows.sort(key=lambda r: (plan.methods.index(r["method"]), int(r["trained_uavs"]), int(r["eval_uavs"]), int(r["seed"])))
    curves.sort(key=lambda r: (plan.methods.index(r["method"]), int(r["seed"]), int(r["episode"])))
    return rows, curves, missing, partial


REFERENCE_FIELDS: tuple[str, ...] = tuple(f for f in ROW_FIELDS if f not in ("train_episodes", "train_wall_s", "eval_wall_s"))
"""Columns of ``transfer_references.csv``: the reference policies' rows (see :mod:`.references`)."""


def _csv(rows: list[dict[str, Any]], fields: tuple[str, ...]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a results or curve CSV with numbers parsed."""
    with open(path, newline="") as handle:
        raw = list(csv.DictReader(handle))
    out = []
    for r in raw:
        out.append({k: (v if k == "method" else float(v)) for k, v in r.items()})
    return out


def group_stats(rows: list[dict[str, Any]], keys: tuple[str, ...], metrics: tuple[str, ...] = TABLE_METRICS) -> list[dict[str, Any]]:
    """Mean and 95% bootstrap interval over seeds of each metric, per group of ``keys``."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[tuple(r[k] for k in keys)].append(r)
    out = []
    for group, members in groups.items():
        entry: dict[str, Any] = dict(zip(keys, group, strict=True))
        entry["seeds"] = len(members)
        for m in metrics:
            entry[m] = bootstrap_ci([float(r[m]) for r in members])
        out.append(entry)
    return out


def label(method: str) -> str:
    """A method's name in tables and legends: peers are marked."""
    return f"{method} (peer)" if is_peer(method) else method


def _cell(stat: tuple[float, float, float], seeds: int) -> str:
    """``mean [low, high]``; over one seed a bootstrap over seeds has no spread, so the cell
    says so instead of showing a zero-width interval."""
    if seeds < 2:
        return f"{stat[0]:.3f} (1 seed: no interval)"
    return f"{stat[0]:.3f} [{stat[1]:.3f}, {stat[2]:.3f}]"


def _cfe_by_n(rows: list[dict[str, Any]], plan: ExperimentPlan, title: str) -> str:
    """One row per method (then the reference policies, where ``rows`` hold them), one column per
    evaluated N: CFE, mean over seeds [95% interval]."""
    groups = {(g["method"], int(g["eval_uavs"])): g for g in group_stats(rows, ("method", "eval_uavs"), ("cfe",))}
    stats = {k: _cell(g["cfe"], g["seeds"]) for k, g in groups.items()}
    ns = sorted({n for _, n in stats})
    lines = [f"{title}:\n", "| method | " + " | ".join(f"N = {n}" for n in ns) + " |",
             "|---|" + "---:|" * len(ns)]  # fmt: skip
    for method in (*plan.methods, *map(reference_label, REFERENCE_POLICIES)):
        if any(m == method for m, _ in stats):
            lines.append(f"| {label(method)} | " + " | ".join(stats.get((method, n), "") for n in ns) + " |")
    return "\n".join(lines) + "\n"


def markdown(plan: ExperimentPlan, rows: list[dict[str, Any]], curves: list[dict[str, Any]]) -> str:
    """Means over seeds with 95% bootstrap intervals, one row per (method, trained N, evaluated N)."""

    head = ("| method | trained N | evaluated N | seeds | " + " | ".join(TABLE_METRICS) + " |\n"
            + "|---|---:|---:|---:|" + "---|" * len(TABLE_METRICS) + "\n")  # fmt: skip
    lines = [f"| {label(g['method'])} | {int(g['trained_uavs'])} | {int(g['eval_uavs'])} | {g['seeds']} | "
             + " | ".join(_cell(g[m], g["seeds"]) for m in TABLE_METRICS) + " |"
             for g in group_stats(rows, ("method", "trained_uavs", "eval_uavs"))]  # fmt: skip
    text = (f"{plan.experiment}, preset {plan.preset}: mean over seeds [95% bootstrap interval over seeds]; "
            "each seed's value is the mean over its evaluation episodes (mean action).\n\n" + head + "\n".join(lines) + "\n")  # fmt: skip
    if plan.experiment == "scalability":
        text += "\n" + _cfe_by_n(rows, plan, "CFE against N")
    elif plan.experiment == "transfer":
        source = [r for r in rows if int(r["trained_uavs"]) == plan.transfer_from]
        native = [r for r in rows if int(r["trained_uavs"]) == int(r["eval_uavs"])]
        text += "\n" + _cfe_by_n(source, plan, f"CFE of the policies trained at N = {plan.transfer_from}, evaluated at N")
        text += "\n" + _cfe_by_n(native, plan, "CFE of the policies trained and evaluated at N")
    if curves:
        last = max(int(c["episode"]) for c in curves)
        final = [c for c in curves if int(c["episode"]) == last]
        text += f"\nLearning curves: CFE of the periodic evaluations at {last} training episodes, and its mean over the whole curve.\n\n"
        text += "| method | seeds | CFE at the end | mean CFE over the curve |\n|---|---:|---|---|\n"
        curve_cfe: dict[tuple[str, float], list[float]] = defaultdict(list)
        for c in curves:
            curve_cfe[(c["method"], c["seed"])].append(float(c["cfe"]))
        for method in plan.methods:
            end = [c["cfe"] for c in final if c["method"] == method]
            avg = [sum(v) / len(v) for (m, _), v in curve_cfe.items() if m == method]  # each seed's mean over its curve
            if end:
                text += f"| {label(method)} | {len(end)} | {_cell(bootstrap_ci(end), len(end))} | {_cell(bootstrap_ci(avg), len(avg))} |\n"
    return text


def write_results(plan: ExperimentPlan, out: Path) -> dict[str, Any]:
    """Write the CSV (and curves) and the Markdown table of ``plan`` from its trial directories."""
    rows, curves, missing, partial = collect(plan, out)
    out = Path(out)
    paths = {"csv": out / f"{plan.experiment}.csv", "md": out / f"{plan.experiment}.md"}
    write_result_file(paths["csv"], _csv(rows, ROW_FIELDS))
    if plan.experiment == "ablation":
        paths["curves"] = out / "ablation_curves.csv"
        write_result_file(paths["curves"], _csv(curves, CURVE_FIELDS))
    values = per_episode_values(rows)
    # the reference policies on the same episodes, in the tables (they have no training run, so
    # not in the CSV of the trained methods); transfer's figure draws them from a CSV of their own
    references = reference_rows(plan, rows, out)
    shown = rows + references
    if plan.experiment == "transfer":
        paths["references"] = out / "transfer_references.csv"
        write_result_file(paths["references"], _csv(references, REFERENCE_FIELDS))
    text = markdown(plan, shown, curves if plan.experiment == "ablation" else []) + rliable_tables(plan, per_episode_values(shown))
    write_result_file(paths["md"], text)
    paths["marl_eval"] = out / "marl_eval.json"
    merged = merge_marl_eval(paths["marl_eval"], marl_eval(plan, rows, values))
    write_result_file(paths["marl_eval"], json.dumps(merged, indent=2, sort_keys=True) + "\n")
    return {"rows": len(rows), "missing": missing, "partial": partial, "paths": paths}


def write_result_file(path: Path, text: str) -> None:
    """Write a result file atomically; a failed write (a full disk) leaves the last good file
    and no temp file, and is reported as one line."""
    try:
        atomic_write_text(path, text)
    except OSError as exc:
        raise ValueError(
            f"cannot write {path}: {exc.strerror}; the last good file is intact, and the same command "
            f"writes it again (finished trials are kept)"
        ) from None


def per_episode_values(rows: list[dict[str, Any]]) -> dict[tuple[str, int, int, int], dict[str, list[float]]]:
    """``{(method, trained N, evaluated N, seed): {metric: per-episode values}}`` of the rows (a
    row written before the per-episode values were kept gives its mean as its one value)."""
    values: dict[tuple[str, int, int, int], dict[str, list[float]]] = {}
    for r in rows:
        key = (r["method"], int(r["trained_uavs"]), int(r["eval_uavs"]), int(r["seed"]))
        per_episode = r.get("per_episode")
        if isinstance(per_episode, dict) and all(m in per_episode for m in METRICS):
            values[key] = {m: [float(v) for v in per_episode[m]] for m in METRICS}
        else:
            values[key] = {m: [float(r[m])] for m in METRICS}
    return values


RunKey = tuple[str, int, int]
"""(method, trained N, evaluated N): the runs of one method at one cell of a table."""


def run_groups(values: dict[tuple[str, int, int, int], dict[str, list[float]]]) -> dict[RunKey, dict[int, dict[str, np.ndarray]]]:
    """``{(method, trained N, evaluated N): {seed: {metric: per-episode values}}}``: the
    training runs (seeds) of each cell, each with its evaluation episodes."""
    groups: dict[RunKey, dict[int, dict[str, np.ndarray]]] = defaultdict(dict)
    for (method, trained, n, seed), v in values.items():
        groups[(method, trained, n)][seed] = {m: np.asarray(x, dtype=np.float64) for m, x in v.items()}
    return groups


def run_matrix(runs: dict[int, dict[str, np.ndarray]], metric: str, seeds: list[int] | None = None) -> np.ndarray:
    """``(runs, 1)``: each run's score, its mean over its evaluation episodes, in seed order."""
    return np.array([[float(np.mean(runs[s][metric]))] for s in (sorted(runs) if seeds is None else seeds)])


def compare_runs(a: dict[int, dict[str, np.ndarray]], b: dict[int, dict[str, np.ndarray]], metric: str,
                 same_episodes: bool = True) -> tuple[tuple[float, float, float], bool]:  # fmt: skip
    """``(P(A > B) [95% interval] over runs, paired)`` on ``metric``: paired by seed when both
    have the same seeds and ``same_episodes`` (the seeds' evaluation episodes are the same for
    both: the same evaluated N), else the runs of each resampled independently."""
    from ehcama.experiments.rlstats import improvement_interval

    paired = same_episodes and sorted(a) == sorted(b)
    return improvement_interval(run_matrix(a, metric), run_matrix(b, metric), paired=paired), paired


def learned_count(key: RunKey, runs: dict[int, dict[str, np.ndarray]],
                  groups: dict[RunKey, dict[int, dict[str, np.ndarray]]]) -> str:  # fmt: skip
    """``"k/n"``: the runs of a cell that left the untrained level (:func:`ehcama.experiments.rlstats.learned`,
    against the random policy on each run's own episodes); ``""`` without the random policy's."""
    from ehcama.experiments.rlstats import learned

    random = groups.get((reference_label("random"), key[1], key[2]), {})
    if key[0] in map(reference_label, REFERENCE_POLICIES) or any(s not in random for s in runs):
        return ""
    k = sum(learned(float(np.mean(runs[s]["return"])), float(np.mean(random[s]["return"]))) for s in runs)
    return f"{k}/{len(runs)}"


def interval_cell(stat: tuple[float, float, float], runs: int, digits: int = 3) -> str:
    """``value [low, high]``; over one run a bootstrap over runs has no spread, so the cell says
    so instead of showing a zero-width interval."""
    if runs < 2:
        return f"{stat[0]:.{digits}f} (1 run: no interval)"
    return f"{stat[0]:.{digits}f} [{stat[1]:.{digits}f}, {stat[2]:.{digits}f}]"


def rliable_tables(plan: ExperimentPlan, values: dict[tuple[str, int, int, int], dict[str, list[float]]],
                   metrics: tuple[str, ...] = ("cfe", "return")) -> str:  # fmt: skip
    """The few-seed statistics over training runs (:mod:`ehcama.experiments.rlstats`) as
    Markdown: per method and (trained N, evaluated N) the runs that learned, the IQM over runs
    with its stratified-bootstrap 95% interval, and the probability that EHCAMA beats each other
    method there (over runs, paired by seed where both have the same seeds); then the seed mean's
    interval from the evaluation episodes alone, labelled as such."""
    from ehcama.experiments.rlstats import evaluation_noise_interval, run_intervals

    groups = run_groups(values)
    order = {m: i for i, m in enumerate(plan.methods)}
    keys = sorted(groups, key=lambda k: (k[1], k[2], order.get(k[0], len(order)), k[0]))
    if not keys:
        return ""
    text = ("\nFew-seed statistics over training runs (rliable; Agarwal et al. 2021): a run's score is its mean over its "
            "evaluation episodes; IQM over runs [stratified-bootstrap 95% interval over runs]; P(EHCAMA > method) over "
            "runs [95% interval] (paired: the same seeds on the same episodes, resampled together; 0.5: no difference); "
            f"learned: {LEARNED_RULE_SHORT}.\n\n"
            "| method | trained N | evaluated N | runs | learned | " + " | ".join(f"IQM {m}" for m in metrics)
            + " | " + " | ".join(f"P(ehcama > method) {m}" for m in metrics) + " |\n"
            "|---|---:|---:|---:|---:|" + "---|" * (2 * len(metrics)) + "\n")  # fmt: skip
    noise = ("\nThe seed mean's interval from the evaluation episodes alone (evaluation noise only: each run's episodes "
             "resampled, the runs held fixed; not an interval for a new training run).\n\n"
             "| method | trained N | evaluated N | runs x episodes | " + " | ".join(f"mean {m}" for m in metrics) + " |\n"
             "|---|---:|---:|---:|" + "---|" * len(metrics) + "\n")  # fmt: skip
    for k in keys:
        method, trained, n = k
        runs = groups[k]
        iqm = [interval_cell(run_intervals({"r": run_matrix(runs, m)}, "iqm")["r"], len(runs)) for m in metrics]
        ref = groups.get(("ehcama", trained, n))
        probs = []
        for m in metrics:
            if method == "ehcama" or ref is None:
                probs.append("")
                continue
            p, paired = compare_runs(ref, runs, m)
            probs.append(interval_cell(p, min(len(ref), len(runs))) + (" paired" if paired else ""))
        text += (f"| {label(method)} | {trained} | {n} | {len(runs)} | {learned_count(k, runs, groups)} | "
                 + " | ".join(iqm) + " | " + " | ".join(probs) + " |\n")  # fmt: skip
        lengths = {len(runs[s][metrics[0]]) for s in runs}
        if len(lengths) == 1:  # the seeds' episode counts agree: a (runs, episodes) matrix
            episodes = lengths.pop()
            cells = [interval_cell(evaluation_noise_interval(np.array([runs[s][m] for s in sorted(runs)])), episodes)
                     for m in metrics]  # fmt: skip
            noise += f"| {label(method)} | {trained} | {n} | {len(runs)} x {episodes} | " + " | ".join(cells) + " |\n"
    return text + noise


def merge_marl_eval(path: Path, new: dict[str, Any]) -> dict[str, Any]:
    """``new`` merged into the marl-eval file at ``path``, so that the experiments sharing a
    directory (scalability, transfer, ablation) all stay in its one ``marl_eval.json``.

    The entries are merged down to the seed: a seed of an algorithm on a task that ``new`` holds
    replaces the file's (the same trial gives the same entry, a rerun its new one); the file's
    other entries are kept, also those of trials no longer in any plan run here (a variant run
    with ``--set`` into the same directory and never rerun): delete the file and rerun the
    directory's experiments with ``--no-train`` to rebuild it from the trials alone. A missing or
    unreadable file counts as empty (the file is derived from the trials: rerunning an
    experiment brings its entries back).
    """
    try:
        merged = json.loads(path.read_text())
    except (OSError, ValueError):
        merged = {}
    if not isinstance(merged, dict):
        merged = {}
    for env, tasks in new.items():
        kept_tasks = merged[env] if isinstance(merged.get(env), dict) else {}
        for task, algorithms in tasks.items():
            kept_algorithms = kept_tasks[task] if isinstance(kept_tasks.get(task), dict) else {}
            for algorithm, seeds in algorithms.items():
                kept_seeds = kept_algorithms[algorithm] if isinstance(kept_algorithms.get(algorithm), dict) else {}
                kept_algorithms[algorithm] = {**kept_seeds, **seeds}
            kept_tasks[task] = kept_algorithms
        merged[env] = kept_tasks
    return merged


def marl_eval(plan: ExperimentPlan, rows: list[dict[str, Any]],
              values: dict[tuple[str, int, int, int], dict[str, list[float]]]) -> dict[str, Any]:  # fmt: skip
    """The rows in marl-eval's JSON format (as BenchMARL's ``JsonWriter`` writes it)::

        {"ehcama": {"recon_n<N>": {"<method>": {"seed_<s>": {
            "step_0": {"step_count": <training env steps>, "<metric>": [per-episode values]},
            "absolute_metrics": {"<metric>": [per-episode values]}}}}}}

    One task per evaluated team size; a policy run at another N than it was trained at is the
    algorithm ``<method>-from-n<trained N>``. Every policy is evaluated once, at the end of its
    training, so ``step_0`` and ``absolute_metrics`` hold the same episodes (``values``, from
    :func:`per_episode_values`).
    """
    horizon = {(spec.method, spec.uavs, spec.seed): int(spec.config["env"]["horizon"]) for spec in plan.trials}
    data: dict[str, Any] = {}
    for r in rows:
        method, trained, n, seed = r["method"], int(r["trained_uavs"]), int(r["eval_uavs"]), int(r["seed"])
        episode_values = values[(method, trained, n, seed)]
        algorithm = method if trained == n else f"{method}-from-n{trained}"
        step = {"step_count": int(r["train_episodes"]) * horizon[(method, trained, seed)], **episode_values}
        data.setdefault("ehcama", {}).setdefault(f"recon_n{n}", {}).setdefault(algorithm, {})[f"seed_{seed}"] = {
            "step_0": step, "absolute_metrics": dict(episode_values)}
    return data


