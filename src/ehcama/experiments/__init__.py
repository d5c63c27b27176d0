"""The paper's experiments: scalability (Fig. 4), zero-shot transfer (Fig. 5), ablation (Fig. 6).

    from ehcama.experiments import make_plan, run_experiment
    run_experiment(make_plan("scalability", "quick"), "results/quick")

writes ``results/quick/scalability.{csv,md,png,json}`` and one trial directory per training run
under ``results/quick/trials/``; the grid runs through Ray Tune (see :mod:`.runner`).
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any

from ehcama.experiments.figures import draw
from ehcama.experiments.plan import (
    BUDGETS,
    DEFAULT_METHODS,
    EXPERIMENTS,
    ExperimentPlan,
    TrialSpec,
    make_plan,
)
from ehcama.experiments.results import write_results
from ehcama.experiments.runner import (
    check_options,
    experiment_lock,
    results_plan,
    run_locked,
    run_plan,
    training_state,
    trial_dir,
    write_record,
)
from ehcama.experiments.trial import backfill_policies, execute_trial, is_finished, read_result


def run_experiment(plan: ExperimentPlan, out: Path, train: bool = True, trained_only: bool = False, **options: Any) -> dict[str, Any]:
    """Run ``plan`` into ``out`` (see :func:`run_plan` for the options), then write its result
    files and figure from the trial directories; returns the run summary with ``results``.

    The result files cover every trial of the experiment that any run has asked for in ``out``
    (this plan merged with the one recorded in ``out/<experiment>.json``:
    :func:`~ehcama.experiments.runner.results_plan`), so that a grid run in pieces keeps the
    tables of the whole grid; the driver rewrites them each time a trial finishes, and once more
    at the end. ``results["missing"]`` counts this plan's unfinished trials, and
    ``results["recorded"]`` the trials the tables hold besides this plan's (finished or not).

    ``train=False`` trains nothing: the result files and figure are written from the trials
    already finished in ``out`` (a grid stopped half-way), and the others are in
    ``results["missing"]``. ``trained_only=True`` trains nothing new either, but evaluates the
    trials whose training has finished at the team sizes the plan asks for (e.g. transfer's
    evaluations of the N = 20 policies, without its runs at the other N); the trials left
    untrained are in ``summary["untrained"]`` (and in ``results["missing"]``).
    """
    if trained_only and not train:
        raise ValueError("--trained-only evaluates trained trials and --no-train evaluates nothing: give one of them")
    opts = {"backend": "ray", "cpus_per_trial": 1.0, "gpus_per_trial": 0.0, "address": None, "max_concurrent": 0,
            "verbose": 1, "echo": print, **options}  # fmt: skip
    check_options(**opts, import_ray=train)  # --no-train: still one line for a bad option
    # every result this plan reads, read once first: one that is not a result (a hand edit, a bad
    # merge) refuses the directory as a whole, in one line, before anything is written
    read = [read_result(trial_dir(Path(out), spec)) for spec in plan.trials]
    if not train and not any(read):
        raise ValueError(f"--no-train: none of the {len(plan.trials)} trials of this {plan.experiment} has a result in {out}")
    if trained_only and not any(training_state(Path(out), spec) == "trained" or read_result(trial_dir(Path(out), spec))
                                for spec in plan.trials):  # fmt: skip
        raise ValueError(f"--trained-only: none of the {len(plan.trials)} trials of this {plan.experiment} is trained in {out}")
    echo = opts["echo"]

    def refresh(tables: ExperimentPlan) -> None:
        """The result files and figure after a trial has finished, while the grid runs on: a
        failure here is one line, not the end of the grid (the files are written again at its end)."""
        try:
            if write_results(tables, Path(out))["rows"]:
                with contextlib.suppress(ValueError):  # no figure yet (no transferred policy): said at the end
                    draw(Path(out), (plan.experiment,))
        except Exception as exc:  # noqa: BLE001 - never stop a grid of hours for its tables
            echo(f"the result files were not rewritten after this trial ({type(exc).__name__}: {exc}); "
                 "they are written again when the run ends")

    with experiment_lock(Path(out)):  # the grid and the result files, by one driver
        if train:
            summary = run_locked(plan, Path(out), **opts, trained_only=trained_only, on_result=refresh)
            tables = summary.pop("tables")
        else:
            tables, previous = results_plan(Path(out), plan)
            for spec in tables.trials:  # the recorded trials too, before the record is written
                read_result(trial_dir(Path(out), spec))
            summary = {"trials": len(plan.trials), "skipped": 0, "ran": 0, "errors": [], "wall_s": 0.0, "untrained": [],
                       "no_policy": []}  # fmt: skip
            write_record(Path(out), tables, previous, {"finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "no_train": True,
                                                       "ran": 0})  # fmt: skip
        summary["policies"] = backfill_policies(tables, Path(out))
        results = write_results(tables, Path(out))
        # this command's own trials, against what this plan asks of them (the merged plan may ask
        # a trial for more evaluations, at team sizes only an earlier run named)
        mine = {spec.key for spec in plan.trials}
        results["recorded"] = len({spec.key for spec in tables.trials} - mine)
        results["missing_recorded"] = [k for k in results["missing"] if k not in mine]
        unfinished = [s for s in plan.trials if not is_finished(s, trial_dir(Path(out), s))]
        results["missing"] = [s.key for s in unfinished]
        results["partial"] = [s.key for s in unfinished if read_result(trial_dir(Path(out), s)) is not None]
        summary["results"] = results
        if not train:
            summary["skipped"] = len(plan.trials) - len(results["missing"])
        summary["figures"], summary["figure_error"] = [], None
        if results["rows"]:
            try:
                summary["figures"] = draw(Path(out), (plan.experiment,))
            except ValueError as exc:  # e.g. no transferred policy finished: the trial errors say why
                summary["figure_error"] = str(exc)
    return summary


__all__ = [
    "BUDGETS", "DEFAULT_METHODS", "EXPERIMENTS", "ExperimentPlan", "TrialSpec", "draw", "execute_trial", "make_plan",
    "run_experiment", "run_plan", "write_results",
]  # fmt: skip
