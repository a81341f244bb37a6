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


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
