"""The load estimate: current per unit of speed change, from the momentum balance of each cycle.

Over one control cycle of T seconds the wheel obeys ``J (w_t - w_(t-1)) = T (k I_t - tau)``
with ``I_t`` the cycle-mean armature current (A), ``k`` the torque per ampere and ``tau`` the
friction and load torque. So the current above what holding the speed draws, per unit of the
speed change, is ``I_t - I_held = (J / (k T)) (w_t - w_(t-1))``: a drive's inertia in units a
controller measures (A per rad/s of change in one cycle) without knowing k, J or T. A free
wheel reads its rotor's small inertia, a wheel that moves a robot the robot's share of it.

Unlike the speed change of one cycle, the estimate stays put while a speed is held: only the
cycles whose speed changes by at least :data:`CHANGE_BANDS` bands update it (exponentially
weighted least squares through the origin, each such cycle's weight its squared change, older
ones fading by :data:`FORGETTING` per informative cycle); the cycles in between update the
held current instead, one per direction of travel, since friction and load torque change sign
with the speed. Before the first informative cycle after ``reset`` the estimate is the prior,
weighted as one change of one band.

Every computation here is elementwise over motors, and a non-finite reading (a lost one) leaves
the memory as it was and makes the next reading's change unknown (not informative).
"""

from __future__ import annotations

import numpy as np

#: A cycle informs the estimate when its speed changes by at least this many bands; smaller
#: changes are too close to the speed reading's noise and update the held current instead.
CHANGE_BANDS = 0.4
#: Weight kept by the earlier informative cycles at each new one (about 20 of them count).
FORGETTING = 0.95
#: Weight kept by the held current's earlier cycles at each held cycle (about 10 count).
HELD_SMOOTHING = 0.9


class LoadEstimator:
    """The load estimate of ``n`` motors, updated once per reading (see the module docstring).

    Args:
        prior: The estimate before the first informative cycle, A per rad/s of speed change
            per cycle (a learned controller's: the mean over the drives it learned on).
        band: The task's band, rad/s: it scales the informative change and the prior's weight.
    """

    def __init__(self, prior: float, band: float) -> None:
        if not (np.isfinite(prior) and prior >= 0.0):
            raise ValueError(f"the load estimate's prior must be finite and >= 0 A per rad/s, "
                             f"got {prior!r}")
        if not (np.isfinite(band) and band > 0.0):
            raise ValueError(f"band must be > 0 rad/s, got {band!r}")
        self.prior, self.band = float(prior), float(band)
        self.reset(0)

    def reset(self, n_motors: int) -> None:
        """Forget every reading: ``n_motors`` motors at the prior."""
        weight = self.band ** 2
        self._change_square = np.full(n_motors, weight)  # sum of weighted (dw)^2, (rad/s)^2
        self._current_change = np.full(n_motors, self.prior * weight)  # sum of dI dw, A rad/s
        self._held = np.zeros((2, n_motors))  # held current per direction, A
        self._previous = np.full(n_motors, np.nan)  # speed at the last reading, rad/s

    def __call__(self, current: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """Take one reading (current A, speed rad/s, shape (n,)); the estimate after it, A per
        rad/s of speed change per cycle, shape (n,)."""
        current = np.asarray(current, dtype=float)
        speed = np.asarray(speed, dtype=float)
        change = speed - self._previous
        known = np.isfinite(change) & np.isfinite(current)
        informs = known & (np.abs(change) >= CHANGE_BANDS * self.band)
        held = known & ~informs
        side = (speed + self._previous < 0.0).astype(np.intp)  # 1: travelling backwards
        motors = np.arange(speed.size)
        before = self._held[side, motors]
        self._held[side, motors] = np.where(
            held, HELD_SMOOTHING * before + (1.0 - HELD_SMOOTHING) * current, before)
        excess = np.where(informs, current - before, 0.0)
        moved = np.where(informs, change, 0.0)
        keep = np.where(informs, FORGETTING, 1.0)
        self._current_change = keep * self._current_change + excess * moved
        self._change_square = keep * self._change_square + moved * moved
        self._previous = np.where(np.isfinite(speed), speed, np.nan)
        return self._current_change / self._change_square


def load_estimates(current: np.ndarray, speed: np.ndarray, prior: float,
                   band: float) -> np.ndarray:
    """The estimate a :class:`LoadEstimator` reset at the first row gives after each row of a
    run's readings (current A, speed rad/s, shape (T, n)), shape (T, n)."""
    current = np.atleast_2d(np.asarray(current, dtype=float))
    speed = np.atleast_2d(np.asarray(speed, dtype=float))
    if current.shape != speed.shape:
        raise ValueError(f"current {current.shape} and speed {speed.shape} readings differ in "
                         "shape")
    estimator = LoadEstimator(prior, band)
    estimator.reset(speed.shape[1])
    return np.array([estimator(i, w) for i, w in zip(current, speed, strict=True)]).reshape(
        speed.shape)
