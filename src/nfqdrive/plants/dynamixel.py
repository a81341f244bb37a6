"""ROBOTIS Dynamixel servos in PWM control mode as a Plant, through the ``dynamixel-sdk`` library.

Protocol 2.0, X-series control table. Per cycle: one Sync Write of Goal PWM(100) to every
servo (no reply), then one Sync Read of Present PWM(124), Present Current(126) and Present
Velocity(128) (8 bytes per servo). At connect, per servo: Ping, Torque Enable(64) off, Bus
Watchdog(98) cleared, Operating Mode(11) = 16 (PWM, read back), PWM Limit(36), Goal PWM 0,
Torque Enable on, Bus Watchdog armed, so that a servo stops on its own when the host falls
silent. ``close()`` sets Goal PWM 0 and torque off.

Fault mapping: a status packet missing, truncated or failing its CRC (after one re-read of a
corrupt one) is a :class:`~nfqdrive.plants.drivers.DriverTimeout` (a ``TimeoutError``: the
runtime's watchdog), a failed port a :class:`~nfqdrive.plants.drivers.DriverLost`, a status
packet with the alert bit a :class:`~nfqdrive.plants.drivers.DriverFault` (the servo's
Hardware Error Status is read into the message). Every error path first tries Goal PWM 0.
Units and setup: ``docs/drivers.md``.
"""

from __future__ import annotations

import logging
import math
import select
import termios
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from nfqdrive.plants.drivers import (
    DriverLink,
    DriverLost,
    DriverSetupError,
    check_positive,
    import_vendor,
)
from nfqdrive.plants.protocol import Reading, check_amplifier_input

log = logging.getLogger("nfqdrive.dynamixel")

# X-series control table (Protocol 2.0): address, size in bytes.
ADDR_MODEL_NUMBER = 0  # 2
ADDR_OPERATING_MODE = 11  # 1, EEPROM
ADDR_PWM_LIMIT = 36  # 2, EEPROM
ADDR_TORQUE_ENABLE = 64  # 1
ADDR_HARDWARE_ERROR = 70  # 1
ADDR_BUS_WATCHDOG = 98  # 1, unit 20 ms, 0 off/clear, -1 (255) tripped
ADDR_GOAL_PWM = 100  # 2, signed
ADDR_PRESENT_PWM = 124  # 2, signed
ADDR_PRESENT_CURRENT = 126  # 2, signed
ADDR_PRESENT_VELOCITY = 128  # 4, signed
READ_START = ADDR_PRESENT_PWM
READ_LENGTH = 8
"""Present PWM, Present Current and Present Velocity in one read."""
OPERATING_MODE_PWM = 16
BUS_WATCHDOG_UNIT = 0.020
"""s per unit of Bus Watchdog(98)."""
ERRBIT_ALERT = 0x80
"""Status-packet error bit: the servo has a hardware error (see Hardware Error Status)."""
HARDWARE_ERRORS = {
    0x01: "input voltage",
    0x04: "overheating",
    0x08: "motor encoder",
    0x10: "electrical shock",
    0x20: "overload",
}
"""Hardware Error Status(70) bits of the X series."""


@dataclass(frozen=True)
class DynamixelConfig:
    """How a Dynamixel's units map onto the wheel (the JSON driver config, ``docs/drivers.md``).

    The defaults are the X series' units (XM430/XH430/XM540: Present Current 2.69 mA; the
    XL330/XC330 have 1 mA, the XL430 reports load instead of current) with the wheel on the
    horn.
    """

    gear_ratio: float = 1.0
    """Servo-horn revolutions per wheel revolution (1: the wheel sits on the horn)."""
    wheel_radius: float | None = None
    """Wheel radius, m; recorded with the run for platform models (speed stays angular)."""
    velocity_unit: float = 0.229
    """Present Velocity(128) resolution, rev/min at the horn per unit."""
    current_unit: float = 0.00269
    """Present Current(126) resolution, A per unit."""
    pwm_full_scale: int = 885
    """Goal PWM(100) at 100 % duty (X series: 885)."""
    pwm_limit: float = 1.0
    """Largest |u| allowed, fraction of full scale; written to PWM Limit(36) at connect and
    applied to u before sending (the servo refuses a Goal PWM beyond it)."""
    bus_watchdog: float = 0.1
    """The servo stops when no instruction arrives for this long while torque is on, s
    (multiples of 0.02 up to 2.54; 0 leaves it off)."""
    baudrate: int = 57_600
    """Bus baud rate the servos are set to (X-series factory default 57600)."""

    def __post_init__(self) -> None:
        owner = "DynamixelConfig"
        for name in ("gear_ratio", "velocity_unit", "current_unit"):
            check_positive(owner, name, getattr(self, name))
        if self.wheel_radius is not None:
            check_positive(owner, "wheel_radius", self.wheel_radius)
        if not 1 <= self.pwm_full_scale <= 32767:
            raise ValueError(f"{owner}.pwm_full_scale must be 1..32767, got "
                             f"{self.pwm_full_scale}")
        if not (0 < self.pwm_limit <= 1):
            raise ValueError(f"{owner}.pwm_limit must be in (0, 1], got {self.pwm_limit}")
        units = self.bus_watchdog / BUS_WATCHDOG_UNIT
        if not (0 <= round(units) <= 127 and abs(units - round(units)) < 1e-6):
            raise ValueError(f"{owner}.bus_watchdog must be 0 to 2.54 s in steps of 0.02, got "
                             f"{self.bus_watchdog}")
        if self.baudrate <= 0:
            raise ValueError(f"{owner}.baudrate must be > 0, got {self.baudrate}")

    @property
    def pwm_limit_units(self) -> int:
        """PWM Limit(36) value."""
        return int(round(self.pwm_limit * self.pwm_full_scale))

    @property
    def bus_watchdog_units(self) -> int:
        """Bus Watchdog(98) value."""
        return int(round(self.bus_watchdog / BUS_WATCHDOG_UNIT))

    def goal_pwm(self, u: np.ndarray) -> list[int]:
        """Goal PWM values for normalised inputs ``u`` (already within the PWM limit)."""
        raw = np.rint(np.asarray(u, dtype=float) * self.pwm_full_scale).astype(int)
        return np.clip(raw, -self.pwm_limit_units, self.pwm_limit_units).tolist()

    def wheel_speed(self, raw: np.ndarray) -> np.ndarray:
        """Wheel speed, rad/s, from Present Velocity values."""
        horn = np.asarray(raw, dtype=float) * self.velocity_unit * (2.0 * math.pi / 60.0)
        return horn / self.gear_ratio

    def current(self, raw: np.ndarray) -> np.ndarray:
        """Current, A, from Present Current values."""
        return np.asarray(raw, dtype=float) * self.current_unit


def signed(value: int, bits: int) -> int:
    """Two's-complement reading of an unsigned ``bits``-wide register value."""
    return value - (1 << bits) if value & (1 << (bits - 1)) else value


def _port_handler_class(sdk: Any) -> type:
    class TimedPortHandler(sdk.PortHandler):
        """The SDK's port with the plant's reply timeout and a blocking wait.

        The SDK allows 2 x 16 ms (a USB adapter's default latency timer) + 2 ms for any
        reply, longer than a 33 ms cycle, and polls the port in a busy loop; this one waits
        in ``select`` for at most the plant's timeout.
        """

        reply_timeout_ms = 10.0

        def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 - SDK name
            self.packet_start_time = self.getCurrentTime()
            self.packet_timeout = self.tx_time_per_byte * packet_length + self.reply_timeout_ms

        def readPort(self, length: int) -> bytes:  # noqa: N802 - SDK name
            remaining = self.packet_timeout - self.getTimeSinceStart()
            if remaining > 0:
                select.select([self.ser.fileno()], [], [], remaining / 1000.0)
            return self.ser.read(length)

    return TimedPortHandler


class DynamixelPlant(DriverLink):
    """Dynamixel servos (Protocol 2.0, X series) in PWM mode, as a
    :class:`~nfqdrive.plants.Plant`.

    Args:
        port: Serial device of the bus adapter (U2D2: ``/dev/ttyUSB0``), or the path
            ``nfqdrive sim-board --protocol dynamixel`` prints.
        ids: Servo IDs, one motor each, in motor order.
        config: Units and safety settings (:class:`DynamixelConfig`).
        cycle_time: Control cycle, s.
        timeout: Longest wait for one status packet, s; ``None``: a quarter of the cycle.

    Connects on construction (see the module docstring). ``step(u)`` writes Goal PWM to all
    servos and reads their PWM, current and velocity; ``stop()`` writes Goal PWM 0;
    ``close()`` also turns the torque off and closes the port (also on leaving ``with``).
    """

    _log = log
    _device = "Dynamixel"

    def __init__(
        self,
        port: str,
        ids: tuple[int, ...] | list[int] = (1,),
        config: DynamixelConfig | None = None,
        cycle_time: float = 0.033,
        timeout: float | None = None,
    ) -> None:
        self._init_link(port, cycle_time, timeout)
        self.config = config if config is not None else DynamixelConfig()
        self.ids = tuple(int(i) for i in ids)
        if not self.ids or len(set(self.ids)) != len(self.ids):
            raise ValueError(f"DynamixelPlant needs distinct servo IDs, got {list(ids)}")
        for i in self.ids:
            if not 0 <= i <= 252:
                raise ValueError(f"Dynamixel ID {i} is outside 0..252")
        self.n_motors = len(self.ids)
        self.models: dict[int, int] = {}
        """Model number per ID (from Ping)."""
        self.firmware: dict[int, int] = {}
        """Firmware version per ID (from Ping)."""
        self.applied_pwm = np.zeros(self.n_motors, dtype=int)
        """Present PWM per servo in the last reading (what the servo applies)."""
        self._last_io = -math.inf

        sdk = import_vendor("dynamixel_sdk", "dynamixel-sdk", "Dynamixel")
        import serial  # a dependency of dynamixel-sdk and of nfqdrive

        self._sdk = sdk
        self._port_errors = (serial.SerialException, OSError, termios.error)
        self._ph = sdk.PacketHandler(2.0)
        self._port = _port_handler_class(sdk)(port)
        self._port.reply_timeout_ms = 1e3 * self.timeout
        try:
            opened = self._port.openPort() and self._port.setBaudRate(self.config.baudrate)
        except self._port_errors as exc:
            raise DriverLost(f"{port}: cannot open the serial port ({exc})") from None
        if not opened:
            raise DriverSetupError(f"{port}: the Dynamixel SDK does not support "
                                   f"{self.config.baudrate} baud")
        self._closed = False
        try:
            self._connect()
        except Exception:
            self._close_port()
            raise

    # --------------------------------------------------------------- Plant protocol
    def reset(self, *, seed: int | None = None) -> Reading:
        """Goal PWM 0, re-arm the bus watchdog and return the reading of a zero-duty cycle.
        ``seed`` is ignored (real hardware has none; the emulator takes ``--seed``)."""
        self._check_open()
        self._rearm_watchdog()
        return self.step(np.zeros(self.n_motors))

    def step(self, u: Any) -> Reading:
        """Write Goal PWM for ``u`` (normalised; clipped to +-pwm_limit and counted) to every
        servo and return the reading (wheel speed rad/s, current A).

        Raises:
            DriverTimeout: A status packet missing or corrupt (Goal PWM 0 was sent).
            DriverFault: A servo reports a hardware error (Goal PWM 0 was sent).
            DriverLost: The port failed.
        """
        self._check_open()
        arr = check_amplifier_input(u, self.n_motors)
        limit = self.config.pwm_limit
        outside = (arr < -limit) | (arr > limit)
        if outside.any():
            self.counters.clipped_inputs += int(outside.sum())
            arr = np.clip(arr, -limit, limit)
        if (self.config.bus_watchdog
                and time.monotonic() - self._last_io > 0.8 * self.config.bus_watchdog):
            # The servo may have stopped on its watchdog (Goal PWM then is read-only).
            self.counters.watchdog_rearms += 1
            self._rearm_watchdog()
        self._write_goal(self.config.goal_pwm(arr))
        values = self._read_present()
        self.applied_pwm = values[:, 0]
        self.counters.steps += 1
        return Reading(current=self.config.current(values[:, 1]),
                       speed=self.config.wheel_speed(values[:, 2]))

    # --------------------------------------------------------------- extras
    def stop(self) -> None:
        """Goal PWM 0 on every servo (torque stays on, so the motors are driven to 0)."""
        self._check_open()
        self.counters.stops_sent += 1
        self._write_goal([0] * self.n_motors)

    def close(self) -> None:
        """Goal PWM 0 and torque off on every servo (best effort), then close the port; safe
        to call twice."""
        if self._closed:
            return
        try:
            self.stop()
            for i in self.ids:
                self._write(i, ADDR_TORQUE_ENABLE, 1, 0, "Torque Enable")
        except Exception as exc:  # the port may be gone; closing must still happen
            self._note(f"stop at close failed: {exc}")
        self._close_port()

    def describe(self) -> dict[str, Any]:
        """A JSON-able description of the plant (for run records)."""
        return {"class": "DynamixelPlant", "port": self.port, "ids": list(self.ids),
                "n_motors": self.n_motors,
                "models": {str(i): m for i, m in self.models.items()},
                "firmware": {str(i): v for i, v in self.firmware.items()},
                "config": asdict(self.config)}

    def __repr__(self) -> str:
        return f"DynamixelPlant({self.port!r}, ids={list(self.ids)})"

    # --------------------------------------------------------------- internals
    def _sdk_call(self, fn: Any, *args: Any) -> Any:
        """An SDK call with port failures mapped onto DriverLost."""
        try:
            result = fn(self._port, *args)
        except self._port_errors as exc:
            self._port.is_using = False  # the SDK leaves the port marked busy
            self._lost(str(exc))
        self._last_io = time.monotonic()
        return result

    def _connect(self) -> None:
        sdk = self._sdk
        for i in self.ids:
            model, result, error = self._sdk_call(self._ph.ping, i)
            if result != sdk.COMM_SUCCESS:
                raise DriverSetupError(
                    f"{self.port}: no Dynamixel with ID {i} answers at {self.config.baudrate} "
                    f"baud ({self._ph.getTxRxResult(result)})")
            self.models[i] = int(model)
            version, result, _ = self._sdk_call(self._ph.read1ByteTxRx, i, 6)
            self.firmware[i] = int(version) if result == sdk.COMM_SUCCESS else -1
        for i in self.ids:
            self._write(i, ADDR_TORQUE_ENABLE, 1, 0, "Torque Enable")
            if self.config.bus_watchdog:  # firmware before v38 has no Bus Watchdog
                self._write(i, ADDR_BUS_WATCHDOG, 1, 0, "Bus Watchdog")
            self._write(i, ADDR_OPERATING_MODE, 1, OPERATING_MODE_PWM, "Operating Mode")
            mode, result, _ = self._sdk_call(self._ph.read1ByteTxRx, i, ADDR_OPERATING_MODE)
            if result != sdk.COMM_SUCCESS or mode != OPERATING_MODE_PWM:
                raise DriverSetupError(f"{self.port}: Dynamixel {i} did not take Operating "
                                       f"Mode {OPERATING_MODE_PWM} (PWM), reads {mode}")
            self._write(i, ADDR_PWM_LIMIT, 2, self.config.pwm_limit_units, "PWM Limit")
            self._write(i, ADDR_GOAL_PWM, 2, 0, "Goal PWM")
            self._write(i, ADDR_TORQUE_ENABLE, 1, 1, "Torque Enable")
        self._rearm_watchdog()

    def _write(self, dxl_id: int, address: int, size: int, value: int, name: str) -> None:
        fn = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx}[size]
        result, error = self._sdk_call(fn, dxl_id, address, value & ((1 << 8 * size) - 1))
        if result != self._sdk.COMM_SUCCESS:
            self._timeout(f"no valid status to the write of {name}({address}) = {value} on "
                          f"ID {dxl_id} ({self._ph.getTxRxResult(result)})")
        if error:
            self.counters.device_errors += 1
            self._check_alert(dxl_id, error)
            raise DriverSetupError(f"{self.port}: Dynamixel {dxl_id} refused {name}({address})"
                                   f" = {value}: {self._ph.getRxPacketError(error)}")

    def _rearm_watchdog(self) -> None:
        self._write_goal([0] * self.n_motors)
        if not self.config.bus_watchdog:
            return
        for i in self.ids:
            self._write(i, ADDR_BUS_WATCHDOG, 1, 0, "Bus Watchdog")  # clears a tripped one
            self._write(i, ADDR_BUS_WATCHDOG, 1, self.config.bus_watchdog_units,
                        "Bus Watchdog")

    def _send_goal(self, goal: list[int]) -> int:
        param: list[int] = []
        for i, value in zip(self.ids, goal, strict=True):
            v = value & 0xFFFF
            param += [i, v & 0xFF, v >> 8]
        return self._sdk_call(self._ph.syncWriteTxOnly, ADDR_GOAL_PWM, 2, param, len(param))

    def _write_goal(self, goal: list[int]) -> None:
        result = self._send_goal(goal)
        if result != self._sdk.COMM_SUCCESS:
            self._timeout(f"Sync Write of Goal PWM failed ({self._ph.getTxRxResult(result)})")

    def _read_present(self) -> np.ndarray:
        """(n, 3) Present PWM, Present Current, Present Velocity (signed register values)."""
        sdk = self._sdk
        ids = list(self.ids)
        result = self._sdk_call(self._ph.syncReadTx, READ_START, READ_LENGTH, ids, len(ids),
                                False)
        if result != sdk.COMM_SUCCESS:
            self._timeout(f"Sync Read could not be sent ({self._ph.getTxRxResult(result)})")
        # Every status packet of the Sync Read is received before any re-read, so that no
        # late packet of this read can be taken for the answer to the next request.
        replies = [self._receive(i) for i in ids]
        values = np.zeros((self.n_motors, 3), dtype=np.int64)
        for k, i in enumerate(ids):
            reply = replies[k]
            if reply is None:
                # One re-read of a corrupt reply: reading does not change the servo's state.
                self.counters.retries += 1
                data, result, err = self._sdk_call(self._ph.readTxRx, i, READ_START,
                                                   READ_LENGTH)
                if result != sdk.COMM_SUCCESS:
                    self._timeout(f"no valid status from ID {i} after a CRC error "
                                  f"({self._ph.getTxRxResult(result)})")
                reply = (err, list(data))
            error, data = reply
            if error:
                self.counters.device_errors += 1
                self._check_alert(i, error)
                self._note(f"ID {i}: {self._ph.getRxPacketError(error)}")
            values[k] = (
                signed(data[0] | data[1] << 8, 16),
                signed(data[2] | data[3] << 8, 16),
                signed(data[4] | data[5] << 8 | data[6] << 16 | data[7] << 24, 32),
            )
        return values

    def _receive(self, dxl_id: int) -> tuple[int, list[int]] | None:
        """(error byte, data) of the status packet of ``dxl_id`` in a Sync Read, or None if
        it failed its CRC; silence or a truncated packet raises DriverTimeout."""
        sdk = self._sdk
        while True:
            pkt, result = self._sdk_call(self._ph.rxPacket, False)
            if result != sdk.COMM_SUCCESS or pkt[4] == dxl_id:
                break
        if result == sdk.COMM_SUCCESS:
            return int(pkt[8]), list(pkt[9:9 + READ_LENGTH])
        if result == sdk.COMM_RX_CORRUPT and len(pkt) >= 11 + READ_LENGTH:
            self.counters.crc_errors += 1
            self._note(f"CRC error in the status packet of ID {dxl_id}")
            return None
        if result == sdk.COMM_RX_CORRUPT:
            self.counters.truncated += 1
        self._timeout(f"no valid status from ID {dxl_id} in the Sync Read "
                      f"({self._ph.getTxRxResult(result)})")
        return None  # unreachable: _timeout raises

    def _check_alert(self, dxl_id: int, error: int) -> None:
        if not error & ERRBIT_ALERT:
            return
        status, result, _ = self._sdk_call(self._ph.read1ByteTxRx, dxl_id, ADDR_HARDWARE_ERROR)
        names = [n for bit, n in HARDWARE_ERRORS.items() if status & bit] \
            if result == self._sdk.COMM_SUCCESS else ["unread"]
        self._fault(f"Dynamixel {dxl_id} reports a hardware error (Hardware Error Status "
                    f"0x{status:02X}: {', '.join(names) or 'unknown'}; it turned its torque off)")

    def _stop_quietly(self) -> None:
        self.counters.stops_sent += 1
        try:
            self._send_goal([0] * self.n_motors)
        except Exception as exc:  # best effort: the servo's bus watchdog remains
            log.debug("%s: Goal PWM 0 after a fault failed: %s", self.port, exc)

    def _close_port(self) -> None:
        self._closed = True
        try:
            self._port.closePort()
        except Exception:  # closing a vanished device may fail; nothing left to do
            pass
