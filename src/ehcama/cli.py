"""The ``ehcama`` command.

Every user mistake (a bad option value, a missing run directory, a corrupt checkpoint) ends with
one line on stderr, ``ehcama: error: ...``, and exit code 2; never a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from ehcama import __version__
from ehcama.errors import NonFiniteError


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ehcama")
def app() -> None:
    """EHCAMA: graph-attention max-entropy multi-agent RL for UAV reconnaissance swarms."""


class UserError(Exception):
    """A mistake of the user's, reported as one line and exit code 2."""


def _fail(message: str) -> None:
    raise UserError(message)


def _positive(name: str, value: int) -> None:
    if value < 1:
        _fail(f"{name} must be an integer >= 1, got {value}")


def _nonnegative(name: str, value: int) -> None:
    if value < 0:
        _fail(f"{name} must be an integer >= 0, got {value}")


def _print_table(title: str, summary: dict[str, dict[str, float]]) -> None:
    lines = [title, f"{'metric':<10}{'mean':>12}{'95% interval':>26}"]
    for key, s in summary.items():
        lines.append(f"{key:<10}{s['mean']:>12.4f}   [{s['low']:>10.4f}, {s['high']:>10.4f}]")
    click.echo("\n".join(lines))


def summary_json(summary: dict[str, dict[str, float]]) -> dict[str, Any]:
    """The ``--json`` form: the metric means as top-level keys, intervals under ``ci95``."""
    out: dict[str, Any] = {k: v["mean"] for k, v in summary.items()}
    out["ci95"] = {k: [v["low"], v["high"]] for k, v in summary.items()}
    return out


def _scenario(uavs: int | None, pois: int | None = None, base: Any = None) -> Any:
    """The scenario: ``base`` (a run's, or the paper's) with the team size and PoIs replaced."""
    from dataclasses import replace

    from ehcama.envs.config import ReconConfig

    config = base if base is not None else ReconConfig()
    if uavs is not None:
        _positive("--uavs", uavs)
        config = replace(config, num_uavs=uavs)
    if pois is not None:
        _positive("--pois", pois)
        config = replace(config, num_pois=pois)
    return config


def _resolve_controller(run_dir: Path | None, policy: str | None, uavs: int | None, pois: int | None, seed: int) -> tuple[Any, Any, str]:
    """(controller, scenario, name) of a run directory or of a reference policy."""
    if run_dir is not None and policy is not None:
        _fail("give either a run directory or --policy, not both")
    if run_dir is None:
        return _controller(policy, seed), _scenario(uavs, pois), f"policy {policy}"
    from ehcama.agent import load_controller
    from ehcama.algos import get_method
    from ehcama.experiments.peers import load_peer_controller, peer_run_dir

    if peer_run_dir(run_dir) is not None:  # a BenchMARL peer trial (or its run directory)
        cfg, controller, peer = load_peer_controller(run_dir)
        if uavs is not None and uavs != cfg.env.num_uavs:
            _fail(f"{peer} runs only with its trained {cfg.env.num_uavs} UAVs, not --uavs {uavs}")
        return controller, _scenario(None, pois, base=cfg.env), f"{peer} from {run_dir}"
    cfg, controller = load_controller(run_dir, deterministic=True, seed=seed)
    spec = get_method(cfg.method)
    if uavs is not None and uavs != cfg.env.num_uavs and not spec.sharing:
        _fail(f"{cfg.method} has one network per UAV (no parameter sharing): it runs only with its trained "
              f"{cfg.env.num_uavs} UAVs, not --uavs {uavs}")
    return controller, _scenario(uavs, pois, base=cfg.env), f"{cfg.method} from {run_dir}"


def _controller(policy: str | None, seed: int) -> Any:
    from ehcama.envs.policies import POLICIES, make_policy

    if policy is None:
        _fail(f"give a run directory or --policy, one of {', '.join(POLICIES)}")
    if policy not in POLICIES:
        _fail(f"--policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    return make_policy(policy, seed=seed)


_RUN_DIR = click.argument("run_dir", required=False, type=click.Path(path_type=Path))
_POLICY = click.option("--policy", default=None, help="Reference policy: random, hover or heuristic.")


@app.command()
@_RUN_DIR
@_POLICY
@click.option("--uavs", default=None, type=int, help="Number of UAVs N (default: the run's, else 20; may differ from training).")
@click.option("--pois", default=None, type=int, help="Number of PoIs (default: the scenario's).")
@click.option("--episodes", default=100, show_default=True, help="Fresh evaluation episodes.")
@click.option("--seed", default=0, show_default=True, help="Seed of the evaluation environments.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
@click.option("--threads", default=0, show_default=True,
              help="torch threads (0: one, so that the numbers repeat exactly; more are faster and equal up to rounding).")
def evaluate(
    run_dir: Path | None, policy: str | None, uavs: int | None, pois: int | None, episodes: int, seed: int, as_json: bool,
    threads: int,
) -> None:
    """Coverage, fairness, energy, CFE and return with 95% intervals.

    Give a run directory (a trained policy, mean action) or --policy (a reference policy).
    """
    from ehcama.evaluation import evaluate_controller
    from ehcama.train import use_threads

    _positive("--episodes", episodes)
    _nonnegative("--seed", seed)
    _nonnegative("--threads", threads)
    use_threads(threads)
    controller, config, name = _resolve_controller(run_dir, policy, uavs, pois, seed)
    summary = evaluate_controller(controller, config, episodes, seed=seed)
    if as_json:
        click.echo(json.dumps(summary_json(summary)))
    else:
        _print_table(f"{name}, {config.num_uavs} UAVs, {episodes} episodes, seed {seed}", summary)


@app.command()
@_RUN_DIR
@_POLICY
@click.option("--uavs", default=None, type=int, help="Number of UAVs N (default: the run's, else 20).")
@click.option("--out", default="episode.gif", show_default=True, type=click.Path(path_type=Path),
              help="Output GIF; a PNG of the last frame is written beside it.")
@click.option("--seed", default=0, show_default=True, help="Seed of the episode.")
@click.option("--fps", default=10, show_default=True, help="Frames per second of the GIF.")
def render(run_dir: Path | None, policy: str | None, uavs: int | None, out: Path, seed: int, fps: int) -> None:
    """An animated GIF of one episode (and a PNG of its last frame). Headless."""
    from ehcama.envs.recon import ReconEnv
    from ehcama.envs.render import record_episode, save_gif, save_png
    from ehcama.train import use_threads

    _nonnegative("--seed", seed)
    _positive("--fps", fps)
    use_threads(0)
    if out.suffix.lower() != ".gif":
        _fail(f"--out must end in .gif, got {str(out)!r}")
    if not out.parent.exists():
        _fail(f"--out: directory {str(out.parent)!r} does not exist")
    controller, config, _ = _resolve_controller(run_dir, policy, uavs, None, seed)
    env = ReconEnv(config, num_envs=1, seed=seed, obs_mode=getattr(controller, "obs_mode", "graph"))
    frames, metrics = record_episode(env, controller, seed=seed)
    save_gif(frames, out, fps=fps)
    png = out.with_suffix(".png")
    save_png(frames[-1], png)
    summary = ", ".join(f"{k} {v:.4f}" for k, v in metrics.items())
    click.echo(f"wrote {out} ({len(frames)} frames) and {png}: {summary}")


_TABLE_COLUMNS = (("entropy", "E"), ("hgat", "H"), ("sharing", "S"), ("recurrent", "R"), ("communication", "C"))


@app.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object {method: Table 1 row} instead of a table.")
def methods(as_json: bool) -> None:
    """The registered methods: Table 1 of the paper (read off the registry) and how each differs.

    Columns: E entropy term, H HGAT encoder, S parameter sharing, R recurrent, C communication,
    and which policy gives a' in the critic target (target_actor or current_policy; - on-policy).
    """
    from ehcama.algos import METHODS

    rows = {name: spec.table_row() for name, spec in METHODS.items()}
    if as_json:
        click.echo(json.dumps(rows))
        return
    width = max(len("method"), *(len(name) for name in rows)) + 2
    header = f"{'method':<{width}}{'policy':<15}" + "".join(f"{short:<5}" for _, short in _TABLE_COLUMNS) + "critic target"
    lines = [header.rstrip()]
    for name, row in rows.items():
        flags = "".join(f"{'yes' if row[key] else '-':<5}" for key, _ in _TABLE_COLUMNS)
        lines.append(f"{name:<{width}}{row['policy']:<15}{flags}{row['critic_target'] or '-'}".rstrip())
    lines.append("")
    lines += [f"{name}: {spec.summary}" for name, spec in METHODS.items()]
    click.echo("\n".join(lines))


def _parse_overrides(items: tuple[str, ...]) -> dict[str, Any]:
    """``--set key=value`` pairs; values are read as JSON when they parse (numbers, true, null)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            _fail(f"--set expects KEY=VALUE (e.g. --set lr=3e-4 or --set env.boundary=free), got {item!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _read_config_file(path: Path) -> dict[str, Any]:
    """A JSON file of TrainConfig fields (``"env": {...}`` for the scenario), as overrides."""
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        _fail(f"--config {path}: {exc.strerror}")
    except json.JSONDecodeError as exc:
        _fail(f"--config {path} is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})")
    if not isinstance(data, dict):
        _fail(f"--config {path} must hold a JSON object of TrainConfig fields, got {type(data).__name__}")
    env = data.pop("env", {})
    if not isinstance(env, dict):
        _fail(f"--config {path}: 'env' must be an object of ReconConfig fields, got {type(env).__name__}")
    return {**data, **{f"env.{k}": v for k, v in env.items()}}


@app.command()
@click.option("--method", default="ehcama", show_default=True, help="Method name (`ehcama methods` lists them).")
@click.option("--uavs", default=20, show_default=True, help="Number of UAVs N.")
@click.option("--preset", "preset_name", default="quick", show_default=True, help="paper, quick, converged or smoke.")
@click.option("--seed", default=0, show_default=True, help="Seed of the run.")
@click.option("--out", default=None, type=click.Path(path_type=Path), help="Run directory (default: a new one under runs/).")
@click.option("--device", default=None, help="auto, cpu, cuda or cuda:K (default: the preset's, auto); with --resume, moves the run there.")
@click.option("--episodes", default=None, type=int, help="Training episodes (default: the preset's).")
@click.option("--config", "config_file", default=None, type=click.Path(path_type=Path), help="JSON file of TrainConfig fields (applied before --set).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override any TrainConfig field (env.NAME for the scenario); repeatable.")
@click.option("--resume", "resume_dir", default=None, type=click.Path(path_type=Path), help="Continue the run in this directory from its last checkpoint.")
@click.option("--progress/--no-progress", default=True, help="Show the progress bar.")
@click.option("--print-config", is_flag=True, help="Print the resolved TrainConfig as JSON and exit (nothing is trained or written).")
@click.pass_context
def train(ctx: click.Context, method: str, uavs: int, preset_name: str, seed: int, out: Path | None, device: str | None,
          episodes: int | None, config_file: Path | None, overrides: tuple[str, ...], resume_dir: Path | None,
          progress: bool, print_config: bool) -> None:  # fmt: skip
    """Train a method and write a run directory; prints its evaluation next to the reference policies."""
    import time

    from ehcama.algos import get_method
    from ehcama.config import PRESETS, fit_intervals, preset
    from ehcama.train import resume as resume_training
    from ehcama.train import train as run_training

    if resume_dir is not None:
        given = [f"--{name.replace('_', '-')}" for name in ctx.params
                 if name not in ("resume_dir", "progress", "device")
                 and ctx.get_parameter_source(name) is not click.core.ParameterSource.DEFAULT]  # fmt: skip
        if given:
            _fail(f"--resume continues a run with its own config; drop {', '.join(given)}")
        result = resume_training(resume_dir, progress=progress, device=device)
        click.echo((resume_dir / "eval.md").read_text())
        click.echo(f"run directory: {resume_dir} (trained {result['train_episodes']} episodes)")
        return
    get_method(method)
    if preset_name not in PRESETS:
        _fail(f"--preset must be one of {', '.join(PRESETS)}, got {preset_name!r}")
    _positive("--uavs", uavs)
    _nonnegative("--seed", seed)
    extra = _read_config_file(config_file) if config_file is not None else {}
    extra.update(_parse_overrides(overrides))
    if device is not None:
        extra["device"] = device
    if episodes is not None:
        _positive("--episodes", episodes)
        extra["episodes"] = episodes
    cfg = fit_intervals(preset(preset_name, method=method, num_uavs=uavs, seed=seed).with_overrides(extra), extra)
    get_method(cfg.method)
    if print_config:
        click.echo(json.dumps(cfg.to_dict(), indent=2))
        return
    from ehcama.envs.recon import resolve_device

    resolve_device(cfg.device)
    if out is None:
        out = Path("runs") / f"{cfg.method}-N{cfg.env.num_uavs}-{preset_name}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    if (out / "config.json").exists():
        _fail(f"--out {out} already holds a run; choose another directory or --resume it")
    result = run_training(cfg, out, progress=progress)
    click.echo((out / "eval.md").read_text())
    click.echo(f"run directory: {out} (trained {result['train_episodes']} episodes in {result['train_wall_s']} s)")


def _int_list(option: str, text: str | None) -> tuple[int, ...] | None:
    """A comma-separated list of integers, e.g. ``--uavs 10,20,30``."""
    if text is None:
        return None
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        _fail(f"{option} must be a comma-separated list of integers (e.g. 10,20,30), got {text!r}")
    raise AssertionError  # unreachable: _fail raises


@app.command()
@click.argument("experiment", metavar="scalability|transfer|ablation")
@click.option("--preset", "preset_name", default="quick", show_default=True, help="paper, quick, converged or smoke.")
@click.option("--out", default=None, type=click.Path(path_type=Path),
              help="Experiment directory (default: results/PRESET; experiments into the same one share training runs).")
@click.option("--methods", default=None, help="Comma-separated methods (default: the paper's for this experiment).")
@click.option("--uavs", default=None, help="Comma-separated team sizes trained at (default: the preset's, 10,20,30,40,50).")
@click.option("--large", default=None, help="transfer: comma-separated team sizes beyond the paper, evaluated only (default: 100,200,500,1000).")
@click.option("--transfer-from", default=None, type=int, help="transfer: team size the transferred policies are trained at; ablation: its N (default 20).")
@click.option("--seeds", default=None, help="Comma-separated seeds (default: the preset's).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a TrainConfig field of every trial; repeatable.")
@click.option("--cpus-per-trial", default=1.0, show_default=True, help="CPUs requested per trial (torch threads follow).")
@click.option("--gpus-per-trial", default=0.0, show_default=True, help="GPUs requested per trial (fractions share a GPU).")
@click.option("--address", default=None, help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray on this machine).")
@click.option("--max-concurrent", default=0, show_default=True, help="Trials at once (0: as many as the resources allow).")
@click.option("--backend", default="ray", show_default=True, help="ray (Ray Tune) or local (this process, one trial at a time).")
@click.option("--no-train", is_flag=True, help="Train nothing: write the result files and figure from the trials already finished in --out.")
@click.option("--trained-only", is_flag=True,
              help="Train nothing new: evaluate the trials whose training has finished in --out at every team size asked for "
                   "(transfer's N = 20 policies without its runs at the other N), and write the result files.")
def experiment(experiment: str, preset_name: str, out: Path | None, methods: str | None, uavs: str | None, large: str | None,
               transfer_from: int | None, seeds: str | None, overrides: tuple[str, ...], cpus_per_trial: float,
               gpus_per_trial: float, address: str | None, max_concurrent: int, backend: str, no_train: bool,
               trained_only: bool) -> None:  # fmt: skip
    """Run one of the paper's experiments and write its results CSV, Markdown table and figure."""
    from ehcama.experiments import make_plan, run_experiment
    from ehcama.train import use_threads

    use_threads(0)  # the driver's own evaluations (the reference policies' rows); trials set their own

    _nonnegative("--max-concurrent", max_concurrent)
    plan = make_plan(
        experiment, preset_name,
        methods=tuple(m.strip() for m in methods.split(",")) if methods else None,
        uavs=_int_list("--uavs", uavs), large=_int_list("--large", large), seeds=_int_list("--seeds", seeds),
        transfer_from=transfer_from, overrides=_parse_overrides(overrides) or None,
    )  # fmt: skip
    out = out if out is not None else Path("results") / preset_name
    for flag, given in (("--no-train", no_train), ("--trained-only", trained_only)):
        if given and not (out / "trials").is_dir():
            _fail(f"{flag} works on the trials in --out, and {out} holds none")
    summary = run_experiment(plan, out, train=not no_train, trained_only=trained_only, backend=backend, cpus_per_trial=cpus_per_trial,
                             gpus_per_trial=gpus_per_trial, address=address, max_concurrent=max_concurrent, echo=click.echo)  # fmt: skip
    results = summary["results"]
    click.echo((out / f"{plan.experiment}.md").read_text())
    for path in (*results["paths"].values(), *summary["figures"]):
        click.echo(f"wrote {path}")
    if results["recorded"]:
        click.echo(f"the result files cover the {plan.experiment} of this command and of the earlier runs recorded in "
                   f"{out / (plan.experiment + '.json')}: {results['recorded']} more trials, "
                   f"{len(results['missing_recorded'])} of them not finished")  # fmt: skip
    if no_train:
        partial = f" ({len(results['partial'])} of them partly evaluated: their rows are in the tables)" if results["partial"] else ""
        click.echo(f"--no-train: the results of the {summary['skipped']} finished trials of {summary['trials']}; "
                   f"{len(results['missing'])} not finished{partial}, not trained")  # fmt: skip
        if summary["figure_error"]:
            click.echo(f"ehcama: no figure: {summary['figure_error']}", err=True)
        return
    click.echo(f"{summary['ran']} trials run, {summary['skipped']} reused, in {summary['wall_s']:.0f} s")
    for line in summary["errors"]:
        click.echo(f"ehcama: trial failed: {line}", err=True)
    if summary["figure_error"]:
        click.echo(f"ehcama: no figure: {summary['figure_error']}", err=True)
    untrained = set(summary["untrained"])
    if untrained:
        waiting = len(untrained) - len(summary["no_policy"])
        click.echo(f"--trained-only: left as they are: {waiting} not trained yet (a run without --trained-only trains "
                   f"them), {len(summary['no_policy'])} finished without a policy (named above)")  # fmt: skip
    incomplete = [key for key in results["missing"] if key not in untrained]
    if summary["errors"] or incomplete:
        _fail(f"{len(incomplete)} of {summary['trials']} trials are incomplete "
              f"({len(summary['errors'])} failed this time); run the same command again to retry them")


@app.command()
@click.argument("directory", type=click.Path(path_type=Path))
def plot(directory: Path) -> None:
    """Redraw the figures of an experiment directory from its result files."""
    from ehcama.experiments import draw

    if not directory.is_dir():
        _fail(f"{directory} is not a directory")
    drawn = draw(directory)
    if not drawn:
        _fail(f"{directory} holds no experiment results (scalability.csv, transfer.csv or ablation_curves.csv)")
    for path in drawn:
        click.echo(f"wrote {path}")


@app.command()
@click.argument("directory", type=click.Path(path_type=Path))
@click.option("--readme", default=None, type=click.Path(path_type=Path),
              help="Also rewrite this file's generated block (between the report's two marker lines).")
@click.option("--compare", "compared", multiple=True, metavar="NAME=DIR",
              help="Also compare EHCAMA with the runs of another experiment directory, named NAME (e.g. a --set variant); repeatable.")
@click.option("--check", is_flag=True, help="Write nothing; exit 1 when a page (or the README block) differs from what the result files give.")
def report(directory: Path, readme: Path | None, compared: tuple[str, ...], check: bool) -> int:
    """Write the results page (report.md) of an experiment directory from its result files:
    statistics over training runs and the verdict on each of the paper's claims."""
    from ehcama.experiments.report import PAGE, render, write_report

    if not directory.is_dir():
        _fail(f"{directory} is not a directory")
    others: dict[str, Path] = {}
    for item in compared:
        name, sep, path = item.partition("=")
        if not sep or not name or not Path(path).is_dir():
            _fail(f"--compare takes NAME=DIR with DIR an experiment directory, got {item!r}")
        others[name] = Path(path)
    if check:
        stale = [path for path, text in render(directory, readme, compare=others).items()
                 if not path.is_file() or path.read_text() != text]  # fmt: skip
        for path in stale:
            click.echo(f"out of date: {path} (`ehcama report {directory}` rewrites it)")
        if not stale:
            click.echo(f"up to date: {directory / PAGE}" + (f" and {readme}" if readme else ""))
        return 1 if stale else 0
    for path in write_report(directory, readme, compare=others):
        click.echo(f"wrote {path}")
    return 0


@app.command()
@click.argument("directory", type=click.Path(path_type=Path))
@click.option("--no-eval", is_flag=True, help="Validate the result files only; run no policy.")
@click.option("--uavs", default=None, help="Comma-separated evaluated team sizes to run again (default: every one a trial has).")
@click.option("--trials", default=None, help="Comma-separated trial-key prefixes to check (default: every trial).")
@click.option("--tolerance", default=None, type=float, help="Largest shift of a metric's mean, in standard errors, counted as close (default 4).")
def check(directory: Path, no_eval: bool, uavs: str | None, trials: str | None, tolerance: float | None) -> int:
    """Check an experiment directory again: validate every result file, and run every trial's
    policy.pt on its recorded episodes to compare with its files. Exit 1 when a file is invalid,
    a number differs, or a trial has no policy to check."""
    from ehcama.experiments.check import DEFAULT_TOLERANCE, check_directory

    if not directory.is_dir():
        _fail(f"{directory} is not a directory")
    if tolerance is not None and not tolerance >= 0:
        _fail(f"--tolerance must be a number >= 0, got {tolerance}")
    sizes = _int_list("--uavs", uavs)
    prefixes = [p for p in (trials or "").split(",") if p] or None
    checks = check_directory(directory, evaluate=not no_eval, uavs=sizes,
                             tolerance=DEFAULT_TOLERANCE if tolerance is None else tolerance, echo=click.echo,
                             only=prefixes)  # fmt: skip
    counts: dict[str, int] = {}
    for c in checks:
        counts[c.status] = counts.get(c.status, 0) + 1
    click.echo(f"{len(checks)} checked: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    bad = [c.key for c in checks if c.status in ("invalid", "differs", "no policy")]
    if bad:
        click.echo(f"not passed: {', '.join(bad)}")
    return 1 if bad else 0


@app.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(path_type=Path))
def checkpoint(paths: tuple[Path, ...]) -> None:
    """Write portable.pt of unfinished runs: the last checkpoint without its replay.

    A few MiB instead of hundreds, written into the run directory beside the small files that
    are copied or committed, so that the run continues on a machine its checkpoints/ never
    reached (`ehcama train --resume DIR`, or the same experiment command again), with its replay
    refilled: not an exact resume, and train.log and eval.json say so. PATHS are run directories,
    or experiment or trial directories (each unfinished trial with a checkpoint; the finished
    trials are counted, the other trials with a run named, and skipped). Safe while the runs train.
    """
    from ehcama.train import write_portable

    runs: list[tuple[Path, bool]] = []  # (run directory, named directly)
    for path in paths:
        if (path / "config.json").is_file():
            runs.append((path, True))
        elif (path / "run" / "config.json").is_file():
            runs.append((path / "run", True))
        elif (path / "trials").is_dir():
            try:
                trials = sorted((path / "trials").iterdir())
            except OSError as exc:
                _fail(f"cannot read {path / 'trials'}: {exc.strerror}")
            runs.extend((trial / "run", False) for trial in trials if (trial / "run" / "config.json").is_file())
        else:
            _fail(f"{path} is not a run, trial or experiment directory (no config.json, run/config.json or trials/)")
    failed, finished = [], 0
    for run_dir, named in runs:
        if not named and (run_dir / "eval.json").is_file():
            finished += 1  # (counted, not named: most of a grid)
            continue
        try:
            written, episodes, fresh = write_portable(run_dir)
        except ValueError as exc:
            if named:
                failed.append(str(exc))
            else:
                click.echo(f"skipped: {exc}")
            continue
        size = written.stat().st_size / 2**20
        click.echo(f"{'wrote' if fresh else 'kept'} {written} ({episodes} episodes, {size:.1f} MiB)"
                   + ("" if fresh else ": as far on as checkpoints/last.pt"))  # fmt: skip
    if finished:
        click.echo(f"skipped {finished} finished trial{'s' * (finished != 1)}")
    if failed:
        _fail(failed[0] + (f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""))


@app.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", default=None, type=click.Path(path_type=Path),
              help="Write OUT.md (the table) and OUT.png (the curves) besides printing the table.")
@click.option("--tolerance", default=None, type=float, help="Spread allowed, as a fraction of heuristic minus random return (default 0.05).")
@click.option("--window", default=None, type=int, help="Evaluations the spread is taken over (default 3).")
def curves(paths: tuple[Path, ...], out: Path | None, tolerance: float | None, window: int | None) -> None:
    """Where the learning curves of runs level off (run, trial or experiment directories)."""
    from ehcama.experiments import levelling
    from ehcama.io import atomic_write_text

    tolerance = levelling.LEVEL_TOLERANCE if tolerance is None else tolerance
    window = levelling.LEVEL_WINDOW if window is None else window
    if not tolerance > 0:
        _fail(f"--tolerance must be a number > 0, got {tolerance!r}")
    _positive("--window", window)
    missing = [str(p) for p in paths if not p.is_dir()]
    if missing:
        _fail(f"not a directory: {', '.join(missing)}")
    rows, refs = levelling.read_curves(list(paths))
    summary = levelling.summarize(rows, refs, tolerance, window)
    table = levelling.markdown(summary, refs, tolerance, window)
    click.echo(table)
    if out is not None:
        atomic_write_text(out.with_suffix(".md"), table)
        levelling.figure(rows, summary, refs, out.with_suffix(".png"))
        click.echo(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.png')}")


def main(argv: list[str] | None = None) -> int:
    """Entry point: runs the app and turns user errors into one line and exit code 2."""
    args = sys.argv[1:] if argv is None else argv
    if not args:  # `ehcama` alone: the help, as a success
        args = ["--help"]
    try:
        result = app.main(args=args, prog_name="ehcama", standalone_mode=False)
    except click.UsageError as exc:
        click.echo(f"ehcama: error: {exc.format_message()}", err=True)
        return 2
    except click.exceptions.Abort:
        click.echo("ehcama: aborted", err=True)
        return 130
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except (UserError, ValueError) as exc:
        click.echo(f"ehcama: error: {exc}", err=True)
        return 2
    except NonFiniteError as exc:
        click.echo(f"ehcama: training stopped: {exc}", err=True)
        return 3
    except KeyboardInterrupt:
        if args and args[0] == "experiment":
            click.echo("ehcama: interrupted; the same command continues: finished trials are kept, the others resume", err=True)
        else:
            click.echo("ehcama: interrupted; `ehcama train --resume DIR` continues from the last checkpoint", err=True)
        return 130
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
