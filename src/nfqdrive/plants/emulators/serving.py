"""Serving a byte-stream device emulator on a pseudo-terminal: in a thread, or until a signal."""

from __future__ import annotations

import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TextIO

from nfqdrive.plants.sim_board import PtyThread, open_pty


@dataclass(frozen=True)
class EmulatorFaults:
    """Deliberate misbehaviour of an emulated device, to test a host's error handling.

    Replies are counted from 1 over the emulator's life; 0 disables each fault.
    """

    drop_every: int = 0
    """Send nothing instead of every N-th reply (the host times out)."""
    corrupt_every: int = 0
    """Flip the CRC of every N-th reply."""
    truncate_every: int = 0
    """Send only the first half of every N-th reply."""
    delay: float = 0.0
    """Wait this long before every reply, s."""

    def __post_init__(self) -> None:
        for name in ("drop_every", "corrupt_every", "truncate_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"EmulatorFaults.{name} must be >= 0")
        if not self.delay >= 0:
            raise ValueError(f"EmulatorFaults.delay must be >= 0 s, got {self.delay}")

    def apply(self, index: int, reply: bytes) -> bytes:
        """The reply as sent when it is the ``index``-th (from 1); CRC in the last 2 bytes."""
        if self.drop_every and index % self.drop_every == 0:
            return b""
        if self.corrupt_every and index % self.corrupt_every == 0:
            reply = reply[:-1] + bytes([reply[-1] ^ 0x5A])
        if self.truncate_every and index % self.truncate_every == 0:
            reply = reply[: len(reply) // 2]
        return reply


class StreamEngine(Protocol):
    """What a served emulator implements."""

    faults: EmulatorFaults
    silent: bool

    def feed(self, data: bytes) -> bytes:
        """Take received bytes; return the bytes to send back (possibly none)."""
        ...

    def tick(self) -> None:
        """Apply wall-clock behaviour (device watchdogs); called regularly."""
        ...


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            select.select([], [fd], [], 0.01)


def serve_fd(engine: StreamEngine, fd: int, should_stop: Callable[[], bool],
             poll: float = 0.01) -> None:
    """Answer bytes arriving on ``fd`` until ``should_stop()``."""
    while not should_stop():
        try:
            ready, _, _ = select.select([fd], [], [], poll)
        except (InterruptedError, ValueError, OSError):
            if should_stop():
                return
            continue
        engine.tick()
        if not ready:
            continue
        try:
            chunk = os.read(fd, 4096)
        except OSError:
            # no client has the terminal open right now; wait for one
            time.sleep(poll)
            continue
        reply = engine.feed(chunk)
        if reply and not engine.silent:
            if engine.faults.delay:
                time.sleep(engine.faults.delay)
            try:
                _write_all(fd, reply)
            except OSError:
                continue


class EmulatorThread(PtyThread):
    """An emulator served on its own pseudo-terminal from a background thread
    (:class:`~nfqdrive.plants.sim_board.PtyThread`); ``unplug()`` is its ``close()``."""

    def __init__(self, engine: StreamEngine) -> None:
        self.engine = engine
        super().__init__(lambda fd, stopped: serve_fd(engine, fd, stopped),
                         type(engine).__name__)

    def unplug(self) -> None:
        """Stop serving and close both ends of the terminal, as a pulled USB cable would."""
        self.close()


def serve_emulator(engine: StreamEngine, out: TextIO | None = None) -> None:
    """Serve ``engine`` until SIGTERM/SIGINT: print the device path as the first line of
    ``out`` (stdout), then answer whatever arrives."""
    out = out if out is not None else sys.stdout
    master, slave, path = open_pty()
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        out.write(path + "\n")
        out.flush()
        # The slave stays open here so that the terminal survives clients coming and going.
        serve_fd(engine, master, stop.is_set)
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
        os.close(master)
        os.close(slave)
