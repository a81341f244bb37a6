"""The fixed-rate control loop: absolute deadlines, overrun policy, watchdog, limits, safe stop.

:func:`run_loop` drives any plant (:class:`~nfqdrive.plants.Plant`) with any controller (the
:class:`~nfqdrive.control.SpeedController` protocol, or a plain ``policy(reading, target) -> u``)
at a fixed period, and records every cycle.

Timing. Deadlines are absolute on the monotonic clock, ``d_k = t0 + k * period``: the loop
sleeps until ``spin`` seconds before ``d_k``, busy-waits the rest, then decides and does the
plant's I/O. Work time never shifts later deadlines. After a stall longer than a period the
grid is re-aligned (missed slots are counted, not replayed in a burst).

Safety, in the order the loop applies it each cycle:

* signal: SIGINT or SIGTERM ends the loop at the next cycle boundary.
* overrun: a cycle starting more than ``overrun_tolerance`` after its deadline does not consult
  the controller; it resends the last output (hold) and is counted. ``max_consecutive_overruns``
  in a row (missed slots count too) abort the run. A cycle whose output reaches the plant that
  late (a slow decision, a stall inside the cycle) is flagged :data:`SLOW`.
* watchdog: a plant that raises ``TimeoutError`` (the :class:`~nfqdrive.plants.serial_plant.
  SerialPlant` does), returns a non-finite reading, or takes longer than ``watchdog_timeout``
  trips the watchdog: the next output is 0 and the controller restarts from 0 once readings
  return. ``max_consecutive_watchdog`` trips in a row abort the run.
* limits: a reading beyond ``speed_limit`` or ``current_limit`` stops the run. Unset limits
  default to those the plant declares (``reading_limits``: a simulator's physics, an NFQ1
  board's HELLO), so an impossible reading (a broken sensor, 999 999 rad/s) always stops it.
* stop: however the loop ends (completed, signal, abort, an exception anywhere) it commands
  0 on every motor before returning: ``plant.stop()`` if the plant has one, else
  ``plant.step(zeros)``.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from nfqdrive.episodes import target_schedule
from nfqdrive.plants.protocol import Plant, Reading, check_amplifier_input, declared_limits
from nfqdrive.runtime.realtime import RealtimeState, enter_realtime, leave_realtime

#: Flag bits of :attr:`LoopResult.flags`, one byte per cycle.
OVERRUN = 1
"""The cycle started later than deadline + tolerance; the last output was held."""
WATCHDOG = 2
"""This cycle's plant step gave no valid reading in time (timeout, non-finite, too slow)."""
ZEROED = 4
"""The output was forced to 0 because the previous step tripped the watchdog."""
LIMIT = 8
"""The reading returned by this cycle's step exceeded a speed or current limit."""
REALIGNED = 16
"""Whole periods were skipped before this cycle (the deadline grid was re-aligned)."""
SLOW = 32
"""This cycle's output reached the plant more than ``overrun_tolerance`` after its deadline
(a slow decision, or the process stalled inside the cycle): the plant held the previous
output for longer than a period, so the cycle is no one-period transition."""

Observer = Callable[[int, Reading, np.ndarray, np.ndarray, "Reading | None", int], Any]


@dataclass(frozen=True)
class LoopConfig:
    """How :func:`run_loop` paces, guards and stops a run."""

    period: float | None = None
    """Control period, s; ``None`` takes the plant's ``cycle_time`` (the paper: 0.033)."""
    paced: bool = True
    """True: hold the fixed rate on the wall clock. False: run cycles back to back as fast as
    the plant allows (simulators; no deadlines, so no overruns)."""
    spin: float = 0.0005
    """The loop sleeps until this many s before each deadline and busy-waits the rest: OS
    wake-ups come late by up to ~0.1-1 ms, spinning removes that (``bench_runtime``)."""
    overrun_tolerance: float | None = None
    """A cycle starting more than this many s after its deadline is an overrun (hold the last
    output, count it); ``None``: half the period."""
    max_consecutive_overruns: int = 10
    """Abort after this many overruns (or missed slots) in a row."""
    watchdog_timeout: float | None = None
    """Longest a ``plant.step`` may take, s, before its reading counts as missing; ``None``:
    one period. Paced runs only (a ``TimeoutError`` from the plant trips it always)."""
    max_consecutive_watchdog: int = 10
    """Abort after this many watchdog trips in a row."""
    speed_limit: float | None = None
    """Stop when any |wheel speed| exceeds this, rad/s. ``None``: the limit the plant declares
    (its ``reading_limits``, :func:`~nfqdrive.plants.protocol.declared_limits`; no limit if it
    declares none); ``math.inf``: explicitly no limit, whatever the plant declares."""
    current_limit: float | None = None
    """Stop when any |current| exceeds this, A. ``None``: the plant's declared limit (as
    ``speed_limit``); ``math.inf``: explicitly no limit."""
    realtime: bool = False
    """Try SCHED_FIFO and mlockall for the run (restored afterwards); never fails if refused."""
    realtime_priority: int = 50
    """SCHED_FIFO priority (1-99) when ``realtime``."""
    lock_memory: bool = True
    """With ``realtime``: also lock the process's memory (no page faults mid-cycle)."""
    handle_signals: bool = True
    """Catch SIGINT/SIGTERM during the run (main thread only) and stop cleanly at the next
    cycle boundary; the previous handlers are restored afterwards."""

    def __post_init__(self) -> None:
        for name in ("period", "overrun_tolerance", "watchdog_timeout"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"LoopConfig.{name} must be None or > 0, got {value}")
        for name in ("speed_limit", "current_limit"):
            value = getattr(self, name)
            if value is not None and not value > 0:  # inf (no limit) is allowed, NaN is not
                raise ValueError(f"LoopConfig.{name} must be None, > 0 or inf, got {value}")
        if not (math.isfinite(self.spin) and self.spin >= 0):
            raise ValueError(f"LoopConfig.spin must be >= 0 s, got {self.spin}")
        for name in ("max_consecutive_overruns", "max_consecutive_watchdog"):
            if getattr(self, name) < 1:
                raise ValueError(f"LoopConfig.{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class TimingReport:
    """Timing of a run. Every duration is in s; errors are absolute values.

    Attributes:
        cycles: Cycles executed.
        period: Target period.
        period_error_median, period_error_p99, period_error_max: |actual start-to-start
            interval - period| over consecutive cycles (pairs across a re-alignment excluded).
        lateness_median, lateness_p99, lateness_max: Start minus deadline.
        decision_median, decision_p99: Controller call.
        io_median, io_p99, io_max: ``plant.step`` (send + reply for a serial plant).
        work_p99, work_max: Whole cycle work, start to end of bookkeeping.
        overruns: Cycles that started late and held the output.
        late_wakeups: Overruns whose previous cycle had finished before the deadline (the OS
            woke the loop late; not the loop's own work).
        missed_slots: Periods skipped by re-alignment after a stall.
        watchdog_trips: Steps without a valid reading in time.
    """

    cycles: int
    period: float
    period_error_median: float
    period_error_p99: float
    period_error_max: float
    lateness_median: float
    lateness_p99: float
    lateness_max: float
    decision_median: float
    decision_p99: float
    io_median: float
    io_p99: float
    io_max: float
    work_p99: float
    work_max: float
    overruns: int
    late_wakeups: int
    missed_slots: int
    watchdog_trips: int

    def rows(self) -> list[tuple[str, str]]:
        """(quantity, value) pairs for a table; durations in ms."""

        def ms(x: float) -> str:
            return f"{1e3 * x:.3f} ms" if math.isfinite(x) else "-"

        return [
            ("cycles", str(self.cycles)),
            ("period", ms(self.period)),
            ("|period error| median / p99 / max",
             f"{ms(self.period_error_median)} / {ms(self.period_error_p99)} / "
             f"{ms(self.period_error_max)}"),
            ("lateness median / p99 / max",
             f"{ms(self.lateness_median)} / {ms(self.lateness_p99)} / {ms(self.lateness_max)}"),
            ("controller decision median / p99",
             f"{ms(self.decision_median)} / {ms(self.decision_p99)}"),
            ("plant I/O median / p99 / max",
             f"{ms(self.io_median)} / {ms(self.io_p99)} / {ms(self.io_max)}"),
            ("cycle work p99 / max", f"{ms(self.work_p99)} / {ms(self.work_max)}"),
            ("overruns (of which late OS wake-ups)", f"{self.overruns} ({self.late_wakeups})"),
            ("missed slots", str(self.missed_slots)),
            ("watchdog trips", str(self.watchdog_trips)),
        ]

    def format(self) -> str:
        """The rows as aligned text lines."""
        rows = self.rows()
        width = max(len(name) for name, _ in rows)
        return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


@dataclass(frozen=True, eq=False)
class LoopResult:
    """Everything a run did, cycle by cycle (K cycles executed, n motors).

    Times are s since the loop's time origin ``t0`` (monotonic clock). The reading of cycle k
    is the one the controller saw when deciding (returned by step k-1, or the initial one);
    NaN where none was valid.

    Attributes:
        period: The period the loop ran at, s (0 when unpaced).
        deadline: Deadline of each cycle, (K,).
        start: When each cycle actually began, (K,).
        decided: When the output was ready (controller returned), (K,).
        stepped: When ``plant.step`` returned, (K,).
        done: When the cycle's bookkeeping (observer included) ended, (K,).
        speed: Wheel speed seen, rad/s, (K, n).
        current: Current seen, A, (K, n).
        target: Target speed, rad/s, (K, n).
        u: Amplifier input sent, normalised, (K, n).
        flags: Bit set per cycle (:data:`OVERRUN`, :data:`WATCHDOG`, :data:`ZEROED`,
            :data:`LIMIT`, :data:`REALIGNED`, :data:`SLOW`), uint8, (K,).
        stop_reason: "completed", "signal SIGTERM", "signal SIGINT", "interrupted",
            "overruns", "watchdog", "limit", "controller error", "plant error" or
            "observer error".
        error: The exception that ended the run, if any (the run still stopped safely).
        stop_sent: True if the final zero command reached the plant: ``plant.stop()`` (or
            the zero step) returned without raising; ``SerialPlant.stop`` raises unless the
            board confirmed.
        stop_error: Why the final zero command failed (e.g. the device vanished), or None.
        final_reading: The last valid reading, or None (on a limit stop: the reading beyond
            the limit).
        missed_slots: Periods skipped by re-alignment.
        realtime: What real-time scheduling achieved (one line).
        detail: One line saying why the run stopped ("" when it completed).
        speed_limit: The speed limit the run applied, rad/s (inf: none).
        current_limit: The current limit the run applied, A (inf: none).
    """

    period: float
    deadline: np.ndarray
    start: np.ndarray
    decided: np.ndarray
    stepped: np.ndarray
    done: np.ndarray
    speed: np.ndarray
    current: np.ndarray
    target: np.ndarray
    u: np.ndarray
    flags: np.ndarray
    stop_reason: str
    error: BaseException | None
    stop_sent: bool
    stop_error: str | None
    final_reading: Reading | None
    missed_slots: int
    realtime: str
    detail: str = ""
    speed_limit: float = math.inf
    current_limit: float = math.inf

    @property
    def cycles(self) -> int:
        """Cycles executed."""
        return int(self.start.shape[0])

    @property
    def ok(self) -> bool:
        """True if the run completed its schedule or was stopped by a signal, and the final
        zero command was sent."""
        return self.stop_sent and (
            self.stop_reason == "completed" or self.stop_reason.startswith("signal")
            or self.stop_reason == "interrupted"
        )

    def count(self, flag: int) -> int:
        """Number of cycles with ``flag`` set."""
        return int(np.count_nonzero(self.flags & flag))

    def timing(self) -> TimingReport:
        """Jitter and overrun statistics of the run."""
        nan = float("nan")

        def stats(x: np.ndarray) -> tuple[float, float, float]:
            if x.size == 0:
                return nan, nan, nan
            return float(np.median(x)), float(np.percentile(x, 99)), float(np.max(x))

        intervals = np.diff(self.start)
        if intervals.size:
            # an interval that spans a re-alignment is not a period
            intervals = intervals[(self.flags[1:] & REALIGNED) == 0]
        pe = stats(np.abs(intervals - self.period)) if self.period > 0 else (nan, nan, nan)
        late = stats(self.start - self.deadline)
        dec = stats(self.decided - self.start)
        io = stats(self.stepped - self.decided)
        work = stats(self.done - self.start)
        over = (self.flags & OVERRUN) != 0
        idx = np.flatnonzero(over)
        idx = idx[idx > 0]
        late_wakeups = int(np.count_nonzero(self.done[idx - 1] <= self.deadline[idx]))
        return TimingReport(
            cycles=self.cycles, period=self.period,
            period_error_median=pe[0], period_error_p99=pe[1], period_error_max=pe[2],
            lateness_median=late[0], lateness_p99=late[1], lateness_max=late[2],
            decision_median=dec[0], decision_p99=dec[1],
            io_median=io[0], io_p99=io[1], io_max=io[2],
            work_p99=work[1], work_max=work[2],
            overruns=int(np.count_nonzero(over)), late_wakeups=late_wakeups,
            missed_slots=self.missed_slots, watchdog_trips=self.count(WATCHDOG),
        )


class _StopFlag:
    """Signal handlers that ask the loop to stop instead of killing it mid-cycle."""

    def __init__(self, enabled: bool) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}
        if enabled and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: object) -> None:
        self.signum = signum

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def _wait_until(deadline: float, spin: float, clock: Callable[[], float]) -> None:
    remaining = deadline - clock()
    if remaining > spin:
        time.sleep(remaining - spin)
    while clock() < deadline:
        pass


def _send_stop(plant: Plant, n: int) -> tuple[bool, str | None]:
    stop = getattr(plant, "stop", None)
    try:
        if callable(stop):
            stop()
        else:
            plant.step(np.zeros(n))
        return True, None
    except Exception as exc:  # the stop is best effort; the reason goes into the result
        return False, f"{type(exc).__name__}: {exc}"


def schedule(levels: Any, hold_cycles: int, n_motors: int = 1) -> np.ndarray:
    """Piecewise-constant targets: each level held for ``hold_cycles`` cycles.

    ``levels`` is a sequence of speeds (rad/s), each a scalar (all motors) or one value per
    motor. Returns shape ``(len(levels) * hold_cycles, n_motors)``.
    """
    if hold_cycles < 1:
        raise ValueError(f"hold_cycles must be >= 1, got {hold_cycles}")
    rows = [np.broadcast_to(np.asarray(level, dtype=float), (n_motors,)) for level in levels]
    if not rows:
        raise ValueError("schedule needs at least one level")
    return np.repeat(np.vstack(rows), hold_cycles, axis=0)


def run_loop(
    plant: Plant,
    controller: Any,
    targets: Any,
    *,
    cycles: int | None = None,
    config: LoopConfig | None = None,
    observer: Observer | None = None,
    reading: Reading | None = None,
    seed: int | None = None,
    until: Callable[[], bool] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> LoopResult:
    """Run ``controller`` against ``plant`` for ``cycles`` cycles at a fixed rate.

    Args:
        plant: Any :class:`~nfqdrive.plants.Plant`.
        controller: A SpeedController (``reset(u0)`` is called with zeros before the first
            cycle and after a watchdog trip) or a plain callable ``(reading, target) -> u``.
        targets: Target wheel speeds, rad/s: shape ``(cycles, n_motors)``, ``(cycles,)`` (same
            for all motors) or a scalar (needs ``cycles``); see
            :func:`nfqdrive.episodes.target_schedule` (and :func:`schedule`).
        cycles: Number of cycles (default: the length of ``targets``).
        config: Timing and safety settings.
        observer: Called after each cycle's step as ``observer(k, reading_seen, target, u,
            new_reading_or_None, flags)``; it runs inside the cycle, so keep it short.
        reading: The plant's current reading; ``None`` calls ``plant.reset(seed=seed)``.
        seed: Passed to ``plant.reset`` when ``reading`` is None.
        until: Checked after every cycle; True ends the run as completed (an experiment that
            decides from its readings when it has seen enough).
        clock: Monotonic clock in s (injectable for tests).

    Returns:
        A :class:`LoopResult`. Errors do not propagate: they end the run safely and are
        returned in ``error`` with ``stop_reason`` and a one-line ``detail`` (check
        ``result.ok``, or :func:`~nfqdrive.runtime.health.check_health`).
    """
    cfg = config if config is not None else LoopConfig()
    n = int(plant.n_motors)
    target_arr = target_schedule(targets, n, cycles)
    total = target_arr.shape[0]
    period = float(cfg.period if cfg.period is not None else plant.cycle_time)
    paced = cfg.paced
    tol = cfg.overrun_tolerance if cfg.overrun_tolerance is not None else 0.5 * period
    wd_timeout = cfg.watchdog_timeout if cfg.watchdog_timeout is not None else period
    if not paced:
        wd_timeout = math.inf  # wall time means nothing to a simulator run flat out
    spin = cfg.spin
    speed_limit, current_limit, limit_sources = _limits(cfg, plant)

    # Preallocated records: the cycle writes into them and allocates nothing of its own.
    rec_deadline = np.full(total, np.nan)
    rec_start = np.full(total, np.nan)
    rec_decided = np.full(total, np.nan)
    rec_stepped = np.full(total, np.nan)
    rec_done = np.full(total, np.nan)
    rec_speed = np.full((total, n), np.nan)
    rec_current = np.full((total, n), np.nan)
    rec_u = np.zeros((total, n))
    rec_flags = np.zeros(total, dtype=np.uint8)
    zeros = np.zeros(n)
    zeros.setflags(write=False)

    reset = getattr(controller, "reset", None)
    reset = reset if callable(reset) else None
    stop = _StopFlag(cfg.handle_signals)
    rt: RealtimeState | None = None
    reason = "completed"
    detail = ""
    last_timeout = "no valid reading"
    error: BaseException | None = None
    phase = "plant"
    k = 0
    missed = 0
    last_valid: Reading | None = None
    try:
        if reading is None:
            reading = plant.reset(seed=seed)
        last_valid = reading
        reading_ok = bool(np.all(np.isfinite(reading.speed)) and np.all(
            np.isfinite(reading.current)))
        if reset is not None:
            phase = "controller"
            reset(zeros.copy())
        if cfg.realtime:
            rt = enter_realtime(cfg.realtime_priority, cfg.lock_memory)
        limited = math.isfinite(speed_limit) or math.isfinite(current_limit)
        u_last: np.ndarray = zeros
        watchdog_pending = not reading_ok
        consec_over = 0
        consec_wd = 0
        realigned = False
        grid = 0
        t0 = clock() + (min(period, 0.01) if paced else 0.0)
        while k < total:
            if stop.signum is not None:
                reason = f"signal {signal.Signals(stop.signum).name}"
                detail = f"stopped by {signal.Signals(stop.signum).name} after {k} cycles"
                break
            if paced:
                deadline = t0 + grid * period
                _wait_until(deadline, spin, clock)
                start = clock()
            else:
                start = clock()
                deadline = start
            flags = REALIGNED if realigned else 0
            if paced and start - deadline > tol:
                flags |= OVERRUN
                consec_over += 1
            elif not realigned:
                consec_over = 0
            if consec_over >= cfg.max_consecutive_overruns:
                reason = "overruns"
                detail = (f"{consec_over} late cycles or missed slots in a row (limit "
                          f"{cfg.max_consecutive_overruns}) at cycle {k}")
                break
            target = target_arr[k]
            seen, seen_ok = reading, reading_ok
            if watchdog_pending:
                u = zeros
                flags |= ZEROED
            elif flags & OVERRUN:
                u = u_last
            else:
                phase = "controller"
                u = check_amplifier_input(controller(reading, target), n)
            decided = clock()
            if paced and decided - deadline > tol:
                flags |= SLOW
            phase = "plant"
            try:
                new = plant.step(u)
            except TimeoutError as exc:
                new = None
                last_timeout = f"{type(exc).__name__}: {exc}"
            stepped = clock()
            phase = "bookkeeping"
            rec_deadline[k] = deadline - t0
            rec_start[k] = start - t0
            rec_decided[k] = decided - t0
            rec_stepped[k] = stepped - t0
            if seen_ok:
                rec_speed[k] = seen.speed
                rec_current[k] = seen.current
            rec_u[k] = u
            u_last = rec_u[k]
            valid = (
                new is not None
                and stepped - decided <= wd_timeout
                and bool(np.all(np.isfinite(new.speed)) and np.all(np.isfinite(new.current)))
            )
            if valid:
                consec_wd = 0
                watchdog_pending = False
                reading, reading_ok, last_valid = new, True, new
                if limited and (np.max(np.abs(new.speed)) > speed_limit
                                or np.max(np.abs(new.current)) > current_limit):
                    flags |= LIMIT
                    detail = _beyond(new, speed_limit, current_limit, limit_sources)
            else:
                flags |= WATCHDOG
                consec_wd += 1
                reading_ok = False
                if not watchdog_pending and reset is not None:
                    phase = "controller"
                    reset(zeros.copy())  # resume from the zero output, bumpless
                watchdog_pending = True
            rec_flags[k] = flags
            if observer is not None:
                phase = "observer"
                observer(k, seen, target, u, new if valid else None, flags)
            rec_done[k] = clock() - t0
            k += 1
            if flags & LIMIT:
                reason = "limit"
                break
            if consec_wd >= cfg.max_consecutive_watchdog:
                reason = "watchdog"
                detail = (f"{consec_wd} watchdog trips in a row (limit "
                          f"{cfg.max_consecutive_watchdog}) at cycle {k - 1}; last: "
                          f"{last_timeout}")
                break
            if until is not None and until():
                break  # the schedule's owner has seen enough: completed
            grid += 1
            realigned = False
            if paced:
                now = clock()
                if now > t0 + (grid + 1) * period:
                    # Stalled past a whole period: start again at the latest grid point rather
                    # than replaying the missed slots back to back.
                    latest = int((now - t0) // period)
                    missed += latest - grid
                    consec_over += latest - grid
                    grid = latest
                    realigned = True
    except KeyboardInterrupt:
        reason = "interrupted"
        detail = f"KeyboardInterrupt after {k} cycles"
    except Exception as exc:
        reason = f"{phase} error" if phase != "bookkeeping" else "plant error"
        error = exc
        detail = f"{type(exc).__name__}: {exc}"
    finally:
        stop_sent, stop_error = _send_stop(plant, n)
        if rt is not None:
            leave_realtime(rt)
        stop.restore()
    # A cycle whose observer raised has its records but was not counted.
    k_rec = k
    if k < total and not np.isnan(rec_start[k]):
        k_rec = k + 1
    return LoopResult(
        period=period if paced else 0.0,
        deadline=rec_deadline[:k_rec], start=rec_start[:k_rec], decided=rec_decided[:k_rec],
        stepped=rec_stepped[:k_rec], done=rec_done[:k_rec], speed=rec_speed[:k_rec],
        current=rec_current[:k_rec], target=np.array(target_arr[:k_rec]), u=rec_u[:k_rec],
        flags=rec_flags[:k_rec], stop_reason=reason, error=error, stop_sent=stop_sent,
        stop_error=stop_error, final_reading=last_valid, missed_slots=missed,
        realtime=rt.summary if rt is not None else "off", detail=detail,
        speed_limit=speed_limit, current_limit=current_limit,
    )


def _limits(cfg: LoopConfig, plant: Plant) -> tuple[float, float, dict[str, str]]:
    """(speed limit rad/s, current limit A, where each came from); inf = no limit."""
    declared = declared_limits(plant)
    values: dict[str, float] = {}
    sources: dict[str, str] = {}
    for name in ("speed", "current"):
        configured = getattr(cfg, f"{name}_limit")
        from_plant = getattr(declared, name) if declared is not None else None
        if configured is not None:
            values[name], sources[name] = float(configured), f"LoopConfig.{name}_limit"
        elif from_plant is not None:
            values[name], sources[name] = float(from_plant), "declared by the plant"
        else:
            values[name], sources[name] = math.inf, "none"
    return values["speed"], values["current"], sources


def _beyond(reading: Reading, speed_limit: float, current_limit: float,
            sources: dict[str, str]) -> str:
    """One line naming the first motor and quantity beyond its limit."""
    for name, values, limit, unit in (("speed", reading.speed, speed_limit, "rad/s"),
                                      ("current", reading.current, current_limit, "A")):
        over = np.flatnonzero(np.abs(values) > limit)
        if over.size:
            m = int(over[0])
            return (f"motor {m} {name} {values[m]:.3f} {unit} is beyond the limit {limit:g} "
                    f"{unit} ({sources[name]}): an impossible reading or a runaway")
    return "reading beyond a limit"
