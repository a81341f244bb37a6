"""Motor drivers a user already owns (RoboClaw, Dynamixel) as Plants: errors, configs, specs.

The driver plants (:class:`~nfqdrive.plants.roboclaw.RoboClawPlant`,
:class:`~nfqdrive.plants.dynamixel.DynamixelPlant`) talk to their devices through the vendors'
own Python libraries, which are an optional extra (``pip install 'nfqdrive[drivers]'``).
This module holds what both share and needs no vendor library: the exceptions that map every
I/O fault onto the runtime's handling, the JSON config loader, and the parser of ``--plant``
specs (:func:`open_driver_plant`). Full documentation: ``docs/drivers.md``.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import math
import types
import typing
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("nfqdrive.drivers")

INSTALL_HINT = "pip install 'nfqdrive[drivers]'"
"""What to run when a vendor library is missing."""

DRIVER_KINDS = ("roboclaw", "dynamixel")
"""The ``--plant`` prefixes :func:`open_driver_plant` understands."""


# --------------------------------------------------------------------------- errors
class DriverError(RuntimeError):
    """Base class of every error a driver plant raises."""


class DriverTimeout(DriverError, TimeoutError):
    """No valid reply in time (silence, CRC errors, truncated replies). A ``TimeoutError``:
    the runtime's watchdog zeroes the next input and ends the run after repeated trips."""


class DriverLost(DriverError, ConnectionError):
    """The port failed or vanished (unplugged adapter, closed emulator); the run stops."""


class DriverFault(DriverError):
    """The device reports a hardware fault (overload, over-temperature, ...); the run stops."""


class DriverSetupError(DriverError):
    """Connecting failed: no device answers, or it refused the safety settings."""


class MissingDriverLibrary(ImportError):
    """The vendor library of a driver plant is not installed."""


def import_vendor(module: str, distribution: str, device: str) -> types.ModuleType:
    """Import a vendor library or raise :class:`MissingDriverLibrary` with the install hint."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDriverLibrary(
            f"{device} support needs the {distribution} library: {INSTALL_HINT}") from None


@dataclass
class DriverCounters:
    """Running counts of what happened on a driver's link (state, not configuration)."""

    steps: int = 0
    """Cycles completed (every exchange of the cycle answered)."""
    retries: int = 0
    """Requests sent again after a bad or missing reply (within one cycle)."""
    crc_errors: int = 0
    """Replies that arrived complete but failed their CRC check."""
    truncated: int = 0
    """Replies cut short (some bytes, then silence)."""
    timeouts: int = 0
    """Cycles that raised :class:`DriverTimeout`."""
    device_errors: int = 0
    """Status replies in which the device reported an error."""
    clipped_inputs: int = 0
    """Amplifier inputs outside the allowed range clipped before sending."""
    stops_sent: int = 0
    """Zero-duty commands sent by stop(), close() and error paths."""
    watchdog_rearms: int = 0
    """Device-side watchdogs re-armed because the host had been silent too long."""
    device_lost: int = 0
    """Times the port failed on read or write."""

    @property
    def requests(self) -> int:
        """Cycles completed, under the name run reports use for SerialPlant's counters."""
        return self.steps

    def as_dict(self) -> dict[str, int]:
        """The counts as a plain dict."""
        return asdict(self)

    def problems(self) -> dict[str, int]:
        """Only the non-zero fault counts."""
        skip = {"steps", "stops_sent"}
        return {k: v for k, v in asdict(self).items() if v and k not in skip}


class DriverLink:
    """What both driver plants share on their link: its timing and state
    (:meth:`_init_link`), and how a fault is met: noted (``last_problem`` and the plant
    module's log), counted, answered with a best-effort duty 0 where the link may still carry
    it, and raised as the error the runtime handles. A plant using it sets ``_log`` and
    ``_device`` (its name in messages) and defines ``_stop_quietly`` (one best-effort stop,
    never raising) and ``close``."""

    _log: logging.Logger
    _device: str

    def _init_link(self, port: str, cycle_time: float, timeout: float | None) -> None:
        """Check and set ``port``, ``cycle_time`` (s) and ``timeout`` (s, default a quarter
        of the cycle), fresh counters and no problem yet; the link counts as closed until the
        plant opens it."""
        if not (math.isfinite(cycle_time) and cycle_time > 0):
            raise ValueError(f"cycle_time must be > 0 s, got {cycle_time}")
        self.port = port
        self.cycle_time = float(cycle_time)
        self.timeout = float(timeout) if timeout is not None else 0.25 * self.cycle_time
        if not (math.isfinite(self.timeout) and self.timeout > 0):
            raise ValueError(f"timeout must be > 0 s, got {timeout}")
        self.counters = DriverCounters()
        self.last_problem: str | None = None
        """The most recent fault on the link, as text (None while all is well)."""
        self._closed = True

    def _stop_quietly(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> typing.Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise DriverLost(f"{self.port}: the {self._device} plant is closed")

    def _note(self, text: str) -> None:
        self.last_problem = text
        self._log.warning("%s: %s", self.port, text)

    def _lost(self, text: str) -> None:
        self.counters.device_lost += 1
        self._note(f"device lost ({text})")
        raise DriverLost(f"{self.port}: {text}")

    def _timeout(self, text: str) -> None:
        self.counters.timeouts += 1
        self._note(text)
        self._stop_quietly()
        raise DriverTimeout(f"{self.port}: {text}")

    def _fault(self, text: str) -> None:
        self._note(text)
        self._stop_quietly()
        raise DriverFault(f"{self.port}: {text}")


# --------------------------------------------------------------------------- configs
def check_positive(owner: str, name: str, value: float) -> None:
    """One-line ValueError unless ``value`` is finite and > 0."""
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{owner}.{name} must be finite and > 0, got {value!r}")


def _type_ok(value: Any, hint: Any) -> bool:
    if hint is type(None):
        return value is None
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return any(_type_ok(value, h) for h in typing.get_args(hint))
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    return True


def _type_name(hint: Any) -> str:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_type_name(h) for h in typing.get_args(hint))
    return {type(None): "null", float: "number", int: "integer", bool: "true/false",
            str: "string"}.get(hint, str(hint))


def config_from_dict(cls: type, data: Any, source: str = "config") -> Any:
    """An instance of the frozen config dataclass ``cls`` from a JSON-like dict.

    Unknown fields, wrong types and out-of-range values raise a one-line ``ValueError``
    that names ``source`` and the field. Integers are accepted where numbers are expected.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: must be a JSON object of fields, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{source}: unknown field {unknown[0]!r} (known fields: "
                         f"{', '.join(known)})")
    missing = [f.name for f in dataclasses.fields(cls)
               if f.name in getattr(cls, "REQUIRED_IN_FILE", ()) and f.name not in data]
    if missing:
        raise ValueError(f"{source}: field {missing[0]!r} is required")
    values = {}
    for name, value in data.items():
        if not _type_ok(value, hints[name]):
            raise ValueError(f"{source}: field {name!r} must be {_type_name(hints[name])}, "
                             f"got {value!r}")
        values[name] = float(value) if hints[name] is float else value
    try:
        return cls(**values)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_config(cls: type, path: str | Path) -> Any:
    """Read a driver config (a JSON object) from ``path``; see :func:`config_from_dict`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read driver config ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    return config_from_dict(cls, data, str(path))


# --------------------------------------------------------------------------- specs
