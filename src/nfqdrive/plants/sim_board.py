"""A simulated NFQ1 motor board on a pseudo-terminal, backed by the project's DCMotor.

``nfqdrive sim-board`` runs :func:`serve`: it opens a pseudo-terminal, prints the device path
as the first line of its output, and answers the NFQ1 protocol (``docs/serial-protocol.md``)
until SIGTERM or SIGINT, so that :class:`~nfqdrive.plants.serial_plant.SerialPlant` and the
whole runtime can be exercised without hardware.

Time model: lock-step. Each valid SET advances the simulated motors by exactly one cycle
(``DCMotor.step``) and the RD reply is the reading at its end, so results are reproducible
from ``--seed`` whatever the host's timing, and a loaded machine cannot change the physics.
A real board instead answers with the measurement of the cycle that just ended; ``--latency 1``
reproduces that one-cycle offset. READ answers the latest reading without stepping (before
the first SET: the reading the motors' reset returned), so a host's reset does not advance the
simulation. The board's watchdog runs on the wall clock: with no valid SET for ``watchdog`` s
it zeroes the outputs and reports it in the next RD status. SETs numbered out of order within
a HELLO session are refused (ERR 8), and every received line is counted
(:class:`BoardCounters`).
"""

from __future__ import annotations

import os
import select
import signal
import sys
import threading
import time
import tty
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import IO, TextIO

import numpy as np

from nfqdrive.plants.dc_motor import DCMotor, MotorParams
from nfqdrive.plants.protocol import Reading
from nfqdrive.plants.serial_plant import (
    CURRENT_SCALE,
    ERR_CHANNELS,
    ERR_MALFORMED,
    ERR_RANGE,
    ERR_SEQUENCE,
    ERR_UNKNOWN,
    MAX_CHANNELS,
    MAX_FRAME,
    PROTOCOL_VERSION,
    SPEED_SCALE,
    STATUS_WATCHDOG,
    U_SCALE,
    FrameError,
    decode,
    encode,
    parse_int,
    parse_seq,
    resync,
    seq_newer,
)

IMPOSSIBLE_WIRE = 999_999_000
"""What :attr:`BoardFaults.impossible_every` reports: 999 999 rad/s and 999 999 A."""
NOISE_LINE = b"\x00\xff#~noise~\x7f,*\n"
"""The line of noise :attr:`BoardFaults.noise_every` sends (fixed: tests stay reproducible)."""


#: The simulated board's HELLO name (followed by `` loads=...``, the load of each channel).
SIM_BOARD_NAME = "nfqdrive-sim-board"


@dataclass(frozen=True)
class BoardFaults:
    """Deliberate misbehaviour, to test a host's error handling (0 disables each)."""

    drop_every: int = 0
    """Send no reply to every N-th SET (the host times out)."""
    corrupt_every: int = 0
    """Give every N-th RD reply to a SET a wrong checksum."""
    garble_every: int = 0
    """Truncate every N-th RD reply to a SET (a malformed frame)."""
    noise_every: int = 0
    """Send a line of noise (:data:`NOISE_LINE`) before every N-th RD reply to a SET."""
    impossible_every: int = 0
    """Report an impossible reading (999 999 rad/s and 999 999 A on every channel) in every
    N-th RD reply to a SET: a broken sensor or a wrong calibration."""
    delay: float = 0.0
    """Wait this long before every reply, s."""
    delay_from: int = 0
    """Delay replies only once this many SETs have been served (0: from the start), so that
    a host can connect before the link turns slow."""

    def __post_init__(self) -> None:
        for name in ("drop_every", "corrupt_every", "garble_every", "noise_every",
                     "impossible_every", "delay_from"):
            if getattr(self, name) < 0:
                raise ValueError(f"BoardFaults.{name} must be >= 0")
        if not self.delay >= 0:
            raise ValueError(f"BoardFaults.delay must be >= 0 s, got {self.delay}")


@dataclass
class BoardCounters:
    """What a :class:`SimBoard` received: every line is one of the accepted or refused
    frames (``frames == hellos + sets + reads + stops + refused``)."""

    frames: int = 0
    """Lines handled (lines too long to buffer included; :meth:`SimBoard.serve` skips blank
    lines)."""
    hellos: int = 0
    """HELLOs answered."""
    sets: int = 0
    """Valid SETs applied (each stepped the motors one cycle)."""
    reads: int = 0
    """READs answered."""
    stops: int = 0
    """STOPs applied."""
    rejected: dict[int, int] = field(default_factory=dict)
    """Frames refused with ERR, by error code."""
    noise: int = 0
    """Lines with bytes before the last ``$`` (discarded; the frame after them handled)."""

    @property
    def refused(self) -> int:
        """Frames refused with ERR, all codes."""
        return sum(self.rejected.values())


class SimBoard:
    """The protocol engine of a simulated board: frames in, frames out, motors in between.

    Args:
        n_motors: Channels (1 to 16).
        load: Load condition name per motor, or one for all (see ``LOADS``).
        seed: Seeds the motors' sensor noise; the motors are reset with it once, here, and
            READ answers that first reading until the first SET.
        params: Drive parameters (default: the Tribot's); ``cycle_time`` is the simulated
            time one SET advances.
        motor: The preset name or motor file ``params`` came from
            (:func:`nfqdrive.plants.motors.load_motor`), named in HELLO so the host can
            load the same model; None: ``params`` are the Tribot's, or a drive the host cannot
            rebuild (then HELLO names no loads and the host has no model).
        latency_cycles: Cycles between a SET and the reading that reflects it (0: lock-step
            plant semantics; 1: like a real board replying with the last finished cycle).
        watchdog: Zero the outputs after this long without a valid SET, s (0: never).
        name: Board name reported by HELLO; the default names the simulator, its loads and
            any drive but the Tribot (``nfqdrive-sim-board loads=air+floor``,
            ``nfqdrive-sim-board loads=nominal motor=pololu-37d-30``), which gives the host
            the drives' model.
        faults: Deliberate misbehaviour for tests.
        trace: Text stream that receives one line per command applied (``SET``, ``STOP``,
            ``WATCHDOG``) with the outputs, flushed at once (to see what the motor got).
        clock: Monotonic clock, s.
        legacy: Behave like a board from before READ, the HELLO limits and the session
            check (to test that hosts still work with one).
    """

    def __init__(
        self,
        n_motors: int = 1,
        load: str | Sequence[str] = "air",
        seed: int | None = None,
        *,
        params: MotorParams | None = None,
        motor: str | None = None,
        latency_cycles: int = 0,
        watchdog: float = 0.1,
        name: str = SIM_BOARD_NAME,
        faults: BoardFaults | None = None,
        trace: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
        legacy: bool = False,
    ) -> None:
        if not 1 <= n_motors <= MAX_CHANNELS:
            raise ValueError(f"n_motors must be in 1..{MAX_CHANNELS}, got {n_motors}")
        p = (params if params is not None else MotorParams()).replace(
            latency_cycles=int(latency_cycles))
        loads = [load] * n_motors if isinstance(load, str) else list(load)
        if len(loads) == 1 and n_motors > 1:
            loads = loads * n_motors
        self.motor = DCMotor(p, n_motors=n_motors, load=loads)
        self.n_motors = n_motors
        self.watchdog = float(watchdog)
        if name == SIM_BOARD_NAME:
            # a simulator may say what it simulates: the host then has the plant's model,
            # unless it could only guess it (a drive neither the Tribot nor named as one word)
            tribot = p.replace(latency_cycles=0) == MotorParams(cycle_time=p.cycle_time)
            named = motor is not None and not any(c in motor for c in " \t,*$")
            if named or (motor is None and tribot):
                name += " loads=" + "+".join(ld.name for ld in self.motor.loads)
            if named and not tribot:
                name += f" motor={motor}"
        self.name = name.replace(",", " ").replace("*", " ").replace("$", " ")
        self.faults = faults if faults is not None else BoardFaults()
        self.trace = trace
        self.clock = clock
        self.legacy = bool(legacy)
        self.counters = BoardCounters()
        self.output = np.zeros(n_motors)
        """The amplifier inputs currently applied (normalised)."""
        self.session_seq: int | None = None
        """The newest sequence number accepted since the last HELLO (None before any)."""
        self._latest = self._wire(self.motor.reset(seed=seed))
        self._last_set = clock()
        self._watchdog_fired = False

    @property
    def sets(self) -> int:
        """Valid SETs served."""
        return self.counters.sets

    # ------------------------------------------------------------------ protocol
    def handle(self, line: bytes) -> bytes | None:
        """The reply to one received line (without or with its newline), or None (dropped).
        Every line is counted in :attr:`counters`; only a valid SET moves the motors."""
        c = self.counters
        c.frames += 1
        garbage, line = resync(line)
        if garbage:
            c.noise += 1
        try:
            fields = decode(line)
            seq = parse_seq(fields[1])
        except FrameError as exc:
            return self._refuse(-1, exc.code, str(exc))
        kind = fields[0]
        if kind == "HELLO" and len(fields) == 2:
            c.hellos += 1
            self.session_seq = seq
            info: list[object] = [PROTOCOL_VERSION, self.n_motors,
                                  round(self.motor.cycle_time * 1e6),
                                  round(self.watchdog * 1e3), self.name]
            if not self.legacy:
                limits = self.motor.reading_limits
                info += [round((limits.speed or 0.0) * SPEED_SCALE),
                         round((limits.current or 0.0) * CURRENT_SCALE)]
            return encode("HELLO", seq, *info)
        if kind == "STOP" and len(fields) == 2:
            c.stops += 1
            self._advance_session(seq)
            self.output[:] = 0.0
            self._trace("STOP")
            return encode("OK", seq)
        if kind == "READ" and len(fields) == 2 and not self.legacy:
            c.reads += 1
            self._advance_session(seq)
            return encode("RD", seq, self._status(), *self._latest)
        if kind in ("HELLO", "STOP", "READ") and not (kind == "READ" and self.legacy):
            return self._refuse(seq, ERR_MALFORMED, f"{kind} takes no fields")
        if kind != "SET":
            return self._refuse(seq, ERR_UNKNOWN, _text(f"unknown type {kind}"))
        if len(fields) - 2 != self.n_motors:
            return self._refuse(seq, ERR_CHANNELS,
                                f"{len(fields) - 2} values for {self.n_motors} channels")
        try:
            values = [parse_int(f) for f in fields[2:]]
        except FrameError as exc:
            return self._refuse(seq, ERR_MALFORMED, _text(str(exc)))
        if any(abs(v) > U_SCALE for v in values):
            return self._refuse(seq, ERR_RANGE, f"u outside +-{U_SCALE}")
        if (not self.legacy and self.session_seq is not None
                and not seq_newer(seq, self.session_seq)):
            return self._refuse(seq, ERR_SEQUENCE,
                                f"SET {seq} is not after {self.session_seq} (second writer?)")
        self._advance_session(seq)
        c.sets += 1
        self._last_set = self.clock()
        # A fresh array per SET: what the motor queues (latency) must never change afterwards.
        applied = np.asarray(values, dtype=float) / U_SCALE
        self.output[:] = applied
        self._trace("SET " + " ".join(f"{v:.4f}" for v in applied))
        self._latest = self._wire(self.motor.step(applied))
        f = self.faults
        n = c.sets
        pairs = self._latest
        if f.impossible_every and n % f.impossible_every == 0:
            pairs = [IMPOSSIBLE_WIRE] * (2 * self.n_motors)
            self._latest = pairs
        reply = encode("RD", seq, self._status(), *pairs)
        if f.drop_every and n % f.drop_every == 0:
            return None
        if f.corrupt_every and n % f.corrupt_every == 0:
            reply = reply[:-3] + (b"00" if reply[-3:-1] != b"00" else b"01") + b"\n"
        if f.garble_every and n % f.garble_every == 0:
            reply = reply[: len(reply) // 2] + b"\n"
        if f.noise_every and n % f.noise_every == 0:
            reply = NOISE_LINE + reply
        return reply

    def refuse_overlong(self) -> bytes:
        """The reply to a line too long to buffer (counted like any refused frame)."""
        self.counters.frames += 1
        return self._refuse(-1, ERR_MALFORMED, "line too long")

    def _refuse(self, seq: int, code: int, text: str) -> bytes:
        rejected = self.counters.rejected
        rejected[code] = rejected.get(code, 0) + 1
        return encode("ERR", seq, code, _text(text))

    def _advance_session(self, seq: int) -> None:
        if self.session_seq is None or seq_newer(seq, self.session_seq):
            self.session_seq = seq

    def _status(self) -> int:
        status = STATUS_WATCHDOG if self._watchdog_fired else 0
        self._watchdog_fired = False
        return status

    @staticmethod
    def _wire(reading: Reading) -> list[int]:
        speed = np.rint(reading.speed * SPEED_SCALE).astype(np.int64)
        current = np.rint(reading.current * CURRENT_SCALE).astype(np.int64)
        return np.column_stack([speed, current]).ravel().tolist()

    def tick(self) -> None:
        """Apply the watchdog; call regularly while no frames arrive."""
        if (self.watchdog > 0 and self.output.any()
                and self.clock() - self._last_set > self.watchdog):
            self.output[:] = 0.0
            self._watchdog_fired = True
            self._trace("WATCHDOG")

    def _trace(self, text: str) -> None:
        if self.trace is not None:
            self.trace.write(f"{self.clock():.6f} {text}\n")
            self.trace.flush()

    # ------------------------------------------------------------------ serving
    def serve(self, fd: int, should_stop: Callable[[], bool], poll: float = 0.02) -> None:
        """Answer frames arriving on file descriptor ``fd`` until ``should_stop()``."""
        buf = bytearray()
        while not should_stop():
            try:
                ready, _, _ = select.select([fd], [], [], poll)
            except InterruptedError:
                continue
            self.tick()
            if not ready:
                continue
            try:
                chunk = os.read(fd, 4096)
            except OSError:
                # no client has the terminal open right now; wait for one
                time.sleep(poll)
                continue
            buf += chunk
            while True:
                i = buf.find(b"\n")
                if i < 0:
                    break
                line = bytes(buf[:i])
                del buf[: i + 1]
                if not line.strip():
                    continue
                reply = self.handle(line)
                if reply is not None:
                    if self.faults.delay and self.sets >= self.faults.delay_from:
                        time.sleep(self.faults.delay)
                    _write_all(fd, reply)
            if len(buf) > MAX_FRAME:
                buf.clear()
                _write_all(fd, self.refuse_overlong())


def _text(text: str) -> str:
    return text.replace(",", ";").replace("*", " ").replace("$", " ")[:80]


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            select.select([], [fd], [], 0.01)


def open_pty() -> tuple[int, int, str]:
    """A raw-mode pseudo-terminal: (master fd, slave fd, slave device path)."""
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line discipline: bytes pass through unchanged
    return master, slave, os.ttyname(slave)


class PtyThread:
    """``serve(fd, stopped)`` answering on its own pseudo-terminal from a background thread
    (for tests, benchmarks and demos in one process). Use as a context manager; ``path`` is
    the device; ``close()`` stops serving and closes both ends of the terminal, as a pulled USB
    cable would (the client's reads and writes then fail)."""

    def __init__(self, serve: Callable[[int, Callable[[], bool]], None], name: str) -> None:
        self.master, self._slave, self.path = open_pty()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=serve, args=(self.master, self._stop.is_set),
                                        daemon=True, name=name)
        self._thread.start()

    def close(self) -> None:
        """Stop serving and close both ends of the terminal."""
        self._stop.set()
        self._thread.join(timeout=5)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> typing.Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BoardThread(PtyThread):
    """A :class:`SimBoard` served on its own pseudo-terminal from a background thread
    (:class:`PtyThread`)."""

    def __init__(self, board: SimBoard) -> None:
        self.board = board
        super().__init__(board.serve, "SimBoard")


def serve(
    n_motors: int = 1,
    load: str | Sequence[str] = "air",
    seed: int | None = None,
    *,
    latency_cycles: int = 0,
    watchdog: float = 0.1,
    cycle_time: float = 0.033,
    params: MotorParams | None = None,
    motor: str | None = None,
    faults: BoardFaults | None = None,
    trace: IO[str] | None = None,
    out: TextIO | None = None,
    legacy: bool = False,
) -> int:
    """Run a simulated board until SIGTERM/SIGINT: print the device path as the first line of
    ``out`` (stdout), then serve. Returns the number of SETs served. ``legacy``: behave like a
    board from before READ, the HELLO limits and the session check."""
    out = out if out is not None else sys.stdout
    board = SimBoard(n_motors, load, seed,
                     params=(params or MotorParams()).replace(cycle_time=cycle_time),
                     motor=motor, latency_cycles=latency_cycles, watchdog=watchdog, faults=faults,
                     trace=trace, legacy=legacy)
    master, slave, path = open_pty()
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        out.write(path + "\n")
        out.flush()
        # The slave stays open here so that the terminal survives clients coming and going.
        board.serve(master, stop.is_set)
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
        os.close(master)
        os.close(slave)
    return board.sets
