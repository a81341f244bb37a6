"""Emulated Dynamixel X-series servos: Protocol 2.0 (CRC-16, byte stuffing), backed by DCMotor.

Wire format (ROBOTIS e-manual, "DYNAMIXEL Protocol 2.0"): every packet is
``FF FF FD 00 | ID | LEN_L LEN_H | INSTRUCTION | [ERROR] | PARAMETERS | CRC_L CRC_H``, where
LEN counts the bytes after it (instruction to CRC), values are little-endian, and the CRC is
CRC-16 with polynomial 0x8005, initial value 0, no reflection (CRC-16/BUYPASS) over every byte
before it. Inside instruction, error and parameters, each ``FF FF FD`` is followed by a stuffed
``FD``, counted in LEN and covered by the CRC; the receiver removes it.

Emulated instructions: Ping (0x01), Read (0x02), Write (0x03), Sync Read (0x82), Sync Write
(0x83); others get an Instruction Error status. A packet failing its CRC gets a CRC Error
status when sent to one servo, nothing when broadcast. Emulated control-table entries:

=======  ====================  ===============================================================
address  name                  emulation
=======  ====================  ===============================================================
0        Model Number          ``model_number`` (default 1020, XM430-W350), read-only
6        Firmware Version      ``firmware``, read-only
7        ID                    the servo's ID, read-only
11       Operating Mode        0, 1, 3, 4, 5, 16 accepted; only 16 (PWM) drives the motor
36       PWM Limit             0..885; a Goal PWM beyond it is refused (Data Limit Error)
64       Torque Enable         0/1; EEPROM entries (below 64) are read-only while it is 1
70       Hardware Error Status set by ``hardware_error_after`` (overload); torque off, alert bit
98       Bus Watchdog          0..127 (20 ms units); with torque on and no instruction for
                               that long: output 0, value -1, Goal PWM read-only until 0
100      Goal PWM              signed; each Write or Sync Write of it advances every simulated
                               motor of the bus by one cycle (lock-step, as ``sim-board``)
124      Present PWM           the PWM applied (0 unless torque on, PWM mode, no error)
126      Present Current       cycle-mean current, ``current_unit`` A units, signed
128      Present Velocity      wheel speed x gear ratio, ``velocity_unit`` rev/min units
=======  ====================  ===============================================================

Other entries read as 0 and refuse writes (Access Error).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Sequence
from typing import TextIO

import numpy as np

from nfqdrive.plants.dc_motor import DCMotor, MotorParams
from nfqdrive.plants.dynamixel import (
    ADDR_BUS_WATCHDOG,
    ADDR_GOAL_PWM,
    ADDR_HARDWARE_ERROR,
    ADDR_MODEL_NUMBER,
    ADDR_OPERATING_MODE,
    ADDR_PRESENT_CURRENT,
    ADDR_PRESENT_PWM,
    ADDR_PRESENT_VELOCITY,
    ADDR_PWM_LIMIT,
    ADDR_TORQUE_ENABLE,
    BUS_WATCHDOG_UNIT,
    ERRBIT_ALERT,
    OPERATING_MODE_PWM,
    DynamixelConfig,
)
from nfqdrive.plants.emulators.serving import EmulatorFaults, serve_emulator

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE, INST_STATUS = 0x01, 0x02, 0x03, 0x55
INST_SYNC_READ, INST_SYNC_WRITE = 0x82, 0x83
ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE, ERR_DATA_LENGTH = 0x02, 0x03, 0x04, 0x05
ERR_DATA_LIMIT, ERR_ACCESS = 0x06, 0x07
ADDR_FIRMWARE = 6
ADDR_ID = 7
TABLE_SIZE = 147
"""Bytes of the emulated control table (X series: up to Present Temperature, 146)."""
EEPROM_END = 64
OPERATING_MODES = (0, 1, 3, 4, 5, 16)
HARDWARE_OVERLOAD = 0x20
WRITABLE = {ADDR_OPERATING_MODE: 1, ADDR_PWM_LIMIT: 2, ADDR_TORQUE_ENABLE: 1,
            ADDR_BUS_WATCHDOG: 1, ADDR_GOAL_PWM: 2}
"""Writable entries: address -> size."""
MAX_PACKET = 1024


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """Dynamixel Protocol 2.0 CRC-16 (polynomial 0x8005, initial 0, no reflection)."""
    # The standard library's binascii has no CRC with this polynomial; one table loop does.
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert the stuffing ``FD`` after every ``FF FF FD`` of ``body``."""
    out = bytearray()
    for i, b in enumerate(body):
        out.append(b)
        if b == 0xFD and i >= 2 and body[i - 2] == 0xFF and body[i - 1] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove the stuffing ``FD`` that follows every ``FF FF FD`` of ``body``."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and out[-3:-1] == b"\xff\xff" and i + 1 < len(body) \
                and body[i + 1] == 0xFD:
            i += 1  # skip the stuffed byte
        i += 1
    return bytes(out)


def packet(dxl_id: int, instruction: int, body: bytes) -> bytes:
    """A complete Protocol 2.0 packet (``body`` = error + parameters for a status)."""
    stuffed = stuff(bytes([instruction]) + body)
    head = HEADER + bytes([dxl_id]) + struct.pack("<H", len(stuffed) + 2)
    raw = head + stuffed
    return raw + struct.pack("<H", crc16(raw))


class DynamixelEmulator:
    """The Protocol 2.0 engine of a bus of emulated X-series servos in one DCMotor.

    Args:
        ids: Servo IDs on the bus, one simulated motor each (in this order).
        load: Load condition per motor, or one for all (``nfqdrive.plants.dc_motor.LOADS``).
        seed: Seeds the simulated motors' sensor noise.
        params: Drive parameters (default: the Tribot's); ``cycle_time`` is the simulated
            time one Goal PWM instruction advances.
        latency_cycles: Cycles between a Goal PWM and its effect.
        config: Units of the emulated registers (default: the X series', wheel on the horn).
        model_number: Model Number reported by Ping and Read (1020: XM430-W350).
        firmware: Firmware Version reported.
        hardware_error_after: Set an overload Hardware Error on the first servo after this
            many Goal PWM instructions (0: never).
        faults: Deliberate misbehaviour (counted over all status packets).
        trace: Text stream that receives a line per output change (``PWM``, ``WATCHDOG``,
            ``TORQUE``).
        clock: Monotonic clock, s (the bus watchdog).
    """

    def __init__(
        self,
        ids: Sequence[int] = (1,),
        load: str | Sequence[str] = "air",
        seed: int | None = None,
        *,
        params: MotorParams | None = None,
        latency_cycles: int = 0,
        config: DynamixelConfig | None = None,
        model_number: int = 1020,
        firmware: int = 46,
        hardware_error_after: int = 0,
        faults: EmulatorFaults | None = None,
        trace: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.ids = tuple(int(i) for i in ids)
        if not self.ids or len(set(self.ids)) != len(self.ids) \
                or any(not 0 <= i <= 252 for i in self.ids):
            raise ValueError(f"Dynamixel IDs must be distinct and in 0..252, got {ids}")
        n = len(self.ids)
        p = (params if params is not None else MotorParams()).replace(
            latency_cycles=int(latency_cycles))
        loads = [load] * n if isinstance(load, str) else list(load)
        if len(loads) == 1:
            loads = loads * n
        self.motor = DCMotor(p, n_motors=n, load=loads)
        self.motor.reset(seed=seed)
        self.config = config if config is not None else DynamixelConfig()
        self.hardware_error_after = int(hardware_error_after)
        self.faults = faults if faults is not None else EmulatorFaults()
        self.trace = trace
        self.clock = clock
        self.silent = False
        """When True, nothing is sent back (servos that fell silent)."""
        self.tables = {i: bytearray(TABLE_SIZE) for i in self.ids}
        """Control table per ID."""
        for i, t in self.tables.items():
            struct.pack_into("<H", t, ADDR_MODEL_NUMBER, model_number)
            t[ADDR_FIRMWARE] = firmware
            t[ADDR_ID] = i
            t[ADDR_OPERATING_MODE] = 3  # factory default: position control
            struct.pack_into("<H", t, ADDR_PWM_LIMIT, self.config.pwm_full_scale)
        self.pwm_steps = 0
        """Goal PWM instructions served (simulated cycles)."""
        self.crc_errors = 0
        """Instruction packets that failed their CRC."""
        self.replies = 0
        self._last_instruction = clock()
        self._buf = bytearray()

    # ------------------------------------------------------------------ state
    def output(self) -> np.ndarray:
        """The duty each servo applies (normalised; 0 unless torque on in PWM mode)."""
        out = np.zeros(len(self.ids))
        for k, i in enumerate(self.ids):
            t = self.tables[i]
            if t[ADDR_TORQUE_ENABLE] and t[ADDR_OPERATING_MODE] == OPERATING_MODE_PWM \
                    and not t[ADDR_HARDWARE_ERROR]:
                out[k] = struct.unpack_from("<h", t, ADDR_GOAL_PWM)[0] / \
                    self.config.pwm_full_scale
        return out

    def _advance(self) -> None:
        u = self.output()
        reading = self.motor.step(u)
        self.pwm_steps += 1
        self._trace("PWM " + " ".join(f"{v:.4f}" for v in u))
        cfg = self.config
        horn_rpm = reading.speed * cfg.gear_ratio * 60.0 / (2.0 * math.pi)
        for k, i in enumerate(self.ids):
            t = self.tables[i]
            struct.pack_into("<h", t, ADDR_PRESENT_PWM, round(u[k] * cfg.pwm_full_scale))
            struct.pack_into("<h", t, ADDR_PRESENT_CURRENT,
                             int(np.clip(round(reading.current[k] / cfg.current_unit),
                                         -32768, 32767)))
            struct.pack_into("<i", t, ADDR_PRESENT_VELOCITY,
                             int(round(horn_rpm[k] / cfg.velocity_unit)))
        if self.hardware_error_after and self.pwm_steps == self.hardware_error_after:
            first = self.tables[self.ids[0]]
            first[ADDR_HARDWARE_ERROR] = HARDWARE_OVERLOAD
            first[ADDR_TORQUE_ENABLE] = 0
            self._trace(f"HARDWARE ERROR {self.ids[0]}")

    # ------------------------------------------------------------------ protocol
    def feed(self, data: bytes) -> bytes:
        """Bytes received; returns the status packets answering every complete packet."""
        self._buf += data
        buf = self._buf
        out = bytearray()
        while True:
            start = buf.find(HEADER)
            if start < 0:
                del buf[: max(0, len(buf) - 3)]  # keep a possible partial header
                break
            del buf[:start]
            if len(buf) < 7:
                break
            length = struct.unpack_from("<H", buf, 5)[0]
            if length < 3 or length > MAX_PACKET:
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                break
            raw = bytes(buf[:total])
            del buf[:total]
            out += self._handle(raw)
        return bytes(out)

    def _status(self, dxl_id: int, error: int, params: bytes = b"") -> bytes:
        if self.tables.get(dxl_id, b"\x00" * TABLE_SIZE)[ADDR_HARDWARE_ERROR]:
            error |= ERRBIT_ALERT
        self.replies += 1
        return self.faults.apply(self.replies, packet(dxl_id, INST_STATUS,
                                                      bytes([error]) + params))

    def _handle(self, raw: bytes) -> bytes:
        dxl_id = raw[4]
        if crc16(raw[:-2]) != struct.unpack_from("<H", raw, len(raw) - 2)[0]:
            self.crc_errors += 1
            return self._status(dxl_id, ERR_CRC) if dxl_id in self.tables else b""
        self._last_instruction = self.clock()
        body = unstuff(raw[7:-2])
        instruction, params = body[0], body[1:]
        if dxl_id != BROADCAST_ID and dxl_id not in self.tables:
            return b""  # another device's packet
        if instruction == INST_PING:
            targets = self.ids if dxl_id == BROADCAST_ID else (dxl_id,)
            return b"".join(self._status(i, 0, bytes(self.tables[i][0:2])
                                         + bytes([self.tables[i][ADDR_FIRMWARE]]))
                            for i in targets)
        if instruction == INST_SYNC_READ and dxl_id == BROADCAST_ID and len(params) >= 4:
            address, size = struct.unpack_from("<HH", params)
            return b"".join(self._read(i, address, size) for i in params[4:]
                            if i in self.tables)
        if instruction == INST_SYNC_WRITE and dxl_id == BROADCAST_ID and len(params) >= 4:
            address, size = struct.unpack_from("<HH", params)
            entries = params[4:]
            for k in range(0, len(entries) - size, size + 1):
                if entries[k] in self.tables:
                    self._write(entries[k], address, entries[k + 1: k + 1 + size])
            if address == ADDR_GOAL_PWM:
                self._advance()
            return b""
        if dxl_id == BROADCAST_ID:
            return b""
        if instruction == INST_READ and len(params) == 4:
            address, size = struct.unpack_from("<HH", params)
            return self._read(dxl_id, address, size)
        if instruction == INST_WRITE and len(params) >= 3:
            address = struct.unpack_from("<H", params)[0]
            error = self._write(dxl_id, address, params[2:])
            if address == ADDR_GOAL_PWM and not error:
                self._advance()
            return self._status(dxl_id, error)
        return self._status(dxl_id, ERR_INSTRUCTION)

    def _read(self, dxl_id: int, address: int, size: int) -> bytes:
        if address + size > TABLE_SIZE or size == 0:
            return self._status(dxl_id, ERR_DATA_RANGE)
        return self._status(dxl_id, 0, bytes(self.tables[dxl_id][address: address + size]))

    def _write(self, dxl_id: int, address: int, data: bytes) -> int:
        """Apply a write; returns the status error code (0: done)."""
        t = self.tables[dxl_id]
        if WRITABLE.get(address) != len(data):
            return ERR_ACCESS if address not in WRITABLE else ERR_DATA_LENGTH
        value = int.from_bytes(data, "little", signed=address == ADDR_GOAL_PWM)
        if address < EEPROM_END and t[ADDR_TORQUE_ENABLE]:
            return ERR_ACCESS
        if address == ADDR_OPERATING_MODE and value not in OPERATING_MODES:
            return ERR_DATA_RANGE
        if address == ADDR_PWM_LIMIT and value > self.config.pwm_full_scale:
            return ERR_DATA_RANGE
        if address == ADDR_TORQUE_ENABLE:
            if value not in (0, 1):
                return ERR_DATA_RANGE
            if value and t[ADDR_HARDWARE_ERROR]:
                return ERR_ACCESS  # a hardware error keeps the torque off until a reboot
            if value != t[ADDR_TORQUE_ENABLE]:
                self._trace(f"TORQUE {dxl_id} {value}")
        if address == ADDR_BUS_WATCHDOG and value > 127:
            return ERR_DATA_RANGE
        if address == ADDR_GOAL_PWM:
            if t[ADDR_BUS_WATCHDOG] == 0xFF:
                return ERR_ACCESS
            if abs(value) > struct.unpack_from("<H", t, ADDR_PWM_LIMIT)[0]:
                return ERR_DATA_LIMIT
        t[address: address + len(data)] = data
        return 0

    def tick(self) -> None:
        """Apply the bus watchdog of every servo with torque on."""
        silent_for = self.clock() - self._last_instruction
        for i in self.ids:
            t = self.tables[i]
            units = t[ADDR_BUS_WATCHDOG]
            if t[ADDR_TORQUE_ENABLE] and 0 < units <= 127 \
                    and silent_for > units * BUS_WATCHDOG_UNIT:
                t[ADDR_BUS_WATCHDOG] = 0xFF
                struct.pack_into("<h", t, ADDR_GOAL_PWM, 0)
                struct.pack_into("<h", t, ADDR_PRESENT_PWM, 0)
                self._trace(f"WATCHDOG {i}")

    def _trace(self, text: str) -> None:
        if self.trace is not None:
            self.trace.write(f"{self.clock():.6f} {text}\n")
            self.trace.flush()


def serve_dynamixel(
    n_motors: int = 1,
    load: str | Sequence[str] = "air",
    seed: int | None = None,
    *,
    ids: Sequence[int] | None = None,
    latency_cycles: int = 0,
    cycle_time: float = 0.033,
    params: MotorParams | None = None,
    config: DynamixelConfig | None = None,
    faults: EmulatorFaults | None = None,
    trace: TextIO | None = None,
    out: TextIO | None = None,
) -> int:
    """Serve emulated Dynamixel servos until SIGTERM/SIGINT: print the device path as the
    first line of ``out`` (stdout), then answer Protocol 2.0. ``ids`` defaults to 1..n_motors.
    Returns the number of Goal PWM instructions served."""
    engine = DynamixelEmulator(
        ids if ids is not None else tuple(range(1, n_motors + 1)), load, seed,
        params=(params or MotorParams()).replace(cycle_time=cycle_time),
        latency_cycles=latency_cycles,
        config=config, faults=faults, trace=trace)
    serve_emulator(engine, out)
    return engine.pwm_steps
