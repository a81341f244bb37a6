"""The speed-control task of the paper's section II: state (I, U, E, w), actions dU, eq. (2).

This module is the only place that knows the paper's cost function (eq. 2) and the state's
layout. The state's first input carries the load: the paper's armature current I, or -- for
one controller over several loads -- the load estimate (:mod:`nfqdrive.control.load_estimate`:
the current per unit of speed change, the drive's inertia as the controller measures it) or
the last cycle's speed change w_t - w_{t-1}. At a given (U, w) the current alone is the same on
every load (the armature equation); set against the speed change it is the load's inertia
(docs/motors.md, pooled loads).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from nfqdrive.control.load_estimate import LoadEstimator, load_estimates
from nfqdrive.plants.protocol import Reading

#: Names and units of the state columns, in order (the paper's layout).
STATE_NAMES = ("current", "u", "error", "speed")
STATE_UNITS = ("A", "normalised", "rad/s", "rad/s")
#: The state's first input for each :attr:`SpeedTaskConfig.load_signal`: (name, unit, meaning).
LOAD_SIGNALS = {
    "current": ("current", "A", "measured armature current I"),
    "speed_change": ("speed_change", "rad/s per cycle",
                     "speed change since the last cycle, compressed beyond one band: "
                     "band * asinh((w_t - w_(t-1)) / band)"),
    "load_estimate": ("load_estimate", "A per rad/s per cycle",
                      "the load estimate (current per unit of speed change over a cycle, "
                      "load_estimate.py) less the task's load_prior"),
}

#: The load signal of one controller learned over several loads: the load estimate tells them
#: apart while a speed is held, where the current alone cannot (docs/motors.md).
POOLED_LOAD_SIGNAL = "load_estimate"


def compress_speed_change(change: np.ndarray | float, band: float) -> np.ndarray:
    """The speed-change input (rad/s per cycle) for a raw change ``w_t - w_(t-1)`` (rad/s per
    cycle) and the task's band (rad/s): ``band * asinh(change / band)``, the change itself up
    to about one band per cycle and growing with its logarithm beyond. Loaded wheels change by
    a few bands per cycle and a free one by tens at a step in U; scaled linearly by the largest,
    the loaded drives' changes would shrink to a sliver of the network's input range."""
    return band * np.arcsinh(np.asarray(change, dtype=float) / band)


@dataclass(frozen=True)
class SpeedTaskConfig:
    """The speed-control task (paper section II), shared by learning, control and evaluation:
    the integrating actions, the band and eq. (2)'s cost. How targets are drawn and how long
    episodes last belong to the learning recipe (:mod:`nfqdrive.learning.recipe`)."""

    action_values: tuple[float, ...] = (-0.3, -0.1, -0.01, 0.0, 0.01, 0.1, 0.3)
    """Integrating actions dU (normalised amplifier input per cycle); U_t = clip(U_{t-1} + dU)."""
    band: float = 5.0
    """Tolerance delta of eq. (2), rad/s: no cost while |w_d - w| < band."""
    step_cost: float = 0.01
    """Cost c of eq. (2) for one cycle outside the band (small, so Q fits a sigmoid's range)."""
    u_min: float = -1.0
    """Lower limit of the integrated output U (normalised)."""
    u_max: float = 1.0
    """Upper limit of the integrated output U (normalised)."""
    inband_cost: float = 0.0
    """Shaping inside the band, a fraction in [0, 1): a cycle with |E| < band costs
    ``step_cost * inband_cost * (E / band)**2`` instead of nothing (0 = eq. (2) exactly). It
    makes the band's centre cheaper than its edge, where sensor noise and drift push the speed
    out; the evaluation still counts steps outside the band."""
    load_signal: str = "current"
    """The state's first input: ``"current"``, the measured armature current I in A (the
    paper); ``"load_estimate"``, the load estimate of :mod:`nfqdrive.control.load_estimate`
    less :attr:`load_prior`, A per rad/s of speed change per cycle (0 at a controller's first
    decision after ``reset``), which tells loads apart where the current alone cannot and
    holds while a speed is held; or ``"speed_change"``, the speed change since the last
    decision w_t - w_{t-1} in rad/s per cycle (0 at a controller's first decision after
    ``reset``), compressed beyond one band per cycle (:func:`compress_speed_change`)."""
    load_prior: float | None = None
    """The load estimate before its first informative cycle, A per rad/s of speed change per
    cycle, and the estimate's zero as the network sees it (``"load_estimate"`` only). None:
    learning sets it to the mean the identification measured over the drives it learns on
    (:meth:`~nfqdrive.learning.identify.Identification.load_prior`); 0 where nothing was
    identified."""
    state_names: tuple[str, ...] = field(default=STATE_NAMES, init=False)
    """Names of the state columns (the first by :attr:`load_signal`; U normalised, E and w in
    rad/s)."""

    def __post_init__(self) -> None:
        if len(self.action_values) == 0:
            raise ValueError("action_values must hold at least one action dU")
        if not all(math.isfinite(a) for a in self.action_values):
            raise ValueError(f"action_values must be finite, got {self.action_values}")
        if len(set(self.action_values)) != len(self.action_values):
            raise ValueError(f"action_values must be distinct, got {self.action_values}")
        if not self.band > 0.0:
            raise ValueError(f"band (delta) must be > 0 rad/s, got {self.band}")
        if not self.step_cost > 0.0:
            raise ValueError(f"step_cost (c) must be > 0, got {self.step_cost}")
        if not -1.0 <= self.u_min < self.u_max <= 1.0:
            raise ValueError(
                f"need -1 <= u_min < u_max <= 1, got u_min={self.u_min}, u_max={self.u_max}"
            )
        if not (math.isfinite(self.inband_cost) and 0.0 <= self.inband_cost < 1.0):
            raise ValueError(f"inband_cost must be in [0, 1), got {self.inband_cost}")
        if self.load_prior is not None and not (
                isinstance(self.load_prior, int | float) and math.isfinite(self.load_prior)
                and self.load_prior >= 0.0):
            raise ValueError(f"load_prior must be finite and >= 0 A per rad/s, got "
                             f"{self.load_prior!r}")
        if self.load_signal not in LOAD_SIGNALS:
            raise ValueError(f"load_signal must be one of {sorted(LOAD_SIGNALS)}, got "
                             f"{self.load_signal!r}")
        object.__setattr__(self, "state_names",
                           (LOAD_SIGNALS[self.load_signal][0], *STATE_NAMES[1:]))

    @property
    def state_units(self) -> tuple[str, ...]:
        """Units of the state columns, in order."""
        return (LOAD_SIGNALS[self.load_signal][1], *STATE_UNITS[1:])

    @property
    def prior(self) -> float:
        """The load estimate's prior in use, A per rad/s per cycle (:attr:`load_prior`, 0 if
        None)."""
        return 0.0 if self.load_prior is None else float(self.load_prior)

    @property
    def speed_change_input(self) -> bool:
        """True when the state's first input is the speed change, not the current."""
        return self.load_signal == "speed_change"

    def to_dict(self) -> dict:
        """JSON-able dict of the init fields."""
        data = asdict(self)
        data.pop("state_names")
        data["action_values"] = list(self.action_values)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> SpeedTaskConfig:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        data.pop("state_names", None)
        # Files of earlier versions also hold the cost convention and the collection's episode
        # length and target range, which now belong to the learning recipe; they do not change
        # how a learned controller acts.
        for legacy in ("cost_on", "episode_cycles", "target_fraction", "reachable_speed"):
            data.pop(legacy, None)
        data["action_values"] = tuple(data["action_values"])
        return cls(**data)


class SpeedTask:
    """State, action integration and cost of the speed-control task, vectorised over motors."""

    def __init__(self, config: SpeedTaskConfig | None = None) -> None:
        self.config = config if config is not None else SpeedTaskConfig()
        self.action_values = np.asarray(self.config.action_values, dtype=float)

    @property
    def n_actions(self) -> int:
        """Number of integrating actions."""
        return int(self.action_values.size)

    def load_signal(self) -> LoadSignal:
        """A fresh memory of the state's first input for one controller (:class:`LoadSignal`)."""
        return LoadSignal(self.config)

    def state(self, reading: Reading, u: np.ndarray, target: np.ndarray,
              signal: LoadSignal | None = None) -> np.ndarray:
        """The controller's input (load signal, U [normalised], E = w_d - w [rad/s],
        w [rad/s]), shape (n_motors, 4). ``signal``: the controller's :class:`LoadSignal`,
        which takes this reading (None: a first decision after a reset)."""
        speed = np.asarray(reading.speed, dtype=float)
        if signal is None:
            signal = self.load_signal()
            signal.reset(speed.size)
        return self.state_from(signal(reading), u, target, speed)

    def load_inputs(self, current: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """The state's first input after each reading of a run from a controller's reset
        (current A, speed rad/s, shape (T, n)), shape (T, n), as :class:`LoadSignal` gives it
        reading by reading."""
        current = np.asarray(current, dtype=float)
        speed = np.asarray(speed, dtype=float)
        config = self.config
        if config.load_signal == "speed_change":
            change = np.zeros_like(speed)
            change[1:] = np.diff(speed, axis=0)
            return compress_speed_change(change, config.band)
        if config.load_signal == "load_estimate":
            return load_estimates(current, speed, config.prior, config.band) - config.prior
        return current.copy()

    def load_input_range(self, signal_range: float) -> float:
        """The largest |first input| for a load signal reaching +- ``signal_range`` (the
        current in A, the raw speed change in rad/s per cycle, or the load estimate's largest
        distance from the prior in A per rad/s per cycle, as identified)."""
        if self.config.speed_change_input:
            return float(compress_speed_change(signal_range, self.config.band))
        return float(signal_range)

    @staticmethod
    def state_from(load_input: np.ndarray, u: np.ndarray, target: np.ndarray,
                   speed: np.ndarray) -> np.ndarray:
        """States (load signal, U [normalised], E = target - w [rad/s], w [rad/s]) from 1-D
        arrays of equal length, shape (N, 4): the one place the state's layout is written."""
        return np.column_stack([load_input, u, np.asarray(target) - speed, speed])

    def integrate(self, u: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """U_t = clip(U_{t-1} + dU[action], u_min, u_max) for action indices ``actions``."""
        actions = np.asarray(actions)
        if actions.size and (actions.min() < 0 or actions.max() >= self.n_actions):
            raise ValueError(
                f"action index out of range [0, {self.n_actions}): got {actions.tolist()}"
            )
        return np.clip(u + self.action_values[actions], self.config.u_min, self.config.u_max)

    def outside_band(self, error: np.ndarray) -> np.ndarray:
        """True where |E| >= band (eq. 2's second line)."""
        return np.abs(error) >= self.config.band

    def cost(self, states: np.ndarray) -> np.ndarray:
        """Eq. (2): c(s) = 0 if |E| < band else c, for states of shape (N, 4); inside the band
        ``c * inband_cost * (E / band)**2`` when ``inband_cost`` > 0."""
        error = states[:, 2]
        inside = self.config.step_cost * self.config.inband_cost * (error / self.config.band) ** 2
        return np.where(self.outside_band(error), self.config.step_cost, inside)


class LoadSignal:
    """The state's first input for one controller's motors, reading by reading: the current,
    or the speed change or load estimate, which remember earlier readings. ``reset(n)`` at the
    controller's reset, then one call per reading (the controllers do both)."""

    def __init__(self, config: SpeedTaskConfig) -> None:
        self.config = config
        self._previous: np.ndarray | None = None  # rad/s, the speed at the last reading
        self._estimator = (LoadEstimator(config.prior, config.band)
                           if config.load_signal == "load_estimate" else None)

    def reset(self, n_motors: int) -> None:
        """Forget every reading (``n_motors`` motors)."""
        self._previous = None
        if self._estimator is not None:
            self._estimator.reset(n_motors)

    def __call__(self, reading: Reading) -> np.ndarray:
        """The first input after ``reading``, shape (n,)."""
        speed = np.asarray(reading.speed, dtype=float)
        current = np.asarray(reading.current, dtype=float)
        if self._estimator is not None:
            return self._estimator(current, speed) - self.config.prior
        if self.config.speed_change_input:
            before = speed if self._previous is None else self._previous
            self._previous = speed.copy()
            return compress_speed_change(speed - before, self.config.band)
        return current.copy()
