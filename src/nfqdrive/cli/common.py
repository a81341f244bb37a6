"""What the commands share: option types, plant specs, the checks of every option, the live
view, run reports, errors.

Heavy imports (numba, pyarrow, torch) happen inside the commands so ``--help`` stays fast.
Every check here runs before a command creates a file or drives a motor
(``docs/exit-codes.md``, "Every user mistake").
"""

from __future__ import annotations

import copy
import importlib
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from typer.core import TyperGroup

import nfqdrive

PlantOpt = Annotated[str, typer.Option(
    "--plant", help="'sim' (the simulated DC motor, in this process), 'serial:PORT' (an NFQ1 "
    "board, e.g. serial:/dev/ttyACM0 or the path `nfqdrive sim-board` prints), "
    "'roboclaw:PORT[:ADDRESS,...]' or 'dynamixel:PORT:ID[,ID...]' (a motor driver through its "
    "vendor's library; see --driver-config) or 'module:Class[:JSON]' (your own Plant class, "
    "importable, built with the JSON object's keyword arguments, e.g. "
    "mymotors:Bench:{\"port\": \"/dev/ttyUSB0\"}).")]
DriverConfigOpt = Annotated[Path | None, typer.Option(
    "--driver-config", help="JSON of a RoboClaw or Dynamixel plant: gear ratio, encoder "
    "resolution, wheel data (docs/drivers.md). Without it the emulator's defaults apply.")]
MotorsOpt = Annotated[int | None, typer.Option(
    "--motors", min=1, max=16, help="Motors: for sim, how many to simulate (default 1); for "
    "serial, the number the board must report (default: whatever it reports).")]
#: The presets as the --motor options name them: the package's motor files, listed without
#: importing the simulator (numba), which would slow every command's start by ~0.15 s.
PRESETS_HELP = "a preset ({}; docs/motors.md)".format(", ".join(sorted(
    path.stem for path in (Path(nfqdrive.__file__).parent / "plants" / "motors").glob("*.json"))))
MotorOpt = Annotated[str | None, typer.Option(
    "--motor", help=f"The simulated drive (--plant sim, sim-board): {PRESETS_HELP} or a "
    "motor file, as `nfqdrive motor --motor` takes (default: "
    "tribot-re35); a simulated board names it in HELLO, so the host has its model.")]
LoadOpt = Annotated[str | None, typer.Option(
    "--load", help="Simulated load per motor, comma-separated, or one for all: the drive's "
    "loads (the Tribot's: air, the wheel in the air; floor; heavy). Default: the drive's "
    "first (air). Only for a simulated drive (--plant sim, sim-board).")]
LoadSignalOpt = Annotated[str | None, typer.Option(
    "--load-signal", help="The state's first input: 'current' (the measured current, A: the "
    "paper), 'load-estimate' (the current per unit of speed change, A per rad/s per cycle: "
    "the drive's inertia, which tells loads apart where the current alone cannot) or "
    "'speed-change' (the speed change since the last cycle, rad/s). Default: load-estimate "
    "when --load names several loads, else current.")]
SeedOpt = Annotated[int, typer.Option("--seed", min=0, help="Seeds every random draw (targets, "
                                      "exploration, the network, a simulated plant's noise).")]
CycleOpt = Annotated[float | None, typer.Option(
    "--cycle-time", help="Control period, s (default: the plant's; the simulator's 0.033, the "
    "paper's): 0.001 to 60 (the simulator: up to 1). Before a paced run a few cycles at "
    "output 0 are timed; a period shorter than a controller decision plus a plant step takes "
    "is refused, one with less than half of it to spare draws a warning.")]
TimeoutOpt = Annotated[float | None, typer.Option(
    "--timeout", help="Serial reply timeout, s (default: half the cycle time on a serial "
    "board, a quarter on a RoboClaw or Dynamixel, whose libraries try a request twice).")]
RealtimeOpt = Annotated[bool, typer.Option(
    "--realtime/--no-realtime", help="Try SCHED_FIFO scheduling and locked memory for the "
    "loop (needs root or CAP_SYS_NICE; never fails if refused, says why).")]
SpeedLimitOpt = Annotated[float | None, typer.Option(
    "--speed-limit", help="Stop, output 0, if any |wheel speed| exceeds this, rad/s (finite, "
    "> 0; default: the plant's declared limit; --no-limits for none).")]
CurrentLimitOpt = Annotated[float | None, typer.Option(
    "--current-limit", help="Stop, output 0, if any |current| exceeds this, A (finite, > 0; "
    "default: the plant's declared limit; --no-limits for none).")]
NoLimitsOpt = Annotated[bool, typer.Option(
    "--no-limits", help="Run without the speed and current limits the plant declares (a "
    "reading beyond them otherwise stops the motor and the run).")]
QuietOpt = Annotated[bool, typer.Option("--quiet", help="No live view or progress lines; the "
                                        "stop reason, health verdict and errors still print.")]
ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", help="JSON file overriding any part of the learning recipe (its fields: "
    "`nfqdrive recipe`), e.g. {\"episodes\": 30, \"nfq\": {\"epochs\": 200}}.")]

#: The simulator's cycle time when none is given, s (the paper's).
SIM_CYCLE_TIME = 0.033
#: The simulated drive when --motor is not given: the paper's.
DEFAULT_MOTOR = "tribot-re35"
#: Shortest ``--cycle-time``, s: the fixed-rate loop wakes up to ~0.1-1 ms late on a desktop
#: OS and spins the last 0.5 ms before each deadline, so it cannot hold a shorter period.
MIN_CYCLE_TIME = 1e-3
#: Longest ``--cycle-time``, s: a longer control period is a slip (seconds for milliseconds).
MAX_CYCLE_TIME = 60.0
#: Longest cycle time of the simulated motor, s: its 33 mechanical sub-steps per cycle stay
#: accurate up to here (at 5 s the unloaded wheel's integration diverges).
SIM_MAX_CYCLE_TIME = 1.0
#: Largest plausible |wheel speed|, rad/s (~950 000 rpm: no wheel turns this fast): bounds
#: ``--targets``, ``--max-target`` and the speed columns of a log ``train`` accepts.
MAX_SPEED = 1e5
#: Largest plausible |current| in a log ``train`` accepts, A (no DC motor here draws 1 kA).
MAX_CURRENT = 1e3
#: Cycles the pace check times before a paced run (after one untimed warm-up cycle).
PACE_PROBES = 5


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print ``error: message`` on stderr; the Exit to raise (2: usage, 1: a failed run)."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def warn(message: str) -> None:
    """Print ``warning: message`` on stderr (also with ``--quiet``)."""
    typer.echo(f"warning: {message}", err=True)


# typer vendors click in newer releases and uses the real one in older ones: take click's
# base error class from the public BadParameter's ancestry so both work.
_CLICK_ERROR = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


class OneLineErrors(TyperGroup):
    """The command group of ``nfqdrive``: a usage error prints as ONE line on stderr,
    ``error: Invalid value for --speed-limit: ...`` (a missing or unknown option also names
    the help to read), whatever the terminal's width; typer's boxed panel would wrap a long
    message over several lines, hard to read in a log or to grep. Exit code 2 as before."""

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except typer.Abort:
            typer.echo("error: aborted", err=True)
            sys.exit(1)
        except _CLICK_ERROR as exc:
            sys.exit(_print_usage_error(exc))
        sys.exit(code if isinstance(code, int) else 0)


def _print_usage_error(exc: Any) -> int:
    """Print a click error as one line; its exit code."""
    message = exc.format_message()
    if type(exc).__name__ == "NoArgsIsHelpError":  # the message is the help (if not shown)
        if message.strip():
            typer.echo(message, err=True)
        return exc.exit_code
    line = " ".join(message.split())
    ctx = getattr(exc, "ctx", None)
    if type(exc).__name__ != "BadParameter" and ctx is not None:
        line += f" (see '{ctx.command_path} --help')"
    typer.echo(f"error: {line}", err=True)
    return exc.exit_code


def check_cycle_time(value: float | None, option: str = "--cycle-time", *,
                     simulated: bool = False) -> float | None:
    """A cycle time, s, within [MIN_CYCLE_TIME, MAX_CYCLE_TIME] (``simulated``: at most
    SIM_MAX_CYCLE_TIME), or None (the plant's)."""
    if value is None:
        return None
    top = SIM_MAX_CYCLE_TIME if simulated else MAX_CYCLE_TIME
    if not (math.isfinite(value) and value > 0):
        raise typer.BadParameter(f"must be a finite number of seconds > 0, got {value:g}",
                                 param_hint=option)
    if simulated and not MIN_CYCLE_TIME <= value <= top:
        raise typer.BadParameter(
            f"{value:g} s is outside what the simulated motor supports ({MIN_CYCLE_TIME:g} to "
            f"{top:g} s: a host paces no faster, and its integration is accurate up to "
            f"{top:g} s)", param_hint=option)
    if value < MIN_CYCLE_TIME:
        raise typer.BadParameter(
            f"{value:g} s is shorter than the fixed-rate loop can hold ({MIN_CYCLE_TIME:g} s "
            "at least)", param_hint=option)
    if value > top:
        raise typer.BadParameter(f"{value:g} s is longer than a control period can sensibly be "
                                 f"({top:g} s at most)", param_hint=option)
    return value


def check_timeout(value: float | None, option: str = "--timeout") -> float | None:
    """A reply timeout, s: finite, > 0 and at most MAX_CYCLE_TIME, or None (the default)."""
    if value is not None and not (math.isfinite(value) and 0 < value <= MAX_CYCLE_TIME):
        raise typer.BadParameter(f"must be a number of seconds > 0 and <= {MAX_CYCLE_TIME:g}, "
                                 f"got {value:g}", param_hint=option)
    return value


def check_limits(speed_limit: float | None, current_limit: float | None,
                 no_limits: bool) -> None:
    """``--speed-limit`` (rad/s) and ``--current-limit`` (A): finite and > 0 (``inf`` is
    refused: ``--no-limits`` says "no limits"), and not together with ``--no-limits``."""
    for value, option, what in ((speed_limit, "--speed-limit", "speed > 0 rad/s"),
                                (current_limit, "--current-limit", "current > 0 A")):
        if value is None:
            continue
        if math.isinf(value) and value > 0:
            raise typer.BadParameter(f"must be a finite {what}, got inf; to run without the "
                                     "limits give --no-limits", param_hint=option)
        if not (math.isfinite(value) and value > 0):  # NaN fails this too
            raise typer.BadParameter(f"must be a finite {what}, got {value:g}",
                                     param_hint=option)
        if no_limits:
            raise typer.BadParameter(f"give {option} or --no-limits, not both",
                                     param_hint=option)


def loads(spec: str | None, n: int, params: Any = None) -> list[str]:
    """``--load``: one load name for all motors, or one per motor, among the loads of the drive
    ``params`` (a ``MotorParams``; default the Tribot's); none given: the drive's first."""
    from nfqdrive.plants.dc_motor import MotorParams

    known = (params if params is not None else MotorParams()).load_names
    names = [s.strip() for s in (spec or "").split(",") if s.strip()] or [known[0]]
    if len(names) == 1:
        names = names * n
    if len(names) != n:
        raise typer.BadParameter(f"give one load or {n} (one per motor), got {len(names)}",
                                 param_hint="--load")
    for name in names:
        if name not in known:
            raise typer.BadParameter(f"unknown load {name!r}; this drive's loads are "
                                     f"{list(known)}", param_hint="--load")
    return names


def sim_motor(motor: str | None, cycle_time: float | None) -> Any:
    """The ``MotorParams`` of ``--motor`` (a preset or a motor file; default the Tribot's),
    at ``--cycle-time`` s if given."""
    from nfqdrive.plants.motors import load_motor

    try:
        params = load_motor(motor or DEFAULT_MOTOR).params
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--motor") from None
    return params if cycle_time is None else params.replace(cycle_time=cycle_time)


def sim_band(motor: str | None, cycle_time: float | None) -> float:
    """The default band of the simulated drive ``--motor``, rad/s: the one `nfqdrive motor`
    uses for it (:func:`~nfqdrive.evaluation.evaluate.drive_band`), so that `learn` and
    `collect` on the simulator give what `nfqdrive motor` gives."""
    from nfqdrive.evaluation.evaluate import drive_band

    return drive_band(sim_motor(motor, cycle_time))


def user_plant(spec: str) -> tuple[Any, dict[str, Any]]:
    """The plant of a ``module:Class[:JSON]`` spec, built with the JSON's keyword arguments."""
    from nfqdrive.plants.protocol import Plant

    module_name, _, rest = spec.partition(":")
    class_name, _, args_text = rest.partition(":")
    if not module_name or not class_name.isidentifier():
        raise typer.BadParameter(f"{spec!r}: use sim, serial:PORT or module:Class[:JSON]",
                                 param_hint="--plant")
    try:
        args = json.loads(args_text) if args_text else {}
    except json.JSONDecodeError as exc:
        raise typer.BadParameter(f"the arguments of {module_name}:{class_name} are not JSON: "
                                 f"{exc}", param_hint="--plant") from None
    if not isinstance(args, dict):
        raise typer.BadParameter("the plant's arguments must be a JSON object of keyword "
                                 "arguments", param_hint="--plant")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except ImportError as exc:
        raise typer.BadParameter(f"cannot import {module_name!r}: {exc}",
                                 param_hint="--plant") from None
    except AttributeError:
        raise typer.BadParameter(f"module {module_name!r} has no {class_name!r}",
                                 param_hint="--plant") from None
    try:
        plant = cls(**args)
    except Exception as exc:  # a user's constructor may raise anything; say what and where
        raise fail(f"{module_name}:{class_name}({args_text or ''}) failed: "
                   f"{type(exc).__name__}: {exc}") from None
    if not isinstance(plant, Plant):
        raise typer.BadParameter(f"{module_name}:{class_name} is not a Plant: it needs "
                                 "cycle_time, n_motors, reset(seed=) and step(u)",
                                 param_hint="--plant")
    n, cycle = getattr(plant, "n_motors", None), getattr(plant, "cycle_time", None)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise fail(f"{module_name}:{class_name}.n_motors must be an int >= 1, got {n!r}")
    if not (isinstance(cycle, int | float) and math.isfinite(cycle) and cycle > 0):
        raise fail(f"{module_name}:{class_name}.cycle_time must be a number of s > 0, got "
                   f"{cycle!r}")
    return plant, {"class": f"{module_name}:{class_name}", "args": args, "n_motors": n}


def open_plant(spec: str, *, motors: int | None, load: str | None, cycle_time: float | None,
               timeout: float | None, driver_config: Path | None = None,
               motor: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The plant named by ``--plant`` and a JSON-able description of it (``motor`` and
    ``load``: the simulated drive and its loads, for ``sim`` only)."""
    from nfqdrive.plants.driver_specs import is_driver_spec

    if spec != "sim":
        for given, option in ((motor, "--motor"), (load, "--load")):
            if given is not None:
                raise typer.BadParameter("applies to --plant sim only (a real plant has the "
                                         "motor and load it has)", param_hint=option)

    if driver_config is not None and not is_driver_spec(spec):
        raise typer.BadParameter("applies to roboclaw: and dynamixel: plants only",
                                 param_hint="--driver-config")
    if is_driver_spec(spec):
        from nfqdrive.plants.driver_specs import open_driver_plant
        from nfqdrive.plants.drivers import DriverError

        try:
            return open_driver_plant(spec, driver_config, cycle_time or SIM_CYCLE_TIME,
                                     motors=motors, timeout=timeout)
        except (ImportError, ValueError, DriverError) as exc:
            raise fail(str(exc)) from None
    if spec == "sim":
        from nfqdrive.plants.dc_motor import DCMotor

        n = motors or 1
        params = sim_motor(motor, cycle_time)
        names = loads(load, n, params)
        plant = DCMotor(params, n_motors=n, load=names)
        return plant, {"class": "DCMotor", "motor": motor or DEFAULT_MOTOR, "load": names,
                       "n_motors": n}
    if spec.startswith("serial:"):
        from nfqdrive.plants.serial_plant import SerialPlant, SerialPlantError

        port = spec[len("serial:"):]
        if not port:
            raise typer.BadParameter("serial:PORT needs a port", param_hint="--plant")
        try:
            plant = SerialPlant(port, n_motors=motors, cycle_time=cycle_time or SIM_CYCLE_TIME,
                                timeout=timeout)
        except SerialPlantError as exc:
            raise fail(str(exc)) from None
        b = plant.board
        return plant, {"class": "SerialPlant", "port": port, "n_motors": plant.n_motors,
                       "board": {"name": b.name, "version": b.version,
                                 "cycle_time_s": b.cycle_time, "watchdog_s": b.watchdog}}
    if cycle_time is not None or motors is not None:
        raise typer.BadParameter("--motors and --cycle-time apply to sim and serial plants; a "
                                 "plant class sets its own", param_hint="--plant")
    return user_plant(spec)


def close(plant: Any) -> None:
    """Close a plant that holds a device (serial port, vendor connection)."""
    method = getattr(plant, "close", None)
    if callable(method):
        method()


def parse_levels(text: str) -> list[float]:
    """``--targets``: comma-separated speeds in rad/s."""
    try:
        levels = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter("comma-separated speeds in rad/s, e.g. 50,-30,80",
                                 param_hint="--targets") from None
    if not levels or not all(math.isfinite(v) for v in levels):
        raise typer.BadParameter("need at least one finite speed", param_hint="--targets")
    for v in levels:
        if abs(v) > MAX_SPEED:
            raise typer.BadParameter(f"{v:g} rad/s is no wheel speed (|target| <= "
                                     f"{MAX_SPEED:g} rad/s)", param_hint="--targets")
    return levels


def reachable_speed(models: Any) -> float | None:
    """The largest |speed| every motor of a plant with these models holds, rad/s (None
    without models)."""
    from nfqdrive.evaluation.tasks import SteadyStateMap

    if models is None:
        return None
    return min(SteadyStateMap(m).reachable_speed for m in models)


def check_speeds(speeds: list[float], plant: Any, models: Any, option: str) -> None:
    """Refuse (usage error) a speed beyond the largest the plant declares it can produce at
    all; warn about one beyond what its model says it holds (the motor saturates)."""
    from nfqdrive.plants.protocol import declared_limits

    top = max(abs(v) for v in speeds)
    declared = declared_limits(plant)
    if declared is not None and declared.speed is not None and top > declared.speed:
        raise typer.BadParameter(f"{top:g} rad/s is beyond the largest speed the plant can "
                                 f"produce ({declared.speed:g} rad/s, declared by it)",
                                 param_hint=option)
    reach = reachable_speed(models)
    if reach is not None and top > reach:
        warn(f"{option} {top:g} rad/s is beyond the {reach:.1f} rad/s the plant holds at full "
             "input (its model's steady state): the motor saturates short of it")


def check_pace(plant: Any, controller: Any, period: float, *, given: bool,
               settable: bool = True) -> None:
    """Refuse (usage error) a control period the plant and controller cannot serve, before a
    paced run: time one warm-up and PACE_PROBES cycles, each a decision of a copy of the
    controller (its random streams untouched) and a plant step at output 0 (the motor stays
    at rest; the run resets the plant afterwards). The period must exceed the median cycle;
    with less than half of it to spare a warning says to expect late cycles. If the plant
    answers none of the steps within its reply timeout the run could not get one reading:
    refused too. Any other failure is left to the run, which stops the motor and reports
    it."""
    n = plant.n_motors
    zeros = np.zeros(n)
    probe = copy.deepcopy(controller) if controller is not None else None
    cycles: list[float] = []
    timeouts = 0
    try:
        reading = plant.reset(seed=0)
        if probe is not None and callable(getattr(probe, "reset", None)):
            probe.reset(zeros.copy())
        for k in range(PACE_PROBES + 1):
            start = time.perf_counter()
            if probe is not None:
                probe(reading, zeros)
            try:
                new = plant.step(zeros.copy())
            except TimeoutError:
                timeouts += 1
                continue
            if k:
                cycles.append(time.perf_counter() - start)
            if np.all(np.isfinite(new.speed)) and np.all(np.isfinite(new.current)):
                reading = new
    except Exception:  # the run meets it again, stops the motor and says what happened
        return
    what = (f"--cycle-time {period:g} s" if given else
            f"the plant's cycle time {period:g} s")
    timeout = getattr(plant, "timeout", None)
    within = "its reply timeout" + (f" of {timeout * 1e3:g} ms (--timeout; default half the "
                                    "cycle time)" if timeout else "")
    if not cycles:
        if timeouts:
            raise fail(f"the plant answered none of {timeouts} test steps (output 0) within "
                       f"{within}: no reading could be had at {what}; a slower link needs a "
                       "longer --cycle-time (or --timeout). Nothing was run.")
        return
    if timeouts:
        warn(f"{timeouts} of {PACE_PROBES + 1} test steps got no reading within {within}: "
             "expect watchdog trips; a longer --cycle-time (or --timeout) avoids them")
    typical = statistics.median(cycles)
    enough = math.ceil(2e4 * typical) / 1e4  # twice the cycle, up to the next 0.1 ms
    fix = (f"give --cycle-time {enough:g} or more" if settable else
           f"the plant class must set a cycle_time of {enough:g} s or more")
    if typical >= period:
        raise fail(f"{what} is shorter than one control cycle takes here: a controller "
                   f"decision and a plant step took {typical * 1e3:.2f} ms (median of "
                   f"{len(cycles)} timed cycles at output 0); {fix}. Nothing was run.")
    if typical > 0.5 * period:
        warn(f"a control cycle takes {typical * 1e3:.2f} ms of the {period * 1e3:g} ms period "
             f"here (median of {len(cycles)}): expect late cycles; {fix}")


class RoundStopped(Exception):
    """A run of the growing batch did not complete: learning stops there.

    Attributes:
        trajectory: What the plant did in that run (its transitions are kept).
    """

    def __init__(self, reason: str, trajectory: Any = None) -> None:
        super().__init__(reason)
        self.trajectory = trajectory


def stop_at_failed_round(collector: Any, results: list) -> Any:
    """``collector`` (the runtime's paced one, appending to ``results``) that raises
    :class:`RoundStopped` after a run that did not complete (aborted on a fault or a limit,
    or stopped by Ctrl-C / SIGTERM): the growing batch would otherwise start the motor again
    for its next round."""

    def collect(*args: Any, **kwargs: Any) -> Any:
        trajectory = collector(*args, **kwargs)
        if results and results[-1].stop_reason != "completed":
            raise RoundStopped(results[-1].stop_reason, trajectory)
        return trajectory

    return collect


def _rows(n: int) -> str:
    return f"{n} such row" if n == 1 else f"{n} such rows"


def check_log(path: Path, log: Any, transitions: Any, task: Any) -> None:
    """Refuse (usage error, naming the row) a log ``train`` must not learn from: a header
    whose actions differ from its task's or from what its rows recorded, an action index
    outside the actions, a state value no motor produces (|current| > MAX_CURRENT A,
    |U| > 1, |error| or |speed| > MAX_SPEED rad/s: a broken sensor or a corrupt log, whose
    one value would swamp the network's inputs)."""
    header_values = log.action_values
    task_values = np.asarray(task.action_values, dtype=float)
    if header_values.shape[1] != 1 or header_values.shape[0] != task_values.size or not (
            np.allclose(header_values[:, 0], task_values)):
        raise fail(f"{path}: its header lists {header_values.shape[0]} action values "
                   f"{header_values[:, 0].tolist()}, its task {task_values.size} "
                   f"{task_values.tolist()}: the header is inconsistent")

    def where(row: int) -> str:
        ids = ", ".join(f"{name} {int(log.column(name)[row])}"
                        for name in ("episode", "step", "motor"))
        return f"{path}: row {row} ({ids})"

    actions = np.asarray(transitions.actions)
    bad = np.flatnonzero((actions < 0) | (actions >= task_values.size))
    if bad.size:
        row = int(bad[0])
        raise fail(f"{where(row)}: action index {int(actions[row])} is outside the "
                   f"{task_values.size} actions its header lists ({_rows(bad.size)})")
    recorded = log.column("action_value")
    mismatch = np.flatnonzero(~np.isclose(recorded, task_values[actions]))
    if mismatch.size:
        row = int(mismatch[0])
        raise fail(f"{where(row)}: action {int(actions[row])} was recorded as dU = "
                   f"{recorded[row]:g}, but the header's action {int(actions[row])} is "
                   f"{task_values[actions[row]]:g} ({_rows(mismatch.size)}): the header "
                   "does not describe these rows")
    bounds = ((MAX_CURRENT, " A", "current"), (1.0 + 1e-9, "", "amplifier input"),
              (MAX_SPEED, " rad/s", "speed error"), (MAX_SPEED, " rad/s", "wheel speed"))
    names = log.state_names
    for prefix, block in (("s_", transitions.states), ("next_", transitions.next_states)):
        for j, (bound, unit, what) in enumerate(bounds):
            beyond = np.flatnonzero(np.abs(block[:, j]) > bound)
            if beyond.size:
                row = int(beyond[0])
                raise fail(f"{where(row)}: {prefix}{names[j]} = {block[row, j]:g}{unit} is "
                           f"beyond +-{bound:g}{unit}, no real {what} "
                           f"({_rows(beyond.size)}): a broken sensor or a corrupt log. Remove "
                           "those rows, or collect again, and train on the result")


def recipe_from(config: Path | None, base=None):
    """The learning recipe: the defaults (or ``base``) with ``--config`` applied."""
    from nfqdrive.learning import Recipe

    if config is None:
        return base if base is not None else Recipe()
    try:
        return Recipe.load(config, base)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--config") from None


class LiveView:
    """Loop observer showing cycle, target, speed and u: a rich live view on a terminal, a
    plain progress line every ``every`` s otherwise (pipes, CI, logs)."""

    def __init__(self, title: str, total: int, period: float, *, every: float = 1.0,
                 extra: Any = None) -> None:
        from rich.console import Console

        self.console = Console()
        self.tty = self.console.is_terminal
        self.title, self.total, self.period, self.extra = title, total, period, extra
        self.every = 0.2 if self.tty else every
        self.overruns = self.watchdog = self.cycles = 0
        self._last = -math.inf
        self._live: Any = None

    def __enter__(self) -> LiveView:
        if self.tty:
            from rich.live import Live

            # Manual refresh: rich's own refresh thread would compete with the loop for the
            # interpreter; rendering happens in the cycle's slack instead.
            self._live = Live(console=self.console, auto_refresh=False, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.__exit__(None, None, None)

    def __call__(self, k: int, seen: Any, target: np.ndarray, u: np.ndarray, new: Any,
                 flags: int) -> None:
        from nfqdrive.runtime.loop import OVERRUN, WATCHDOG

        self.cycles += 1
        self.overruns += bool(flags & OVERRUN)
        self.watchdog += bool(flags & WATCHDOG)
        now = time.monotonic()
        if now - self._last < self.every and self.cycles < self.total:
            return
        self._last = now
        speed = new.speed if new is not None else np.full(len(u), np.nan)
        extra = self.extra() if self.extra is not None else ""
        if self.tty:
            from rich.text import Text

            # Plain styled text: a rich Table costs ~1.5-4 ms to render, Text ~0.2 ms, and
            # rendering happens inside a control cycle.
            view = Text()
            view.append(f"{self.title}  ", style="bold")
            view.append(f"cycle {self.cycles}/{self.total}  t = {self.cycles * self.period:.1f}"
                        f" s  {extra}\n")
            view.append(f"{'motor':>5}  {'target rad/s':>12}  {'speed rad/s':>12}  {'u':>7}\n",
                        style="dim")
            for m in range(len(u)):
                view.append(f"{m:>5}  {target[m]:>12.2f}  {speed[m]:>12.2f}  {u[m]:>+7.3f}\n")
            view.append(f"overruns {self.overruns}  watchdog {self.watchdog}",
                        style="red" if self.overruns or self.watchdog else "dim")
            self._live.update(view, refresh=True)
        else:
            def join(xs: Any, spec: str) -> str:
                return ",".join(format(x, spec) for x in xs)

            typer.echo(f"{self.title}: cycle {self.cycles}/{self.total} target "
                       f"[{join(target, '.1f')}] speed [{join(speed, '.1f')}] u "
                       f"[{join(u, '+.3f')}] overruns {self.overruns} watchdog "
                       f"{self.watchdog} {extra}".rstrip())
            sys.stdout.flush()


def print_run_report(results: list, plant: Any) -> None:
    """The timing report of the last fixed-rate run and the serial link's health."""
    from rich.console import Console
    from rich.table import Table

    result = results[-1]
    table = Table(title=f"runtime report: {result.stop_reason}"
                  + (f" (last of {len(results)} runs)" if len(results) > 1 else ""))
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for name, value in result.timing().rows():
        table.add_row(name, value)
    table.add_row("real-time", result.realtime)
    counters = getattr(plant, "counters", None)
    if counters is not None:
        problems = counters.problems()
        table.add_row("serial link", ", ".join(f"{k} {v}" for k, v in problems.items())
                      or f"clean ({counters.requests} requests)")
    table.add_row("final command 0 sent", "yes" if result.stop_sent else
                  f"NO ({result.stop_error})")
    Console().print(table)


def finish(results: list, plant: Any, *, band: float | None = None, quiet: bool = False) -> int:
    """Print how the runs ended and their health verdict (always, also with ``--quiet``);
    the exit code (``docs/exit-codes.md``): the worst of the runs'."""
    from nfqdrive.runtime.health import EXIT_OK, check_health

    if not results:
        return EXIT_OK
    if not quiet:
        print_run_report(results, plant)
    counters = getattr(plant, "counters", None)
    code = EXIT_OK
    for k, result in enumerate(results):
        verdict = check_health(result, counters=counters if k == len(results) - 1 else None,
                               band=band)
        if result.detail:
            typer.echo(f"stopped: {result.detail}" if result.stop_reason != "completed"
                       else result.detail)
        if result.error is not None:
            typer.echo(f"error: {type(result.error).__name__}: {result.error}", err=True)
        if not verdict.ok or k == len(results) - 1:
            typer.echo(f"health: {verdict.summary()}")
        code = max(code, verdict.exit_code, key=lambda c: (c != EXIT_OK, c == 1, c))
    return code


def out_file(path: Path, option: str = "--out") -> Path:
    """An output file whose directory exists and that is not a directory (checked before any
    work is done)."""
    if path.is_dir():
        raise typer.BadParameter(f"{path} is a directory; give a file name", param_hint=option)
    if not path.parent.exists():
        raise typer.BadParameter(f"directory {path.parent} does not exist", param_hint=option)
    return path


def out_dir(path: Path, option: str = "--out") -> Path:
    """An output directory: refused if it is an existing file (checked before any work)."""
    if path.exists() and not path.is_dir():
        raise typer.BadParameter(f"{path} exists and is not a directory", param_hint=option)
    return path


def pick_load_signal(option: str | None, load: str | None) -> str:
    """The task's ``load_signal`` from ``--load-signal`` (default: by the loads ``--load``
    names), or a BadParameter."""
    from nfqdrive.control.task import LOAD_SIGNALS, POOLED_LOAD_SIGNAL

    if option is None:
        names = {name.strip() for name in (load or "").split(",") if name.strip()}
        return POOLED_LOAD_SIGNAL if len(names) > 1 else "current"
    signal = option.replace("-", "_")
    if signal not in LOAD_SIGNALS:
        choices = " or ".join(repr(name.replace("_", "-")) for name in LOAD_SIGNALS)
        raise typer.BadParameter(f"must be {choices}, got {option!r}",
                                 param_hint="--load-signal")
    return signal
