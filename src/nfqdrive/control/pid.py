"""Vectorised discrete PID speed controller with anti-windup, and its integrating-action variant.

The baseline the learned controller is judged against (``notes/evaluation.md``, "Baselines,
fairly"). One :class:`PID` drives ``n`` motors at once, with one gain set or one per motor, at
the plant's cycle time, through the same call protocol as the NFQ controller
(:class:`~nfqdrive.control.base.SpeedController`). The law reads like simple-pid's ``PID``
(integrate, clamp, derivative on the measurement), but on arrays: simple-pid is one scalar
controller per instance (wall-clock dt by default) with no derivative filter, feedforward or
rate-limited actuator, and a Python loop over 1 000 instances would cost more than the plant.

Per motor and cycle k (reading y_k in rad/s, target r_k in rad/s, cycle time T in s)::

    e_k = r_k - y_k
    d_k = a d_{k-1} - kd (1 - a) (y_k - y_{k-1}) / T        a = Tf / (Tf + T)
    b_k = ff(r_k) + kp e_k + d_k
    I_k = I_{k-1} + ki T e_k                                  (limited by anti-windup)
    u_k = actuator(clip(b_k + I_k, low_k, high_k))            low/high: [u_min, u_max]

- Derivative on the measurement, not the error: a set-point step gives no derivative kick.
  ``Tf`` is a first-order low-pass (backward Euler) against the 0.3 rad/s speed noise.
- Anti-windup by conditional integration (default, no parameter to tune): the integrator
  moves by ki T e_k only as far as keeps b_k + I_k inside [low_k, high_k]; an integrator
  already past the limit (because b_k jumped) is kept, not pulled back. Freezing the whole
  step whenever it would saturate is the textbook variant, but it stalls a PI whose single
  step ki T e already exceeds the headroom at large errors. ``"back-calculation"`` (I gains
  (T/Tt)(u - v) per cycle, tracking time Tt) and ``"none"`` (for comparison) are available.
- Bumpless start: on the first call the integrator is set to u0 - ff(y_0), so with zero
  error the first output is exactly the input the motor was holding, and with a feedforward
  map a set-point change still moves u by ff(r_0) - ff(y_0) at once.
- :class:`IntegratingPID` may only move u by the paper's integrating actions dU per cycle
  (u_k = u_{k-1} + dU, dU from the task's set): the desired output is rate-limited (this is
  what anti-windup sees) and then rounded to the nearest reachable u_{k-1} + dU. The
  difference from :class:`PID` is the actuator handicap the learned controller works under.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from nfqdrive.control.base import as_motor_vector, check_call
from nfqdrive.control.task import SpeedTaskConfig
from nfqdrive.plants.protocol import Reading

#: Anti-windup schemes :class:`PID` implements.
ANTI_WINDUP = ("conditional", "back-calculation", "none")

#: Maps target speeds (n,) rad/s to amplifier inputs (n,) normalised: static feedforward.
FeedforwardMap = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class PIDGains:
    """One PID gain set. u is the normalised amplifier input (dimensionless, [-1, 1]).

    Raises ValueError for NaN, infinite or negative values, and for all-zero gains.
    """

    kp: float
    """Proportional gain, u per rad/s of speed error (>= 0)."""
    ki: float = 0.0
    """Integral gain, u per (rad/s x s) = per rad of accumulated error (>= 0)."""
    kd: float = 0.0
    """Derivative gain on the measured speed, u per rad/s^2 = s per rad/s (>= 0)."""
    derivative_filter: float = 0.0
    """Time constant Tf of the first-order low-pass on the derivative, s (>= 0; 0 = none)."""
    feedforward: bool = False
    """Add the static feedforward ff(target) (the PID's ``feedforward_map``) to the output."""

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "derivative_filter"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
                raise ValueError(f"PIDGains.{name} must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"PIDGains.{name} must be finite and >= 0, got {value}")
        if not isinstance(self.feedforward, bool | np.bool_):
            raise ValueError(f"PIDGains.feedforward must be True or False, got "
                             f"{self.feedforward!r}")
        if self.kp == 0.0 and self.ki == 0.0 and self.kd == 0.0:
            raise ValueError("PIDGains: kp, ki and kd are all 0; the controller would do "
                             "nothing but hold its first output")

    def to_dict(self) -> dict:
        """JSON-able dict of the fields."""
        return {k: (bool(v) if k == "feedforward" else float(v)) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> PIDGains:
        """Inverse of :meth:`to_dict`."""
        return cls(**data)


class InverseSteadyState:
    """Feedforward from a steady-state curve: the input that holds a speed, by interpolation.

    Args:
        u: Amplifier inputs, normalised, increasing.
        speed: Steady-state speed of each input, rad/s (non-decreasing, as fig. 4's curves).

    The curve is flat at 0 rad/s inside the dead zone and below breakaway; there the inverse is
    taken as u = 0, and every other speed maps to the smallest |u| that reaches it, so the map
    is monotonic and odd for a symmetric curve. Speeds beyond the curve map to its end inputs.
    """

    def __init__(self, u: np.ndarray, speed: np.ndarray) -> None:
        u = np.asarray(u, dtype=float)
        speed = np.asarray(speed, dtype=float)
        if u.ndim != 1 or u.shape != speed.shape or u.size < 2:
            raise ValueError("u and speed must be 1-D arrays of equal length >= 2")
        if np.any(np.diff(u) <= 0.0) or np.any(np.diff(speed) < -1e-9):
            raise ValueError("need increasing u and a non-decreasing steady-state speed")
        pos = speed > 0.0
        neg = speed < 0.0
        # smallest |u| for each speed: first occurrence going outwards from u = 0
        pos_speed, pos_first = np.unique(speed[pos], return_index=True)
        neg_speed, neg_last = np.unique(-speed[neg][::-1], return_index=True)
        self._speed = np.concatenate([-neg_speed[::-1], [0.0], pos_speed])
        self._u = np.concatenate([u[neg][::-1][neg_last][::-1], [0.0], u[pos][pos_first]])

    def __call__(self, speed: np.ndarray) -> np.ndarray:
        """Input (normalised) whose steady-state speed is ``speed`` (rad/s)."""
        return np.interp(np.asarray(speed, dtype=float), self._speed, self._u)


class PID:
    """Discrete PID speed controller for ``n`` motors (see the module docstring for the law).

    Construct, ``reset(u0)``, then call once per cycle with the reading and the targets.

    Args:
        gains: One :class:`PIDGains` for every motor, or one per motor (the length must then
            equal the number of motors at ``reset``); lets a tuner try many gain sets in one
            vectorised rollout.
        cycle_time: Seconds between calls, T (the paper: 0.033 s).
        u_min: Lower output limit, normalised.
        u_max: Upper output limit, normalised.
        feedforward_map: Target speed (rad/s) -> input, used where ``gains.feedforward``.
        anti_windup: One of :data:`ANTI_WINDUP`.
        tracking_time: Tt of back-calculation, s (> 0); ignored by the other schemes.

    Attributes:
        integral: Integrator state per motor, normalised input units (I above).
        last_desired: Desired output v per motor at the last call, before the actuator.
    """

    def __init__(
        self,
        gains: PIDGains | Sequence[PIDGains],
        *,
        cycle_time: float = 0.033,
        u_min: float = -1.0,
        u_max: float = 1.0,
        feedforward_map: FeedforwardMap | None = None,
        anti_windup: str = "conditional",
        tracking_time: float = 0.1,
    ) -> None:
        gain_list = [gains] if isinstance(gains, PIDGains) else list(gains)
        if not gain_list or not all(isinstance(g, PIDGains) for g in gain_list):
            raise ValueError("gains must be a PIDGains or a non-empty sequence of them")
        if not (cycle_time > 0.0 and math.isfinite(cycle_time)):
            raise ValueError(f"cycle_time must be a finite number of seconds > 0, got "
                             f"{cycle_time}")
        if not -1.0 <= u_min < u_max <= 1.0:
            raise ValueError(f"need -1 <= u_min < u_max <= 1, got {u_min}, {u_max}")
        if anti_windup not in ANTI_WINDUP:
            raise ValueError(f"anti_windup must be one of {ANTI_WINDUP}, got {anti_windup!r}")
        if not (tracking_time > 0.0 and math.isfinite(tracking_time)):
            raise ValueError(f"tracking_time must be finite and > 0 s, got {tracking_time}")
        if any(g.feedforward for g in gain_list) and feedforward_map is None:
            raise ValueError("gains ask for feedforward but no feedforward_map was given")
        self.gains = gains
        self.cycle_time = float(cycle_time)
        self.u_min = float(u_min)
        self.u_max = float(u_max)
        self.feedforward_map = feedforward_map
        self.anti_windup = anti_windup
        self.tracking_time = float(tracking_time)
        self._gain_list = gain_list
        self._per_motor = not isinstance(gains, PIDGains)
        self.integral = np.zeros(0)
        self.last_desired = np.zeros(0)
        self._u = np.zeros(0)
        self._first = True

    def _gain_arrays(self, n: int) -> None:
        if self._per_motor and len(self._gain_list) != n:
            raise ValueError(f"{len(self._gain_list)} gain sets for {n} motors")
        rows = self._gain_list if self._per_motor else self._gain_list * n
        self._kp = np.array([g.kp for g in rows])
        self._ki = np.array([g.ki for g in rows])
        self._kd = np.array([g.kd for g in rows])
        tf = np.array([g.derivative_filter for g in rows])
        self._alpha = tf / (tf + self.cycle_time)
        self._ff = np.array([g.feedforward for g in rows], dtype=bool)

    def reset(self, u0: np.ndarray) -> None:
        """Start a run for ``len(u0)`` motors currently holding input ``u0`` (normalised)."""
        u0 = np.atleast_1d(np.asarray(u0, dtype=float))
        self._u = np.clip(as_motor_vector(u0, u0.size, "u0"), self.u_min, self.u_max)
        n = self._u.size
        self._gain_arrays(n)
        self.integral = np.zeros(n)
        self.last_desired = self._u.copy()
        self._derivative = np.zeros(n)
        self._previous_speed = np.zeros(n)
        self._first = True

    def _feedforward(self, speed: np.ndarray) -> np.ndarray:
        if not self._ff.any():
            return np.zeros_like(speed)
        return np.where(self._ff, self.feedforward_map(speed), 0.0)

    def _range(self) -> tuple[np.ndarray | float, np.ndarray | float]:
        """Lowest and highest output the actuator can give this cycle (what anti-windup sees)."""
        return self.u_min, self.u_max

    def _realise(self, limited: np.ndarray) -> np.ndarray:
        """The input actually applied for a limited output (the plain PID applies it)."""
        return limited

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        """The next amplifier input u per motor (normalised) from the reading and targets."""
        n = self._u.size
        target = check_call(reading, target, n)
        speed = reading.speed
        if self._first:
            self.integral = self._u - self._feedforward(speed)
            self._previous_speed = speed.copy()
            self._first = False
        error = target - speed
        slope = (speed - self._previous_speed) / self.cycle_time
        self._derivative = (self._alpha * self._derivative
                            - self._kd * (1.0 - self._alpha) * slope)
        self._previous_speed = speed.copy()
        base = self._feedforward(target) + self._kp * error + self._derivative
        step = self._ki * self.cycle_time * error
        low, high = self._range()
        if self.anti_windup == "conditional":
            # Integrate only as far as the limit: freezing on any step that would saturate
            # stalls a PI whose single step ki T e already exceeds the headroom (large errors);
            # an integrator already past the limit is kept, not pulled back.
            up = np.maximum(self.integral, np.minimum(self.integral + step, high - base))
            down = np.minimum(self.integral, np.maximum(self.integral + step, low - base))
            self.integral = np.where(step > 0.0, up, np.where(step < 0.0, down, self.integral))
            desired = base + self.integral
        else:
            desired = base + self.integral + step
            self.integral = self.integral + step
            if self.anti_windup == "back-calculation":
                self.integral += (self.cycle_time / self.tracking_time
                                  * (np.clip(desired, low, high) - desired))
        self.last_desired = desired
        self._u = self._realise(np.clip(desired, low, high))
        return self._u.copy()


class IntegratingPID(PID):
    """A PID that may only change u by the task's integrating actions: u_k = u_{k-1} + dU.

    The desired output is limited to the range the actions can reach in one cycle (what
    anti-windup sees) and rounded to the nearest reachable clip(u_{k-1} + dU, u_min, u_max);
    ties go to the smaller |dU|. Only the PID's actuator differs from :class:`PID`.

    Args:
        gains: As :class:`PID`.
        task: The speed task whose ``action_values`` and U limits apply (default: the
            paper's).
        **kwargs: Further :class:`PID` arguments (``u_min``/``u_max`` come from the task).
    """

    def __init__(self, gains: PIDGains | Sequence[PIDGains],
                 task: SpeedTaskConfig | None = None, **kwargs) -> None:
        task = task if task is not None else SpeedTaskConfig()
        super().__init__(gains, u_min=task.u_min, u_max=task.u_max, **kwargs)
        order = np.argsort(np.abs(np.asarray(task.action_values)), kind="stable")
        self.action_values = np.asarray(task.action_values, dtype=float)[order]

    def _range(self) -> tuple[np.ndarray, np.ndarray]:
        low = np.maximum(self._u + self.action_values.min(), self.u_min)
        high = np.minimum(self._u + self.action_values.max(), self.u_max)
        return low, high

    def _realise(self, limited: np.ndarray) -> np.ndarray:
        reachable = np.clip(self._u[:, None] + self.action_values[None, :],
                            self.u_min, self.u_max)
        # argmin takes the first minimum: the actions are sorted by |dU|
        best = np.abs(reachable - limited[:, None]).argmin(axis=1)
        return reachable[np.arange(self._u.size), best]
