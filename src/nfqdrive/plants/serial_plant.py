"""A real motor board behind a serial port, as a Plant: the NFQ1 line protocol and its client.

The protocol (full text: ``docs/serial-protocol.md``) is ASCII, one frame per line::

    $NFQ1,<TYPE>,<seq>,<field>,...*<CS>\\n

``CS`` is the XOR of every byte between ``$`` and ``*``, two hex digits (as in NMEA 0183).
Numbers are decimal integers in fixed-point units so that firmware needs no floating-point
printf: amplifier input in 1/10000 of full scale, speed in mrad/s (wheel side), current in mA.
Sequence numbers are 0..65535, digits only.

==========================  ==================================================================
host -> board               board -> host
==========================  ==================================================================
``HELLO,<seq>``             ``HELLO,<seq>,<version>,<channels>,<cycle_us>,<watchdog_ms>,<name>``
                            ``[,<max_speed>,<max_current>]`` (optional, mrad/s and mA, 0: none)
``SET,<seq>,<u0>,...``      ``RD,<seq>,<status>,<speed0>,<current0>,<speed1>,<current1>,...``
``READ,<seq>``              ``RD,...`` with the latest measurement; nothing changes on the board
``STOP,<seq>``              ``OK,<seq>``
(anything it cannot use)    ``ERR,<seq>,<code>,<text>`` (seq -1 when unreadable)
==========================  ==================================================================

Within a session (from one HELLO to the next) the board applies a SET only if its sequence
number is newer than the session's previous one (ERR 8 otherwise), so a second program
writing to the same port is refused and shows; STOP is applied whatever its number.

:class:`SerialPlant` speaks it over pyserial; :class:`ReplyFilter` is its I/O-free half, which
sorts every received line into the awaited answer, late (stale) answers, frames that answer no
request of this host (rogue), and bad lines. Every fault (checksum, malformed, stale or rogue
frame, error reply, timeout, vanished device) is counted in :attr:`SerialPlant.counters`,
logged on the ``nfqdrive.serial`` logger, and never leaves the motor driven: the plant sends
STOP where the link still works, and raises a specific exception (:class:`PlantTimeout` is a
``TimeoutError``, which the runtime's watchdog handles).
"""

from __future__ import annotations

import logging
import math
import os
import select
import time
from collections import OrderedDict
from collections.abc import Callable, Collection
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np

from nfqdrive.plants.protocol import Reading, ReadingLimits, check_amplifier_input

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
SEQ_MODULUS = 65_536
"""Sequence numbers run 0..65535 and wrap."""
SEQ_AHEAD = SEQ_MODULUS // 2 - 1
"""A sequence number is newer than another if it is 1..32767 ahead, modulo 65536 (serial
number arithmetic, as RFC 1982): the board's session check."""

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
ERR_SEQUENCE = 8
ERROR_NAMES = {
    ERR_CHECKSUM: "checksum",
    ERR_MALFORMED: "malformed frame",
    ERR_UNKNOWN: "unknown message type",
    ERR_CHANNELS: "wrong number of channels",
    ERR_RANGE: "value out of range",
    ERR_VERSION: "unsupported protocol version",
    ERR_FAULT: "driver fault",
    ERR_SEQUENCE: "sequence number out of order (another program writing to the port?)",
}

STOP_TRIES = 3
"""How many STOPs :meth:`SerialPlant.stop` sends before it gives up (STOP is idempotent)."""

ANSWERS = {"HELLO": ("HELLO", "ERR"), "SET": ("RD", "ERR"), "READ": ("RD", "ERR"),
           "STOP": ("OK", "ERR")}
"""The reply types that answer each request type."""

_DIGITS = frozenset("0123456789")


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
    newline); raises :class:`FrameError` with the protocol's error code. The sequence number
    is not checked here (:func:`parse_seq`)."""
    line = line.rstrip(b"\r\n")
    if len(line) + 1 > MAX_FRAME:
        raise FrameError(ERR_MALFORMED, f"frame longer than {MAX_FRAME} bytes")
    star = line.rfind(b"*")
    if not line.startswith(b"$") or star < 0 or len(line) - star != 3:
        raise FrameError(ERR_MALFORMED, "frame must look like $...*HH")
    body = line[1:star]
    hex_digits = line[star + 1:]
    if not all(c in b"0123456789abcdefABCDEF" for c in hex_digits):
        raise FrameError(ERR_MALFORMED, "checksum is not two hex digits")
    expected = int(hex_digits, 16)
    if checksum(body) != expected:
        raise FrameError(ERR_CHECKSUM, f"checksum {expected:02X} != {checksum(body):02X}")
    if any(b < 0x20 or b > 0x7E or b in b"$*" for b in body):
        raise FrameError(ERR_MALFORMED, "frame holds a byte outside 0x20..0x7E, or $ or *")
    fields = body.decode("ascii").split(",")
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
    """A decimal integer field (an optional ``-``, then 1 to 9 digits; no ``+``, no spaces)
    or a FrameError."""
    digits = text[1:] if text[:1] == "-" else text
    if not digits or len(digits) > 9 or not _DIGITS.issuperset(digits):
        raise FrameError(ERR_MALFORMED, f"field {text[:20]!r} is not a decimal integer "
                                        "(optional -, 1 to 9 digits)")
    return int(text)


def parse_unsigned(text: str) -> int:
    """A non-negative decimal integer field (1 to 9 digits, no sign) or a FrameError."""
    if not text or len(text) > 9 or not _DIGITS.issuperset(text):
        raise FrameError(ERR_MALFORMED, f"field {text[:20]!r} is not an unsigned decimal "
                                        "integer (1 to 9 digits)")
    return int(text)


def parse_seq(text: str, *, allow_unknown: bool = False) -> int:
    """A sequence number field: 0..65535, digits only; ``allow_unknown`` also accepts the
    ``-1`` of an ERR reply to an unreadable frame. Anything else raises a FrameError."""
    if allow_unknown and text == "-1":
        return -1
    if not text or len(text) > 5 or not _DIGITS.issuperset(text) or int(text) >= SEQ_MODULUS:
        raise FrameError(ERR_MALFORMED, f"sequence number {text[:20]!r} is not 0..65535")
    return int(text)


def seq_newer(seq: int, last: int) -> bool:
    """True if sequence number ``seq`` comes after ``last`` (1..32767 ahead, modulo 65536)."""
    return 1 <= (seq - last) % SEQ_MODULUS <= SEQ_AHEAD


def parse_reading(fields: list[str], n_motors: int) -> tuple[int, Reading]:
    """(status, reading) of the fields of an RD frame for ``n_motors`` channels (speed rad/s,
    current A), or a FrameError saying what is wrong with them."""
    if len(fields) != 3 + 2 * n_motors:
        raise FrameError(ERR_CHANNELS, f"RD has {len(fields) - 3} values, {2 * n_motors} "
                                       f"expected ({n_motors} channel(s))")
    status = parse_unsigned(fields[2])
    values = np.array([parse_int(f) for f in fields[3:]], dtype=float)
    return status, Reading(current=values[1::2] / CURRENT_SCALE,
                           speed=values[0::2] / SPEED_SCALE)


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
    max_speed: float | None = None
    """Largest |wheel speed| the board's drives can produce, rad/s (HELLO field 7, mrad/s);
    None: not declared (0 on the wire, or a board from before the field)."""
    max_current: float | None = None
    """Largest |current| the board's drives can draw, A (HELLO field 8, mA); None: not
    declared."""

    @property
    def reading_limits(self) -> ReadingLimits | None:
        """The declared limits, or None if the board declares neither."""
        if self.max_speed is None and self.max_current is None:
            return None
        return ReadingLimits(speed=self.max_speed, current=self.max_current)


def parse_hello(fields: list[str]) -> BoardInfo:
    """The :class:`BoardInfo` of the fields of a HELLO reply, or a FrameError. The limits
    after the name are optional (boards from before them send 7 fields); fields after the
    limits are ignored (room for later additions)."""
    if fields[0] != "HELLO" or len(fields) < 7:
        raise FrameError(ERR_MALFORMED, "HELLO reply needs version, channels, cycle_us, "
                                        "watchdog_ms and a name")
    if len(fields) == 8:
        raise FrameError(ERR_MALFORMED, "HELLO reply gives a speed limit but no current limit")
    version, channels, cycle_us, watchdog_ms = (parse_unsigned(f) for f in fields[2:6])
    max_speed = max_current = None
    if len(fields) >= 9:
        speed_wire, current_wire = parse_unsigned(fields[7]), parse_unsigned(fields[8])
        max_speed = speed_wire / SPEED_SCALE if speed_wire else None
        max_current = current_wire / CURRENT_SCALE if current_wire else None
    return BoardInfo(version=version, channels=channels, cycle_time=cycle_us * 1e-6,
                     watchdog=watchdog_ms * 1e-3, name=fields[6], max_speed=max_speed,
                     max_current=max_current)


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


# --------------------------------------------------------------------------- link state
@dataclass
class SerialCounters:
    """Running counts of everything that happened on the link (state, not configuration)."""

    requests: int = 0
    """Frames sent (HELLO, SET, READ, STOP)."""
    replies: int = 0
    """Valid replies matched to their request (late answers to fire-and-forget STOPs too)."""
    checksum_errors: int = 0
    """Received lines with a wrong checksum."""
    malformed: int = 0
    """Received lines that are not NFQ1 frames, or replies with wrong fields."""
    stale: int = 0
    """Valid frames answering an earlier request of this host (arrived after its timeout)."""
    rogue: int = 0
    """Valid frames answering no request of this host: a number it never sent or that was
    answered already, or a type that does not answer the request with that number (another
    program writing to the port, or a board bug)."""
    timeouts: int = 0
    """Requests without a valid reply in time."""
    board_errors: int = 0
    """ERR replies from the board."""
    sequence_errors: int = 0
    """ERR 8 replies: the board saw a SET numbered out of order (another writer)."""
    resends: int = 0
    """SETs (or READs, STOPs) sent again after the board reported it received a corrupted
    frame."""
    rereads: int = 0
    """READs sent because a corrupted line arrived while an RD was awaited (recovers the
    reading without stepping the board again)."""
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


class Received(NamedTuple):
    """One received line as :meth:`ReplyFilter.sort` classified it."""

    fields: list[str] | None
    """The frame's fields if it answers an awaited request (or is an ERR with seq -1), else
    None (counted: stale, rogue, bad)."""
    seq: int | None
    """Its sequence number if it was a valid frame."""
    corrupt: bool
    """True if the line was no valid frame (checksum, malformed): possibly a mangled reply."""


class ReplyFilter:
    """The host's half of NFQ1 without I/O: numbers the requests and sorts every received line
    into the answer awaited, late answers, rogue frames and bad lines, counting each.

    Args:
        counters: Where the counts go.
        note: Called with a one-line description of each problem (SerialPlant logs it).
        window: How many unanswered requests are remembered (an answer to an older one counts
            as rogue, not stale).
    """

    def __init__(self, counters: SerialCounters, note: Callable[[str], None] | None = None,
                 *, window: int = 256) -> None:
        self.counters = counters
        self._note = note if note is not None else (lambda text: None)
        self.window = int(window)
        self._seq = 0
        self._sent: OrderedDict[int, str] = OrderedDict()  # unanswered requests, oldest first
        self._late: set[int] = set()  # requests whose answer is expected after the wait

    def request(self, kind: str) -> int:
        """The sequence number of the next request, of type ``kind``, now outstanding."""
        self._seq = (self._seq + 1) % SEQ_MODULUS
        seq = self._seq
        self._sent.pop(seq, None)
        self._late.discard(seq)
        self._sent[seq] = kind
        while len(self._sent) > self.window:
            old, _ = self._sent.popitem(last=False)
            self._late.discard(old)
        return seq

    def answer_later(self, seq: int) -> None:
        """Request ``seq`` is not waited for (a fire-and-forget STOP, a READ whose SET was
        answered first): its answer, when it comes, is expected, not stale."""
        if seq in self._sent:
            self._late.add(seq)

    def sort(self, line: bytes, waiting: Collection[int]) -> Received:
        """Classify one received line (without its newline) while the requests ``waiting``
        await their answers; everything that is not such an answer is counted here."""
        c = self.counters
        garbage, frame = resync(line)
        if garbage:
            c.malformed += 1
            self._note(f"partial frame or noise discarded: {garbage[:80]!r}")
        try:
            fields = decode(frame)
            seq = parse_seq(fields[1], allow_unknown=fields[0] == "ERR")
        except FrameError as exc:
            if exc.code == ERR_CHECKSUM:
                c.checksum_errors += 1
                self._note(f"checksum error in {frame[:80]!r}")
            else:
                c.malformed += 1
                self._note(f"{exc}: {frame[:80]!r}")
            return Received(None, None, True)
        kind = fields[0]
        if seq == -1:
            if waiting:
                return Received(fields, -1, False)
            c.stale += 1
            self._note(f"ERR -1 arrived while no request was waiting: {frame[:80]!r}")
            return Received(None, -1, False)
        requested = self._sent.get(seq)
        if requested is not None and kind in ANSWERS.get(requested, ()):
            del self._sent[seq]
            if seq in waiting:
                return Received(fields, seq, False)
            if seq in self._late:
                self._late.discard(seq)
                c.replies += 1
            else:
                c.stale += 1
                self._note(f"late {kind} {seq} for {requested} {seq} discarded")
            return Received(None, seq, False)
        c.rogue += 1
        what = f"the {requested} {seq} this host sent" if requested else "no request of this host"
        self._note(f"{kind} {seq} answers {what} (another program writing to the port?)")
        return Received(None, seq, False)


# --------------------------------------------------------------------------- client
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

    The port is opened (bytes already waiting in it are discarded: they answer no request of
    this host) and the handshake done on construction, so ``n_motors`` is known.
    ``reset`` repeats the handshake, stops the motors and returns the board's current
    reading (READ, which does not step it); ``step`` sends one SET and returns the RD reply;
    ``stop`` raises unless the board confirmed it.
    Readings are wheel speed in rad/s and current in A, as reported by the board; the board,
    not this class, is responsible for their calibration. ``reading_limits`` are the limits
    the board declares in HELLO (None if it declares none).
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
        self.supports_read: bool | None = None
        """Whether the board answers READ (None until tried; False: it predates READ and
        :meth:`read` falls back to SET 0)."""
        self._link = ReplyFilter(self.counters, self._note)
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
            self._discard_input()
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
        """Handshake again, command 0 on every motor (STOP) and return the board's current
        reading (:meth:`read`: the simulated board's first reading after its own reset, a
        real board's latest measurement), without stepping the board.

        ``seed`` is accepted for the Plant protocol and ignored: a real motor has no seed
        (``nfqdrive sim-board --seed`` seeds the simulated board)."""
        self._drain()
        self.board = self._handshake()
        self.stop()
        return self.read()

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
        set_seq = self._send("SET", *wire)
        waiting = {set_seq}
        read_seq: int | None = None
        resent = False
        while True:
            got = self._receive(waiting, deadline)
            if got is None:
                self._timeout(f"no RD reply to SET {set_seq} within "
                              f"{1e3 * self.timeout:.1f} ms")
            if got.fields is None:
                if got.corrupt and read_seq is None and self.supports_read is not False:
                    # The RD may have been that line. A READ asks for the same measurement
                    # again without stepping the board; the link keeps the order, so its
                    # answer reflects this SET whatever the line was.
                    read_seq = self._send("READ")
                    waiting.add(read_seq)
                    self.counters.rereads += 1
                continue
            kind = got.fields[0]
            if kind == "RD":
                for other in waiting - {got.seq}:
                    self._link.answer_later(other)
                return self._reading(got.fields)
            code = self._error_code(got.fields)
            if got.seq == read_seq and code == ERR_UNKNOWN:
                self.supports_read = False
                waiting.discard(read_seq)
                continue
            if code in (ERR_CHECKSUM, ERR_MALFORMED):
                if read_seq is not None:
                    # ambiguous (the READ may be what arrived mangled): never risk a second SET
                    continue
                if not resent:
                    # the board saw our frame corrupted on the wire: one fresh try
                    resent = True
                    self.counters.resends += 1
                    waiting.add(self._send("SET", *wire))
                    continue
            self._fail(BoardError(code, ",".join(got.fields[3:])))

    def drive_models(self) -> list | None:
        """The drives' models where the board is nfqdrive's simulator and names its loads in
        HELLO (``nfqdrive-sim-board loads=floor+floor``): the optional model protocol of
        :mod:`nfqdrive.plants.model`, so evaluation can bound a run over the link. None for
        a real board: it has no model."""
        loads = simulated_loads(self.board)
        if loads is None:
            return None
        from nfqdrive.plants.dc_motor import DCMotor, MotorParams
        from nfqdrive.plants.motors import load_motor

        motor = simulated_motor(self.board)
        try:
            params = MotorParams() if motor is None else load_motor(motor).params
            return DCMotor(params.replace(cycle_time=self.board.cycle_time),
                           n_motors=self.n_motors, load=loads).drive_models()
        except ValueError:  # a motor file this host does not have, or loads it does not hold
            return None

    # --------------------------------------------------------------- extras
    @property
    def reading_limits(self) -> ReadingLimits | None:
        """The largest readings the board declares its drives can produce (HELLO), or None."""
        return self.board.reading_limits

    def read(self) -> Reading:
        """The board's latest reading without stepping it (READ). A board that predates READ
        (it answers ERR 3) gets SET 0 instead, then and ever after: on the lock-step
        simulated board that advances the motor one cycle.

        Raises:
            PlantTimeout, DeviceLost, BoardError: as :meth:`step`.
        """
        if self.supports_read is False:
            return self.step(self._zero)
        deadline = time.monotonic() + self.timeout
        first = self._send("READ")
        waiting = {first}
        retries = 2  # READ changes nothing on the board: asking again is always safe
        while True:
            got = self._receive(waiting, deadline)
            if got is None:
                self._timeout(f"no RD reply to READ {first} within "
                              f"{1e3 * self.timeout:.1f} ms")
            if got.fields is None:
                if got.corrupt and retries:
                    retries -= 1
                    self.counters.rereads += 1
                    waiting.add(self._send("READ"))
                continue
            if got.fields[0] == "RD":
                self.supports_read = True
                for other in waiting - {got.seq}:
                    self._link.answer_later(other)
                return self._reading(got.fields)
            code = self._error_code(got.fields)
            if code == ERR_UNKNOWN and got.seq in waiting:
                self.supports_read = False
                self._note("board does not know READ; SET 0 reads it (steps it one cycle)")
                return self.step(self._zero)
            if code in (ERR_CHECKSUM, ERR_MALFORMED) and retries:
                retries -= 1
                self.counters.resends += 1
                waiting.add(self._send("READ"))
                continue
            self._fail(BoardError(code, ",".join(got.fields[3:])))

    def stop(self) -> None:
        """Command 0 on every motor (STOP) and wait for the board's OK.

        STOP changes nothing but the outputs, so it is sent up to :data:`STOP_TRIES` times:
        again after each ``timeout`` without an OK, and at once when the board saw it
        corrupted. An answer to any of them confirms the stop.

        Raises:
            PlantTimeout: No OK came (the motor may or may not have stopped: the board's
                watchdog is the backstop).
            DeviceLost: The device failed.
            BoardError: The board answered with another ERR.
        """
        waiting: set[int] = set()
        for _ in range(STOP_TRIES):
            if waiting:
                self.counters.resends += 1
            waiting.add(self._send("STOP"))
            self.counters.stops_sent += 1
            deadline = time.monotonic() + self.timeout
            while True:
                got = self._receive(waiting, deadline)
                if got is None:
                    break
                if got.fields is None:
                    continue
                if got.fields[0] == "OK":
                    for other in waiting - {got.seq}:
                        self._link.answer_later(other)
                    return
                code = self._error_code(got.fields)
                if code in (ERR_CHECKSUM, ERR_MALFORMED):
                    break
                raise BoardError(code, ",".join(got.fields[3:]))
        for seq in waiting:
            self._link.answer_later(seq)  # the board may still answer: expected, not stale
        self.counters.timeouts += 1
        text = f"no OK to {len(waiting)} STOP(s) within {1e3 * self.timeout:.1f} ms each"
        self._note(text)
        raise PlantTimeout(f"{self.port}: {text}")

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
        seq = self._link.request(kind)
        frame = encode(kind, seq, *fields)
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
        return seq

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
        # Fire and forget: the OK is sorted out as expected when the next request waits.
        try:
            seq = self._send("STOP")
            self.counters.stops_sent += 1
            self._link.answer_later(seq)
        except DeviceLost:
            pass

    def _error_code(self, fields: list[str]) -> int:
        self.counters.board_errors += 1
        try:
            code = parse_unsigned(fields[2])
        except (IndexError, FrameError):
            code = ERR_MALFORMED
        if code == ERR_SEQUENCE:
            self.counters.sequence_errors += 1
        self._note(f"board replied ERR {','.join(fields[2:])}")
        return code

    def _reading(self, fields: list[str]) -> Reading:
        try:
            status, reading = parse_reading(fields, self.n_motors)
        except FrameError as exc:
            self._malformed(f"RD: {exc}")
            self._timeout(f"no valid RD ({exc})")
        self.counters.replies += 1
        if status & STATUS_WATCHDOG:
            self.counters.board_watchdog += 1
            self._note("board watchdog had zeroed the outputs (host was silent too long)")
        if status & STATUS_FAULT:
            self._fail(BoardError(ERR_FAULT, "RD status reports a driver fault"))
        return reading

    def _receive(self, waiting: Collection[int], deadline: float) -> Received | None:
        """The next received line, sorted (:meth:`ReplyFilter.sort`), or None at the
        deadline."""
        line = self._read_line(deadline)
        if line is None:
            return None
        return self._link.sort(line, waiting)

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

    def _drain(self) -> None:
        """Sort (and so count) every complete line already received, without waiting."""
        while True:
            chunk = self._read_chunk(0.0)
            if not chunk:
                break
            self._buf += chunk
        while (i := self._buf.find(b"\n")) >= 0:
            line = bytes(self._buf[:i])
            del self._buf[: i + 1]
            self._link.sort(line, ())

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
        # A slow board's answer to an earlier try is as good as one to the latest.
        retry = 0.25
        sent: set[int] = set()
        got: Received | None = None
        while got is None:
            sent.add(self._send("HELLO"))
            try_deadline = time.monotonic() + retry
            while True:
                got = self._receive(sent, try_deadline)
                if got is None or got.fields is not None:
                    break
            if got is None and time.monotonic() - start > self.connect_timeout:
                raise HandshakeError(
                    f"{self.port}: no HELLO reply within {self.connect_timeout:.1f} s "
                    "(is it an NFQ1 board? is the port right?)"
                )
        fields = got.fields
        for other in sent - {got.seq}:
            self._link.answer_later(other)
        if fields[0] == "ERR":
            code = self._error_code(fields)
            raise HandshakeError(f"{self.port}: board refused HELLO (error {code}: "
                                 f"{','.join(fields[3:])})")
        try:
            info = parse_hello(fields)
        except FrameError as exc:
            raise HandshakeError(f"{self.port}: bad HELLO reply {fields}: {exc}") from None
        if info.version != PROTOCOL_VERSION:
            raise HandshakeError(f"{self.port}: board speaks protocol version {info.version}, "
                                 f"this nfqdrive version {PROTOCOL_VERSION}")
        if not 1 <= info.channels <= MAX_CHANNELS:
            raise HandshakeError(f"{self.port}: board reports {info.channels} channels")
        self.counters.replies += 1
        return info


def simulated_motor(board: BoardInfo) -> str | None:
    """The drive nfqdrive's simulated board names in HELLO (``motor=pololu-37d-30``: a
    preset or a motor file), else None (the Tribot's, or not a simulator)."""
    words = board.name.split()
    if not words or words[0] != "nfqdrive-sim-board":
        return None
    return next((w[len("motor="):] for w in words[1:] if w.startswith("motor=")), None)


def simulated_loads(board: BoardInfo) -> list[str] | None:
    """The load of each channel when ``board`` is nfqdrive's simulated board naming them
    (``nfqdrive-sim-board loads=air+floor``), else None."""
    words = board.name.split()
    if not words or words[0] != "nfqdrive-sim-board":
        return None
    for word in words[1:]:
        if word.startswith("loads="):
            loads = word[len("loads="):].split("+")
            return loads if len(loads) == board.channels else None
    return None
