"""Tests for the fixed-rate runtime: pacing records, overrun policy, watchdog, limits, stops."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from board_process import start_board
from nfqdrive.plants import Reading
from nfqdrive.plants.protocol import ReadingLimits
from nfqdrive.runtime import (
    LIMIT,
    OVERRUN,
    REALIGNED,
    WATCHDOG,
    ZEROED,
    LoopConfig,
    enter_realtime,
    leave_realtime,
    run_loop,
    schedule,
)
from nfqdrive.runtime.loop import SLOW

PERIOD = 0.01


class ScriptedPlant:
    """Speed follows u (100 rad/s per unit), current = u; misbehaves on chosen steps."""

    def __init__(self, n_motors: int = 1, *, sleep_on=(), sleep: float = 0.0, timeout_on=(),
                 ramp: float = 0.0, nan_on=()) -> None:
        self.n_motors = n_motors
        self.cycle_time = PERIOD
        self.sleep_on = set(sleep_on)
        self.sleep = sleep
        self.timeout_on = set(timeout_on)
        self.nan_on = set(nan_on)
        self.ramp = ramp
        self.sent: list[np.ndarray] = []

    def reset(self, *, seed=None) -> Reading:
        return Reading(current=np.zeros(self.n_motors), speed=np.zeros(self.n_motors))

    def step(self, u) -> Reading:
        i = len(self.sent)
        self.sent.append(np.array(u, dtype=float))
        if i in self.sleep_on or "all" in self.sleep_on:
            time.sleep(self.sleep)
        if i in self.timeout_on or "all" in self.timeout_on:
            raise TimeoutError("no reply")
        speed = 100.0 * np.asarray(u, dtype=float) + self.ramp * i
        if i in self.nan_on:
            speed = np.full(self.n_motors, np.nan)
        return Reading(current=np.asarray(u, dtype=float), speed=speed)


class CountingController:
    """Returns a new output every call (0.01 * calls), so a held output is recognisable."""

    def __init__(self, *, slow_on=(), sleep: float = 0.0, fail_on=None) -> None:
        self.calls = 0
        self.resets: list[np.ndarray] = []
        self.slow_on = set(slow_on)
        self.sleep = sleep
        self.fail_on = fail_on

    def reset(self, u0: np.ndarray) -> None:
        self.resets.append(np.array(u0))

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        if self.calls == self.fail_on:
            raise RuntimeError("controller bug")
        if self.calls in self.slow_on:
            time.sleep(self.sleep)
        self.calls += 1
        return np.full(reading.n_motors, 0.01 * self.calls)


def fast(**kw) -> LoopConfig:
    """A 10 ms loop; tests not about overruns or slow steps get tolerances no loaded machine
    exceeds, so that nothing but the behaviour under test can change their outcome."""
    settings = {"overrun_tolerance": 1.0, "watchdog_timeout": 1.0, **kw}
    return LoopConfig(period=PERIOD, **settings)


def test_runs_the_schedule_records_every_cycle_and_stops_at_zero():
    plant = ScriptedPlant(n_motors=2)
    ctl = CountingController()
    targets = schedule([10.0, [20.0, -20.0]], hold_cycles=5, n_motors=2)
    seen = []
    result = run_loop(plant, ctl, targets, config=fast(),
                      observer=lambda k, r, t, u, new, f: seen.append(k))
    assert result.ok and result.stop_reason == "completed"
    assert result.cycles == 10 and seen == list(range(10))
    assert ctl.calls == 10 and len(ctl.resets) == 1 and not ctl.resets[0].any()
    # absolute deadlines on one grid: a period apart, whatever the work took (a stalled
    # machine may skip whole periods; then the cycle says so)
    gaps = np.diff(result.deadline) / PERIOD
    np.testing.assert_allclose(gaps, np.round(gaps), rtol=0, atol=1e-6)
    assert np.all(gaps[(result.flags[1:] & REALIGNED) == 0] < 1.5) and np.all(gaps > 0.5)
    assert np.all(result.start >= result.deadline)
    np.testing.assert_array_equal(result.target[5], [20.0, -20.0])
    # the reading the controller saw at cycle k came back from step k-1
    np.testing.assert_allclose(result.speed[1:], 100.0 * result.u[:-1])
    assert len(plant.sent) == 11 and not plant.sent[-1].any()
    report = result.timing()
    assert report.cycles == 10 and np.isfinite(report.period_error_median)
    assert "period error" in report.format()


def test_plain_callable_policy_and_unpaced_mode():
    plant = ScriptedPlant()
    result = run_loop(plant, lambda reading, target: np.array([0.3]), 5.0, cycles=200,
                      config=LoopConfig(paced=False))
    assert result.ok and result.cycles == 200
    assert result.period == 0.0 and result.timing().overruns == 0
    np.testing.assert_allclose(result.u[:, 0], 0.3)
    assert not plant.sent[-1].any()


def test_late_cycles_hold_the_last_output_and_are_counted():
    slow = {3, 9, 15}
    plant = ScriptedPlant()
    ctl = CountingController(slow_on=slow, sleep=1.6 * PERIOD)
    result = run_loop(plant, ctl, 0.0, cycles=25,
                      config=fast(max_consecutive_overruns=1000, overrun_tolerance=None))
    assert result.stop_reason == "completed" and result.stop_sent
    over = (result.flags & OVERRUN) != 0
    zeroed = (result.flags & ZEROED) != 0  # only if the machine stalled a step > 1 s
    # each slow call makes the next cycle late (or, on a very loaded machine, skips slots)
    assert over.sum() + result.missed_slots >= len(slow)
    # held cycles resend the previous output and never consult the controller
    idx = np.flatnonzero(over & ~zeroed)
    before = np.vstack([np.zeros((1, 1)), result.u])[idx]  # the output held before cycle 0 is 0
    np.testing.assert_array_equal(result.u[idx], before)
    assert ctl.calls == result.cycles - np.count_nonzero(over | zeroed)
    assert result.timing().overruns == over.sum()
    # the slow decisions themselves reached the plant late: their cycles are no transitions
    late_output = result.decided - result.deadline > 0.5 * PERIOD
    np.testing.assert_array_equal((result.flags & SLOW) != 0, late_output)
    assert late_output.sum() >= len(slow)


def test_persistent_overruns_abort_the_run_with_output_zero():
    plant = ScriptedPlant(sleep_on={"all"}, sleep=2.5 * PERIOD)
    result = run_loop(plant, CountingController(), 0.0, cycles=200,
                      config=fast(max_consecutive_overruns=3, overrun_tolerance=None))
    assert result.stop_reason == "overruns" and not result.ok
    assert result.cycles < 200
    assert not plant.sent[-1].any()


def test_watchdog_zeroes_the_output_after_a_timeout_then_resumes():
    plant = ScriptedPlant(timeout_on={4})
    ctl = CountingController()
    result = run_loop(plant, ctl, 0.0, cycles=10, config=fast())
    assert result.stop_reason == "completed"
    assert result.flags[4] & WATCHDOG
    assert result.flags[5] & ZEROED and not result.u[5].any()
    assert np.isnan(result.speed[5]).all()  # no valid reading was seen at cycle 5
    # restarted from the zero output: the controller was reset with zeros at the trip
    assert len(ctl.resets) == 2 and not ctl.resets[1].any()
    assert result.u[6, 0] > 0 and not result.flags[6] & (WATCHDOG | ZEROED)


@pytest.mark.parametrize("kind", ["slow", "nan"])
def test_slow_or_invalid_readings_trip_the_watchdog(kind):
    if kind == "slow":
        plant = ScriptedPlant(sleep_on={2}, sleep=0.25)
        config = fast(watchdog_timeout=0.1, max_consecutive_overruns=1000)
    else:
        plant = ScriptedPlant(nan_on={2})
        config = fast()
    result = run_loop(plant, CountingController(), 0.0, cycles=6, config=config)
    assert result.stop_reason == "completed"
    assert result.flags[2] & WATCHDOG
    assert not result.u[3].any() and result.flags[3] & ZEROED


def test_repeated_timeouts_abort_with_output_zero():
    plant = ScriptedPlant(timeout_on={"all"})
    result = run_loop(plant, CountingController(), 0.0, cycles=100,
                      config=fast(max_consecutive_watchdog=4))
    assert result.stop_reason == "watchdog"
    assert result.cycles == 4 and result.count(WATCHDOG) == 4
    assert result.detail.startswith("4 watchdog trips in a row (limit 4)")
    assert "no reply" in result.detail  # the plant's own words
    assert not plant.sent[-1].any()


@pytest.mark.parametrize(("limit", "value"), [("speed_limit", 150.0), ("current_limit", 0.05)])
def test_limits_stop_the_run(limit, value):
    plant = ScriptedPlant(ramp=20.0)  # speed 100 u + 20 k, current u = 0.01 k
    result = run_loop(plant, CountingController(), 0.0, cycles=100,
                      config=fast(**{limit: value}))
    assert result.stop_reason == "limit" and not result.ok
    assert result.flags[-1] & LIMIT and result.cycles < 100
    assert result.stop_sent and not plant.sent[-1].any()


class DeclaringPlant(ScriptedPlant):
    """A ScriptedPlant that declares the largest readings it can produce."""

    reading_limits = ReadingLimits(speed=150.0, current=0.5)


@pytest.mark.parametrize(("config", "stops"), [
    ({}, True),  # the plant's declared limits apply by default
    ({"speed_limit": math.inf, "current_limit": math.inf}, False),  # explicitly disabled
    ({"speed_limit": 5000.0}, True),  # the declared current limit still applies
])
def test_declared_limits_apply_unless_disabled(config, stops):
    plant = DeclaringPlant(ramp=20.0)  # speed 100 u + 20 k, current u = 0.01 k
    result = run_loop(plant, CountingController(), 0.0, cycles=60, config=fast(**config))
    assert (result.stop_reason == "limit") == stops
    assert not plant.sent[-1].any()
    if stops:
        assert result.cycles < 60 and result.flags[-1] & LIMIT
        assert "beyond the limit" in result.detail and "declared by the plant" in result.detail
    else:
        assert result.ok and result.cycles == 60 and result.speed_limit == math.inf


def test_an_impossible_reading_from_a_simulator_stops_the_run_by_default():
    from nfqdrive.plants.dc_motor import DCMotor

    class BrokenSensor(DCMotor):
        def step(self, u):
            reading = super().step(u)
            if self.time > 0.2:  # the encoder wire breaks after 0.2 s
                return Reading(current=reading.current, speed=np.full(1, 999_999.0))
            return reading

    plant = BrokenSensor()
    result = run_loop(plant, lambda r, t: np.array([0.5]), 0.0, cycles=100,
                      config=LoopConfig(paced=False))
    assert result.stop_reason == "limit" and not result.ok and result.stop_sent
    assert result.cycles == 7 and result.final_reading.speed[0] == 999_999.0
    assert result.speed_limit == plant.reading_limits.speed
    assert "motor 0 speed 999999.000 rad/s" in result.detail


def test_errors_end_the_run_safely_and_are_reported():
    plant = ScriptedPlant()
    result = run_loop(plant, CountingController(fail_on=3), 0.0, cycles=10, config=fast())
    assert result.stop_reason == "controller error"
    assert isinstance(result.error, RuntimeError) and result.cycles == 3
    assert not plant.sent[-1].any()

    result = run_loop(ScriptedPlant(), lambda r, t: np.array([np.nan]), 0.0, cycles=5,
                      config=fast())
    assert result.stop_reason == "controller error" and isinstance(result.error, ValueError)

    def bad_observer(*args):
        raise KeyError("observer bug")

    plant = ScriptedPlant()
    result = run_loop(plant, CountingController(), 0.0, cycles=5, config=fast(),
                      observer=bad_observer)
    assert result.stop_reason == "observer error" and result.cycles == 1
    assert not plant.sent[-1].any()


def test_stop_failure_is_reported_not_raised():
    class Vanishing(ScriptedPlant):
        def step(self, u):
            raise OSError("device vanished")

    result = run_loop(Vanishing(), CountingController(), 0.0, cycles=5, config=fast())
    assert result.stop_reason == "plant error" and not result.stop_sent
    assert "vanished" in result.stop_error


def test_config_validation():
    with pytest.raises(ValueError, match="period"):
        LoopConfig(period=0.0)
    with pytest.raises(ValueError, match="max_consecutive_overruns"):
        LoopConfig(max_consecutive_overruns=0)
    with pytest.raises(ValueError, match="speed_limit"):
        LoopConfig(speed_limit=float("nan"))
    with pytest.raises(ValueError, match="current_limit"):
        LoopConfig(current_limit=0.0)
    assert LoopConfig(speed_limit=math.inf).speed_limit == math.inf
    with pytest.raises(ValueError, match="shape"):
        run_loop(ScriptedPlant(n_motors=2), CountingController(), np.zeros((5, 3)))


def test_realtime_never_fails(monkeypatch):
    state = enter_realtime(priority=10, lock_memory=False)
    try:
        assert state.messages
    finally:
        leave_realtime(state)
    assert os.sched_getscheduler(0) == state.previous_policy

    def refuse(*args):
        raise PermissionError("not allowed")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    state = enter_realtime(priority=10, lock_memory=False)
    assert not state.scheduler and "not permitted" in state.summary
    leave_realtime(state)
    result = run_loop(ScriptedPlant(), CountingController(), 0.0, cycles=3,
                      config=fast(realtime=True, lock_memory=False))
    assert result.ok and "not permitted" in result.realtime


LOOP_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np
    from nfqdrive.plants import Reading
    from nfqdrive.runtime import LoopConfig, run_loop

    class FilePlant:
        n_motors = 1
        cycle_time = 0.01
        def __init__(self, path):
            self.f = open(path, "w", buffering=1)
        def reset(self, *, seed=None):
            return Reading(current=[0.0], speed=[0.0])
        def step(self, u):
            self.f.write(f"{float(u[0])}\\n")
            return Reading(current=[0.0], speed=[50.0 * float(u[0])])

    result = run_loop(FilePlant(sys.argv[1]), lambda r, t: np.array([0.5]), 0.0,
                      cycles=1_000_000, config=LoopConfig(realtime=True))
    print(result.stop_reason, result.stop_sent, flush=True)
    """
)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly_with_last_command_zero(tmp_path: Path, sig):
    log = tmp_path / "commands.txt"
    proc = subprocess.Popen([sys.executable, "-c", LOOP_SCRIPT, str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if log.exists() and log.read_text().count("\n") >= 5:
                break
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.05)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert out.split() == ["signal", sig.name, "True"]
    lines = log.read_text().split()
    assert float(lines[-2]) == 0.5 and float(lines[-1]) == 0.0


# ----------------------------------------------------------------------------- commands
@pytest.fixture(scope="module")
def cli():
    from typer.testing import CliRunner

    from nfqdrive.cli import app

    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)

    return invoke


@pytest.mark.parametrize(("command", "words"), [
    ("sim-board", ["--motors", "--load", "--seed", "default", " s "]),
    ("collect", ["--episodes", "--cycles", "rad/s", "default", "--plant"]),
    ("train", ["--iterations", "--config", "default"]),
    ("learn", ["--plant", "--config", "rad/s", "default"]),
    ("run", ["--targets", "rad/s", "--cycles", "default", "--realtime"]),
])
def test_every_command_has_help_with_units_and_defaults(cli, command, words):
    result = cli(command, "--help")
    assert result.exit_code == 0
    text = " ".join(result.output.split())
    for word in words:
        assert word.strip() in text, word




def last_command(trace: Path) -> str:
    return trace.read_text().splitlines()[-1].split(" ", 1)[1]


def test_a_sim_board_of_another_drive_gives_the_host_its_model(cli, tmp_path: Path):
    """`sim-board --motor`: the serial path on a drive the package ships as a preset, scored
    against that drive's bound."""
    from nfqdrive.control.nfq_controller import NFQController, untrained_q
    from nfqdrive.control.task import SpeedTask, SpeedTaskConfig

    task = SpeedTask(SpeedTaskConfig(band=2.4))
    path = tmp_path / "c.npz"
    NFQController(untrained_q(task, seed=0), task).save(path)
    proc, device = start_board("--motor", "pololu-37d-30", "--load", "nominal")
    try:
        result = cli("run", path, "--plant", f"serial:{device}", "--targets", "10", "--hold",
                     20, "--timeout", 0.5, "--no-realtime", "--quiet")
        assert result.exit_code in (0, 3), result.output  # 3: an untrained controller
        assert "optimality ratio" in result.output and "no model" not in result.output
        result = cli("run", path, "--plant", f"serial:{device}", "--targets", "80",
                     "--timeout", 0.5, "--no-realtime", "--quiet")
        assert result.exit_code == 2 and "--targets" in result.output  # beyond its 33 rad/s
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    result = cli("sim-board", "--motor", "maxon-re25-gp26", "--load", "floor")
    assert result.exit_code == 2 and "this drive's loads" in " ".join(result.output.split())


def test_collect_train_run_end_to_end_over_the_serial_sim_board(cli, tmp_path: Path):
    from nfqdrive.data import read_log
    from nfqdrive.learning.collection import episode_lengths

    trace = tmp_path / "trace.txt"
    proc, path = start_board("--motors", "2", "--load", "floor", "--trace", str(trace))
    try:
        log = tmp_path / "log.parquet"
        result = cli("collect", "--plant", f"serial:{path}", "--episodes", 3, "--cycles", 20,
                     "--out", log, "--timeout", 0.5, "--no-realtime", "--seed", 1,
                     "--max-target", 60)
        # paced: a loaded machine may show late cycles (exit 3, unhealthy), the data are kept
        assert result.exit_code in (0, 3), result.output
        assert "runtime report: completed" in result.output
        assert last_command(trace) == "STOP"
        loaded = read_log(log)
        first = loaded.metadata["identification_cycles"]  # the identification opens the log
        skipped = int(result.output.split("motor-cycles not logged")[0].split("(")[-1])
        # the identification (longer than the budget of 3 x 20 cycles) and one whole episode
        assert len(loaded) == 2 * (first + 20) - skipped and len(loaded) >= 60
        assert loaded.metadata["plant"]["class"] == "SerialPlant"
        assert loaded.metadata["identification"]["reachable_speed_rad_s"] > 90.0  # floor
        assert set(loaded.column("motor")) == {0, 1}
        assert set(loaded.column("episode")) >= {0, 1, 2}

        controller = tmp_path / "ctl.npz"
        config = tmp_path / "recipe.json"
        config.write_text('{"nfq": {"epochs": 10}, "relabel_targets": 1}')
        result = cli("train", log, "--out", controller, "--iterations", 2, "--config", config,
                     "--quiet")
        assert result.exit_code == 0, result.output
        assert controller.exists()

        # the learned controller collects the next batch (epsilon-greedy), here unpaced
        log2 = tmp_path / "log2.parquet"
        result = cli("collect", "--plant", "sim", "--fast", "--policy", controller,
                     "--episodes", 2, "--cycles", 10, "--out", log2, "--quiet", "--no-realtime")
        assert result.exit_code == 0, result.output
        again = read_log(log2)
        first = again.metadata["identification_cycles"]
        assert len(again) == first + sum(episode_lengths(2 * 10, 10, first)) == first + 10
        assert again.metadata["epsilon"] == 0.2
        assert again.metadata["policy"] == str(controller.resolve())

        record = tmp_path / "run.npz"
        result = cli("run", controller, "--plant", f"serial:{path}", "--targets", "30,-30",
                     "--hold", 15, "--timeout", 0.5, "--record", record)
        # a 2-iteration controller barely holds its targets: the run completes, unhealthy
        assert result.exit_code == 3, result.output
        assert "health: unhealthy" in result.output
        assert "optimality ratio" in result.output  # the simulated board names its model
        assert "period error" in result.output and "final command 0 sent" in result.output
        assert last_command(trace) == "STOP"
        with np.load(record) as z:
            assert z["u"].shape == (30, 2) and z["target"][0, 0] == 30.0
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_command_errors_exit_nonzero_with_a_message(cli, tmp_path: Path):
    result = cli("collect", "--plant", "usb", "--out", tmp_path / "x.parquet")
    assert result.exit_code == 2 and "serial:PORT" in result.output
    result = cli("train", tmp_path / "missing.parquet", "--out", tmp_path / "c.npz")
    assert result.exit_code == 2
    (tmp_path / "junk.npz").write_bytes(b"not a controller")
    result = cli("run", tmp_path / "junk.npz", "--cycles", 3)
    assert result.exit_code == 2
    result = cli("collect", "--plant", "serial:/dev/does-not-exist", "--out",
                 tmp_path / "y.parquet")
    assert result.exit_code == 2


def collect_process(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "nfqdrive.cli", "collect", *map(str, args)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_collect_killed_mid_run_keeps_all_but_the_last_second(cli, tmp_path: Path):
    from nfqdrive.data import read_log

    log = tmp_path / "log.parquet"
    proc = collect_process("--plant", "sim", "--episodes", 100, "--cycles", 50, "--out",
                           str(log), "--load", "air", "--no-realtime")
    printed = 0
    try:
        # the identification opens the run (about 50 cycles on the free wheel; its data are
        # written when it ends), then ~2 s of episodes at 33 ms
        while printed < 110:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
            if line.startswith("collect: cycle "):
                printed = int(line.split()[2].split("/")[0])
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    loaded = read_log(log)  # readable although the writer died mid-run
    one_second = int(np.ceil(1.0 / 0.033))
    assert printed - one_second <= len(loaded) < 5000
    assert loaded.metadata["identification_cycles"] < 100
    steps, episodes = loaded.column("step"), loaded.column("episode")
    assert steps.min() >= 0 and steps.max() < 50 and np.all(np.diff(episodes) >= 0)
    config = tmp_path / "recipe.json"
    config.write_text('{"nfq": {"epochs": 5}, "relabel_targets": 0}')
    result = cli("train", log, "--out", tmp_path / "ctl.npz", "--iterations", 1, "--config",
                 config, "--quiet")
    assert result.exit_code == 0, result.output


def test_collect_stopped_by_sigterm_sends_zero_and_keeps_everything(tmp_path: Path):
    from nfqdrive.data import read_log

    trace = tmp_path / "trace.txt"
    board, path = start_board("--trace", str(trace))
    log = tmp_path / "log.parquet"
    proc = collect_process("--plant", f"serial:{path}", "--episodes", 100, "--out", str(log),
                           "--timeout", "0.5", "--max-target", "60")
    try:
        for _ in range(2):
            assert proc.stdout.readline().startswith("collect: cycle")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert "signal SIGTERM" in out and last_command(trace) == "STOP"
        logged = int(out.split("logged ")[-1].split()[0])
        assert len(read_log(log)) == logged > 0
    finally:
        for p in (proc, board):
            if p.poll() is None:
                p.kill()
