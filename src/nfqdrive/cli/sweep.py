"""``nfqdrive sweep``: trials of an experiment over seeds and settings, locally or on Ray."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from nfqdrive.cli.common import fail, out_dir

#: The experiments a sweep runs: each one's trial function ``trial(settings, seed)`` and the
#: configuration class whose defaults the trial runs under (``module:name``).
EXPERIMENTS = {"motor": ("nfqdrive.experiments.motor:trial",
                         "nfqdrive.experiments.motor:MotorExperimentConfig"),
               "robot": ("nfqdrive.experiments.robot:trial",
                         "nfqdrive.experiments.robot:RobotExperimentConfig")}


def experiment_defaults(experiment: str) -> str:
    """The fingerprint of an experiment's default configuration (its recipe included): a
    trial run under other defaults is run again."""
    from nfqdrive import trials as runner

    if experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {experiment!r}; choose one of "
                         f"{sorted(EXPERIMENTS)}")
    config = runner.resolve(EXPERIMENTS[experiment][1])
    return runner.fingerprint(config().to_dict())


def register(app: typer.Typer) -> None:
    """Add ``sweep`` to ``app``."""
    app.command("sweep")(sweep)


def sweep(
    out: Annotated[Path, typer.Option("--out", help=(
        "Output directory: results.parquet (one row per trial), summary.md (per setting and "
        "load: median and worst ratio, seeds settling every task) and summary.png; an "
        "existing table is resumed (finished trials are not run again)."))],
    experiment: Annotated[str, typer.Option("--experiment", help="motor (section III on a "
                                            "simulated drive) or robot (section IV).")] = "motor",
    seeds: Annotated[str, typer.Option("--seeds", help="Seeds A:B (A..B-1) or N (0..N-1).")]
    = "0:5",
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="field=value for every trial (repeatable): a recipe field (`nfqdrive "
        "recipe`; nfq.epochs=200 for the network's) or the experiment's (motor, loads, band "
        "for motor). Values are JSON where they parse.")] = None,
    grid: Annotated[list[str] | None, typer.Option(
        "--grid", help="field=v1,v2,... swept (repeatable; every combination).")] = None,
    backend: Annotated[str, typer.Option("--backend", help="local (processes on this machine) "
                                         "or ray (a local Ray instance, or a cluster with "
                                         "--address).")] = "local",
    address: Annotated[str | None, typer.Option(
        "--address", help="Ray cluster to join, e.g. ray://head:10001 or auto (with --backend "
        "ray).")] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, max=256, help="Trials run at "
                                         "once (local processes, or Ray's CPUs when it is "
                                         "started here).")] = 1,
    rerun_stale: Annotated[bool, typer.Option(
        "--rerun-stale", help="Measure again the finished trials that other code measured "
        "(another nfqdrive version or a changed checkout); the rows they replace are kept in "
        "superseded.parquet. Without it they are kept and reported.")] = False,
) -> None:
    """Run an experiment's trials over seeds and settings into one table: results.parquet holds
    one row per trial (experiment, seed, every swept field, status, optimality ratio and
    settled fraction per load, transitions, wall seconds); a failing trial is recorded and
    the sweep goes on; each finished trial's controller is kept under OUT/trials/. Run it again
    to resume."""
    from nfqdrive import trials as runner

    out_dir(out)
    if experiment not in EXPERIMENTS:
        raise typer.BadParameter(f"choose one of {sorted(EXPERIMENTS)}",
                                 param_hint="--experiment")
    if backend not in ("local", "ray"):
        raise typer.BadParameter("choose local or ray", param_hint="--backend")
    if address is not None and backend != "ray":
        raise typer.BadParameter("applies to --backend ray", param_hint="--address")
    try:
        chosen = runner.parse_seeds(seeds)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--seeds") from None
    fixed, varied = {}, {}
    for option, items in (("--set", set_ or []), ("--grid", grid or [])):
        for item in items:
            try:
                name, value = runner.parse_assignment(item, option)
                if option == "--set":
                    fixed[name] = runner.parse_value(value)
                else:
                    varied[name] = runner.parse_values(value)
            except ValueError as exc:
                raise typer.BadParameter(str(exc), param_hint=option) from None
    trials = runner.grid(experiment, EXPERIMENTS[experiment][0], chosen, fixed, varied,
                         experiment_defaults(experiment))
    typer.echo(f"{len(trials)} trials of {experiment} on {backend} with {workers} worker(s)")
    old = runner.stale(trials, out)
    if old:
        versions = ", ".join(sorted({str(row.get("code") or "unrecorded") for row in old}))
        typer.echo(f"{len(old)} finished trial(s) here were measured by other code ({versions}; "
                   f"this is {runner.code_version()}): " + (
                       "measuring them again (the old rows go to superseded.parquet)"
                       if rerun_stale else "kept; --rerun-stale measures them again"))

    def report(row, done: int, total: int) -> None:
        figures = ", ".join(f"{k} {v:.2f}" for k, v in row.items()
                            if k.startswith("optimality_ratio.") and v is not None)
        typer.echo(f"[{done}/{total}] seed {row['seed']}: {row['status']} "
                   f"({row['wall_seconds']:.0f} s) {figures or row.get('error', '')}")

    try:
        rows = runner.run_trials(trials, out, backend=backend, workers=workers,
                                 address=address, progress=report, rerun_stale=rerun_stale)
    except ImportError as exc:
        raise fail(str(exc)) from None
    plot = runner.summary_plot(rows, out / "summary.png")
    table = runner.summary_table(rows)
    if len(table) > 2:
        (out / "summary.md").write_text("\n".join(table) + "\n")
        typer.echo("\n".join(table))
    failed = sum(row["status"] != "ok" for row in rows)
    typer.echo(f"{len(rows) - failed} of {len(rows)} trials finished; wrote "
               f"{out / 'results.parquet'}" + (f" and {plot}" if plot else ""))
    kept = sum(bool(row.get(runner.FILES)) for row in rows)
    if kept:
        typer.echo(f"{kept} trial(s)' controllers are under {out / runner.TRIAL_FILES} (each row's "
                   f"{runner.FILES!r} column names its own)")
    if failed:
        raise typer.Exit(1)
