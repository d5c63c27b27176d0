"""Running an experiment's grid of trials through Ray Tune, on one machine or a cluster.

``ray.init()`` starts a local Ray on this machine; with ``address`` (or ``RAY_ADDRESS`` in the
environment) the same grid runs on an existing cluster. Each trial is a Tune function trainable
with its own CPU/GPU request; torch's intra-op threads follow the trial's CPUs.

Nothing is lost and nothing is done twice: trials whose result already covers what the plan
asks are not sent to Tune at all, and an unfinished trial resumes from its own checkpoint in
its trial directory (Tune's retry after a crashed worker does the same). On a cluster, ``out``
must be a path every node sees (NFS or similar) for the resume to find the checkpoints; each
trial's result also comes back to the driver through Tune, so the result files are complete
even without shared storage.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ehcama import __version__
from ehcama.experiments.plan import ExperimentPlan, TrialSpec, merge_plans
from ehcama.experiments.trial import execute_trial, is_finished, store_result
from ehcama.locks import DirectoryLock
from ehcama.machine import describe_machine

TRIAL_RETRIES = 2
"""Ray Tune retries of a trial whose worker or node died (each resumes from the trial's last
checkpoint); a trial that fails more often is reported failed, and the next run retries it."""

EXPERIMENT_IN_USE_ADVICE = "another `ehcama experiment` runs into it; nothing was changed: wait for it to end or give another --out"


def trial_dir(out: Path, spec: TrialSpec) -> Path:
    return Path(out) / "trials" / spec.key


def _tune_trial(config: dict[str, Any], specs: dict[str, dict[str, Any]]) -> None:
    """The Tune function trainable: one trial (``config["trial"]`` is its key), reported once
    with its whole result."""
    from ray import tune

    if not config["gpus"]:  # a trial granted no GPU must not take one ("auto" would find it)
        os.environ["CUDA_VISIBLE_DEVICES"] = ""
    spec = TrialSpec.from_dict(specs[config["trial"]])
    result = execute_trial(spec, trial_dir(Path(config["out"]), spec), threads=config["threads"])
    main = next((r for r in result["rows"] if int(r["eval_uavs"]) == spec.uavs), result["rows"][0])
    tune.report({"cfe": main["cfe"], "return": main["return"], "result_json": json.dumps(result)})


def _error_line(key: str, exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return f"{key}: {type(exc).__name__}: {lines[-1] if lines else ''}"


def _run_local(pending: list[TrialSpec], out: Path, threads: int, on_result: Callable[[], None] | None = None) -> list[str]:
    """The same trials in this process, one after another (``backend="local"``: no Ray);
    ``on_result`` is called after each trial that finished."""
    errors = []
    for spec in pending:
        try:
            execute_trial(spec, trial_dir(out, spec), threads=threads)
        except Exception as exc:  # report every failed trial, keep the others
            errors.append(_error_line(spec.key, exc))
            continue
        if on_result is not None:
            on_result()
    return errors


def _import_ray() -> Any:
    try:
        import ray
        from ray import tune  # noqa: F401
    except ImportError:
        raise ValueError("experiments run through Ray Tune, which is not installed: pip install 'ehcama[ray]'") from None
    return ray


def _huge_pages_env() -> dict[str, Any] | None:
    """The runtime_env that gives the trials' processes the user's huge-page choice
    (``THP_MEM_ALLOC_ENABLE``, see ``ehcama/__init__.py``) before they import torch, on a
    cluster's other machines too; None when there is nothing to pass: the variable is unset or
    ehcama's own default (each trial process sets that itself when it imports ehcama, and a
    cluster node started with its own value keeps it), or the job's runtime_env already sets it
    (``ray job submit --runtime-env-json``: Ray refuses to merge the same key twice)."""
    import ehcama

    value = os.environ.get("THP_MEM_ALLOC_ENABLE")
    if value is None or ehcama.huge_pages_by_default:
        return None
    try:
        job = json.loads(os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR", "{}"))
        if "THP_MEM_ALLOC_ENABLE" in ((job.get("runtime_env") or {}).get("env_vars") or {}):
            return None
    except (json.JSONDecodeError, AttributeError):
        pass
    return {"env_vars": {"THP_MEM_ALLOC_ENABLE": value}}


def _connect(ray: Any, address: str | None, verbose: int) -> None:
    """Join the cluster at ``address``, else start a local Ray."""
    if ray.is_initialized():
        return
    huge = _huge_pages_env()
    try:
        if address:
            ray.init(address=address, log_to_driver=verbose > 1, runtime_env=huge)
        else:
            ray.init(include_dashboard=False, log_to_driver=verbose > 1, runtime_env=huge)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise ValueError(f"cannot start {where}: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}") from None


def _run_tune(pending: list[TrialSpec], out: Path, name: str, cpus: float, gpus: float, address: str | None,
              max_concurrent: int, verbose: int, on_result: Callable[[], None] | None = None) -> list[str]:  # fmt: skip
    ray = _import_ray()
    from ray import tune

    class StoreEachResult(tune.Callback):  # type: ignore[misc]
        """In the driver, as each trial reports: its result into its trial directory (a node
        without shared storage has written it only there), then ``on_result``, so that the
        result files follow the grid while it runs instead of only at its end."""

        def on_trial_result(self, iteration: int, trials: Any, trial: Any, result: dict[str, Any], **info: Any) -> None:
            key = (trial.config or {}).get("trial")
            if key not in specs or "result_json" not in result:
                return
            try:  # never wait here (this is Tune's event loop) and never raise (it would end the grid)
                store_result(trial_dir(out, TrialSpec.from_dict(specs[key])), json.loads(result["result_json"]), wait=0)
            except Exception:  # noqa: BLE001 - stored (or reported) again by the loop after the grid
                return
            if on_result is not None:
                on_result()

    address = address or os.environ.get("RAY_ADDRESS") or None
    _connect(ray, address, verbose)
    have = ray.cluster_resources()
    for kind, want in (("CPU", cpus), ("GPU", gpus)):
        # Tune waits forever for a trial that no node can hold: refuse it instead. (A cluster
        # with autoscaling may grow; there, node types are the user's to choose.)
        if want > have.get(kind, 0.0) and not address:
            flag = "--cpus-per-trial" if kind == "CPU" else "--gpus-per-trial"
            raise ValueError(f"{flag} {want:g} is more than this machine has ({have.get(kind, 0.0):g} {kind}s)")
    threads = max(1, math.floor(cpus))
    specs = {s.key: s.to_dict() for s in pending}
    trainable = tune.with_resources(tune.with_parameters(_tune_trial, specs=specs), {"cpu": cpus, "gpu": gpus})
    tuner = tune.Tuner(
        trainable,
        param_space={"trial": tune.grid_search(list(specs)), "out": str(out.resolve()), "threads": threads,
                     "gpus": gpus},
        tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent or None, trial_dirname_creator=lambda t: t.config["trial"]),
        run_config=tune.RunConfig(name=name, storage_path=str((out / "ray").resolve()), verbose=verbose,
                                  failure_config=tune.FailureConfig(max_failures=TRIAL_RETRIES),
                                  callbacks=[StoreEachResult()]),
    )  # fmt: skip
    grid = tuner.fit()
    errors = []
    for result in grid:
        # A trial that never started (the grid was interrupted) has no config and no error:
        # it has no result either, and is reported as missing.
        key = (result.config or {}).get("trial")
        if key not in specs:
            continue
        if result.error is not None:
            errors.append(_error_line(key, result.error))
        elif result.metrics and "result_json" in result.metrics:
            try:
                store_result(trial_dir(out, TrialSpec.from_dict(specs[key])), json.loads(result.metrics["result_json"]))
            except ValueError as exc:  # e.g. its directory is still held by a lost worker: retried next run
                errors.append(_error_line(key, exc))
    return errors


def check_options(backend: str = "ray", cpus_per_trial: float = 1.0, gpus_per_trial: float = 0.0,
                  address: str | None = None, import_ray: bool = True, **_: Any) -> None:  # fmt: skip
    """Refuse bad runner options (one line naming the option) before anything is written;
    ``import_ray``: also check that Ray imports, when the backend is Ray and trials will run."""
    if backend not in ("ray", "local"):
        raise ValueError(f"backend must be 'ray' or 'local', got {backend!r}")
    if not (isinstance(cpus_per_trial, int | float) and math.isfinite(cpus_per_trial) and cpus_per_trial > 0):
        raise ValueError(f"cpus-per-trial must be a finite number > 0, got {cpus_per_trial!r}")
    if not (isinstance(gpus_per_trial, int | float) and math.isfinite(gpus_per_trial) and gpus_per_trial >= 0):
        raise ValueError(f"gpus-per-trial must be a finite number >= 0, got {gpus_per_trial!r}")
    if backend == "local" and (address or gpus_per_trial):
        raise ValueError("--backend local runs in this process: --address and --gpus-per-trial need --backend ray")
    if backend == "ray" and import_ray:
        _import_ray()


@contextmanager
def experiment_lock(out: Path) -> Iterator[None]:
    """Create ``out`` and hold its lock: one driver per experiment directory.

    A second driver is refused (one line naming the directory and the holder), rather than made
    to wait or to share the grid: the driver rewrites the experiment's result files from every
    trial directory and schedules its grid on Ray without knowing of another driver's, so two
    of them would race for the same trials and the same files; a refusal says so at once, where
    a wait would block a terminal for hours without a word. The trials themselves are locked in
    the processes that run them (:func:`~ehcama.experiments.trial.trial_lock`).
    """
    out = Path(out)
    try:
        (out / "trials").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot write the experiment directory {out}: {exc.strerror}") from None
    with DirectoryLock(out, "experiment directory", advice=EXPERIMENT_IN_USE_ADVICE):
        yield


def run_plan(
    plan: ExperimentPlan,
    out: Path,
    backend: str = "ray",
    cpus_per_trial: float = 1.0,
    gpus_per_trial: float = 0.0,
    address: str | None = None,
    max_concurrent: int = 0,
    verbose: int = 1,
    echo: Any = print,
) -> dict[str, Any]:
    """Run the unfinished trials of ``plan`` into ``out`` and record the experiment, holding the
    experiment directory's lock (:func:`experiment_lock`).

    Returns ``{"trials", "skipped", "ran", "errors", "wall_s"}`` (also in ``out/<experiment>.json``
    next to the plan, versions and options).

    Raises:
        ehcama.locks.DirectoryInUse: another driver runs an experiment into ``out``.
    """
    check_options(backend, cpus_per_trial, gpus_per_trial, address)
    with experiment_lock(out):
        return run_locked(plan, Path(out), backend, cpus_per_trial, gpus_per_trial, address, max_concurrent, verbose, echo)


def training_state(out: Path, spec: TrialSpec) -> str:
    """``"trained"``: the trial's training run has finished and its policy is there to evaluate
    it at more team sizes (``policy.pt``, or the final checkpoint it is written from); ``"no
    policy"``: it finished, but its policy is gone (a trial that predates ``policy.pt`` whose
    checkpoints stayed on another machine); ``"untrained"``: it has not finished training."""
    from ehcama.agent import has_policy
    from ehcama.experiments.peers import PEER_FILE, POLICY_FILE, is_peer

    run = trial_dir(out, spec) / "run"
    if is_peer(spec.method):  # a peer writes its policy, then peer.json, when its training ends
        return "trained" if (run / PEER_FILE).is_file() and (run / POLICY_FILE).is_file() else "untrained"
    if not (run / "eval.json").is_file():
        return "untrained"
    return "trained" if has_policy(run) else "no policy"


def run_locked(plan: ExperimentPlan, out: Path, backend: str, cpus_per_trial: float, gpus_per_trial: float,
               address: str | None, max_concurrent: int, verbose: int, echo: Any,
               trained_only: bool = False, on_result: Callable[[ExperimentPlan], None] | None = None) -> dict[str, Any]:  # fmt: skip
    """:func:`run_plan` for a caller that holds ``out``'s lock. ``trained_only``: run only the
    trials whose training has finished (evaluations at new team sizes), and leave the others,
    counted in ``untrained`` (with those that finished without a policy, in ``no_policy`` too).

    The experiment's record (``out/<experiment>.json``) gains this run; its plan becomes this
    plan merged with the one recorded there (:func:`results_plan`), returned as ``tables``: what
    the result files cover. ``on_result(tables)`` is called each time a trial has finished."""
    tables, previous = results_plan(out, plan)
    pending = [s for s in plan.trials if not is_finished(s, trial_dir(out, s))]
    skipped = len(plan.trials) - len(pending)
    states = {s.key: training_state(out, s) for s in pending} if trained_only else {}
    untrained = [s for s in pending if states.get(s.key, "trained") != "trained"]
    no_policy = [s for s in untrained if states[s.key] == "no policy"]
    pending = [s for s in pending if s not in untrained]
    left = (f", {len(untrained) - len(no_policy)} not trained yet and {len(no_policy)} finished without a policy to "
            "evaluate, left as they are (--trained-only)") if trained_only else ""  # fmt: skip
    echo(f"{plan.experiment} ({plan.preset}): {len(plan.trials)} trials, {skipped} already finished, {len(pending)} to run{left}")
    for spec in no_policy:
        echo(f"{spec.key}: finished, but its policy.pt is gone: restore it (scripts/restore_policies.py) "
             f"or delete {trial_dir(out, spec)} to train it again")
    each = (lambda: on_result(tables)) if on_result is not None else None
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    run = {"started": started, "backend": backend, "cpus_per_trial": cpus_per_trial, "gpus_per_trial": gpus_per_trial}
    # recorded before any trial runs, so that a run killed part-way has its plan in the record (and
    # the tables it rewrote after each trial have theirs); the entry is completed when it ends
    write_record(out, tables, previous, {**run, "unfinished": True})
    start = time.perf_counter()
    errors: list[str] = []
    if pending:
        if backend == "local":
            errors = _run_local(pending, out, max(1, math.floor(cpus_per_trial)), each)
        else:
            name = f"{plan.experiment}-{time.strftime('%Y%m%d-%H%M%S')}"
            errors = _run_tune(pending, out, name, cpus_per_trial, gpus_per_trial, address, max_concurrent, verbose, each)
    wall = time.perf_counter() - start
    write_record(out, tables, previous, {**run, "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "ran": len(pending),
                                         "skipped": skipped, "errors": errors, "wall_s": round(wall, 1),
                                         **({"untrained_left": len(untrained)} if trained_only else {})})  # fmt: skip
    return {"trials": len(plan.trials), "skipped": skipped, "ran": len(pending), "errors": errors, "wall_s": wall,
            "untrained": [s.key for s in untrained], "no_policy": [s.key for s in no_policy], "tables": tables}  # fmt: skip


def read_record(out: Path, experiment: str) -> dict[str, Any] | None:
    """The experiment's record in ``out`` (its plan and runs), or None when there is none or it
    cannot be read (the record is derived: the next run writes it again)."""
    try:
        record = json.loads((Path(out) / f"{experiment}.json").read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def results_plan(out: Path, plan: ExperimentPlan) -> tuple[ExperimentPlan, dict[str, Any] | None]:
    """What the result files of ``plan``'s experiment in ``out`` cover: ``(plan merged with the
    plan recorded there, the record whose runs go on)``.

    Every run of an experiment into a directory adds its plan to the recorded one
    (:func:`~ehcama.experiments.plan.merge_plans`), so a piece of a grid rewrites the tables of
    the whole grid, never of the piece alone.

    Raises:
        ValueError: the record is of another configuration (another preset, ``--set`` or
            ``--transfer-from``): one line, before anything is written. Mixed into one
            directory, the second configuration would replace the record and its tables,
            and the first one's next piece would find a record not its own.
    """
    record = read_record(out, plan.experiment)
    recorded = record.get("plan") if record is not None else None
    if not isinstance(recorded, dict):
        return plan, None
    merged = merge_plans(recorded, plan)
    if merged is None:
        raise ValueError(f"{Path(out) / (plan.experiment + '.json')} records a {plan.experiment} of another configuration "
                         f"(preset {recorded.get('preset')!r}, --set {recorded.get('overrides', '?')}, --transfer-from "
                         f"{recorded.get('transfer_from')}); nothing was changed: give another --out, or delete that "
                         "file to start its record and tables again from this run's trials")  # fmt: skip
    return merged, record


def write_record(out: Path, tables: ExperimentPlan, previous: dict[str, Any] | None, run: dict[str, Any]) -> None:
    """Write the experiment's record: the plan its result files cover, versions, and the runs
    of ``previous`` (the record that plan was merged from) with ``run`` appended, which names
    this driver's machine (on a Ray cluster the trials may run on others: each trial's
    ``config.json`` and ``train.log`` name its own)."""
    import torch

    from ehcama.experiments.results import write_result_file

    runs = list(previous.get("runs", [])) if previous is not None and isinstance(previous.get("runs"), list) else []
    record = {"plan": tables.to_dict(), "version": __version__, "torch": torch.__version__, "runs": [*runs, {"machine": describe_machine(), **run}]}
    write_result_file(Path(out) / f"{tables.experiment}.json", json.dumps(record, indent=2, sort_keys=True) + "\n")
