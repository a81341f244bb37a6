"""The paper's experiments as commands: ``curve``, ``motor``, ``pid``, ``robot``, ``reproduce``."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from nfqdrive.cli.common import PRESETS_HELP, ConfigOpt, SeedOpt, fail, out_dir, recipe_from
from nfqdrive.experiments.reporting import fmt

OutDir = Annotated[Path, typer.Option("--out", help="Output directory (created if missing).")]


def register(app: typer.Typer) -> None:
    """Add this module's commands to ``app``."""
    for command in (curve, motor, pid, robot, reproduce):
        app.command()(command)


def curve(
    out: OutDir = Path("runs/curve"),
    u_step: Annotated[
        float, typer.Option(help="Spacing of the amplifier inputs u (normalised), at most 0.05.")
    ] = 0.05,
) -> None:
    """Paper fig. 4: steady-state wheel speed (rad/s) against amplifier input u in [-1, 1] for
    the three load conditions, beside the ideal linear motor. Writes OUT/curve.csv (columns
    load,u,speed), OUT/curve.png and OUT/curve.json (nonlinearity per load)."""
    from nfqdrive.experiments.curve import compute_curve, write_curve

    out_dir(out)
    if not 0.0 < u_step <= 0.05:
        raise typer.BadParameter("must be in (0, 0.05]", param_hint="--u-step")
    result = compute_curve(u_step=u_step)
    paths = write_curve(result, out)
    for name in result.speeds:
        typer.echo(f"{name:6s} max speed {np.max(np.abs(result.speeds[name])):6.1f} rad/s, "
                   f"nonlinearity {result.nonlinearity(name):.3f}")
    typer.echo(f"wrote {paths['csv']} and {paths['png']}")


def motor(
    out: OutDir = Path("runs/motor"),
    seed: SeedOpt = 0,
    motor_name: Annotated[str, typer.Option(
        "--motor", help=f"The drive: {PRESETS_HELP} or a motor file.")
    ] = "tribot-re35",
    load: Annotated[str, typer.Option(
        "--load", help="Load learned on, or several comma-separated (pooled: one network from "
        "episodes on all, 1.5x the single-load budget, two networks fitted afresh at the end, "
        "also scored on a held-out load); the "
        "preset's loads, e.g. air, floor, heavy for the Tribot.")] = "",
    band: Annotated[float | None, typer.Option(
        "--band", help="The band, rad/s (default: the drive's free reachable speed / 24, at "
        "least 8 x its speed noise: 5 rad/s on the Tribot).")] = None,
    config: ConfigOpt = None,
    curve_seeds: Annotated[
        int, typer.Option(min=0, help="Seeds of the learning curve (0 skips it).")
    ] = 5,
    eval_tasks: Annotated[int, typer.Option(min=1, help="Evaluation tasks per load.")] = 20,
) -> None:
    """Paper section III: learn a speed controller from scratch on a simulated drive with the
    learning recipe (identification, growing batch, epsilon-greedy, NFQ every 2 episodes),
    evaluate it on seeded task sets of every load against the bound, and write OUT/report.md,
    OUT/metrics.json, OUT/config.json, the figures (figs. 5-8, learning curve, the controller
    under every load), OUT/controller.npz and the transition log OUT/transitions.parquet."""
    from nfqdrive.experiments.motor import MotorExperimentConfig, run_motor_experiment, setup
    from nfqdrive.plants.motors import load_motor

    out_dir(out)
    try:
        params = load_motor(motor_name).params
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--motor") from None
    names = tuple(n.strip() for n in load.split(",") if n.strip()) or params.load_names[:1]
    if band is not None and not (math.isfinite(band) and band > 0):
        raise typer.BadParameter(f"must be a speed in rad/s > 0, got {band}",
                                 param_hint="--band")
    try:
        experiment = MotorExperimentConfig(recipe=recipe_from(config), motor=motor_name,
                                           loads=names, band=band, seed=seed,
                                           curve_seeds=curve_seeds, eval_tasks=eval_tasks)
        setup(experiment)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--load") from None
    metrics = run_motor_experiment(out, experiment, progress=typer.echo)
    for load_name, m in metrics["controllers"]["nfq"].items():
        typer.echo(f"nfq {load_name:12s} optimality ratio {fmt(m['optimality_ratio'])}  "
                   f"settled {m['settled_fraction']:.2f}")
    typer.echo(f"wrote {out / 'report.md'}")


def _controller_file(path: Path | None, option: str):
    """A controller file, loaded now so a bad one fails before any work."""
    from nfqdrive.control.nfq_controller import NFQController

    if path is None:
        return None
    if not path.is_file():
        raise typer.BadParameter(f"controller file {path} does not exist or is not a file",
                                 param_hint=option)
    try:
        return NFQController.load(path)
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint=option) from None


def pid(
    out: OutDir = Path("runs/pid"),
    seed: SeedOpt = 0,
    nfq: Annotated[Path | None, typer.Option(
        "--nfq", help="NFQ controller file (.npz); default: learn one on the free motor.")
    ] = None,
    tasks_per_load: Annotated[int, typer.Option(
        min=1, help="Tasks per load condition (tuning and evaluation set).")] = 20,
    budget: Annotated[int, typer.Option(
        min=2, help="Candidate gain sets per tuning run (differential evolution).")] = 1200,
    held_out: Annotated[bool, typer.Option(
        help="Also evaluate on fresh task sets (seed + 1).")] = True,
    identification_seconds: Annotated[float, typer.Option(
        "--identification-seconds", min=0.5, help="Plant time, s, of the duty-step experiment "
        "the identified PIs are designed from (per load).")] = 10.0,
) -> None:
    """Paper fig. 9 and the PID baselines: PID gains tuned by differential evolution on the
    evaluation task sets (one set for all loads, and one per load; u direct and restricted to
    the integrating actions), and the PIs an engineer would pick from a short experiment on
    each load (identified model + SIMC rule or tuning on the model; relay auto-tuning, each
    with its identification_seconds), compared with an NFQ controller and the bound. Writes
    OUT/fig9.png, OUT/report.md, OUT/metrics.json and OUT/pid_gains.json (reused while the
    set-up is unchanged)."""
    from nfqdrive.experiments.pid import run_pid_experiment, where_pid_wins

    out_dir(out)
    controller = _controller_file(nfq, "--nfq")
    result = run_pid_experiment(out, seed=seed, nfq=controller, tasks_per_load=tasks_per_load,
                                tuning_budget=budget, held_out=held_out,
                                identification_seconds=identification_seconds,
                                progress=typer.echo)
    for line in where_pid_wins(result):
        typer.echo(line)


def robot(
    out: OutDir = Path("runs/robot"),
    seed: SeedOpt = 0,
    free_controller: Annotated[Path | None, typer.Option(
        "--free-controller", help="Section III controller file (.npz); default: learn one on "
        "the free motor.")] = None,
) -> None:
    """Paper section IV: NFQ learned on the simulated robot from 50 x 150 cycles of random
    driving, compared on drive commands (fig. 10 and seeded chains) with the free-motor
    controller, a jointly tuned PID and the bound (a search on the noise-free robot). Writes
    OUT/report.md, OUT/fig10.png, OUT/controller.npz, OUT/transitions.parquet, OUT/config.json
    and OUT/metrics.json."""
    from nfqdrive.experiments.robot import CONTROLLER_NAMES, run_robot_experiment

    out_dir(out)
    free = _controller_file(free_controller, "--free-controller")
    config = dataclasses.replace(robot_config(), seed=seed)
    result = run_robot_experiment(out, config, free, progress=lambda m: typer.echo(m, err=True))
    for name in CONTROLLER_NAMES:
        m = result["controllers"][name]
        typer.echo(f"{name}: optimality ratio {m['optimality_ratio']:.2f}, settled "
                   f"{m['settled_fraction']:.2f}")
    typer.echo(f"wrote {out / 'report.md'}")


def robot_config():
    """The configuration of the ``robot`` and ``reproduce`` commands (tests shrink it)."""
    from nfqdrive.experiments.robot import RobotExperimentConfig

    return RobotExperimentConfig()


def reproduce(
    out: OutDir = Path("runs/reproduce"),
    curve_seeds: Annotated[
        int, typer.Option(min=0, help="Seeds of the section III learning curve.")
    ] = 5,
    pid_budget: Annotated[
        int, typer.Option(min=2, help="Candidate gain sets per PID tuning run.")
    ] = 1200,
    readme: Annotated[Path | None, typer.Option(
        "--readme", help="Also write the results table into this README, between its "
        "<!-- results:begin --> and <!-- results:end --> markers.")] = None,
) -> None:
    """The whole paper on the simulators: fig. 4, section III, fig. 9 and section IV into
    OUT/{fig4,motor,pid,robot}/, with OUT/report.md putting each claim of the paper beside
    the measured figure, OUT/results.md (the results table) and OUT/summary.json (claims and
    wall times in s)."""
    from nfqdrive.experiments.motor import MotorExperimentConfig
    from nfqdrive.experiments.reproduce import run_reproduce, update_readme

    if out.exists() and not out.is_dir():
        raise fail(f"--out {out} exists and is not a directory")
    if readme is not None and "<!-- results:begin -->" not in (
            readme.read_text() if readme.is_file() else ""):
        raise typer.BadParameter(f"{readme} is no file with a <!-- results:begin --> block",
                                 param_hint="--readme")
    summary = run_reproduce(out, motor=MotorExperimentConfig(curve_seeds=curve_seeds),
                            robot=robot_config(), pid_budget=pid_budget, progress=typer.echo)
    for row in summary["claims"]:
        typer.echo(f"- {row['claim']}\n    nfqdrive: {row['nfqdrive']}")
    if readme is not None:
        update_readme(readme, (out / "results.md").read_text())
        typer.echo(f"wrote the results table into {readme}")
    typer.echo(f"wall time {summary['timings_s']['total']:.0f} s; wrote {out / 'report.md'}")
