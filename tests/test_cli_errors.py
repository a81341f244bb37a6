"""Every user mistake on the command line: one error line naming the option, exit code 2 (or
the documented one), no traceback, nothing created or changed, before any work starts."""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from nfqdrive.cli import app
from nfqdrive.plants.protocol import Reading

PART = "part-000000.parquet"
HEADER = "_nfqdrive.json"


class SlowPlant:
    """A plant whose step takes far longer than its cycle (a slow link, a slow sensor)."""

    n_motors = 1

    def __init__(self, cycle_time: float = 0.002, sleep: float = 0.05) -> None:
        self.cycle_time, self.sleep = cycle_time, sleep

    def reset(self, *, seed=None) -> Reading:
        return Reading(current=np.zeros(1), speed=np.zeros(1))

    def step(self, u) -> Reading:
        time.sleep(self.sleep)
        return Reading(current=np.zeros(1), speed=np.zeros(1))


class FailingPlant:
    """A plant whose third step after a reset raises (a driver bug, a lost device)."""

    n_motors = 1
    cycle_time = 0.01

    def reset(self, *, seed=None) -> Reading:
        self.steps = 0
        return Reading(current=np.zeros(1), speed=np.zeros(1))

    def step(self, u) -> Reading:
        self.steps += 1
        if self.steps == 3:
            raise RuntimeError("the driver gave up")
        return Reading(current=np.zeros(1), speed=np.zeros(1))


class SilentPlant:
    """A plant that answers no step in time (``every`` = 1) or every other one (2)."""

    n_motors = 1
    cycle_time = 0.01

    def __init__(self, every: int = 1) -> None:
        self.every = every

    def reset(self, *, seed=None) -> Reading:
        self.steps = 0
        return Reading(current=np.zeros(1), speed=np.zeros(1))

    def step(self, u) -> Reading:
        self.steps += 1
        if self.steps % self.every == 0:
            raise TimeoutError("no reply")
        return Reading(current=np.zeros(1), speed=np.zeros(1))


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def error_line(result, code: int = 2) -> str:
    """The one ``error:`` line of a failed command (asserting the exit code, no traceback)."""
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, result.output
    return lines[0]


def usage_error(result, *words: str) -> str:
    """A usage error: exit 2, the error line is all the command printed, naming ``words``."""
    line = error_line(result, 2)
    assert [x for x in result.output.splitlines() if x.strip()] == [line], result.output
    for word in words:
        assert word in line, (word, line)
    return line


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A controller, a small good log, and broken copies of each."""
    from nfqdrive.control.nfq_controller import NFQController, untrained_q
    from nfqdrive.control.task import SpeedTask

    d = tmp_path_factory.mktemp("files")
    controller = NFQController(untrained_q(SpeedTask(), seed=0), SpeedTask()).save(d / "c.npz")
    good = d / "good.parquet"
    result = invoke("collect", "--out", good, "--fast", "--episodes", 1, "--cycles", 10,
                    "--quiet", "--max-target", 60)
    assert result.exit_code == 0, result.output

    def copy(name: str) -> Path:
        shutil.copytree(good, d / name)
        return d / name

    def set_column(log: Path, column: str, row: int, value) -> None:
        table = pq.read_table(log / PART)
        values = table.column(column).to_numpy().copy()
        values[row] = value
        table = table.set_column(table.schema.get_field_index(column), column, pa.array(values))
        pq.write_table(table, log / PART)

    def edit_header(log: Path, edit) -> None:
        header = json.loads((log / HEADER).read_text())
        edit(header)
        (log / HEADER).write_text(json.dumps(header))

    set_column(copy("action9.parquet"), "action", 3, 9)
    set_column(copy("absurd.parquet"), "s_speed", 4, 1e300)
    set_column(copy("amps.parquet"), "next_current", 2, -5e4)

    def five_actions(h):  # header and task agree on 5 actions, the rows use all 7
        h["action_values"] = h["action_values"][:5]
        h["metadata"]["task"]["action_values"] = h["metadata"]["task"]["action_values"][:5]

    edit_header(copy("five.parquet"), five_actions)
    edit_header(copy("task.parquet"), lambda h: h.update(action_values=h["action_values"][:5]))

    def mirrored(h):  # the same 7 values, in the opposite order: no row's dU matches
        h["action_values"] = h["action_values"][::-1]
        h["metadata"]["task"]["action_values"] = h["metadata"]["task"]["action_values"][::-1]

    edit_header(copy("mirrored.parquet"), mirrored)

    (d / "text.npz").write_text("not a controller")
    np.savez(d / "pickled.npz", header=np.array([{"format": "x"}], dtype=object))
    np.save(d / "array.npy", np.zeros(3))
    os.replace(d / "array.npy", d / "array.npz")
    (d / "empty.npz").write_bytes(b"")
    (d / "a-file").write_text("keep me")
    return {"controller": controller, "good": good, "dir": d,
            **{p.stem: p for p in d.iterdir() if p.name != "good.parquet"}}


# ----------------------------------------------------------------------------- limits
@pytest.mark.parametrize(("args", "words"), [
    (["--speed-limit", "0"], ["--speed-limit", "got 0"]),
    (["--speed-limit", "-1"], ["--speed-limit", "got -1"]),
    (["--speed-limit", "nan"], ["--speed-limit", "got nan"]),
    (["--speed-limit", "inf"], ["--speed-limit", "inf", "--no-limits"]),
    (["--current-limit", "nan"], ["--current-limit", "got nan"]),
    (["--current-limit", "inf"], ["--current-limit", "--no-limits"]),
    (["--speed-limit", "50", "--no-limits"], ["--speed-limit", "--no-limits", "not both"]),
    (["--timeout", "-1"], ["--timeout"]),
    (["--timeout", "nan"], ["--timeout"]),
])
def test_run_refuses_bad_limits(files, args, words, tmp_path):
    record = tmp_path / "r.npz"
    result = invoke("run", files["controller"], "--cycles", 3, "--no-realtime", "--record",
                    record, *args)
    usage_error(result, *words)
    assert not record.exists()


@pytest.mark.parametrize(("args", "option"), [
    (["--speed-limit", "-1"], "--speed-limit"),
    (["--current-limit", "inf"], "--current-limit"),
    (["--cycle-time", "inf"], "--cycle-time"),
    (["--cycle-time", "1e300"], "--cycle-time"),
    (["--cycle-time", "0.00001"], "--cycle-time"),
    (["--max-target", "inf"], "--max-target"),
    (["--max-target", "1e308"], "--max-target"),
    (["--max-target", "500"], "--max-target"),  # beyond the simulator's declared 186 rad/s
    (["--plant", "serial:/dev/null", "--timeout", "-1"], "--timeout"),
    (["--plant", "serial:/dev/null", "--fast"], "--fast"),
    (["--seed", "-1"], "--seed"),
])
def test_collect_refuses_bad_options_and_leaves_nothing_behind(args, option, tmp_path):
    out = tmp_path / "log.parquet"
    line = usage_error(invoke("collect", "--out", out, "--episodes", 1, "--cycles", 5,
                              "--no-realtime", *args), option)
    if option != "--out":
        assert "--out" not in line  # the message blames the option at fault
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_the_corrected_collect_runs_where_the_mistaken_one_failed(tmp_path):
    out = tmp_path / "log.parquet"
    usage_error(invoke("collect", "--out", out, "--speed-limit", "-1", "--fast", "--cycles",
                       5, "--episodes", 1), "--speed-limit")
    result = invoke("collect", "--out", out, "--speed-limit", "500", "--fast", "--cycles", 5,
                    "--episodes", 1, "--quiet")
    assert result.exit_code == 0, result.output
    assert out.is_dir()


@pytest.mark.parametrize("value", ["inf", "1e300", "0.0001", "2"])
def test_run_refuses_a_cycle_time_out_of_range(files, value):
    result = invoke("run", files["controller"], "--cycle-time", value, "--cycles", 3,
                    "--no-realtime")
    usage_error(result, "--cycle-time")


# ----------------------------------------------------------------------------- seeds
@pytest.mark.parametrize("command", [
    ["train", "LOG", "--out", "OUT/c.npz"], ["collect", "--out", "OUT/log.parquet"],
    ["learn", "--out", "OUT/learned"], ["motor", "--out", "OUT/motor"],
    ["pid", "--out", "OUT/pid"], ["robot", "--out", "OUT/robot"], ["sim-board"],
])
def test_a_negative_seed_is_refused_by_every_command(files, command, tmp_path):
    args = [str(files["good"]) if a == "LOG" else a.replace("OUT", str(tmp_path))
            for a in command]
    usage_error(invoke(*args, "--seed", "-1"), "--seed")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- train
@pytest.mark.parametrize(("log", "words"), [
    ("action9", ["row 3", "episode 0, step 3, motor 0", "action index 9", "7 actions"]),
    ("five", ["row 0", "action index 6", "5 actions"]),  # the identification opens with +0.3
    ("task", ["header lists 5 action values", "its task 7"]),
    ("mirrored", ["row 0", "recorded as dU", "header does not describe these rows"]),
    ("absurd", ["row 4", "s_speed = 1e+300 rad/s", "no real wheel speed"]),
    ("amps", ["row 2", "next_current = -50000 A", "no real current"]),
])
def test_train_refuses_a_log_it_must_not_learn_from(files, log, words, tmp_path):
    out = tmp_path / "c.npz"
    result = invoke("train", files[log], "--out", out, "--iterations", 1)
    line = error_line(result)
    for word in words:
        assert word in line, (word, line)
    assert "training on" not in result.output  # refused before any training
    assert not out.exists()


@pytest.mark.parametrize(("where", "words"), [
    ("missing/c.npz", ["--out", "does not exist"]), (".", ["--out", "is a directory"])])
def test_train_refuses_an_out_it_cannot_write_before_training(files, where, words, tmp_path):
    result = invoke("train", files["good"], "--out", tmp_path / where, "--iterations", 1)
    usage_error(result, *words)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- run
def test_run_refuses_a_record_in_a_missing_directory_before_running(files, tmp_path):
    result = invoke("run", files["controller"], "--record", tmp_path / "no" / "r.npz",
                    "--cycles", 3, "--no-realtime")
    usage_error(result, "--record", "does not exist")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("targets", "words"), [
    ("1e308", ["--targets", "no wheel speed"]),
    ("50,300", ["--targets", "300 rad/s", "declared"]),
])
def test_run_refuses_targets_no_plant_reaches(files, targets, words):
    usage_error(invoke("run", files["controller"], "--targets", targets, "--cycles", 3,
                       "--no-realtime"), *words)


def test_run_warns_of_a_target_beyond_the_reachable_speed(files):
    from nfqdrive.evaluation.tasks import SteadyStateMap
    from nfqdrive.plants.dc_motor import DCMotor, MotorParams
    from nfqdrive.plants.protocol import declared_limits

    plant = DCMotor(MotorParams())
    reach = SteadyStateMap(plant.drive_models()[0]).reachable_speed
    target = 0.5 * (reach + declared_limits(plant).speed)  # beyond reach, within the limit
    result = invoke("run", files["controller"], "--targets", f"{target:.1f}", "--hold", 3,
                    "--quiet", "--no-realtime")
    assert result.exit_code in (0, 3), result.output  # it runs: an untrained net is unhealthy
    warning = next(x for x in result.output.splitlines() if x.startswith("warning:"))
    assert f"--targets {target:.1f} rad/s" in warning and f"{reach:.1f} rad/s" in warning


@pytest.mark.parametrize("command", ["run", "collect", "learn"])
def test_a_cycle_the_plant_cannot_serve_is_refused_up_front(files, command, tmp_path):
    plant = f"{__name__}:SlowPlant"  # 2 ms cycle, 50 ms per step
    out = tmp_path / "out"
    args = {"run": ["run", files["controller"], "--targets", "10", "--cycles", 20],
            "collect": ["collect", "--out", out, "--max-target", 10, "--cycles", 20],
            "learn": ["learn", "--out", out, "--max-target", 10]}[command]
    line = error_line(invoke(*args, "--plant", plant, "--no-realtime"))
    assert "cycle time 0.002 s is shorter than one control cycle takes" in line
    suggested = float(re.search(r"cycle_time of ([0-9.]+) s or more", line).group(1))
    assert suggested >= 0.1  # twice the >= 50 ms a step takes
    assert not out.exists()


def test_a_plant_that_never_answers_in_time_is_refused_up_front(files):
    result = invoke("run", files["controller"], "--plant", f"{__name__}:SilentPlant",
                    "--targets", "10", "--cycles", 20, "--no-realtime")
    line = error_line(result)
    assert "answered none of 6 test steps" in line and "Nothing was run" in line
    assert "within +-" not in result.output  # no run report: nothing ran


def test_a_plant_that_misses_some_test_steps_draws_a_warning(files):
    result = invoke("run", files["controller"], "--plant",
                    f'{__name__}:SilentPlant:{{"every": 2}}', "--targets", "10", "--cycles", 6,
                    "--quiet", "--no-realtime")
    assert result.exit_code in (1, 3), result.output  # it runs, and trips the watchdog
    assert "warning: 3 of 6 test steps got no reading" in result.output
    assert "watchdog trip" in result.output


def test_run_help_explains_the_cycle_time_rule():
    text = " ".join(invoke("run", "--help").output.replace("│", " ").split())
    assert "shorter than a controller decision plus a plant step" in text


# ----------------------------------------------------------------------------- controllers
@pytest.mark.parametrize("bad", ["text", "pickled", "array", "empty"])
@pytest.mark.parametrize("command", ["run", "export", "pid", "robot"])
def test_a_bad_controller_file_is_refused_without_allow_pickle_advice(files, bad, command,
                                                                      tmp_path):
    path = files[bad]
    out = tmp_path / "out"
    args = {"run": ["run", path, "--cycles", 3, "--no-realtime"],
            "export": ["export", path, "--format", "numpy", "--out", out],
            "pid": ["pid", "--nfq", path, "--out", out],
            "robot": ["robot", "--free-controller", path, "--out", out]}[command]
    line = error_line(invoke(*args))
    assert path.name in line and "not a readable" in line
    assert "allow_pickle" not in line and "pickle.load" not in line
    if command in ("pid", "robot"):
        assert args[1] in line  # --nfq / --free-controller
    assert not out.exists()


def test_loading_a_pickled_file_through_the_api_never_advises_allow_pickle(files):
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.export import load_controller
    from nfqdrive.nfq import QFunction

    for load in (QFunction.load, NFQController.load, load_controller):
        for bad in ("pickled", "text"):
            with pytest.raises(ValueError) as info:
                load(files[bad])
            assert "allow_pickle" not in str(info.value)
    with pytest.raises(ValueError, match="pickled Python objects"):
        QFunction.load(files["pickled"])


@pytest.mark.parametrize("missing", ["--nfq", "--free-controller"])
def test_a_missing_controller_file_is_named(missing, tmp_path):
    command = "pid" if missing == "--nfq" else "robot"
    usage_error(invoke(command, missing, tmp_path / "none.npz", "--out", tmp_path / "o"),
                missing, "does not exist")


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_controller_and_exported_files_get_the_umask_permissions(files, umask, tmp_path):
    from nfqdrive.control.nfq_controller import NFQController

    previous = os.umask(umask)
    try:
        NFQController.load(files["controller"]).save(tmp_path / "c.npz")
        result = invoke("export", tmp_path / "c.npz", "--format", "all", "--out",
                        tmp_path / "exp")
        assert result.exit_code == 0, result.output
    finally:
        os.umask(previous)
    written = [tmp_path / "c.npz", *(tmp_path / "exp").iterdir()]
    assert tmp_path / "exp" / "nfq_policy.npz" in written
    for path in written:
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, path


# ----------------------------------------------------------------------------- outputs
@pytest.mark.parametrize("command", ["curve", "motor", "reproduce"])
def test_an_out_onto_an_existing_file_is_refused(files, command):
    target = files["a-file"]
    assert "--out" in error_line(invoke(command, "--out", target))
    assert target.read_text() == "keep me"


def test_collect_onto_an_existing_log_speaks_command_line_words(files):
    before = sorted((p.name, p.stat().st_mtime_ns) for p in files["good"].iterdir())
    line = usage_error(invoke("collect", "--out", files["good"], "--fast", "--cycles", 5,
                              "--episodes", 1), "--out", "--append", "--overwrite")
    assert "mode=" not in line
    assert sorted((p.name, p.stat().st_mtime_ns) for p in files["good"].iterdir()) == before


def test_learn_refuses_an_out_holding_a_learning_run(tmp_path):
    (tmp_path / "controller.npz").write_text("an earlier controller")
    usage_error(invoke("learn", "--out", tmp_path), "--out", "controller.npz")
    assert (tmp_path / "controller.npz").read_text() == "an earlier controller"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["controller.npz"]


# ----------------------------------------------------------------------------- sim-board
@pytest.mark.parametrize(("args", "option"), [
    (["--trace", "NODIR/trace.txt"], "--trace"),
    (["--latency", "1e9"], "--latency"),
    (["--latency", "1000000000"], "--latency"),
    (["--cycle-time", "inf"], "--cycle-time"),
    (["--cycle-time", "5"], "--cycle-time"),
    (["--watchdog", "inf"], "--watchdog"),
])
def test_sim_board_refuses_bad_options_before_serving(args, option, tmp_path, monkeypatch):
    import nfqdrive.plants.sim_board

    def serve(*args, **kwargs):  # would serve until killed
        raise AssertionError("the board was started")

    monkeypatch.setattr(nfqdrive.plants.sim_board, "serve", serve)
    args = [a.replace("NODIR", str(tmp_path / "missing")) for a in args]
    usage_error(invoke("sim-board", *args), option)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- --quiet
def test_quiet_still_prints_why_a_run_stopped(files, tmp_path):
    result = invoke("run", files["controller"], "--speed-limit", "0.5", "--targets", "50",
                    "--hold", 30, "--quiet", "--no-realtime")
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "stopped: motor 0 speed" in result.output and "health: failed" in result.output

    out = tmp_path / "log.parquet"
    result = invoke("collect", "--out", out, "--speed-limit", "0.5", "--episodes", 1,
                    "--cycles", 30, "--quiet", "--no-realtime")
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "stopped: motor 0 speed" in result.output and "health: failed" in result.output


@pytest.mark.parametrize("command", ["run", "collect", "learn"])
def test_quiet_still_prints_a_plant_error(files, command, tmp_path):
    args = {"run": ["run", files["controller"], "--targets", "10", "--cycles", 10],
            "collect": ["collect", "--out", tmp_path / "log", "--max-target", 10],
            "learn": ["learn", "--out", tmp_path / "learned", "--max-target", 10]}[command]
    result = invoke(*args, "--plant", f"{__name__}:FailingPlant", "--quiet", "--no-realtime")
    line = error_line(result, 1)
    assert "RuntimeError: the driver gave up" in line
    assert "stopped: RuntimeError: the driver gave up" in result.output
    assert "health: failed" in result.output


def test_learn_stops_at_a_failed_round_and_keeps_what_it_made(tmp_path):
    config = tmp_path / "recipe.json"
    config.write_text('{"episodes": 4, "relabel_targets": 0, "nfq": {"hidden": [4], '
                      '"epochs": 2}}')
    out = tmp_path / "learned"
    result = invoke("learn", "--out", out, "--paced", "--speed-limit", "0.5", "--config",
                    config, "--quiet", "--no-realtime")
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    assert "learning stopped: a run of episodes stopped (limit)" in result.output
    assert "stopped: motor 0 speed" in result.output and "health: failed" in result.output
    assert result.output.count("health:") == 1  # one round ran: no restart after the trip
    assert not (out / "controller.npz").exists() and (out / "transitions.parquet").is_dir()
