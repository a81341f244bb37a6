"""A real motor board behind a serial port, as a Plant: the NFQ1 line protocol and its client.

The protocol (full text: ``docs/serial-protocol.md``) is ASCII, one frame per line::

    $NFQ1,<TYPE>,<seq>,<field>,...*<CS>\\n

``CS`` is the XOR of every byte between ``$`` and ``*``, two hex digits (as in NMEA 0183).
Numbers are decimal integers in fixed-point units so that firmware needs no floating-point
printf: amplifier input in 1/10000 of full scale, speed in mrad/s (wheel side), current in mA.

==========================  ==================================================================
host -> board               board -> host
==========================  ==================================================================
``HELLO,<seq>``             ``HELLO,<seq>,<version>,<channels>,<cycle_us>,<watchdog_ms>,<name>``
``SET,<seq>,<u0>,...``      ``RD,<seq>,<status>,<speed0>,<current0>,<speed1>,<current1>,...``
``STOP,<seq>``              ``OK,<seq>``
(anything it cannot use)    ``ERR,<seq>,<code>,<text>`` (seq -1 when unreadable)
==========================  ==================================================================

:class:`SerialPlant` speaks it over pyserial. Every fault (checksum, malformed or stale frame,
error reply, timeout, vanished device) is counted in :attr:`SerialPlant.counters`, logged on
the ``nfqdrive.serial`` logger, and never leaves the motor driven: the plant sends STOP where
the link still works, and raises a specific exception (:class:`PlantTimeout` is a
``TimeoutError``, which the runtime's watchdog handles).
"""

from __future__ import annotations

import logging
import math
import os
import select
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from nfqdrive.plants.protocol import Reading, check_amplifier_input

log = logging.getLogger("nfqdrive.serial")

TAG = "NFQ1"
"""Protocol tag and version carried by every frame."""
PROTOCOL_VERSION = 1
U_SCALE = 10_000
"""Wire units per unit of normalised amplifier input (u = 1.0 is sent as 10000)."""
SPEED_SCALE = 1_000
"""Wire units per rad/s (mrad/s)."""
CURRENT_SCALE = 1_000
"""Wire units per A (mA)."""
MAX_FRAME = 512
"""Longest frame either side must accept, bytes including ``$``, ``*CS`` and newline."""
MAX_CHANNELS = 16

STATUS_WATCHDOG = 1
"""RD status bit: the board's watchdog zeroed the outputs since its previous reply."""
STATUS_FAULT = 4
"""RD status bit: the driver reports a fault (over-current, over-temperature); outputs off."""

ERR_CHECKSUM = 1
ERR_MALFORMED = 2
ERR_UNKNOWN = 3
ERR_CHANNELS = 4
ERR_RANGE = 5
ERR_VERSION = 6
ERR_FAULT = 7
ERROR_NAMES = {
    ERR_CHECKSUM: "checksum",
    ERR_MALFORMED: "malformed frame",
    ERR_UNKNOWN: "unknown message type",
    ERR_CHANNELS: "wrong number of channels",
    ERR_RANGE: "value out of range",
    ERR_VERSION: "unsupported protocol version",
    ERR_FAULT: "driver fault",
}


# --------------------------------------------------------------------------- framing
class FrameError(ValueError):
    """A line that is not a valid NFQ1 frame; ``code`` is the protocol's error code."""

    def __init__(self, code: int, text: str) -> None:
        super().__init__(text)
        self.code = code


def checksum(body: bytes) -> int:
    """XOR of all bytes of ``body`` (the text between ``$`` and ``*``)."""
    cs = 0
    for b in body:
        cs ^= b
    return cs


def encode(kind: str, *fields: object) -> bytes:
    """One frame, newline included: ``$NFQ1,<kind>,<fields...>*CS\\n``."""
    body = ",".join((TAG, kind, *map(str, fields))).encode("ascii")
    return b"$%s*%02X\n" % (body, checksum(body))


def decode(line: bytes) -> list[str]:
    """The fields after the tag (``[TYPE, seq, ...]``) of one line (with or without its
    newline); raises :class:`FrameError` with the protocol's error code."""
    line = line.rstrip(b"\r\n")
    if len(line) + 1 > MAX_FRAME:
        raise FrameError(ERR_MALFORMED, f"frame longer than {MAX_FRAME} bytes")
    star = line.rfind(b"*")
    if not line.startswith(b"$") or star < 0 or len(line) - star != 3:
        raise FrameError(ERR_MALFORMED, "frame must look like $...*HH")
    body = line[1:star]
    try:
        expected = int(line[star + 1:], 16)
    except ValueError:
        raise FrameError(ERR_MALFORMED, "checksum is not two hex digits") from None
    if checksum(body) != expected:
        raise FrameError(ERR_CHECKSUM, f"checksum {expected:02X} != {checksum(body):02X}")
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError(ERR_MALFORMED, "non-ASCII bytes in frame") from None
    fields = text.split(",")
    if fields[0] != TAG:
        if fields[0].startswith("NFQ"):
            raise FrameError(ERR_VERSION, f"protocol {fields[0]} not supported (need {TAG})")
        raise FrameError(ERR_MALFORMED, f"frame does not start with {TAG}")
    if len(fields) < 3:
        raise FrameError(ERR_MALFORMED, "frame needs a type and a sequence number")
    return fields[1:]


def resync(line: bytes) -> tuple[bytes, bytes]:
    """Split a received line into (garbage, frame): ``$`` only ever starts a frame, so
    anything before the last ``$`` is the remains of a broken frame or line noise."""
    start = line.rfind(b"$")
    if start <= 0:
        return b"", line
    return line[:start], line[start:]


def parse_int(text: str) -> int:
    """A decimal integer field (optional sign, digits only) or a FrameError."""
    digits = text[1:] if text[:1] in ("-", "+") else text
    if not digits.isdigit() or len(digits) > 9:
        raise FrameError(ERR_MALFORMED, f"field {text!r} is not a decimal integer")
    return int(text)


# --------------------------------------------------------------------------- exceptions
class SerialPlantError(RuntimeError):
    """Base class of every error SerialPlant raises."""


class PlantTimeout(SerialPlantError, TimeoutError):
    """No valid reply within the timeout (the runtime's watchdog catches ``TimeoutError``)."""


class DeviceLost(SerialPlantError, ConnectionError):
    """The serial device vanished (unplugged, board process ended, read/write failed)."""


class BoardError(SerialPlantError):
    """The board refused a request (``ERR`` reply) or reports a driver fault; ``code`` is the
    protocol's error code."""

    def __init__(self, code: int, text: str) -> None:
        super().__init__(f"board error {code} ({ERROR_NAMES.get(code, 'unknown')}): {text}")
        self.code = code


class HandshakeError(SerialPlantError):
    """HELLO failed: no answer, wrong protocol version, or a channel-count mismatch."""


# --------------------------------------------------------------------------- client
@dataclass(frozen=True)
class BoardInfo:
    """What the board said in its HELLO reply."""

    version: int
    """Protocol version the board speaks (1)."""
    channels: int
    """Number of motor channels."""
    cycle_time: float
    """The board's nominal control cycle, s (informational; the host sets the pace)."""
    watchdog: float
    """The board zeroes its outputs after this long without a valid SET, s (0: none)."""
    name: str
    """Free-text board identification."""


@dataclass
class SerialCounters:
    """Running counts of everything that happened on the link (state, not configuration)."""

    requests: int = 0
    """Frames sent (HELLO, SET, STOP)."""
    replies: int = 0
    """Valid replies matched to their request."""
    checksum_errors: int = 0
    """Received lines with a wrong checksum."""
    malformed: int = 0
    """Received lines that are not NFQ1 frames, or replies with wrong fields."""
    stale: int = 0
    """Valid frames answering an earlier request (arrived after its timeout)."""
    timeouts: int = 0
    """Requests without a valid reply in time."""
    board_errors: int = 0
    """ERR replies from the board."""
    resends: int = 0
    """SETs sent again after the board reported it received a corrupted frame."""
    clipped_inputs: int = 0
    """Amplifier input values outside [-1, 1] clipped before sending."""
    board_watchdog: int = 0
    """Replies saying the board's watchdog had zeroed the outputs."""
    stops_sent: int = 0
    """STOP frames sent (explicit stops and error paths)."""
    device_lost: int = 0
    """Times the device failed on read or write."""

    def as_dict(self) -> dict[str, int]:
        """The counts as a plain dict."""
        return asdict(self)

    def problems(self) -> dict[str, int]:
        """Only the non-zero fault counts."""
        skip = {"requests", "replies", "stops_sent"}
        return {k: v for k, v in asdict(self).items() if v and k not in skip}


class SerialPlant:
    """A motor board speaking NFQ1 over a serial port, as a :class:`~nfqdrive.plants.Plant`.

    Args:
        port: Device path (``/dev/ttyACM0``, the path ``nfqdrive sim-board`` prints) or a
            pyserial URL.
        n_motors: Expected number of channels; ``None`` takes the board's HELLO answer,
            a number that differs from it raises :class:`HandshakeError`.
        cycle_time: Control cycle the host will run at, s (the paper: 0.033).
        timeout: Longest wait for a reply, s; ``None``: half the cycle time, so a late reply
            still leaves time to hold the rate.
        baudrate: Line speed (ignored by USB CDC devices and pseudo-terminals).
        connect_timeout: How long the HELLO handshake keeps retrying, s (boards that reset
            when the port opens, like most Arduinos, need ~2 s to boot).

    The port is opened and the handshake done on construction, so ``n_motors`` is known.
    ``reset`` repeats the handshake, commands 0 and returns the first reading; ``step``
    sends one SET and returns the RD reply. Readings are wheel speed in rad/s and current in
    A, as reported by the board; the board, not this class, is responsible for their
    calibration.
    """

    def __init__(
        self,
        port: str,
        n_motors: int | None = None,
        cycle_time: float = 0.033,
        timeout: float | None = None,
        *,
        baudrate: int = 115_200,
        connect_timeout: float = 3.0,
    ) -> None:
        if not (math.isfinite(cycle_time) and cycle_time > 0):
            raise ValueError(f"cycle_time must be > 0 s, got {cycle_time}")
        self.port = port
        self.cycle_time = float(cycle_time)
        self.timeout = float(timeout) if timeout is not None else 0.5 * self.cycle_time
        if not self.timeout > 0:
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        self.connect_timeout = float(connect_timeout)
        self.counters = SerialCounters()
        self.last_problem: str | None = None
        """The most recent fault on the link, as text (None while all is well)."""
        self._seq = 0
        self._buf = bytearray()
        self._closed = False
        import serial  # pyserial: only needed when a real port is used

        self._serial_mod = serial
        try:
            self._ser = serial.serial_for_url(port, baudrate=baudrate, timeout=0,
                                              write_timeout=self.timeout, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            # absent, unplugged, or held by another process (ports are opened exclusively)
            raise DeviceLost(f"cannot open {port}: {exc}") from exc
        try:
            self._fd: int | None = self._ser.fileno()
        except (AttributeError, OSError, NotImplementedError):
            self._fd = None
        try:
            self.board = self._handshake()
        except SerialPlantError:
            self._closed = True
            self._ser.close()
            raise
        if n_motors is not None and n_motors != self.board.channels:
            self.close()
            raise HandshakeError(
                f"{port}: board {self.board.name!r} has {self.board.channels} channel(s), "
                f"{n_motors} expected"
            )
        self.n_motors = self.board.channels
        self._zero = np.zeros(self.n_motors)

    # --------------------------------------------------------------- Plant protocol
    def reset(self, *, seed: int | None = None) -> Reading:
        """Handshake again, command 0 on every motor and return the first reading.

        ``seed`` is accepted for the Plant protocol and ignored: a real motor has no seed
        (``nfqdrive sim-board --seed`` seeds the simulated board)."""
        self._discard_input()
        self.board = self._handshake()
        self.stop()
        return self.step(self._zero)

    def step(self, u: Any) -> Reading:
        """Send amplifier input ``u`` (normalised; clipped to [-1, 1] and counted) and return
        the board's reading (speed rad/s, current A).

        Raises:
            PlantTimeout: No valid RD within ``timeout`` (STOP was sent).
            DeviceLost: The device failed.
            BoardError: The board refused the SET or reports a fault (STOP was sent).
        """
        arr = check_amplifier_input(u, self.n_motors)
        outside = (arr < -1.0) | (arr > 1.0)
        if outside.any():
            self.counters.clipped_inputs += int(outside.sum())
            arr = np.clip(arr, -1.0, 1.0)
        wire = np.rint(arr * U_SCALE).astype(np.int64).tolist()
        deadline = time.monotonic() + self.timeout
        resent = False
        seq = self._send("SET", *wire)
        while True:
            fields = self._reply(seq, deadline)
            if fields is None:
                self._timeout(f"no RD reply to SET {seq} within {1e3 * self.timeout:.1f} ms")
            kind = fields[0]
            if kind == "RD":
                return self._reading(fields)
            if kind == "ERR":
                code = self._error_code(fields)
                if code in (ERR_CHECKSUM, ERR_MALFORMED) and not resent:
                    # the board saw our frame corrupted on the wire: one fresh try
                    resent = True
                    self.counters.resends += 1
                    seq = self._send("SET", *wire)
                    continue
                self._fail(BoardError(code, ",".join(fields[3:])))
            self._malformed(f"unexpected {kind} reply to SET")

    # --------------------------------------------------------------- extras
    def stop(self) -> None:
        """Command 0 on every motor (STOP) and wait for the board's OK; a missing OK is
        counted and logged, not raised (the motor may already be stopped)."""
        deadline = time.monotonic() + self.timeout
        seq = self._send("STOP")
        self.counters.stops_sent += 1
        while True:
            fields = self._reply(seq, deadline)
            if fields is None:
                self.counters.timeouts += 1
                self._note(f"no OK to STOP {seq}")
                return
            if fields[0] == "OK":
                return
            if fields[0] == "ERR":
                self._error_code(fields)
                return
            self._malformed(f"unexpected {fields[0]} reply to STOP")

    def close(self) -> None:
        """Stop the motors (best effort) and close the port; safe to call twice."""
        if self._closed:
            return
        try:
            self.stop()
        except SerialPlantError:
            pass
        self._closed = True
        try:
            self._ser.close()
        except Exception:  # closing a vanished device may fail; nothing left to do
            pass

    def __enter__(self) -> SerialPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SerialPlant({self.port!r}, n_motors={getattr(self, 'n_motors', '?')})"

    # --------------------------------------------------------------- internals
    def _note(self, text: str) -> None:
        self.last_problem = text
        log.warning("%s: %s", self.port, text)

    def _malformed(self, text: str) -> None:
        self.counters.malformed += 1
        self._note(text)

    def _send(self, kind: str, *fields: object) -> int:
        self._seq = (self._seq + 1) % 65536
        frame = encode(kind, self._seq, *fields)
        try:
            if self._fd is not None:
                view = memoryview(frame)
                while view:
                    view = view[os.write(self._fd, view):]
            else:
                self._ser.write(frame)
        except (OSError, self._serial_mod.SerialException) as exc:
            self._lost(f"write failed: {exc}")
        self.counters.requests += 1
        return self._seq

    def _lost(self, text: str) -> None:
        self.counters.device_lost += 1
        self._note(f"device lost ({text})")
        raise DeviceLost(f"{self.port}: {text}")

    def _timeout(self, text: str) -> None:
        self.counters.timeouts += 1
        self._note(text)
        self._stop_quietly()
        raise PlantTimeout(f"{self.port}: {text}")

    def _fail(self, exc: SerialPlantError) -> None:
        self._note(str(exc))
        self._stop_quietly()
        raise exc

    def _stop_quietly(self) -> None:
        # Fire and forget: the OK will be discarded as stale by the next request.
        try:
            self._send("STOP")
            self.counters.stops_sent += 1
        except DeviceLost:
            pass

    def _error_code(self, fields: list[str]) -> int:
        self.counters.board_errors += 1
        try:
            code = parse_int(fields[2])
        except (IndexError, FrameError):
            code = ERR_MALFORMED
        self._note(f"board replied ERR {','.join(fields[2:])}")
        return code

    def _reading(self, fields: list[str]) -> Reading:
        n = self.n_motors
        if len(fields) != 3 + 2 * n:
            self._malformed(f"RD has {len(fields) - 3} values, {2 * n} expected")
            self._timeout("no valid RD (wrong number of values)")
        try:
            status = parse_int(fields[2])
            values = np.array([parse_int(f) for f in fields[3:]], dtype=float)
        except FrameError as exc:
            self._malformed(f"RD: {exc}")
            self._timeout("no valid RD (bad value)")
        self.counters.replies += 1
        if status & STATUS_WATCHDOG:
            self.counters.board_watchdog += 1
            self._note("board watchdog had zeroed the outputs (host was silent too long)")
        if status & STATUS_FAULT:
            self._fail(BoardError(ERR_FAULT, "RD status reports a driver fault"))
        return Reading(current=values[1::2] / CURRENT_SCALE, speed=values[0::2] / SPEED_SCALE)

    def _reply(self, seq: int, deadline: float) -> list[str] | None:
        """The fields of the first valid frame answering request ``seq`` (an ERR with seq -1
        counts), or None at the deadline. Other lines are counted and skipped."""
        while True:
            line = self._read_line(deadline)
            if line is None:
                return None
            garbage, line = resync(line)
            if garbage:
                self._malformed(f"partial frame or noise discarded: {garbage[:80]!r}")
            try:
                fields = decode(line)
                reply_seq = parse_int(fields[1])
            except FrameError as exc:
                if exc.code == ERR_CHECKSUM:
                    self.counters.checksum_errors += 1
                    self._note(f"checksum error in {line[:80]!r}")
                else:
                    self._malformed(f"{exc}: {line[:80]!r}")
                continue
            if reply_seq == seq or (fields[0] == "ERR" and reply_seq == -1):
                return fields
            self.counters.stale += 1

    def _read_line(self, deadline: float) -> bytes | None:
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[: i + 1]
                return line
            if len(self._buf) > MAX_FRAME:
                self._malformed(f"{len(self._buf)} bytes without a newline discarded")
                self._buf.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._buf += self._read_chunk(remaining)

    def _read_chunk(self, timeout: float) -> bytes:
        try:
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], timeout)
                if not ready:
                    return b""
                chunk = os.read(self._fd, 4096)
                if not chunk:
                    self._lost("end of file")
                return chunk
            self._ser.timeout = timeout
            return self._ser.read(max(1, self._ser.in_waiting))
        except (OSError, self._serial_mod.SerialException) as exc:
            self._lost(f"read failed: {exc}")
            raise  # unreachable: _lost raises

    def _discard_input(self) -> None:
        self._buf.clear()
        try:
            self._ser.reset_input_buffer()
        except (OSError, self._serial_mod.SerialException) as exc:
            self._lost(f"flush failed: {exc}")

    def _handshake(self) -> BoardInfo:
        start = time.monotonic()
        # A booting board (most Arduinos reset when the port opens) misses early HELLOs;
        # a quarter second between tries keeps its receive buffer from filling with them.
        retry = 0.25
        while True:
            seq = self._send("HELLO")
            fields = self._reply(seq, time.monotonic() + retry)
            if fields is not None:
                break
            if time.monotonic() - start > self.connect_timeout:
                raise HandshakeError(
                    f"{self.port}: no HELLO reply within {self.connect_timeout:.1f} s "
                    "(is it an NFQ1 board? is the port right?)"
                )
        if fields[0] == "ERR":
            code = self._error_code(fields)
            raise HandshakeError(f"{self.port}: board refused HELLO (error {code}: "
                                 f"{','.join(fields[3:])})")
        if fields[0] != "HELLO" or len(fields) < 7:
            raise HandshakeError(f"{self.port}: bad HELLO reply {fields}")
        try:
            version, channels, cycle_us, watchdog_ms = (parse_int(f) for f in fields[2:6])
        except FrameError as exc:
            raise HandshakeError(f"{self.port}: bad HELLO reply {fields}: {exc}") from None
        if version != PROTOCOL_VERSION:
            raise HandshakeError(f"{self.port}: board speaks protocol version {version}, "
                                 f"this nfqdrive version {PROTOCOL_VERSION}")
        if not 1 <= channels <= MAX_CHANNELS:
            raise HandshakeError(f"{self.port}: board reports {channels} channels")
        self.counters.replies += 1
        return BoardInfo(version=version, channels=channels, cycle_time=cycle_us * 1e-6,
                         watchdog=watchdog_ms * 1e-3, name=",".join(fields[6:]))
