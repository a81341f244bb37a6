"""Sub-commands for real and simulated motors: ``sim-board``, ``collect``, ``train``, ``run``.

``register(app)`` adds them to a typer app (``nfqdrive.cli`` does); ``python -m
nfqdrive.runtime.commands ...`` runs them stand-alone. Heavy imports (numba, pyarrow, torch)
happen inside the commands so that ``--help`` stays fast.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

PlantOpt = Annotated[str, typer.Option(
    "--plant", help="'sim' (the simulated DC motor, in this process) or 'serial:PORT' (an NFQ1 "
    "board, e.g. serial:/dev/ttyACM0 or the path `nfqdrive sim-board` prints).")]
MotorsOpt = Annotated[int | None, typer.Option(
    "--motors", min=1, max=16, help="Motors: for sim, how many to simulate (default 1); for "
    "serial, the number the board must report (default: whatever it reports).")]
LoadOpt = Annotated[str, typer.Option(
    "--load", help="Simulated load per motor, comma-separated, or one for all: air (wheel in "
    "the air), floor (robot on the floor), heavy. Only for --plant sim.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Seeds targets, exploration and the "
                                      "simulated plant's noise.")]
CycleOpt = Annotated[float, typer.Option("--cycle-time", min=0.001, help="Control period, s "
                                         "(the paper: 0.033).")]
TimeoutOpt = Annotated[float | None, typer.Option(
    "--timeout", help="Serial reply timeout, s (default: half the cycle time).")]
RealtimeOpt = Annotated[bool, typer.Option(
    "--realtime/--no-realtime", help="Try SCHED_FIFO scheduling and locked memory for the "
    "loop (needs root or CAP_SYS_NICE; never fails if refused, says why).")]
SpeedLimitOpt = Annotated[float | None, typer.Option(
    "--speed-limit", help="Stop, output 0, if any |wheel speed| exceeds this, rad/s.")]
CurrentLimitOpt = Annotated[float | None, typer.Option(
    "--current-limit", help="Stop, output 0, if any |current| exceeds this, A.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", help="No live view or progress lines.")]


# ----------------------------------------------------------------------------- helpers
def _loads(spec: str, n: int) -> list[str]:
    from nfqdrive.plants.dc_motor import LOADS

    names = [s.strip() for s in spec.split(",") if s.strip()]
    if len(names) == 1:
        names = names * n
    if len(names) != n:
        raise typer.BadParameter(f"give one load or {n} (one per motor), got {len(names)}",
                                 param_hint="--load")
    for name in names:
        if name not in LOADS:
            raise typer.BadParameter(f"unknown load {name!r}; choose from {sorted(LOADS)}",
                                     param_hint="--load")
    return names


def open_plant(spec: str, *, motors: int | None, load: str, cycle_time: float,
               timeout: float | None) -> tuple[Any, dict[str, Any]]:
    """The plant named by ``--plant`` and a JSON-able description of it."""
    if spec == "sim":
        from nfqdrive.plants.dc_motor import DCMotor, MotorParams

        n = motors or 1
        loads = _loads(load, n)
        plant = DCMotor(MotorParams(cycle_time=cycle_time), n_motors=n, load=loads)
        return plant, {"plant": "DCMotor", "load": loads, "n_motors": n}
    if spec.startswith("serial:") and len(spec) > len("serial:"):
        from nfqdrive.plants.serial_plant import SerialPlant, SerialPlantError

        port = spec[len("serial:"):]
        try:
            plant = SerialPlant(port, n_motors=motors, cycle_time=cycle_time, timeout=timeout)
        except SerialPlantError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        b = plant.board
        return plant, {"plant": "SerialPlant", "port": port, "n_motors": plant.n_motors,
                       "board": {"name": b.name, "version": b.version,
                                 "cycle_time_s": b.cycle_time, "watchdog_s": b.watchdog}}
    raise typer.BadParameter("use 'sim' or 'serial:PORT'", param_hint="--plant")


def _close(plant: Any) -> None:
    close = getattr(plant, "close", None)
    if callable(close):
        close()


def _parse_levels(text: str) -> list[float]:
    try:
        levels = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter("comma-separated speeds in rad/s, e.g. 50,-30,80",
                                 param_hint="--targets") from None
    if not levels or not all(math.isfinite(v) for v in levels):
        raise typer.BadParameter("need at least one finite speed", param_hint="--targets")
    return levels


class LiveView:
    """Loop observer showing cycle, target, speed and u: a rich live table on a terminal,
    a plain progress line every ``every`` s otherwise (pipes, CI, logs)."""

    def __init__(self, title: str, total: int, period: float, *, every: float = 1.0,
                 extra: Any = None) -> None:
        from rich.console import Console

        self.console = Console()
        self.tty = self.console.is_terminal
        self.title = title
        self.total = total
        self.period = period
        self.every = 0.2 if self.tty else every
        self.extra = extra
        self.overruns = 0
        self.watchdog = 0
        self._last = -math.inf
        self._live: Any = None
        self.cycles = 0

    def __enter__(self) -> LiveView:
        if self.tty:
            from rich.live import Live

            # Manual refresh: rich's own refresh thread would compete with the loop for the
            # interpreter; rendering here happens in the cycle's slack instead.
            self._live = Live(console=self.console, auto_refresh=False, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.__exit__(None, None, None)

    def __call__(self, k: int, seen: Any, target: np.ndarray, u: np.ndarray, new: Any,
                 flags: int) -> None:
        from nfqdrive.runtime.loop import OVERRUN, WATCHDOG

        self.cycles = k + 1
        self.overruns += bool(flags & OVERRUN)
        self.watchdog += bool(flags & WATCHDOG)
        now = time.monotonic()
        if now - self._last < self.every and k + 1 < self.total:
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
            view.append(f"cycle {k + 1}/{self.total}  t = {(k + 1) * self.period:.1f} s  "
                        f"{extra}\n")
            view.append(f"{'motor':>5}  {'target rad/s':>12}  {'speed rad/s':>12}  {'u':>7}\n",
                        style="dim")
            for m in range(len(u)):
                view.append(f"{m:>5}  {target[m]:>12.2f}  {speed[m]:>12.2f}  {u[m]:>+7.3f}\n")
            view.append(f"overruns {self.overruns}  watchdog {self.watchdog}",
                        style="red" if self.overruns or self.watchdog else "dim")
            self._live.update(view, refresh=True)
        else:
            def fmt(xs: Any, spec: str) -> str:
                return ",".join(format(x, spec) for x in xs)

            typer.echo(
                f"{self.title}: cycle {k + 1}/{self.total} target [{fmt(target, '.1f')}]"
                f" speed [{fmt(speed, '.1f')}] u [{fmt(u, '+.3f')}]"
                f" overruns {self.overruns} watchdog {self.watchdog} {extra}".rstrip()
            )
            sys.stdout.flush()


def _chain(*observers: Any) -> Any:
    active = [o for o in observers if o is not None]

    def observe(*args: Any) -> None:
        for o in active:
            o(*args)

    return observe


def _report(result: Any, plant: Any) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"runtime report: {result.stop_reason}")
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
    if result.error is not None:
        typer.echo(f"error: {type(result.error).__name__}: {result.error}", err=True)


def _exit_for(result: Any) -> None:
    if not result.ok:
        raise typer.Exit(1)


# ----------------------------------------------------------------------------- commands
def sim_board(
    motors: Annotated[int, typer.Option("--motors", min=1, max=16,
                                        help="Motor channels.")] = 1,
    load: Annotated[str, typer.Option("--load", help="Load per motor (comma-separated) or one "
                                      "for all: air, floor, heavy.")] = "air",
    seed: Annotated[int, typer.Option("--seed", help="Seeds the sensor noise.")] = 0,
    latency: Annotated[int, typer.Option("--latency", min=0, help="Cycles between a SET and "
                                         "the reading that reflects it (1 = like a real "
                                         "board).")] = 0,
    watchdog: Annotated[float, typer.Option("--watchdog", min=0.0, help="Zero the outputs "
                                            "after this long without a valid SET, s (0: "
                                            "off).")] = 0.1,
    cycle_time: CycleOpt = 0.033,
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
    realtime: Annotated[bool, typer.Option(
        "--realtime/--no-realtime", help="Serve at SCHED_FIFO priority, as a microcontroller "
        "would answer: replies then measure the host and the link, not this process's "
        "scheduling (never fails if refused).")] = False,
) -> None:
    """Serve a simulated NFQ1 motor board on a pseudo-terminal.

    Prints the device path as the first line, then answers the protocol until SIGTERM or
    Ctrl-C. Each SET advances the simulated DC motors by one cycle (lock-step, reproducible
    from --seed). Connect with --plant serial:PATH."""
    from nfqdrive.plants.sim_board import BoardFaults, serve
    from nfqdrive.runtime.realtime import enter_realtime

    loads = _loads(load, motors)
    if realtime:
        # one priority below the loop's default, so a board on the same core never starves it
        typer.echo(f"sim-board: {enter_realtime(priority=40, lock_memory=False).summary}",
                   err=True)
    faults = BoardFaults(drop_every=drop_every, corrupt_every=corrupt_every,
                         garble_every=garble_every)
    trace_file = open(trace, "a", buffering=1) if trace is not None else None
    try:
        sets = serve(motors, loads, seed, latency_cycles=latency, watchdog=watchdog,
                     cycle_time=cycle_time, faults=faults, trace=trace_file)
    finally:
        if trace_file is not None:
            trace_file.close()
    typer.echo(f"sim-board stopped after {sets} SETs", err=True)


def collect(
    out: Annotated[Path, typer.Option("--out", help="Transition log to write (a directory "
                                      "of Parquet parts, conventionally *.parquet).")],
    plant: PlantOpt = "sim",
    policy: Annotated[str, typer.Option(
        "--policy", help="'random' (uniformly random dU through the integrating output) or "
        "a controller file from `nfqdrive train` (epsilon-greedy).")] = "random",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes; each holds "
                                          "a new random target (the paper: 50).")] = 50,
    cycles: Annotated[int, typer.Option("--cycles", min=1, help="Cycles per episode (the "
                                        "paper: 150 = 5 s at 33 ms).")] = 150,
    epsilon: Annotated[float, typer.Option("--epsilon", min=0.0, max=1.0, help="Random-action "
                                           "probability with a controller policy.")] = 0.2,
    max_target: Annotated[float, typer.Option("--max-target", min=1.0, help="Random targets "
                                              "are uniform in +- this, rad/s.")] = 99.0,
    motors: MotorsOpt = None,
    load: LoadOpt = "air",
    seed: SeedOpt = 0,
    cycle_time: CycleOpt = 0.033,
    timeout: TimeoutOpt = None,
    fast: Annotated[bool, typer.Option("--fast", help="With --plant sim: no fixed rate, run "
                                       "as fast as the simulator goes.")] = False,
    append: Annotated[bool, typer.Option("--append", help="Add to an existing log instead "
                                         "of refusing to overwrite it.")] = False,
    realtime: RealtimeOpt = True,
    speed_limit: SpeedLimitOpt = None,
    current_limit: CurrentLimitOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Drive a plant at the fixed rate and log every transition (s, dU, c, s') AS IT GOES.

    The log is readable at any moment; a crash, SIGKILL or Ctrl-C loses at most the last
    second. Units: speeds rad/s (wheel), current A, u normalised to [-1, 1]."""
    from nfqdrive.control.nfq_controller import NFQController, RandomIntegratingController
    from nfqdrive.control.task import STATE_NAMES, SpeedTask, SpeedTaskConfig
    from nfqdrive.data import TransitionLog
    from nfqdrive.runtime.loop import LoopConfig, run_loop
    from nfqdrive.runtime.recording import TransitionRecorder

    rng = np.random.default_rng(seed)
    if policy == "random":
        task = SpeedTask(SpeedTaskConfig(episode_cycles=cycles, reachable_speed=max_target,
                                         target_fraction=1.0))
        controller: Any = RandomIntegratingController(task, rng=rng)
    else:
        if not Path(policy).is_file():
            raise typer.BadParameter(f"{policy} is neither 'random' nor a controller file",
                                     param_hint="--policy")
        try:
            controller = NFQController.load(policy, epsilon=epsilon, rng=rng)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--policy") from None
        task = SpeedTask(SpeedTaskConfig.from_dict({
            **controller.task.config.to_dict(), "episode_cycles": cycles,
            "reachable_speed": max_target, "target_fraction": 1.0}))
    the_plant, described = open_plant(plant, motors=motors, load=load, cycle_time=cycle_time,
                                      timeout=timeout)
    try:
        n = the_plant.n_motors
        targets = np.repeat(task.sample_targets(rng, (episodes, n)), cycles, axis=0)
        metadata = {
            **described, "cycle_time_s": cycle_time, "paced": not fast,
            "units": {"current": "A", "u": "normalised", "error": "rad/s", "speed": "rad/s"},
            "policy": policy if policy == "random" else str(Path(policy).resolve()),
            "epsilon": epsilon if policy != "random" else 1.0, "seed": seed,
            "task": task.config.to_dict(),
        }
        try:
            log = TransitionLog(out, STATE_NAMES, task.action_values, metadata=metadata,
                                mode="a" if append else "x", flush_interval=0.5)
        except (FileExistsError, ValueError) as exc:
            raise typer.BadParameter(str(exc), param_hint="--out") from None
        recorder = TransitionRecorder(log, controller, task, cycles)
        live = None if quiet else LiveView(
            "collect", episodes * cycles, cycle_time,
            extra=lambda: f"episode {min(live.cycles // cycles + 1, episodes)}/{episodes} "
                          f"logged {recorder.transitions}")
        config = LoopConfig(period=cycle_time, paced=not (fast and plant == "sim"),
                            realtime=realtime, speed_limit=speed_limit,
                            current_limit=current_limit)
        try:
            if live is not None:
                with live:
                    result = run_loop(the_plant, controller, targets, config=config,
                                      observer=_chain(recorder, live), seed=seed)
            else:
                result = run_loop(the_plant, controller, targets, config=config,
                                  observer=recorder, seed=seed)
        finally:
            log.close()
    finally:
        _close(the_plant)
    if not quiet:
        _report(result, the_plant)
    typer.echo(f"logged {recorder.transitions} transitions ({recorder.skipped} cycles "
               f"skipped) to {out}")
    _exit_for(result)


def train(
    log_path: Annotated[Path, typer.Argument(metavar="LOG", help="Transition log from "
                                             "`nfqdrive collect`.")],
    out: Annotated[Path, typer.Option("--out", help="Controller file to write (.npz).")],
    iterations: Annotated[int, typer.Option("--iterations", min=1, help="NFQ iterations "
                                            "(the paper: 30).")] = 30,
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Rprop epochs per "
                                        "iteration (the paper: 300).")] = 300,
    seed: Annotated[int, typer.Option("--seed", help="Seeds the network "
                                      "initialisation.")] = 0,
    quiet: QuietOpt = False,
) -> None:
    """Learn a speed controller with NFQ from a transition log; write it as a controller file
    (network, input scaling and the speed task: action set dU, band in rad/s)."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.control.task import SpeedTaskConfig
    from nfqdrive.data import read_log
    from nfqdrive.nfq import NFQConfig, fit

    try:
        log = read_log(log_path)
        transitions = log.to_transitions()
    except (FileNotFoundError, ValueError) as exc:
        typer.echo(f"error: cannot train on {log_path}: {exc}", err=True)
        raise typer.Exit(2) from None
    task_dict = log.metadata.get("task")
    task = SpeedTaskConfig.from_dict(task_dict) if task_dict else SpeedTaskConfig()
    action_values = log.action_values
    if not np.allclose(action_values[:, 0], task.action_values):
        task = SpeedTaskConfig.from_dict({**task.to_dict(),
                                          "action_values": action_values[:, 0].tolist()})
    start = time.perf_counter()
    q = fit(transitions, action_values, NFQConfig(epochs=epochs, seed=seed), iterations,
            progress=not quiet)
    seconds = time.perf_counter() - start
    q.metadata["training"] = {"log": str(Path(log_path).resolve()),
                              "transitions": len(transitions), "iterations": iterations,
                              "epochs": epochs, "seed": seed, "seconds": seconds}
    NFQController(q, task).save(out)
    typer.echo(f"trained on {len(transitions)} transitions in {seconds:.1f} s "
               f"({iterations} iterations x {epochs} epochs); wrote {out}")


def run(
    controller_path: Annotated[Path, typer.Argument(metavar="CONTROLLER", help="Controller "
                                                    "file from `nfqdrive train`.")],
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
    load: LoadOpt = "air",
    seed: SeedOpt = 0,
    cycle_time: CycleOpt = 0.033,
    timeout: TimeoutOpt = None,
    realtime: RealtimeOpt = True,
    speed_limit: SpeedLimitOpt = None,
    current_limit: CurrentLimitOpt = None,
    record: Annotated[Path | None, typer.Option("--record", help="Write every cycle "
                                                "(times, readings, targets, u, flags) to "
                                                "this .npz.")] = None,
    quiet: QuietOpt = False,
) -> None:
    """Drive a plant with a learned controller at the fixed rate; print the timing report
    (period jitter, overruns, decision and I/O times) and how well targets were held."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.runtime.loop import LoopConfig, run_loop, schedule
    from nfqdrive.runtime.recording import save_result

    levels = _parse_levels(targets)
    try:
        controller = NFQController.load(controller_path)
    except (OSError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    the_plant, described = open_plant(plant, motors=motors, load=load, cycle_time=cycle_time,
                                      timeout=timeout)
    try:
        n = the_plant.n_motors
        plan = schedule(levels, hold, n)
        total = cycles if cycles is not None else plan.shape[0]
        plan = np.resize(plan, (total, n))  # repeats the schedule when --cycles is longer
        config = LoopConfig(period=cycle_time, realtime=realtime, speed_limit=speed_limit,
                            current_limit=current_limit)
        live = None if quiet else LiveView("run", total, cycle_time)
        if live is not None:
            with live:
                result = run_loop(the_plant, controller, plan, config=config, observer=live,
                                  seed=seed)
        else:
            result = run_loop(the_plant, controller, plan, config=config, seed=seed)
    finally:
        _close(the_plant)
    _report(result, the_plant)
    band = controller.task.config.band
    err = np.abs(result.target - result.speed)
    inside = float(np.mean(err[np.isfinite(err)] < band)) if np.isfinite(err).any() else 0.0
    typer.echo(f"within +-{band:g} rad/s of target: {100 * inside:.1f} % of cycles")
    if record is not None:
        save_result(result, record, metadata={**described, "controller": str(controller_path)})
        typer.echo(f"wrote {record}")
    _exit_for(result)


def register(app: typer.Typer) -> None:
    """Add ``sim-board``, ``collect``, ``train`` and ``run`` to ``app``."""
    app.command("sim-board")(sim_board)
    app.command("collect")(collect)
    app.command("train")(train)
    app.command("run")(run)


def main() -> None:
    """Stand-alone entry point: ``python -m nfqdrive.runtime.commands <command> ...``."""
    app = typer.Typer(add_completion=False, no_args_is_help=True,
                      pretty_exceptions_enable=False)
    register(app)
    app()


if __name__ == "__main__":
    main()
