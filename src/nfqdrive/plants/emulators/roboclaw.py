"""An emulated RoboClaw: packet serial with its CRC16, backed by the project's DCMotor.

Wire format (RoboClaw user manual, "Packet Serial" and "Advanced Packet Serial"): the host
sends ``[address, command, data..., CRC16]`` for a write, which the RoboClaw acknowledges with
``0xFF`` (a packet failing its CRC is dropped without reply), and ``[address, command]`` for a
read, answered with ``[data..., CRC16]``. Multi-byte values are big-endian; the CRC is
CRC16-CCITT (polynomial 0x1021, initial value 0) over every byte of the exchange from the
address on, sent high byte first.

Emulated commands, exactly those :class:`~nfqdrive.plants.roboclaw.RoboClawPlant` sends:

====  ======================  ========================================================
cmd   name                    emulation
====  ======================  ========================================================
14    Set Serial Timeout      stored; the duty of both channels is zeroed after that
                              long without a packet (wall clock)
15    Read Serial Timeout     the stored value (1 byte, 100 ms units)
21    Read Firmware Version   ``"<name> v<version>\\n\\0"``
34    Drive M1/M2 duty        sets both duties (+-32767) and advances the address's two
                              simulated motors by one cycle (lock-step, as ``sim-board``)
49    Read Motor Currents     cycle-mean current magnitudes, 10 mA units
78    Read Encoder Counters   32-bit counts, integrated from the simulated wheel speed
90    Read Status             0 (no error or warning)
====  ======================  ========================================================

Other commands get no reply (as a RoboClaw ignores what it cannot parse). Several addresses
can share one emulated bus, each with its own pair of simulated motors.
"""

from __future__ import annotations

import binascii
import math
import struct
import time
from collections.abc import Callable, Sequence
from typing import TextIO

import numpy as np

from nfqdrive.plants.dc_motor import DCMotor, MotorParams
from nfqdrive.plants.emulators.serving import EmulatorFaults, serve_emulator
from nfqdrive.plants.roboclaw import (
    CURRENT_UNIT,
    DUTY_FULL_SCALE,
    SERIAL_TIMEOUT_UNIT,
    RoboClawConfig,
)

CMD_SET_TIMEOUT = 14
CMD_GET_TIMEOUT = 15
CMD_GET_VERSION = 21
CMD_MIXED_DUTY = 34
CMD_GET_CURRENTS = 49
CMD_GET_ENCODERS = 78
CMD_GET_STATUS = 90
WRITE_DATA_BYTES = {CMD_SET_TIMEOUT: 1, CMD_MIXED_DUTY: 4}
"""Data bytes (between command and CRC) of the emulated write commands."""
READ_COMMANDS = (CMD_GET_TIMEOUT, CMD_GET_VERSION, CMD_GET_CURRENTS, CMD_GET_ENCODERS,
                 CMD_GET_STATUS)
PARTIAL_PACKET_TIMEOUT = 0.05
"""A partial packet older than this is discarded, s (a new packet starts afresh)."""


def crc16(data: bytes) -> int:
    """RoboClaw's CRC16-CCITT (XMODEM: polynomial 0x1021, initial value 0, no reflection)."""
    return binascii.crc_hqx(data, 0)


def _seeds(seed: int | None, n: int) -> list[int | None]:
    if seed is None:
        return [None] * n
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(n)]


class RoboClawEmulator:
    """The packet-serial engine of one or more emulated RoboClaws on one bus.

    Args:
        addresses: Packet-serial addresses served (0x80..0x87), two motors each.
        load: Load condition per motor (M1, M2 of the first address, then the next), or one
            for all; see ``nfqdrive.plants.dc_motor.LOADS``.
        seed: Seeds the simulated motors' sensor noise.
        params: Drive parameters (default: the Tribot's); ``cycle_time`` is the simulated
            time one duty command advances.
        latency_cycles: Cycles between a duty command and its effect.
        config: Encoder resolution and gear ratio the emulated encoders have (default: those
            of the simulated drive, which the plant's default config assumes too).
        name: Firmware name in Read Firmware Version.
        faults: Deliberate misbehaviour (counted over all replies).
        trace: Text stream that receives a line per duty change (``DUTY``, ``TIMEOUT``).
        clock: Monotonic clock, s (the serial timeout and partial packets).
    """

    def __init__(
        self,
        addresses: Sequence[int] = (0x80,),
        load: str | Sequence[str] = "air",
        seed: int | None = None,
        *,
        params: MotorParams | None = None,
        latency_cycles: int = 0,
        config: RoboClawConfig | None = None,
        name: str = "nfqdrive RoboClaw emulator v1.0",
        faults: EmulatorFaults | None = None,
        trace: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.addresses = tuple(int(a) for a in addresses)
        if not self.addresses or any(not 0x80 <= a <= 0x87 for a in self.addresses):
            raise ValueError(f"RoboClaw addresses must be in 0x80..0x87, got {addresses}")
        n = 2 * len(self.addresses)
        loads = [load] * n if isinstance(load, str) else list(load)
        if len(loads) == 1:
            loads = loads * n
        if len(loads) > n:
            raise ValueError(f"{len(loads)} loads for {n} channels")
        loads += ["air"] * (n - len(loads))
        p = (params if params is not None else MotorParams()).replace(
            latency_cycles=int(latency_cycles))
        self.config = config if config is not None else RoboClawConfig()
        self.motors: dict[int, DCMotor] = {}
        for i, (a, s) in enumerate(zip(self.addresses, _seeds(seed, len(self.addresses)),
                                       strict=True)):
            self.motors[a] = DCMotor(p, n_motors=2, load=loads[2 * i: 2 * i + 2])
            self.motors[a].reset(seed=s)
        self.cycle_time = p.cycle_time
        self.name = name
        self.faults = faults if faults is not None else EmulatorFaults()
        self.trace = trace
        self.clock = clock
        self.silent = False
        """When True, nothing is sent back (a device that fell silent)."""
        self.duty = {a: np.zeros(2) for a in self.addresses}
        """Duty currently applied per address (normalised, M1 and M2)."""
        self.serial_timeout = {a: 0.0 for a in self.addresses}
        """Serial timeout per address, s (0: off, the RoboClaw's factory setting)."""
        self.status = {a: 0 for a in self.addresses}
        """Status word (Read Status) per address."""
        self.counts = {a: np.zeros(2) for a in self.addresses}
        self.currents = {a: np.zeros(2) for a in self.addresses}
        self.duty_commands = 0
        """Duty commands served (simulated cycles)."""
        self.crc_errors = 0
        """Write packets dropped for a wrong CRC."""
        self.ignored = 0
        """Bytes or packets that were not an emulated command for a served address."""
        self.replies = 0
        now = clock()
        self._last_packet = {a: now for a in self.addresses}
        self._last_byte = now
        self._buf = bytearray()

    # ------------------------------------------------------------------ protocol
    def feed(self, data: bytes) -> bytes:
        """Bytes received; returns the replies to every complete packet among them."""
        now = self.clock()
        if self._buf and now - self._last_byte > PARTIAL_PACKET_TIMEOUT:
            self._buf.clear()
        self._last_byte = now
        self._buf += data
        out = bytearray()
        buf = self._buf
        while len(buf) >= 2:
            address, command = buf[0], buf[1]
            if address not in self.duty:
                del buf[0]
                self.ignored += 1
                continue
            if command in READ_COMMANDS:
                length = 2
            elif command in WRITE_DATA_BYTES:
                length = 2 + WRITE_DATA_BYTES[command] + 2
            else:
                del buf[:2]
                self.ignored += 1
                continue
            if len(buf) < length:
                break
            packet = bytes(buf[:length])
            del buf[:length]
            if command in WRITE_DATA_BYTES:
                if crc16(packet[:-2]) != int.from_bytes(packet[-2:], "big"):
                    self.crc_errors += 1
                    continue
                self._last_packet[address] = now
                reply = self._write(address, command, packet[2:-2])
            else:
                self._last_packet[address] = now
                payload = self._read(address, command)
                reply = payload + crc16(packet + payload).to_bytes(2, "big")
            self.replies += 1
            out += self.faults.apply(self.replies, reply)
        return bytes(out)

    def tick(self) -> None:
        """Apply each address's serial timeout (zero its duty after silence)."""
        now = self.clock()
        for a in self.addresses:
            t = self.serial_timeout[a]
            if t > 0 and self.duty[a].any() and now - self._last_packet[a] > t:
                self.duty[a][:] = 0.0
                self._trace(f"TIMEOUT 0x{a:02X}")

    def _write(self, address: int, command: int, data: bytes) -> bytes:
        if command == CMD_SET_TIMEOUT:
            self.serial_timeout[address] = data[0] * SERIAL_TIMEOUT_UNIT
        else:
            m1, m2 = struct.unpack(">hh", data)
            duty = np.clip(np.array([m1, m2], dtype=float), -DUTY_FULL_SCALE,
                           DUTY_FULL_SCALE) / DUTY_FULL_SCALE
            self.duty[address] = duty
            self._trace(f"DUTY 0x{address:02X} {duty[0]:.4f} {duty[1]:.4f}")
            reading = self.motors[address].step(duty)
            self.counts[address] += reading.speed * self.cycle_time * \
                self.config.counts_per_wheel_rad
            self.currents[address] = reading.current
            self.duty_commands += 1
        return b"\xff"

    def _read(self, address: int, command: int) -> bytes:
        if command == CMD_GET_TIMEOUT:
            return bytes([round(self.serial_timeout[address] / SERIAL_TIMEOUT_UNIT)])
        if command == CMD_GET_VERSION:
            return self.name.encode("ascii")[:46] + b"\n\x00"
        if command == CMD_GET_CURRENTS:
            # A RoboClaw reports the magnitude of each motor's current.
            raw = np.clip(np.rint(np.abs(self.currents[address]) / CURRENT_UNIT), 0, 32767)
            return struct.pack(">HH", *raw.astype(int).tolist())
        if command == CMD_GET_ENCODERS:
            raw = [int(math.floor(c)) & 0xFFFFFFFF for c in self.counts[address]]
            return struct.pack(">II", *raw)
        return struct.pack(">I", self.status[address])

    def _trace(self, text: str) -> None:
        if self.trace is not None:
            self.trace.write(f"{self.clock():.6f} {text}\n")
            self.trace.flush()


def addresses_for(n_motors: int) -> tuple[int, ...]:
    """The addresses 0x80, 0x81, ... that give ``n_motors`` channels (two per RoboClaw)."""
    if not 1 <= n_motors <= 16:
        raise ValueError(f"a RoboClaw bus serves 1..16 motors (8 addresses), got {n_motors}")
    return tuple(0x80 + i for i in range(math.ceil(n_motors / 2)))


def serve_roboclaw(
    n_motors: int = 2,
    load: str | Sequence[str] = "air",
    seed: int | None = None,
    *,
    addresses: Sequence[int] | None = None,
    latency_cycles: int = 0,
    cycle_time: float = 0.033,
    params: MotorParams | None = None,
    config: RoboClawConfig | None = None,
    faults: EmulatorFaults | None = None,
    trace: TextIO | None = None,
    out: TextIO | None = None,
) -> int:
    """Serve emulated RoboClaws until SIGTERM/SIGINT: print the device path as the first line
    of ``out`` (stdout), then answer packet serial. ``addresses`` defaults to as many as
    ``n_motors`` needs (0x80, 0x81, ...). Returns the number of duty commands served."""
    engine = RoboClawEmulator(
        addresses if addresses is not None else addresses_for(n_motors), load, seed,
        params=(params or MotorParams()).replace(cycle_time=cycle_time),
        latency_cycles=latency_cycles,
        config=config, faults=faults, trace=trace)
    serve_emulator(engine, out)
    return engine.duty_commands
