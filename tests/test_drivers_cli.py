"""The commands drive the emulated vendor drivers end to end (``--plant roboclaw:`` and
``dynamixel:``, ``sim-board --protocol``)."""

import re

import pytest
from typer.testing import CliRunner

from board_process import start_board
from nfqdrive.cli import app
from nfqdrive.data import read_log
from nfqdrive.learning.collection import episode_lengths


@pytest.mark.parametrize(("protocol", "spec"), [("roboclaw", "roboclaw:{path}:0x80,0x81"),
                                                ("dynamixel", "dynamixel:{path}:1,2,3")])
def test_collect_train_run_through_an_emulated_driver(tmp_path, protocol, spec):
    board, path = start_board("--protocol", protocol, "--motors", "3", "--load", "floor")
    runner = CliRunner()
    plant = spec.format(path=path)
    try:
        log = tmp_path / "log.parquet"
        result = runner.invoke(app, ["collect", "--plant", plant, "--motors", "3", "--episodes",
                                     "2", "--cycles", "15", "--out", str(log), "--max-target",
                                     "60", "--no-realtime", "--quiet"])
        # paced: a loaded machine may show late cycles (exit 3, unhealthy), the data are kept
        assert result.exit_code in (0, 3), result.output
        loaded = read_log(log)
        first = loaded.metadata["identification_cycles"]  # longer than the 2 x 15 budget:
        planned = (first + sum(episode_lengths(2 * 15, 15, first))) * 3  # one episode
        # a late cycle is invalid and gives no transition: every motor-cycle is logged or
        # counted, and on a machine shared with other work (CI beside a sweep lost 7 of 230
        # cycles) no more than a twentieth is lost
        not_logged = int(re.search(r"\((\d+) motor-cycles not logged", result.output).group(1))
        assert len(loaded) + not_logged == planned and not_logged <= planned // 20, result.output
        assert loaded.metadata["plant"]["class"] != "DCMotor"
        config = tmp_path / "recipe.json"
        config.write_text('{"nfq": {"epochs": 5, "hidden": [6, 5]}, "relabel_targets": 0}')
        controller = tmp_path / "c.npz"
        result = runner.invoke(app, ["train", str(log), "--out", str(controller), "--config",
                                     str(config), "--iterations", "1", "--quiet"])
        assert result.exit_code == 0, result.output
        result = runner.invoke(app, ["run", str(controller), "--plant", plant, "--motors", "3",
                                     "--targets", "20", "--hold", "10", "--no-realtime",
                                     "--quiet"])
        assert result.exit_code in (0, 3), result.output  # a 1-iteration net may be unhealthy
        assert "health:" in result.output and "final command 0" not in result.output
    finally:
        board.terminate()
        board.wait(timeout=10)


def test_a_driver_config_for_another_plant_is_refused(tmp_path):
    result = CliRunner().invoke(app, ["run", "c.npz", "--plant", "sim", "--driver-config",
                                      str(tmp_path / "x.json")])
    assert result.exit_code == 2
