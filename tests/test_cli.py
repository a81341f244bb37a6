"""Tests for the `nfqdrive` command line as a whole."""

import subprocess
import sys

from typer.testing import CliRunner

from nfqdrive.cli import app

COMMANDS = ("curve", "motor", "pid", "robot", "reproduce", "collect", "train", "run",
            "sim-board", "export")


def test_every_command_is_registered_with_help():
    runner = CliRunner()
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in COMMANDS:
        sub = runner.invoke(app, [command, "--help"])
        assert sub.exit_code == 0, (command, sub.output)


def test_command_line_loads_without_pytorch():
    # A robot laptop runs and exports controllers without the training stack.
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from typer.testing import CliRunner\n"
        "from nfqdrive.cli import app\n"
        "out = CliRunner().invoke(app, ['--help']).output\n"
        "assert all(c in out for c in ('run', 'export', 'collect', 'robot', 'pid')), out\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
