"""The ``nfqdrive export`` command: write a controller as NumPy, ONNX or C for deployment."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer


class Format(StrEnum):
    """Export formats (see docs/export.md)."""

    numpy = "numpy"
    onnx = "onnx"
    c = "c"
    all = "all"


def export_command(
    controller: Annotated[Path, typer.Argument(
        help="Controller file (.npz) written by `nfqdrive train` / NFQController.save.",
        show_default=False)],
    fmt: Annotated[Format, typer.Option(
        "--format", "-f", case_sensitive=False,
        help="numpy: NAME.py loader + NAME.npz (needs NumPy only); onnx: NAME.onnx (state "
             "(N, 4) float32 -> q_values, action, du); c: NAME.h + NAME.c (float32, <math.h> "
             "only) + NAME_host_test.c; all: every one.", show_default=False)],
    out: Annotated[Path, typer.Option(
        "--out", help="Output directory (created if missing).")] = Path("export"),
    name: Annotated[str, typer.Option(
        "--name", help="Base name of the files, the C symbol prefix and the Python module.")
    ] = "nfq_policy",
) -> None:
    """Export a learned speed controller for deployment without nfqdrive.

    Every export takes the state (the controller's load signal: current I in A, or the speed
    change since the last cycle in rad/s; integrated output U normalised, error E = target -
    speed in rad/s, speed in rad/s), picks argmin_a Q (ties: lowest
    index) and integrates U <- clip(U + dU(a), u_min, u_max), deciding as NFQController does.
    A corrupt, truncated or other-version controller file is refused (exit code 2).
    """
    from nfqdrive.export import FORMATS, check_name, export, load_controller

    try:
        check_name(name)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--name") from None
    try:
        ctl = load_controller(controller)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    formats = FORMATS if fmt is Format.all else (fmt.value,)
    for f in formats:
        try:
            paths = export(ctl, f, out, name)
        except (ImportError, OSError, ValueError) as exc:
            typer.echo(f"error: {f} export failed: {exc}", err=True)
            raise typer.Exit(1) from None
        typer.echo(f"{f}: wrote " + ", ".join(str(p) for p in paths))


def register(app: typer.Typer) -> None:
    """Add the ``export`` command to ``app``."""
    app.command("export")(export_command)
