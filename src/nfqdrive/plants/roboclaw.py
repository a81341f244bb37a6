"""A Basicmicro RoboClaw (brushed DC, packet serial) as a Plant, through the ``basicmicro`` library.

Per cycle and RoboClaw address: Duty M1M2 (command 34, duty in +-32767), Read Encoder Counters
(78) and Read Motor Currents (49, 10 mA units). Speed is the encoder count difference over the
cycle divided by the cycle time, converted to wheel rad/s with the config's encoder resolution
and gear ratio, as the project's simulator measures it. At connect the plant reads the firmware
version (21) and status (90), commands duty 0 and sets the RoboClaw's serial timeout (14, read
back with 15), so that the motors stop on their own when the host falls silent.

Fault mapping: a reply missing or failing its CRC after the library's retry is a
:class:`~nfqdrive.plants.drivers.DriverTimeout` (a ``TimeoutError``: the runtime's watchdog),
a failed port a :class:`~nfqdrive.plants.drivers.DriverLost`; every error path first tries to
command duty 0. Units and setup: ``docs/drivers.md``.
"""

from __future__ import annotations

import logging
import math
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

log = logging.getLogger("nfqdrive.roboclaw")

DUTY_FULL_SCALE = 32767
"""RoboClaw duty at 100 % (commands 32-34)."""
CURRENT_UNIT = 0.01
"""A per unit of Read Motor Currents (49): 10 mA."""
SERIAL_TIMEOUT_UNIT = 0.1
"""s per unit of Set Serial Timeout (14)."""
STATUS_ERROR_MASK = 0x0000FFFF
"""Status (90) bits that are errors on current firmware (the upper half are warnings)."""

# Reply lengths (payload + CRC16) of the commands the plant uses, to tell CRC errors from silence.
_REPLY_ACK = 1
_REPLY_ENCODERS = 4 + 4 + 2
_REPLY_CURRENTS = 2 + 2 + 2
_REPLY_TIMEOUT = 1 + 2
_REPLY_STATUS = 4 + 2


@dataclass(frozen=True)
class RoboClawConfig:
    """How a RoboClaw's units map onto the wheel (the JSON driver config, ``docs/drivers.md``).

    The defaults describe the project's simulated drive (what the emulator serves): a
    500-line encoder on the motor and a 4.8:1 gear. A JSON file must state
    ``encoder_counts`` and ``gear_ratio``: defaults there would silently mis-scale a real
    motor's speed.
    """

    REQUIRED_IN_FILE = ("encoder_counts", "gear_ratio")

    encoder_counts: int = 2000
    """Encoder counts per revolution of the shaft the encoder sits on, after the RoboClaw's
    x4 quadrature decoding (a 500-line encoder gives 2000)."""
    gear_ratio: float = 4.8
    """Encoder-shaft revolutions per wheel revolution (the gearbox ratio when the encoder is
    on the motor, 1 when it is on the wheel)."""
    wheel_radius: float | None = None
    """Wheel radius, m; recorded with the run for platform models (speed stays angular)."""
    motors: int | None = None
    """Motors driven, taken as M1, M2 of the first address, then of the next; ``None``: every
    channel (two per address). Unused channels are held at duty 0."""
    serial_timeout: float = 0.1
    """The RoboClaw stops both motors when no packet arrives for this long, s (0.1 to 25.5 in
    steps of 0.1); written at connect."""
    baudrate: int = 38_400
    """Packet-serial baud rate the RoboClaw is set to (its factory default 38400; USB ports
    ignore it)."""
    current_sign_from_duty: bool = True
    """RoboClaw reports current magnitudes: give each the sign of the duty sent, so that the
    current is signed like the torque as every nfqdrive plant reports it (a braking motor
    then shows the wrong sign). ``false`` passes the device's value through."""

    def __post_init__(self) -> None:
        owner = "RoboClawConfig"
        if self.encoder_counts < 1:
            raise ValueError(f"{owner}.encoder_counts must be >= 1, got {self.encoder_counts}")
        check_positive(owner, "gear_ratio", self.gear_ratio)
        if self.wheel_radius is not None:
            check_positive(owner, "wheel_radius", self.wheel_radius)
        if self.motors is not None and self.motors < 1:
            raise ValueError(f"{owner}.motors must be >= 1, got {self.motors}")
        units = self.serial_timeout / SERIAL_TIMEOUT_UNIT
        if not (1 <= round(units) <= 255 and abs(units - round(units)) < 1e-6):
            raise ValueError(f"{owner}.serial_timeout must be 0.1 to 25.5 s in steps of 0.1 "
                             f"(0 would disable the stop), got {self.serial_timeout}")
        if self.baudrate <= 0:
            raise ValueError(f"{owner}.baudrate must be > 0, got {self.baudrate}")

    @property
    def counts_per_wheel_rad(self) -> float:
        """Encoder counts per radian of the wheel."""
        return self.encoder_counts * self.gear_ratio / (2.0 * math.pi)

    def wheel_speed(self, delta_counts: np.ndarray, interval: float) -> np.ndarray:
        """Wheel speed, rad/s, from encoder counts gained over ``interval`` s."""
        return np.asarray(delta_counts, dtype=float) / self.counts_per_wheel_rad / interval

    @staticmethod
    def duty(u: np.ndarray) -> list[int]:
        """RoboClaw duty (+-32767) for normalised inputs ``u`` in [-1, 1]."""
        return np.rint(np.asarray(u, dtype=float) * DUTY_FULL_SCALE).astype(int).tolist()

    def current(self, raw: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Current, A, from Read Motor Currents values and the inputs sent."""
        amps = np.asarray(raw, dtype=float) * CURRENT_UNIT
        if self.current_sign_from_duty:
            amps = np.abs(amps) * np.where(np.asarray(u) < 0, -1.0, 1.0)
        return amps


def count_delta(new: int, old: int) -> int:
    """Signed difference of two 32-bit encoder counters (wrap-around safe)."""
    return ((new - old + 2**31) % 2**32) - 2**31


class _Link:
    """The library's pyserial port, watched.

    ``basicmicro`` retries a request and reports a timeout both when the reply failed its CRC
    and when nothing came, and it turns port failures into the same timeout. This wrapper
    records, per attempt, the bytes received and any port error, so that the plant can count
    CRC errors and tell a lost device from a silent one.
    """

    def __init__(self, ser: Any, port_errors: tuple[type[BaseException], ...]) -> None:
        self._ser = ser
        self._port_errors = port_errors
        self.attempts: list[int] = []
        self.error: BaseException | None = None
        self._reading = True

    def begin(self) -> None:
        self.attempts = []
        self._reading = True

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ser, name)

    def write(self, data: bytes) -> int | None:
        if self._reading:  # a write after reads starts a new request attempt
            self.attempts.append(0)
            self._reading = False
        try:
            return self._ser.write(data)
        except self._port_errors as exc:
            self.error = exc
            raise

    def read(self, size: int = 1) -> bytes:
        self._reading = True
        try:
            data = self._ser.read(size)
        except self._port_errors as exc:
            self.error = exc
            raise
        if self.attempts:
            self.attempts[-1] += len(data)
        return data

    def flushInput(self) -> None:  # noqa: N802 - the name basicmicro calls
        try:
            self._ser.reset_input_buffer()
        except self._port_errors as exc:
            self.error = exc
            raise

    reset_input_buffer = flushInput


class RoboClawPlant(DriverLink):
    """One or more RoboClaws on one packet-serial port, as a :class:`~nfqdrive.plants.Plant`.

    Args:
        port: Serial device (``/dev/ttyACM0`` for the RoboClaw's USB port, a USB-TTL adapter,
            or the path ``nfqdrive sim-board --protocol roboclaw`` prints).
        addresses: Packet-serial addresses (0x80..0x87); two motors each.
        config: Units and safety settings (:class:`RoboClawConfig`).
        cycle_time: Control cycle, s; the speed is counts gained per cycle over this time, so
            run the loop paced at this period (the runtime does) on real hardware.
        timeout: Longest wait for one reply attempt, s; ``None``: a quarter of the cycle. The
            library tries each request twice, so a silent device raises after about twice
            this.

    Connects on construction (see the module docstring). ``step(u)`` sends the duty of every
    motor, then reads encoders and currents; ``stop()`` commands duty 0; ``close()`` stops
    and closes the port (also on leaving a ``with`` block).
    """

    _log = log
    _device = "RoboClaw"

    def __init__(
        self,
        port: str,
        addresses: tuple[int, ...] | list[int] = (0x80,),
        config: RoboClawConfig | None = None,
        cycle_time: float = 0.033,
        timeout: float | None = None,
    ) -> None:
        self._init_link(port, cycle_time, timeout)
        self.config = config if config is not None else RoboClawConfig()
        self.addresses = tuple(int(a) for a in addresses)
        if not self.addresses:
            raise ValueError("RoboClawPlant needs at least one address")
        for a in self.addresses:
            if not 0x80 <= a <= 0x87:
                raise ValueError(f"RoboClaw address {a} is outside 128..135 (0x80..0x87)")
        channels = 2 * len(self.addresses)
        self.n_motors = self.config.motors if self.config.motors is not None else channels
        if self.n_motors > channels:
            raise ValueError(f"RoboClawConfig.motors is {self.n_motors}, but "
                             f"{len(self.addresses)} address(es) have {channels} channels")
        self.firmware: dict[int, str] = {}
        """Firmware version string per address (Read Firmware Version, 21)."""
        self.status: dict[int, int] = {}
        """Status word per address at connect (Read Status, 90)."""
        self._u_sent = np.zeros(channels)
        self._counts: list[int] | None = None

        bm = import_vendor("basicmicro", "basicmicro", "RoboClaw")
        import serial  # a dependency of basicmicro and of nfqdrive
        from basicmicro.exceptions import BasicmicroError

        self._bm_errors: tuple[type[BaseException], ...] = (BasicmicroError,)
        self._dev = bm.Basicmicro(port, self.config.baudrate, retries=2)
        if not self._dev.Open():
            raise DriverLost(f"{port}: cannot open the serial port (absent, or in use)")
        # The library opens with a 1 s read timeout; a cycle needs replies within the cycle.
        self._dev._port.timeout = self.timeout
        self._link = _Link(self._dev._port, (serial.SerialException, OSError, termios.error))
        self._dev._port = self._link
        self._closed = False
        try:
            self._connect()
        except Exception:
            self._close_port()
            raise

    # --------------------------------------------------------------- Plant protocol
    def reset(self, *, seed: int | None = None) -> Reading:
        """Command duty 0, re-arm the serial timeout, take the encoder baseline, wait one
        cycle and return the reading of a zero-duty cycle. ``seed`` is ignored (real hardware
        has none; the emulator takes ``--seed``)."""
        self._check_open()
        self.stop()
        for a in self.addresses:
            self._set_serial_timeout(a)
        self._counts = self._read_counts()
        time.sleep(self.cycle_time)  # so that the first count difference spans a cycle
        return self.step(np.zeros(self.n_motors))

    def step(self, u: Any) -> Reading:
        """Send duty ``u`` (normalised, clipped to [-1, 1] and counted) to every motor and
        return the reading (wheel speed rad/s, current A).

        Raises:
            DriverTimeout: A reply missing or corrupt after the retry (duty 0 was tried).
            DriverLost: The port failed.
        """
        self._check_open()
        arr = check_amplifier_input(u, self.n_motors)
        outside = (arr < -1.0) | (arr > 1.0)
        if outside.any():
            self.counters.clipped_inputs += int(outside.sum())
            arr = np.clip(arr, -1.0, 1.0)
        channels = np.zeros(2 * len(self.addresses))
        channels[: self.n_motors] = arr
        self._send_duty(channels)
        counts = self._read_counts()
        raw_current = []
        for a in self.addresses:
            _, c1, c2 = self._call("Read Motor Currents", self._dev.ReadCurrents, a,
                                   reply=_REPLY_CURRENTS)
            raw_current += [c1, c2]
        if self._counts is None:
            delta = np.zeros(len(counts))
        else:
            delta = np.array([count_delta(n, o) for n, o in zip(counts, self._counts,
                                                                 strict=True)])
        self._counts = counts
        n = self.n_motors
        self.counters.steps += 1
        return Reading(
            current=self.config.current(np.array(raw_current[:n]), arr),
            speed=self.config.wheel_speed(delta[:n], self.cycle_time),
        )

    # --------------------------------------------------------------- extras
    def stop(self) -> None:
        """Command duty 0 on every channel of every address."""
        self._check_open()
        self.counters.stops_sent += 1
        self._send_duty(np.zeros(2 * len(self.addresses)))

    def close(self) -> None:
        """Command duty 0 (best effort) and close the port; safe to call twice."""
        if self._closed:
            return
        try:
            self.stop()
        except Exception as exc:  # the port may be gone; closing must still happen
            self._note(f"duty 0 at close failed: {exc}")
        self._close_port()

    def describe(self) -> dict[str, Any]:
        """A JSON-able description of the plant (for run records)."""
        return {"class": "RoboClawPlant", "port": self.port,
                "addresses": list(self.addresses), "n_motors": self.n_motors,
                "firmware": {str(a): v for a, v in self.firmware.items()},
                "status": {str(a): f"0x{s:08X}" for a, s in self.status.items()},
                "config": asdict(self.config)}

    def __repr__(self) -> str:
        return f"RoboClawPlant({self.port!r}, addresses={list(self.addresses)})"

    # --------------------------------------------------------------- internals
    def _connect(self) -> None:
        for a in self.addresses:
            self._link.begin()
            ok, version = self._dev.ReadVersion(a)
            if self._link.error is not None:
                self._lost(f"read failed at connect: {self._link.error}")
            if not ok:
                raise DriverSetupError(
                    f"{self.port}: no RoboClaw answers at address 0x{a:02X} (packet serial "
                    f"mode? {self.config.baudrate} baud? that address?)")
            self.firmware[a] = version.strip()
        self.stop()
        for a in self.addresses:
            self._set_serial_timeout(a)
            _, got = self._call("Read Serial Timeout", self._dev.GetTimeout, a,
                                reply=_REPLY_TIMEOUT)
            if abs(got - self.config.serial_timeout) > 1e-6:
                raise DriverSetupError(f"{self.port}: RoboClaw 0x{a:02X} kept serial timeout "
                                       f"{got} s, {self.config.serial_timeout} s was set")
            _, status = self._call("Read Status", self._dev.ReadError, a, reply=_REPLY_STATUS)
            self.status[a] = status
            if status & STATUS_ERROR_MASK:
                log.warning("%s: RoboClaw 0x%02X reports status 0x%08X (an error: the motors "
                            "may not move; see the RoboClaw manual, command 90)", self.port, a,
                            status)

    def _set_serial_timeout(self, address: int) -> None:
        # basicmicro sends int(seconds * 10), which truncates 0.3 s to 2 units: hand it the
        # middle of the wanted unit so that the truncation lands on it.
        units = round(self.config.serial_timeout / SERIAL_TIMEOUT_UNIT)
        self._call("Set Serial Timeout", self._dev.SetTimeout, address,
                   (units + 0.5) * SERIAL_TIMEOUT_UNIT, reply=_REPLY_ACK)

    def _send_duty(self, channels: np.ndarray) -> None:
        duty = RoboClawConfig.duty(channels)
        for i, a in enumerate(self.addresses):
            self._call("Duty M1M2", self._dev.DutyM1M2, a, duty[2 * i], duty[2 * i + 1],
                       reply=_REPLY_ACK)
        self._u_sent = channels

    def _read_counts(self) -> list[int]:
        counts: list[int] = []
        for a in self.addresses:
            _, e1, e2 = self._call("Read Encoder Counters", self._dev.GetEncoders, a,
                                   reply=_REPLY_ENCODERS)
            counts += [e1, e2]
        return counts

    def _call(self, what: str, fn: Any, address: int, *args: Any, reply: int) -> Any:
        """One library request; CRC errors and retries counted, faults mapped."""
        self._link.begin()
        try:
            result = fn(address, *args)
        except self._bm_errors:
            result = None
        except self._link._port_errors as exc:  # raised past the library
            self._link.error = self._link.error or exc
            result = None
        attempts = self._link.attempts
        failed = attempts[:-1] if self._succeeded(result) else attempts
        self.counters.retries += max(0, len(attempts) - 1)
        self.counters.crc_errors += sum(1 for n in failed if n >= reply > 1)
        self.counters.truncated += sum(1 for n in failed if 0 < n < reply)
        if self._link.error is not None:
            self._lost(f"{what}: {self._link.error}")
        if not self._succeeded(result):
            self._timeout(f"no valid reply to {what} from 0x{address:02X} "
                          f"({len(attempts)} tries of {1e3 * self.timeout:.1f} ms)")
        return result

    @staticmethod
    def _succeeded(result: Any) -> bool:
        if isinstance(result, tuple):
            return bool(result) and bool(result[0])
        return bool(result)

    def _stop_quietly(self) -> None:
        duty = RoboClawConfig.duty(np.zeros(2))
        self.counters.stops_sent += 1
        for a in self.addresses:
            self._link.begin()
            try:
                self._dev.DutyM1M2(a, *duty)
            except Exception as exc:  # best effort: the motor's own serial timeout remains
                log.debug("%s: duty 0 after a fault failed: %s", self.port, exc)
            if self._link.error is not None:
                return

    def _close_port(self) -> None:
        self._closed = True
        try:
            self._dev.close()
        except Exception:  # closing a vanished device may fail; nothing left to do
            pass
