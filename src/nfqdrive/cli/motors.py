"""Commands for your own motor: ``sim-board``, ``collect``, ``learn``, ``train``, ``run``,
``recipe``."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from nfqdrive.cli.common import (
    DEFAULT_MOTOR,
    MAX_SPEED,
    SIM_CYCLE_TIME,
    ConfigOpt,
    CurrentLimitOpt,
    CycleOpt,
    DriverConfigOpt,
    LiveView,
    LoadOpt,
    LoadSignalOpt,
    MotorOpt,
    MotorsOpt,
    NoLimitsOpt,
    PlantOpt,
    QuietOpt,
    RealtimeOpt,
    RoundStopped,
    SeedOpt,
    SpeedLimitOpt,
    TimeoutOpt,
    check_cycle_time,
    check_limits,
    check_log,
    check_pace,
    check_speeds,
    check_timeout,
    close,
    fail,
    finish,
    loads,
    open_plant,
    out_dir,
    out_file,
    parse_levels,
    pick_load_signal,
    recipe_from,
    sim_band,
    sim_motor,
    stop_at_failed_round,
    warn,
)

MaxTargetOpt = Annotated[float | None, typer.Option(
    "--max-target", help="Training targets are drawn within +- this, rad/s (default: the "
    "recipe's share of the reachable speed the identification measures).")]
BandOpt = Annotated[float | None, typer.Option(
    "--band", help="The task's tolerance, rad/s (default: the identified reachable speed / "
    "24, at least 8 x the identified speed noise; on --plant sim the drive's free reachable "
    "speed and noise instead, as `nfqdrive motor` judges every load of it: the paper's 5 "
    "rad/s on the Tribot).")]


def register(app: typer.Typer) -> None:
    """Add this module's commands to ``app``."""
    app.command("sim-board")(sim_board)
    app.command("collect")(collect)
    app.command("learn")(learn)
    app.command("train")(train)
    app.command("run")(run)
    app.command("recipe")(recipe)


def sim_board(
    motors: Annotated[int, typer.Option("--motors", min=1, max=16,
                                        help="Motor channels.")] = 1,
    motor: MotorOpt = None,
    load: LoadOpt = None,
    seed: SeedOpt = 0,
    latency: Annotated[int, typer.Option("--latency", min=0, max=100, help="Cycles between a "
                                         "SET and the reading that reflects it (1 = like a "
                                         "real board).")] = 0,
    watchdog: Annotated[float, typer.Option("--watchdog", min=0.0, max=60.0, help="Zero the "
                                            "outputs after this long without a valid SET, s "
                                            "(0: off).")] = 0.1,
    cycle_time: Annotated[float, typer.Option("--cycle-time", help="The simulated cycle, s "
                                              "(0.001 to 1).")] = SIM_CYCLE_TIME,
    trace: Annotated[Path | None, typer.Option("--trace", help="Append every applied "
                                               "command (SET/STOP/WATCHDOG) to this file.")]
    = None,
    drop_every: Annotated[int, typer.Option("--drop-every", min=0, help="Fault injection: "
                                            "no reply to every N-th SET.")] = 0,
    corrupt_every: Annotated[int, typer.Option("--corrupt-every", min=0, help="Fault "
                                               "injection: bad checksum on every N-th RD.")]
    = 0,
    garble_every: Annotated[int, typer.Option("--garble-every", min=0, help="Fault "
                                              "injection: truncate every N-th RD.")] = 0,
    noise_every: Annotated[int, typer.Option("--noise-every", min=0, help="Fault injection: "
                                             "a line of noise before every N-th RD.")] = 0,
    impossible_every: Annotated[int, typer.Option(
        "--impossible-every", min=0, help="Fault injection: report 999 999 rad/s and A in "
        "every N-th RD (a broken sensor).")] = 0,
    delay: Annotated[float, typer.Option("--delay", min=0.0, max=10.0, help="Fault "
                                         "injection: wait this long before every reply, s.")]
    = 0.0,
    delay_from: Annotated[int, typer.Option("--delay-from", min=0, help="Delay replies only "
                                            "after this many SETs.")] = 0,
    legacy: Annotated[bool, typer.Option("--legacy", help="Behave like a board from before "
                                         "READ, the HELLO limits and the session check.")]
    = False,
    realtime: Annotated[bool, typer.Option(
        "--realtime/--no-realtime", help="Serve at SCHED_FIFO priority, as a microcontroller "
        "would answer (never fails if refused).")] = False,
    protocol: Annotated[str, typer.Option(
        "--protocol", help="Wire protocol: nfq1 (nfqdrive's own board), roboclaw (Basicmicro "
        "packet serial) or dynamixel (ROBOTIS protocol 2.0, PWM mode); the fault options "
        "apply to nfq1.")] = "nfq1",
) -> None:
    """Serve a simulated motor board on a pseudo-terminal.

    Prints the device path as the first line, then answers the protocol until SIGTERM or
    Ctrl-C. Each duty command advances the simulated DC motors by one cycle (lock-step,
    reproducible from --seed). Connect with --plant serial:PATH (nfq1),
    roboclaw:PATH[:ADDRESS,...] or dynamixel:PATH:1[,2,...] (IDs 1..motors)."""
    from nfqdrive.plants.sim_board import BoardFaults, serve
    from nfqdrive.runtime.realtime import enter_realtime

    check_cycle_time(cycle_time, simulated=True)
    if protocol not in ("nfq1", "roboclaw", "dynamixel"):
        raise typer.BadParameter(f"unknown protocol {protocol!r}; choose nfq1, roboclaw or "
                                 "dynamixel", param_hint="--protocol")
    params = sim_motor(motor, None)
    names = loads(load, motors, params)
    if trace is not None and not trace.parent.exists():
        raise typer.BadParameter(f"directory {trace.parent} does not exist",
                                 param_hint="--trace")
    if realtime:
        # one priority below the loop's default, so a board on the same core never starves it
        typer.echo(f"sim-board: {enter_realtime(priority=40, lock_memory=False).summary}",
                   err=True)
    faults = BoardFaults(drop_every=drop_every, corrupt_every=corrupt_every,
                         garble_every=garble_every, noise_every=noise_every,
                         impossible_every=impossible_every, delay=delay, delay_from=delay_from)
    trace_file = open(trace, "a", buffering=1) if trace is not None else None
    try:
        if protocol == "nfq1":
            sets = serve(motors, names, seed, latency_cycles=latency, watchdog=watchdog,
                         cycle_time=cycle_time, params=params, motor=motor, faults=faults,
                         trace=trace_file, legacy=legacy)
        else:
            from nfqdrive.plants import emulators

            vendor = emulators.serve_roboclaw if protocol == "roboclaw" \
                else emulators.serve_dynamixel
            sets = vendor(motors, names, seed, latency_cycles=latency, cycle_time=cycle_time,
                          params=params, trace=trace_file)
    finally:
        if trace_file is not None:
            trace_file.close()
    typer.echo(f"sim-board stopped after {sets} SETs", err=True)


def _check_max_target(max_target: float | None, plant: Any = None) -> None:
    """``--max-target`` (rad/s), if given, is a speed within what ``plant`` can do (checked
    against the plant once it is open), or a BadParameter."""
    from nfqdrive.plants.model import drive_models

    if max_target is None:
        return
    if not (math.isfinite(max_target) and 0 < max_target <= MAX_SPEED):
        raise typer.BadParameter(f"must be a speed in rad/s, > 0 and <= {MAX_SPEED:g}, "
                                 f"got {max_target:g}", param_hint="--max-target")
    if plant is not None:
        check_speeds([max_target], plant, drive_models(plant), "--max-target")


def _check_band(band: float | None) -> None:
    if band is not None and not (math.isfinite(band) and band > 0):
        raise typer.BadParameter(f"must be a speed in rad/s > 0, got {band}",
                                 param_hint="--band")


def _say_identified(ident: Any, period: float, quiet: bool) -> None:
    """The identification's result, and its advice on the cycle time (always printed)."""
    if not quiet:
        typer.echo(f"identified in {ident.seconds:.1f} s: reachable speed "
                   f"{ident.reachable_speed:.1f} rad/s, current range "
                   f"{ident.current_range:.1f} A, time constant {ident.time_constant:.3f} s")
    advice = ident.advice(period)
    if advice:
        typer.echo(f"note: {advice}", err=True)


def _check_options(plant: str, cycle_time: float | None, timeout: float | None,
                   speed_limit: float | None, current_limit: float | None,
                   no_limits: bool) -> None:
    """The options collect, learn and run share, checked before anything is opened."""
    check_cycle_time(cycle_time, simulated=plant == "sim")
    check_timeout(timeout)
    check_limits(speed_limit, current_limit, no_limits)


def _loop_config(cycle_time: float | None, plant: Any, realtime: bool, speed_limit, current_limit,
                 no_limits: bool = False):
    """The fixed-rate loop's settings; limits default to the plant's declared ones."""
    from nfqdrive.runtime.loop import LoopConfig

    if no_limits:
        speed_limit = current_limit = math.inf
    return LoopConfig(period=cycle_time or plant.cycle_time, realtime=realtime,
                      speed_limit=speed_limit, current_limit=current_limit)


#: The built-in collection policies of ``collect --policy``.
DRIVERS = ("steer", "random")


def _controller(policy: str, task_config, epsilon: float, rng):
    from nfqdrive.control.drivers import RandomIntegratingController, SteeringDriver
    from nfqdrive.control.nfq_controller import NFQController

    if policy == "random":
        return RandomIntegratingController(task_config, rng=rng)
    if policy == "steer":
        return SteeringDriver(task_config, rng=rng, epsilon=epsilon)
    if not Path(policy).is_file():
        raise typer.BadParameter(f"{policy} is neither 'steer', 'random' nor a controller file",
                                 param_hint="--policy")
    try:
        return NFQController.load(policy, epsilon=epsilon, rng=rng)
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--policy") from None


def collect(
    out: Annotated[Path, typer.Option("--out", help="Transition log to write (a directory "
                                      "of Parquet parts, conventionally *.parquet).")],
    plant: PlantOpt = "sim",
    policy: Annotated[str, typer.Option(
        "--policy", help="'steer' (dU towards each episode's target by the error's sign and "
        "size in bands, epsilon random: data like a controller's, for `train`), 'random' "
        "(uniformly random dU through the integrating output, the paper's section IV) or a "
        "controller file from `nfqdrive learn`/`train` (epsilon-greedy).")] = "steer",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Budget in episodes "
                                          "(the identification's cycles included); each holds "
                                          "a new random target per motor (the paper: 50).")
                        ] = 50,
    cycles: Annotated[int, typer.Option("--cycles", min=1, help="Cycles per episode (the "
                                        "paper: 150 = 5 s at 33 ms).")] = 150,
    epsilon: Annotated[float, typer.Option(
        "--epsilon", min=0.0, max=1.0,
        help="Random-action probability with 'steer' or a controller policy.")] = 0.2,
    max_target: MaxTargetOpt = None,
    band: BandOpt = None,
    motors: MotorsOpt = None,
    motor: MotorOpt = None,
    load: LoadOpt = None,
    load_signal: LoadSignalOpt = None,
    seed: SeedOpt = 0,
    cycle_time: CycleOpt = None,
    timeout: TimeoutOpt = None,
    driver_config: DriverConfigOpt = None,
    fast: Annotated[bool, typer.Option("--fast", help="With --plant sim: no fixed rate, run "
                                       "as fast as the simulator goes.")] = False,
    append: Annotated[bool, typer.Option("--append", help="Add to an existing log.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing log.")
                         ] = False,
    config: ConfigOpt = None,
    realtime: RealtimeOpt = True,
    speed_limit: SpeedLimitOpt = None,
    current_limit: CurrentLimitOpt = None,
    no_limits: NoLimitsOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Drive a plant and log every transition (s, dU, c, s') AS IT GOES.

    A short identification experiment opens the run (steps of U to +1 and -1: it measures the
    reachable speed for the target range; its cycles are logged too, and the header records
    what it measured, e.g. the band it suggests, which `train` uses) and counts in the budget
    of --episodes x --cycles cycles, as in `nfqdrive learn`; then one random target per
    episode and motor (the first episode completes the identification's). The log's costs are
    charged with --band (default: on --plant sim the drive's band, as `nfqdrive motor` and
    `learn` use; elsewhere the band the identification suggests when steering, else the
    paper's 5 rad/s); `train` re-costs every row under its own band. Targets and exploration
    are drawn as `nfqdrive learn` draws them (same seed, same draws). The log is readable at
    any moment; a crash, SIGKILL or Ctrl-C loses at most the last second. Units: speeds
    rad/s (wheel), current A, u normalised to [-1, 1]."""
    from nfqdrive import episodes as engine
    from nfqdrive.control.drivers import SteeringDriver
    from nfqdrive.control.task import SpeedTaskConfig
    from nfqdrive.learning.collection import (
        Streams,
        collect_episodes,
        episode_lengths,
        episode_targets,
        in_process,
        log_sink,
        open_log,
    )
    from nfqdrive.learning.identify import IdentificationIncomplete, identify
    from nfqdrive.runtime.recording import paced_collector

    _check_options(plant, cycle_time, timeout, speed_limit, current_limit, no_limits)
    _check_band(band)
    _check_max_target(max_target)
    if append and overwrite:
        raise typer.BadParameter("give --append or --overwrite, not both", param_hint="--out")
    if out.exists() and not (append or overwrite):
        raise typer.BadParameter(f"{out} exists: add --append to extend it or --overwrite to "
                                 "replace it", param_hint="--out")
    if out.exists() and not out.is_dir():
        raise typer.BadParameter(f"{out} is a file, not a transition log (a directory)",
                                 param_hint="--out")
    if not out.parent.exists():
        raise typer.BadParameter(f"directory {out.parent} does not exist", param_hint="--out")
    if fast and plant != "sim":
        raise typer.BadParameter("applies to --plant sim only (a real motor runs at its fixed "
                                 "rate)", param_hint="--fast")
    recipe = recipe_from(config)
    streams = Streams.from_seed(seed)
    signal = pick_load_signal(load_signal, load)
    if band is None and plant == "sim" and policy in DRIVERS:
        band = sim_band(motor, cycle_time)  # the simulated drive's, as `nfqdrive motor` and `learn`
    controller = _controller(policy, SpeedTaskConfig(band=band if band is not None else
                                                     SpeedTaskConfig().band,
                                                     load_signal=signal),
                             epsilon, streams.exploration)
    if load_signal is not None and controller.task.config.load_signal != signal:
        raise typer.BadParameter(f"the controller {policy} was learned on the load signal "
                                 f"{controller.task.config.load_signal!r}; it cannot act on "
                                 f"{signal!r}", param_hint="--load-signal")
    the_plant, described = open_plant(plant, motors=motors, load=load, cycle_time=cycle_time,
                                      timeout=timeout, driver_config=driver_config,
                                      motor=motor)
    try:
        _check_max_target(max_target, the_plant)  # within what the plant can do
    except typer.BadParameter:
        close(the_plant)
        raise
    results: list = []
    period = cycle_time or the_plant.cycle_time
    live = None if quiet else LiveView("collect", episodes * cycles, period)
    if fast and plant == "sim":
        collector = in_process
    else:
        collector = paced_collector(_loop_config(cycle_time, the_plant, realtime, speed_limit,
                                                 current_limit, no_limits),
                                    observer=live, results=results)
    task = controller.task
    try:
        if collector is not in_process:
            check_pace(the_plant, controller, period, given=cycle_time is not None,
                       settable=_settable(plant))
        try:  # opened before anything moves: the identification is logged as it goes too
            log = open_log(out, task.config, cycle_time=period, target_limit=0.0,
                           episode_cycles=cycles, plant=described,
                           mode="a" if append else "w" if overwrite else "x",
                           policy=policy if policy in DRIVERS else str(Path(policy).resolve()),
                           epsilon=epsilon if policy != "random" else 1.0, seed=seed,
                           paced=collector is not in_process)
        except FileExistsError as exc:
            if "mode=" in str(exc):  # another process made it since the check above
                raise typer.BadParameter(f"{out} exists: add --append to extend it or "
                                         "--overwrite to replace it", param_hint="--out"
                                         ) from None
            raise typer.BadParameter(str(exc), param_hint="--out") from None
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--out") from None
        try:
            with live if live is not None and collector is not in_process else _quiet():
                try:
                    ident = identify(the_plant, task, collector, seed=streams.plant_seed,
                                     sink=log_sink(log, first_cycle=0, episode_cycles=cycles))
                except IdentificationIncomplete as exc:
                    kept = engine.transitions(exc.trajectory, task)
                    typer.echo(f"stopped: {exc}; logged {len(kept)} transitions ({kept.dropped} "
                               f"motor-cycles not logged) to {out}")
                    log.close()
                    raise typer.Exit(finish(results, the_plant, quiet=quiet)) from None
                limits = ident.target_limits(recipe.target_fraction, the_plant.n_motors,
                                             max_target)  # checked above
                first = ident.trajectory.decisions
                if policy == "steer" and band is None:  # steer by the drive's own band
                    controller = SteeringDriver(SpeedTaskConfig(band=ident.band(),
                                                                load_signal=signal),
                                                rng=streams.exploration, epsilon=epsilon)
                log.update_metadata({"target_limit_rad_s": float(limits.min()),
                                     "target_limits_rad_s": limits.tolist(),
                                     # what the run controls to; random driving has none
                                     "band_rad_s": controller.task.config.band
                                     if policy != "random" else
                                     band if band is not None else ident.band(),
                                     "identification": ident.to_dict(),
                                     "identification_cycles": first})
                lengths = episode_lengths(episodes * cycles, cycles, first)
                targets = episode_targets(streams.targets, len(lengths), the_plant.n_motors,
                                          limits, recipe.low_target_share)
                _, made = collect_episodes(
                    the_plant, controller, task, targets, lengths, seed=None,
                    start=ident.trajectory.end, collector=collector,
                    sink_for=lambda offset: log_sink(log, first_cycle=first + offset,
                                                     episode_cycles=cycles))
            _say_identified(ident, period, quiet)
        finally:
            log.close()
    finally:
        close(the_plant)
    measured = engine.transitions(ident.trajectory, task)
    typer.echo(f"logged {len(made) + len(measured)} transitions "
               f"({made.dropped + measured.dropped} motor-cycles not logged: no valid reading or "
               f"not the controller's decision; the identification's {first} cycles first) to "
               f"{out}")
    code = finish(results, the_plant, quiet=quiet)
    if code:
        raise typer.Exit(code)


class _quiet:
    """A context that does nothing (no live view)."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def learn(
    out: Annotated[Path, typer.Option("--out", help="Output directory (created): "
                                      "controller.npz, transitions.parquet, recipe.json; one "
                                      "that holds them already is refused.")],
    plant: PlantOpt = "sim",
    seed: SeedOpt = 0,
    max_target: MaxTargetOpt = None,
    band: BandOpt = None,
    config: ConfigOpt = None,
    motors: MotorsOpt = None,
    motor: MotorOpt = None,
    load: LoadOpt = None,
    load_signal: LoadSignalOpt = None,
    cycle_time: CycleOpt = None,
    timeout: TimeoutOpt = None,
    driver_config: DriverConfigOpt = None,
    paced: Annotated[bool, typer.Option("--paced", help="With --plant sim: run at the fixed "
                                        "rate as a real motor would (default: as fast as the "
                                        "simulator goes).")] = False,
    realtime: RealtimeOpt = True,
    speed_limit: SpeedLimitOpt = None,
    current_limit: CurrentLimitOpt = None,
    no_limits: NoLimitsOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Learn a speed controller on a plant by the growing batch (the paper's section III, the
    recipe `nfqdrive motor` uses): a short identification experiment (steps of U to +1 and
    -1: reachable speed, current range, time constant), then act epsilon-greedily for 2
    episodes, refit NFQ on all data, repeat. On a real plant the motor is stopped while NFQ
    trains. Every transition is logged as it is made."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
    from nfqdrive.data import read_log
    from nfqdrive.learning import learn as learn_controller
    from nfqdrive.learning.collection import in_process
    from nfqdrive.learning.identify import IdentificationIncomplete
    from nfqdrive.learning.patterns import start_network
    from nfqdrive.runtime.recording import paced_collector

    _check_options(plant, cycle_time, timeout, speed_limit, current_limit, no_limits)
    _check_band(band)
    _check_max_target(max_target)
    out_dir(out)
    kept = [name for name in ("controller.npz", "transitions.parquet") if (out / name).exists()]
    if kept:
        raise typer.BadParameter(f"{out} already holds a learning run ({', '.join(kept)}): "
                                 "give a new directory, or move those away first",
                                 param_hint="--out")
    recipe = recipe_from(config)
    signal = pick_load_signal(load_signal, load)
    if band is None and plant == "sim":  # the simulated drive's band, as `nfqdrive motor`
        band = sim_band(motor, cycle_time)
    task = None if band is None else SpeedTaskConfig(band=band, load_signal=signal)
    the_plant, described = open_plant(plant, motors=motors, load=load, cycle_time=cycle_time,
                                      timeout=timeout, driver_config=driver_config,
                                      motor=motor)
    results: list = []
    stopped: str | None = None
    try:
        _check_max_target(max_target, the_plant)  # within what the plant can do
        period = cycle_time or the_plant.cycle_time
        live = None if quiet else LiveView("learn", recipe.episode_cycles(period)
                                           * recipe.episodes_per_fit, period, every=5.0)
        if plant == "sim" and not paced:
            collector = in_process
        else:
            loop_config = _loop_config(cycle_time, the_plant, realtime, speed_limit,
                                       current_limit, no_limits)
            learning_task = SpeedTask(recipe.learning_task(
                task or SpeedTaskConfig(load_signal=signal)))
            # the decisions cost what the learning network's will
            stand_in = NFQController(start_network(learning_task, recipe, 0), learning_task)
            check_pace(the_plant, stand_in, period, given=cycle_time is not None,
                       settable=_settable(plant))
            collector = stop_at_failed_round(
                paced_collector(loop_config, observer=live, results=results), results)
        # created only now, every option checked: a mistake leaves nothing behind
        out.mkdir(parents=True, exist_ok=True)
        recipe.save(out / "recipe.json")
        if not quiet:
            typer.echo(f"learning on {described['class']}: {recipe.episodes} episodes, "
                       f"{recipe.describe(period)}")
        start = time.perf_counter()
        try:
            result = learn_controller(
                the_plant, task, recipe, seed=seed, target_limit=max_target,
                load_signal=signal, log_path=out / "transitions.parquet",
                log_metadata={"plant": described, "recipe": recipe.to_dict()},
                collector=collector, progress=None if quiet else (
                    lambda e, n: typer.echo(f"episode {e}/{n}") if e % 10 == 0 else None))
            _say_identified(result.identification, period, quiet)
            if not quiet:  # a slow drive's episodes and horizon are longer than announced
                typer.echo("for this drive: "
                           + recipe.describe(period, result.identification.time_constant))
        except RoundStopped as exc:
            stopped = f"a run of episodes stopped ({exc})"
        except RuntimeError as exc:  # the identification cut short, or nothing valid recorded
            if not isinstance(exc, IdentificationIncomplete) and not str(exc).startswith(
                    ("learning recorded no valid transition", "writing transition log")):
                raise  # a bug: its traceback helps
            stopped = str(exc)
        path = out / "transitions.parquet"
        logged = len(read_log(path)) if path.exists() else 0
    finally:
        close(the_plant)
    if stopped is not None:
        typer.echo(f"learning stopped: {stopped}; no controller written; the {logged} "
                   f"transitions made are kept in {out / 'transitions.parquet'}")
        code = finish(results, the_plant, quiet=quiet)
        # Ctrl-C or SIGTERM: stopped on request (the run's own code); anything else failed
        asked = bool(results) and (results[-1].stop_reason == "interrupted"
                                   or results[-1].stop_reason.startswith("signal"))
        raise typer.Exit(code if asked else 1)
    result.controller.q.metadata["training"] = {
        "plant": described, "seed": seed, "transitions": len(result.transitions),
        "interaction_seconds": result.interaction_seconds, "recipe": recipe.to_dict()}
    result.controller.save(out / "controller.npz")
    typer.echo(f"learned from {len(result.transitions)} transitions "
               f"({result.interaction_seconds:.0f} s of interaction, {result.dropped} "
               f"motor-cycles lost) in {time.perf_counter() - start:.0f} s; wrote "
               f"{out / 'controller.npz'}")
    code = finish(results, the_plant, quiet=quiet)
    if code:
        raise typer.Exit(code)


def train(
    log_path: Annotated[Path, typer.Argument(metavar="LOG", help="Transition log from "
                                             "`nfqdrive collect` or `learn`.")],
    out: Annotated[Path, typer.Option("--out", help="Controller file to write (.npz).")],
    iterations: Annotated[int | None, typer.Option("--iterations", min=1, help="NFQ "
                                                   "iterations (default: the recipe's "
                                                   "offline_iterations, 60).")]
    = None,
    config: ConfigOpt = None,
    band: BandOpt = None,
    seed: Annotated[int | None, typer.Option(
        "--seed", min=0, help="Seeds relabelling and the network (default: the log's seed, "
        "as `learn` with that seed would draw them; else 0).")] = None,
    quiet: QuietOpt = False,
) -> None:
    """Learn a speed controller with NFQ from a transition log, with the learning recipe (the
    one `nfqdrive motor` uses): the actions dU, cycle time and target range come from the
    log's header; the band is --band, else the one the logged run controlled to, else the one
    the log's identification suggests, else the log's task's. Writes the controller file
    (network, scaling, task)."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.data import read_log
    from nfqdrive.learning import PAPER_CYCLE_TIME
    from nfqdrive.learning import train as train_controller
    from nfqdrive.learning.offline import log_task

    out_file(out)
    _check_band(band)
    recipe = recipe_from(config)
    try:
        log = read_log(log_path)
        transitions = log.to_transitions()
        header = log_task(log.metadata, transitions, band)
    except (FileNotFoundError, KeyError, TypeError, ValueError) as exc:
        raise fail(f"cannot train on {log_path}: {exc}") from None
    check_log(log_path, log, transitions, header.task)
    logged_seed = log.metadata.get("seed")
    if seed is None:
        seed = logged_seed if isinstance(logged_seed, int) and logged_seed >= 0 else 0
    task, cycle = header.task, header.cycle_time
    try:
        limit = header.row_limits(log.column("motor"))
    except ValueError as exc:
        raise fail(f"cannot train on {log_path}: {exc}") from None
    span = np.unique(np.asarray(limit, dtype=float))
    if not quiet:
        typer.echo(f"training on {len(transitions)} transitions ({cycle * 1e3:g} ms cycles"
                   + ("" if math.isclose(cycle, PAPER_CYCLE_TIME) else
                      f", not the paper's {PAPER_CYCLE_TIME * 1e3:g} ms: the recipe's "
                      "horizons are in seconds and scale with it")
                   + f"): {recipe.describe(cycle, header.time_constant)}; relabelled "
                   "targets within +-" + " / ".join(f"{v:.1f}" for v in span) + " rad/s"
                   + (" (each motor its own)" if span.size > 1 else ""))
    start = time.perf_counter()
    try:
        result = train_controller(transitions, task, recipe, cycle_time=cycle,
                                  target_limit=limit, seed=seed, iterations=iterations,
                                  input_magnitudes=header.input_magnitudes,
                                  time_constant=header.time_constant,
                                  progress=None if quiet else (
                                      lambda k, n: typer.echo(f"iteration {k}/{n}")))
    except ValueError as exc:
        raise fail(f"cannot train on {log_path}: {exc}") from None
    seconds = time.perf_counter() - start
    controller: NFQController = result.controller
    controller.q.metadata["training"] = {
        "log": str(Path(log_path).resolve()), "plant": log.metadata.get("plant"),
        "transitions": len(transitions),
        "patterns": result.patterns, "seed": seed, "seconds": seconds,
        "recipe": recipe.to_dict()}
    controller.save(out)
    typer.echo(f"trained on {len(transitions)} transitions ({result.patterns} patterns) in "
               f"{seconds:.1f} s; wrote {out}")


def run(
    controller_path: Annotated[Path, typer.Argument(metavar="CONTROLLER", help="Controller "
                                                    "file from `nfqdrive learn`/`train`.")],
    plant: PlantOpt = "sim",
    targets: Annotated[str, typer.Option("--targets", help="Target wheel speeds, rad/s, "
                                         "comma-separated; each held for --hold cycles.")]
    = "50,-30,80,0",
    hold: Annotated[int, typer.Option("--hold", min=1, help="Cycles each target is held "
                                      "(100 = 3.3 s at 33 ms).")] = 100,
    cycles: Annotated[int | None, typer.Option("--cycles", min=1, help="Total cycles "
                                               "(default: the targets once; more repeats "
                                               "them).")] = None,
    motors: MotorsOpt = None,
    motor: MotorOpt = None,
    load: LoadOpt = None,
    seed: SeedOpt = 0,
    cycle_time: CycleOpt = None,
    timeout: TimeoutOpt = None,
    driver_config: DriverConfigOpt = None,
    realtime: RealtimeOpt = True,
    speed_limit: SpeedLimitOpt = None,
    current_limit: CurrentLimitOpt = None,
    no_limits: NoLimitsOpt = False,
    record: Annotated[Path | None, typer.Option("--record", help="Write every cycle "
                                                "(times, readings, targets, u, flags) to "
                                                "this .npz.")] = None,
    quiet: QuietOpt = False,
) -> None:
    """Drive a plant with a learned controller at the fixed rate; print the timing report,
    the share of cycles in band and, where the plant has a model, the optimality ratio of the
    run against the bound of the same targets."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.runtime.loop import run_loop, schedule
    from nfqdrive.runtime.recording import save_result

    _check_options(plant, cycle_time, timeout, speed_limit, current_limit, no_limits)
    levels = parse_levels(targets)
    if record is not None:
        out_file(record, "--record")
    if not controller_path.is_file():
        raise fail(f"controller file {controller_path} does not exist or is not a file")
    try:
        controller = NFQController.load(controller_path)
    except (OSError, ValueError) as exc:
        raise fail(str(exc)) from None
    the_plant, described = open_plant(plant, motors=motors, load=load, cycle_time=cycle_time,
                                      timeout=timeout, driver_config=driver_config,
                                      motor=motor)
    learned_on = (controller.q.metadata.get("training") or {}).get("plant") or {}
    if plant == "sim" and learned_on.get("class") == "DCMotor" \
            and learned_on.get("motor", DEFAULT_MOTOR) != described["motor"]:
        warn(f"the controller learned on the simulated {learned_on.get('motor', DEFAULT_MOTOR)}"
             f"; this run simulates {described['motor']} (--motor)")
    try:
        models = _models(the_plant)
        check_speeds(levels, the_plant, models, "--targets")
        n = the_plant.n_motors
        plan = schedule(levels, hold, n)
        total = cycles if cycles is not None else plan.shape[0]
        plan = np.resize(plan, (total, n))  # repeats the schedule when --cycles is longer
        config = _loop_config(cycle_time, the_plant, realtime, speed_limit, current_limit,
                              no_limits)
        check_pace(the_plant, controller, config.period, given=cycle_time is not None,
                   settable=_settable(plant))
        live = None if quiet else LiveView("run", total, config.period)
        if live is not None:
            with live:
                result = run_loop(the_plant, controller, plan, config=config, observer=live,
                                  seed=seed)
        else:
            result = run_loop(the_plant, controller, plan, config=config, seed=seed)
    finally:
        close(the_plant)
    band = controller.task.config.band
    err = np.abs(result.target - result.speed)
    outside = ~(err < band)  # a lost reading counts as outside the band
    typer.echo(f"within +-{band:g} rad/s of target: {100 * (1 - outside.mean()):.1f} % of "
               "cycles")
    typer.echo(_ratio_line(result, outside, models, controller.task))
    if record is not None:
        save_result(result, record, metadata={**described, "controller": str(controller_path)})
        typer.echo(f"wrote {record}")
    code = finish([result], the_plant, band=band, quiet=quiet)
    if code:
        raise typer.Exit(code)


def _models(plant: Any):
    from nfqdrive.plants.model import drive_models

    return drive_models(plant)


def _settable(plant: str) -> bool:
    """Whether ``--cycle-time`` applies to this ``--plant`` (a plant class sets its own)."""
    from nfqdrive.plants.driver_specs import is_driver_spec

    return plant == "sim" or plant.startswith("serial:") or is_driver_spec(plant)


def _ratio_line(result: Any, outside: np.ndarray, models, task) -> str:
    """``optimality ratio R (steps outside band S, bound B)`` for the run's targets, the bound
    starting from the run's first reading with the amplifier off (as the run started)."""
    from nfqdrive.evaluation.bound import min_steps_outside, transition_table
    from nfqdrive.evaluation.metrics import optimality_ratio

    steps = int(outside.sum())
    if models is None:
        return (f"steps outside band {steps}; no optimality ratio: the plant offers no model "
                "to compute the bound on")
    if result.cycles == 0 or not np.all(np.isfinite(result.speed[0])):
        return "no valid first reading: no optimality ratio"
    bound = 0
    for m, model in enumerate(models):
        bound += int(min_steps_outside(transition_table(model), task.action_values,
                                       task.config.band, result.target[None, :, m],
                                       result.speed[0, m:m + 1], np.zeros(1))[0])
    ratio = optimality_ratio(steps, bound)
    return f"optimality ratio {ratio:.2f} (steps outside band {steps}, bound {bound})"


def recipe(
    config: ConfigOpt = None,
) -> None:
    """Print the learning recipe as JSON (the defaults, or with --config applied): the fields
    a --config file may override."""
    typer.echo(json.dumps(recipe_from(config).to_dict(), indent=2))
