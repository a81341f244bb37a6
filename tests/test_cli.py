"""Tests for the `nfqdrive` command line as a whole."""

import subprocess
import sys

from typer.testing import CliRunner

from nfqdrive.cli import app

COMMANDS = ("curve", "motor", "pid", "robot", "reproduce", "collect", "learn", "train", "run",
            "sim-board", "export", "recipe")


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


def test_several_loads_learn_on_the_speed_change_through_collect_train_and_learn(tmp_path):
    """The user's pooled-load path picks the load signal `nfqdrive motor` does."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.data import read_log

    runner = CliRunner()
    config = tmp_path / "recipe.json"
    config.write_text('{"episodes": 2, "relabel_targets": 1, "nfq": {"hidden": [6, 5], '
                      '"epochs": 10}}')
    pooled = ["--plant", "sim", "--motors", "3", "--load", "air,floor,heavy"]
    result = runner.invoke(app, ["learn", *pooled, "--out", str(tmp_path / "run"),
                                 "--config", str(config), "--quiet"])
    assert result.exit_code == 0, result.output
    learned = NFQController.load(tmp_path / "run" / "controller.npz")
    assert learned.task.config.load_signal == "speed_change"
    log = tmp_path / "log.parquet"
    result = runner.invoke(app, ["collect", *pooled, "--fast", "--episodes", "2", "--cycles",
                                 "100", "--out", str(log), "--quiet"])
    assert result.exit_code == 0, result.output
    assert read_log(log).state_names[0] == "speed_change"
    limits = read_log(log).metadata["target_limits_rad_s"]
    assert len(set(limits)) == 3 and limits[0] > limits[2]  # the free wheel reaches further
    result = runner.invoke(app, ["train", str(log), "--out", str(tmp_path / "c.npz"),
                                 "--config", str(config), "--iterations", "2", "--quiet"])
    assert result.exit_code == 0, result.output
    assert NFQController.load(tmp_path / "c.npz").task.config.speed_change_input
    result = runner.invoke(app, ["collect", "--plant", "sim", "--fast", "--load-signal",
                                 "speed_change", "--out", str(tmp_path / "one.parquet"),
                                 "--episodes", "2", "--cycles", "100", "--quiet"])
    assert result.exit_code == 0, result.output  # one load, the signal asked for
    assert read_log(tmp_path / "one.parquet").state_names[0] == "speed_change"
    result = runner.invoke(app, ["collect", "--plant", "sim", "--policy", str(tmp_path / "c.npz"),
                                 "--load-signal", "current", "--out", str(tmp_path / "x.parquet")])
    assert result.exit_code == 2 and "learned on the load signal" in result.output
    result = runner.invoke(app, ["learn", "--plant", "sim", "--load-signal", "torque",
                                 "--out", str(tmp_path / "bad")])
    assert result.exit_code == 2 and "speed-change" in result.output


def test_learn_train_run_on_your_own_plant_class(tmp_path):
    """A plant class the package never saw, named on the command line, takes every path."""
    runner = CliRunner()
    plant = 'user_plants:FirstOrderMotor:{"n_motors": 2}'
    config = tmp_path / "recipe.json"
    config.write_text('{"episodes": 2, "relabel_targets": 1, "nfq": {"hidden": [6, 5], '
                      '"epochs": 10}}')
    out = tmp_path / "mine"
    result = runner.invoke(app, ["learn", "--plant", plant, "--out", str(out), "--config",
                                 str(config), "--max-target", "60", "--quiet"])
    assert result.exit_code == 0, result.output
    from nfqdrive.data import read_log

    log = read_log(out / "transitions.parquet")
    assert log.metadata["plant"]["class"] == "user_plants:FirstOrderMotor"
    assert "DCMotor" not in str(log.metadata)
    result = runner.invoke(app, ["train", str(out / "transitions.parquet"), "--out",
                                 str(tmp_path / "c.npz"), "--config", str(config),
                                 "--iterations", "2", "--quiet"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["run", str(tmp_path / "c.npz"), "--plant", plant,
                                 "--targets", "20,-20", "--hold", "10", "--quiet",
                                 "--no-realtime"])
    assert result.exit_code in (0, 3), result.output  # 3: a tiny controller, unhealthy
    assert "no optimality ratio: the plant offers no model" in result.output
    assert "health:" in result.output  # the verdict prints even with --quiet


def test_bad_plant_specs_give_one_line_errors(tmp_path):
    from nfqdrive.control.nfq_controller import NFQController, untrained_q
    from nfqdrive.control.task import SpeedTask

    path = tmp_path / "c.npz"
    NFQController(untrained_q(SpeedTask(), seed=0), SpeedTask()).save(path)
    runner = CliRunner()
    for spec, words in [("nosuchmodule:Plant", "cannot import"),
                        ("user_plants:Nothing", "has no 'Nothing'"),
                        ("user_plants:FirstOrderMotor:[1]", "JSON object"),
                        ("user_plants:FirstOrderMotor:{bad", "not JSON"),
                        ("numpy:ndarray:{}", "failed"),
                        ("serial:", "needs a port")]:
        result = runner.invoke(app, ["run", str(path), "--plant", spec, "--cycles", "1"])
        assert result.exit_code == 2, (spec, result.output)
        assert words in " ".join(result.output.split()), (spec, result.output)


def test_run_against_the_simulator_prints_the_optimality_ratio(tmp_path):
    from nfqdrive.control.nfq_controller import NFQController, untrained_q
    from nfqdrive.control.task import SpeedTask

    path = tmp_path / "c.npz"
    NFQController(untrained_q(SpeedTask(), seed=0), SpeedTask()).save(path)
    result = CliRunner().invoke(app, ["run", str(path), "--plant", "sim", "--targets", "30",
                                      "--hold", "20", "--quiet", "--no-realtime"])
    assert result.exit_code == 3, result.output  # an untrained network holds nothing
    assert "health: unhealthy" in result.output
    line = next(x for x in result.output.splitlines() if x.startswith("optimality ratio"))
    ratio, steps, bound = line.split()[2], line.split()[6].rstrip(","), line.split()[-1][:-1]
    assert float(ratio) == float(steps) / float(bound)
