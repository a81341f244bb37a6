"""The ``nfqdrive`` command line: thin wrappers that parse options and call experiments."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

app = typer.Typer(
    name="nfqdrive",
    help="Learn DC-motor speed controllers with Neural Fitted Q Iteration (Hafner & Riedmiller).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

OutDir = Annotated[Path, typer.Option("--out", help="Output directory (created if missing).")]
Seed = Annotated[int, typer.Option("--seed", help="Seed of every random draw of the run.")]


@app.callback()
def _root() -> None:
    """Learn DC-motor speed controllers with Neural Fitted Q Iteration (Hafner & Riedmiller).

    Units: speeds in wheel-side rad/s, currents in A, times in s, amplifier input u normalised
    to [-1, 1] (PWM duty)."""


@app.command()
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

    if not 0.0 < u_step <= 0.05:
        raise typer.BadParameter("must be in (0, 0.05]", param_hint="--u-step")
    result = compute_curve(u_step=u_step)
    paths = write_curve(result, out)
    for name in result.speeds:
        typer.echo(
            f"{name:6s} max speed {np.max(np.abs(result.speeds[name])):6.1f} rad/s, "
            f"nonlinearity {result.nonlinearity(name):.3f}"
        )
    typer.echo(f"wrote {paths['csv']} and {paths['png']}")


@app.command()
def motor(
    out: OutDir = Path("runs/motor"),
    seed: Seed = 0,
    load: Annotated[
        str, typer.Option(help="Load condition learned on: air (L0), floor (L1), heavy (L2).")
    ] = "air",
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes of 100 cycles (33 ms each) of interaction.")
    ] = 60,
    epochs: Annotated[int, typer.Option(min=1, help="Rprop epochs per NFQ iteration.")] = 300,
    relabel: Annotated[
        int, typer.Option(min=0, help="Relabelled copies of each transition (0: paper).")
    ] = 9,
    relabel_near: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Share of relabelled targets drawn near "
                            "the recorded speed (normal, std 3 bands) instead of uniform.")
    ] = 0.5,
    hidden: Annotated[
        str, typer.Option(help="Hidden layer widths of the Q-network, comma-separated "
                          "(the paper: 10,10).")
    ] = "20,20",
    inband_cost: Annotated[
        float, typer.Option(min=0.0, max=0.99, help="Cost shaping inside the band: a cycle "
                            "with error E costs c * this * (E / band)^2 (0: eq. (2) exactly).")
    ] = 0.95,
    average_last: Annotated[
        int, typer.Option(min=1, help="The controller averages the Q-functions of the last N "
                          "NFQ calls (one network, N times as wide; 1: the newest alone).")
    ] = 5,
    curve_seeds: Annotated[
        int, typer.Option(min=0, help="Seeds of the learning curve (0 skips it).")
    ] = 5,
    eval_tasks: Annotated[int, typer.Option(min=1, help="Evaluation tasks per load.")] = 20,
) -> None:
    """Paper section III: learn a speed controller from scratch on the simulated motor
    (growing batch, epsilon-greedy, NFQ every 2 episodes), evaluate it on seeded task sets of
    every load against the bound, and write OUT/report.md, OUT/metrics.json, the figures
    (figs. 5-8, learning curve, free controller under load), OUT/controller.npz and the
    transition log OUT/transitions.parquet."""
    import dataclasses

    from nfqdrive.experiments.motor import (
        MotorExperimentConfig,
        default_learning,
        run_motor_experiment,
    )
    from nfqdrive.plants.dc_motor import resolve_load

    try:
        resolve_load(load)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--load") from None
    try:
        widths = tuple(int(w) for w in hidden.split(","))
        nfq = dataclasses.replace(default_learning().nfq, hidden=widths, epochs=epochs,
                                  seed=seed)
    except ValueError as exc:
        raise typer.BadParameter(f"{hidden!r}: {exc}", param_hint="--hidden") from None
    base = default_learning()
    learning = dataclasses.replace(base, load=load, episodes=episodes,
                                   relabel_targets=relabel, relabel_near_fraction=relabel_near,
                                   seed=seed, nfq=nfq, average_last=average_last,
                                   task=dataclasses.replace(base.task, inband_cost=inband_cost))
    config = MotorExperimentConfig(learning=learning, curve_seeds=curve_seeds,
                                   eval_tasks=eval_tasks)
    metrics = run_motor_experiment(out, config, progress=typer.echo)
    for name, per_load in metrics["controllers"].items():
        for load_name, m in per_load.items():
            typer.echo(f"{name:5s} {load_name:6s} optimality ratio "
                       f"{m['optimality_ratio']:.2f}  settled {m['settled_fraction']:.2f}")
    typer.echo(f"wrote {out / 'report.md'}")


@app.command()
def reproduce(
    out: OutDir = Path("runs/reproduce"),
    curve_seeds: Annotated[
        int, typer.Option(min=0, help="Seeds of the section III learning curve.")
    ] = 5,
    pid_budget: Annotated[
        int, typer.Option(min=2, help="Candidate gain sets per PID tuning run.")
    ] = 1200,
) -> None:
    """The whole paper on the simulators: fig. 4, section III, fig. 9 and section IV into
    OUT/{fig4,motor,pid,robot}/, with OUT/report.md putting each claim of the paper beside
    the measured figure and OUT/summary.json (claims and wall times in s)."""
    from nfqdrive.experiments.motor import MotorExperimentConfig
    from nfqdrive.experiments.reproduce import run_reproduce

    summary = run_reproduce(out, motor=MotorExperimentConfig(curve_seeds=curve_seeds),
                            pid_budget=pid_budget, progress=typer.echo)
    for row in summary["claims"]:
        typer.echo(f"- {row['claim']}\n    nfqdrive: {row['nfqdrive']}")
    typer.echo(f"wall time {summary['timings_s']['total']:.0f} s; wrote {out / 'report.md'}")


def _register_commands() -> None:
    from nfqdrive.experiments.pid import register as register_pid
    from nfqdrive.export.commands import register as register_export
    from nfqdrive.runtime.commands import register as register_runtime

    register_pid(app)
    register_runtime(app)
    register_export(app)
    try:
        from nfqdrive.experiments.robot import register as register_robot
    except ImportError:  # the robot experiment lands separately
        return
    register_robot(app)


_register_commands()


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
