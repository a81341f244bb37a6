"""The ``nfqdrive`` command line: thin wrappers that parse options and call experiments."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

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


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
