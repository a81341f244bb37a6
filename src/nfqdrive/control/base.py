"""The call protocol every speed controller follows (NFQ, PID, replayed sequences)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from nfqdrive.plants.protocol import Reading


@runtime_checkable
class SpeedController(Protocol):
    """A speed controller for ``n_motors`` motors at once, called once per control cycle.

    Like simple-pid's ``PID``: construct with its limits, ``reset`` before a run, then call it
    every cycle with the latest reading and the target speeds; it returns the amplifier input to
    hold for the next cycle.
    """

    def reset(self, u0: np.ndarray) -> None:
        """Start a run for ``len(u0)`` motors whose amplifier input is currently ``u0``
        (normalised, [-1, 1]); the first output continues from it (bumpless start)."""
        ...

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        """Amplifier input u (normalised, [-1, 1], shape ``(n_motors,)``) for the next cycle,
        from the reading (A, rad/s) and target wheel speeds (rad/s, shape ``(n_motors,)``)."""
        ...


def as_motor_vector(value: object, n_motors: int, name: str) -> np.ndarray:
    """``value`` broadcast to a finite float vector of shape (n_motors,), or a ValueError."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n_motors, float(arr))
    if arr.shape != (n_motors,):
        raise ValueError(f"{name} must have shape ({n_motors},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def check_call(reading: Reading, target: object, n_motors: int) -> np.ndarray:
    """Validate one controller call: the reading has the motors the controller was reset for,
    and the targets (rad/s) broadcast to a finite (n_motors,) vector, which is returned."""
    if reading.n_motors != n_motors:
        raise ValueError(f"reading has {reading.n_motors} motors, controller was reset "
                         f"for {n_motors}")
    return as_motor_vector(target, n_motors, "target")
