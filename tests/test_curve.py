"""Tests for the fig. 4 experiment and the `nfqdrive curve` command."""

import csv

import numpy as np
from typer.testing import CliRunner

from nfqdrive.cli import app


def test_curve_command_writes_csv_and_png(tmp_path):
    result = CliRunner().invoke(app, ["curve", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((tmp_path / "curve.csv").open()))
    assert set(rows[0]) == {"load", "u", "speed"}
    for load in ("air", "floor", "heavy"):
        u = np.array([float(r["u"]) for r in rows if r["load"] == load])
        assert u[0] == -1.0 and u[-1] == 1.0 and np.max(np.diff(u)) <= 0.05 + 1e-9
    assert (tmp_path / "curve.png").stat().st_size > 10_000


def test_curve_command_rejects_coarse_step(tmp_path):
    result = CliRunner().invoke(app, ["curve", "--out", str(tmp_path), "--u-step", "0.2"])
    assert result.exit_code != 0
