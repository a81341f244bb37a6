"""Tests for the `nfqdrive` command line as a whole."""

import json
import subprocess
import sys

from typer.testing import CliRunner

from nfqdrive.cli import app
from nfqdrive.data import read_log

COMMANDS = ("curve", "motor", "pid", "robot", "reproduce", "collect", "learn", "train", "run",
            "sim-board", "export", "recipe")


def test_every_command_is_registered_with_help():
    runner = CliRunner()
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in COMMANDS:
        sub = runner.invoke(app, [command, "--help"])
        assert sub.exit_code == 0, (command, sub.output)


def test_motor_help_names_every_preset_without_importing_the_simulator():
    # The help lists the motor files itself, so a new preset shows; it must agree with the
    # package's own list, and building it must not import the numba simulator.
    from nfqdrive.cli.common import PRESETS_HELP
    from nfqdrive.plants.motors import preset_names

    listed = PRESETS_HELP.split("(", 1)[1].split(";", 1)[0].split(", ")
    assert listed == preset_names()
    code = ("import sys, nfqdrive.cli.common\n"
            "assert 'nfqdrive.plants.dc_motor' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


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


def test_several_loads_learn_on_the_load_estimate_through_collect_train_and_learn(tmp_path):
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
    assert learned.task.config.load_signal == "load_estimate"
    # its zero is the identification's mean over the three loads (A per rad/s per cycle)
    assert learned.task.config.load_prior > 0
    log = tmp_path / "log.parquet"
    result = runner.invoke(app, ["collect", *pooled, "--fast", "--episodes", "2", "--cycles",
                                 "100", "--out", str(log), "--quiet"])
    assert result.exit_code == 0, result.output
    assert read_log(log).state_names[0] == "load_estimate"
    limits = read_log(log).metadata["target_limits_rad_s"]
    assert len(set(limits)) == 3 and limits[0] > limits[2]  # the free wheel reaches further
    result = runner.invoke(app, ["train", str(log), "--out", str(tmp_path / "c.npz"),
                                 "--config", str(config), "--iterations", "2", "--quiet"])
    assert result.exit_code == 0, result.output
    assert NFQController.load(tmp_path / "c.npz").task.config.load_signal == "load_estimate"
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
    assert result.exit_code == 2 and "load-estimate" in result.output


def test_learn_on_a_simulated_preset_gives_the_controller_nfqdrive_motor_gives(tmp_path):
    """`learn --plant sim --motor M --load L` learns what `nfqdrive motor` learns on M under L:
    the same drive, band, budget and draws, so the same network to the last bit."""
    import numpy as np

    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.experiments.motor import MotorExperimentConfig, setup
    from nfqdrive.learning import Recipe, learn
    from nfqdrive.plants.dc_motor import DCMotor

    overrides = {"episodes": 4, "relabel_targets": 1, "nfq": {"hidden": [6, 5], "epochs": 10}}
    config = tmp_path / "recipe.json"
    config.write_text(json.dumps(overrides))
    result = CliRunner().invoke(app, ["learn", "--plant", "sim", "--motor", "maxon-re25-gp26",
                                      "--load", "nominal", "--seed", "2", "--out",
                                      str(tmp_path / "run"), "--config", str(config),
                                      "--quiet"])
    assert result.exit_code == 0, result.output
    learned = NFQController.load(tmp_path / "run" / "controller.npz")
    s = setup(MotorExperimentConfig(recipe=Recipe().with_overrides(overrides),
                                    motor="maxon-re25-gp26", loads=("nominal",), seed=2,
                                    curve_seeds=0))
    assert s.task.band != 5.0  # not the Tribot's: the drive's own band reached the CLI
    expected = learn(DCMotor(s.params, load=list(s.loads)), s.task, s.recipe, seed=2).controller
    assert learned.task.config == expected.task.config
    for (w, b), (w0, b0) in zip(learned.q.layers, expected.q.layers, strict=True):
        assert np.array_equal(w, w0) and np.array_equal(b, b0)
    log = read_log(tmp_path / "run" / "transitions.parquet")
    assert log.metadata["plant"]["motor"] == "maxon-re25-gp26"
    assert log.metadata["plant"]["load"] == ["nominal"]


def test_pooled_learn_on_the_simulator_gives_nfqdrive_motors_controller_at_its_budget(tmp_path):
    """`nfqdrive motor --load air,floor,heavy` spreads 1.5x the single-load budget over the
    loads and fits two networks afresh at the end; `learn` with one motor per load, that many
    episodes and final networks learns the same network."""
    import numpy as np

    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.experiments.motor import MotorExperimentConfig, setup
    from nfqdrive.learning import Recipe, learn
    from nfqdrive.plants.dc_motor import DCMotor

    tiny = {"relabel_targets": 1, "offline_iterations": 4, "nfq": {"hidden": [6, 5], "epochs": 10}}
    s = setup(MotorExperimentConfig(recipe=Recipe().with_overrides({**tiny, "episodes": 6}),
                                    loads=("air", "floor", "heavy"), seed=1, curve_seeds=0))
    assert s.recipe.episodes == 3  # 6 x 1.5 / 3
    assert s.recipe.final_networks == 2
    config = tmp_path / "recipe.json"
    config.write_text(json.dumps({**tiny, "episodes": s.recipe.episodes,
                                  "final_networks": s.recipe.final_networks}))
    result = CliRunner().invoke(app, ["learn", "--plant", "sim", "--motors", "3", "--load",
                                      "air,floor,heavy", "--seed", "1", "--out",
                                      str(tmp_path / "run"), "--config", str(config),
                                      "--quiet"])
    assert result.exit_code == 0, result.output
    learned = NFQController.load(tmp_path / "run" / "controller.npz")
    expected = learn(DCMotor(s.params, n_motors=3, load=list(s.loads)), s.task, s.recipe,
                     seed=1).controller
    assert learned.task.config == expected.task.config
    for (w, b), (w0, b0) in zip(learned.q.layers, expected.q.layers, strict=True):
        assert np.array_equal(w, w0) and np.array_equal(b, b0)


def test_collect_train_run_on_a_simulated_preset(tmp_path):
    """The user's path on a drive the package was not tuned on: the log, the controller and
    the run all carry that drive's band and loads."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.evaluation.evaluate import drive_band
    from nfqdrive.plants.motors import load_motor

    runner = CliRunner()
    drive = ["--plant", "sim", "--motor", "pololu-37d-30", "--load", "nominal"]
    log = tmp_path / "log.parquet"
    result = runner.invoke(app, ["collect", *drive, "--fast", "--episodes", "3", "--cycles",
                                 "100", "--out", str(log), "--quiet"])
    assert result.exit_code == 0, result.output
    band = drive_band(load_motor("pololu-37d-30").params)
    header = read_log(log).metadata
    assert header["band_rad_s"] == band and band < 5.0  # the Pololu's 33 rad/s reach / 24
    assert header["plant"]["motor"] == "pololu-37d-30"
    config = tmp_path / "recipe.json"
    config.write_text('{"relabel_targets": 1, "nfq": {"hidden": [6, 5], "epochs": 10}}')
    result = runner.invoke(app, ["train", str(log), "--out", str(tmp_path / "c.npz"),
                                 "--config", str(config), "--iterations", "2", "--quiet"])
    assert result.exit_code == 0, result.output
    assert NFQController.load(tmp_path / "c.npz").task.config.band == band
    result = runner.invoke(app, ["run", str(tmp_path / "c.npz"), *drive, "--targets", "10,-10",
                                 "--hold", "20", "--quiet", "--no-realtime"])
    assert result.exit_code in (0, 3), result.output  # 3: a tiny controller, unhealthy
    assert "optimality ratio" in result.output and "no model" not in result.output
    result = runner.invoke(app, ["run", str(tmp_path / "c.npz"), *drive, "--targets", "80",
                                 "--quiet", "--no-realtime"])
    assert result.exit_code == 2 and "--targets" in result.output  # beyond the Pololu's reach
    result = runner.invoke(app, ["run", str(tmp_path / "c.npz"), "--plant", "sim", "--targets",
                                 "10", "--hold", "5", "--quiet", "--no-realtime"])
    assert "learned on the simulated pololu-37d-30; this run simulates tribot-re35" in \
        " ".join(result.output.split())  # --motor forgotten: said, not refused


def test_the_simulated_drive_is_checked_before_anything_runs(tmp_path):
    runner = CliRunner()
    for args, words in [(["--motor", "no-such-motor"], "unknown motor preset"),
                        (["--motor", str(tmp_path / "missing.json")], "does not exist"),
                        (["--motor", "maxon-re25-gp26", "--load", "floor"],
                         "this drive's loads are ['free', 'nominal', 'heavy']"),
                        (["--plant", "serial:/dev/null", "--motor", "maxon-re25-gp26"],
                         "applies to --plant sim only"),
                        (["--plant", "serial:/dev/null", "--load", "air"],
                         "applies to --plant sim only")]:
        out = tmp_path / "never"
        result = runner.invoke(app, ["learn", *args, "--out", str(out), "--quiet"])
        assert result.exit_code == 2, (args, result.output)
        assert words in " ".join(result.output.split()), (args, result.output)
        assert not out.exists()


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
