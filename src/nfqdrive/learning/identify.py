"""A short identification experiment on any plant: what the learning recipe scales itself by.

Before learning, the plant is driven through steps of the integrated output U -- up to +1,
then over to -1 -- each level held until every motor's speed has settled (or a cap). From the
readings: the reachable speed (the smaller steady |speed| at full duty either way, over the
motors), the current range (the largest |current|, a full reversal included), the largest
speed change in one cycle (the other load signal's range) and a time
constant (the 63 % rise time of the step to +1, corrected for the integrating ramp and the
cycle-mean reading) and the speed reading's noise (from cycle-to-cycle changes while a level is
held). The steps move U only
by the task's integrating actions, so every cycle is an ordinary transition: the experiment's
data join the learning data, and its plant time counts in the interaction budget.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from nfqdrive.control.load_estimate import load_estimates
from nfqdrive.control.task import SpeedTask
from nfqdrive.episodes import Start, Trajectory
from nfqdrive.plants.protocol import Plant, Reading

#: The levels of U the experiment visits, in order.
LEVELS = (1.0, -1.0)
#: Cycles per settling check; a level is settled when two such windows agree.
WINDOW = 5
#: Two windows agree when their mean speeds differ by less than this share of the speed ...
SETTLED_SHARE = 0.002
#: ... or by less than this many rad/s (at rest).
SETTLED_SPEED = 0.2
#: Longest a level is held, s (a drive slower than this is reported as not settled).
MAX_LEVEL_SECONDS = 10.0
#: The paper's band of 5 rad/s on the Tribot's free wheel (120.8 rad/s): a band this fraction
#: of a drive's reachable speed is as demanding on any drive.
BAND_SHARE = 1.0 / 24.0
#: ... but never narrower than this many standard deviations of the speed reading's noise: a
#: band near the noise makes the learned controller chatter inside it and single noisy
#: readings leave it (docs/motors.md).
NOISE_BANDS = 8.0
#: The network's nominal input magnitudes relative to what was identified: the load signal
#: (current or speed change) over half its range, speed and error over the reachable speed / 2.4
#: (the Tribot: 5 A, 50 rad/s).
CURRENT_SHARE, SPEED_SHARE = 0.5, 1.0 / 2.4
#: Where :meth:`Identification.to_dict` (and so a log's header) keeps each load signal's range.
LOAD_SIGNAL_RANGE_KEYS = {"current": "current_range_a",
                          "speed_change": "speed_change_range_rad_s",
                          "load_estimate": "load_estimate_range_a_per_rad_s"}


class IdentificationIncomplete(RuntimeError):
    """The run ended before the experiment's steps were done (a signal, a fault)."""

    def __init__(self, message: str, trajectory: Trajectory) -> None:
        super().__init__(message)
        self.trajectory = trajectory
        """What the plant did until then."""


class StepDriver:
    """Moves U to each level of :data:`LEVELS` with the largest actions, holds it (dU = 0)
    until every motor's speed has settled or the cap is reached, then takes the next level:
    an integrating controller that reports its states and actions like the learned one.

    Attributes:
        steady: Each level's settled mean speed per motor, rad/s.
        rise_end: Decisions of the first level (the step to +1), for the rise time.
        settled: Whether every level settled within the cap.
    """

    def __init__(self, task: SpeedTask, cap: int) -> None:
        if 0.0 not in task.action_values:
            raise ValueError("identification holds its levels with the action dU = 0")
        self.task = task
        self.cap = cap
        self.level_index = 0
        self.held = 0
        self.window: list[np.ndarray] = []
        self.means: list[np.ndarray] = []
        self.steady: dict[float, np.ndarray] = {}
        self.rise_end = 0
        self.decisions = 0
        self.settled = True
        self.recent: deque[np.ndarray] = deque(maxlen=2 * WINDOW)  # the last two windows
        self.noise_square_sum = 0.0
        self.noise_count = 0
        self.u = np.zeros(0)
        self.last_states = np.zeros((0, 4))
        self.last_actions = np.zeros(0, dtype=np.int64)
        self.load_signal = self.task.load_signal()  # the first input's memory

    def done(self) -> bool:
        """True once every level has been held."""
        return self.level_index >= len(LEVELS)

    def reset(self, u0: np.ndarray) -> None:
        """Start from input ``u0`` (normalised)."""
        self.u = np.asarray(u0, dtype=float).copy()
        self.load_signal.reset(self.u.size)

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        """The next input: one action nearer the level (normalised)."""
        self._observe(reading)
        level = LEVELS[min(self.level_index, len(LEVELS) - 1)]
        self.last_states = self.task.state(reading, self.u, target, self.load_signal)
        reach = np.clip(self.u[:, None] + self.task.action_values[None, :],
                        self.task.config.u_min, self.task.config.u_max)
        self.last_actions = np.abs(reach - level).argmin(axis=1)
        self.u = self.task.integrate(self.u, self.last_actions)
        self.decisions += 1
        return self.u.copy()

    def _observe(self, reading: Reading) -> None:
        """Settling check on the readings since the level was reached (windows of
        :data:`WINDOW` cycles)."""
        if self.decisions == 0 or self.done():
            return
        level = LEVELS[self.level_index]
        self.held += 1
        if np.allclose(self.u, level):
            self.window.append(reading.speed)
            self.recent.append(np.asarray(reading.speed, dtype=float))
        if len(self.window) == WINDOW:
            self.means.append(np.mean(self.window, axis=0))
            self.window = []
        calm = len(self.means) >= 2 and np.all(
            np.abs(self.means[-1] - self.means[-2])
            < np.maximum(SETTLED_SPEED, SETTLED_SHARE * np.abs(self.means[-1])))
        if calm or self.held >= self.cap:
            self.settled &= bool(calm)
            self.steady[level] = self.means[-1] if self.means else reading.speed
            if self.level_index == 0:
                self.rise_end = self.decisions
            if len(self.recent) >= 2:  # the settled windows' cycle-to-cycle changes
                steps = np.diff(np.asarray(self.recent), axis=0)
                self.noise_square_sum += float(np.sum(steps ** 2))
                self.noise_count += steps.size
            self.level_index += 1
            self.held, self.window, self.means = 0, [], []
            self.recent.clear()

    def speed_noise(self) -> float:
        """The speed reading's noise, rad/s: the standard deviation that makes the held
        levels' cycle-to-cycle changes (two readings' noise each) as large as measured, pooled
        over the motors; 0 before a level was held."""
        if self.noise_count == 0:
            return 0.0
        return math.sqrt(self.noise_square_sum / self.noise_count / 2.0)


@dataclass(frozen=True)
class Identification:
    """What the experiment measured.

    Attributes:
        reachable_speed: The largest speed every motor holds in both directions, rad/s (the
            smaller steady |speed| at u = +1 and u = -1, over the motors).
        current_range: The largest |current| seen, A.
        time_constant: The 63 % rise time of the speed after the step to u = +1, s (the
            time constant of a first-order drive); a drive that rises within about a third of a
            cycle reads as that.
        settled: Whether every level settled within the cap.
        trajectory: Everything the plant did during the experiment.
        speed_noise: The speed reading's noise, rad/s (standard deviation, from the changes
            between consecutive readings while a level was held, pooled over the motors; a
            drive still creeping at the cap reads a little noisier than it is).
        speed_change_range: The largest |speed change| between consecutive readings, rad/s
            per cycle (the speed-change load signal's range; a full reversal included).
        reachable_speeds: Each motor's own reachable speed, rad/s (the smaller steady |speed|
            at u = +1 and u = -1); motors under different loads reach different speeds.
        load_estimates: Each motor's load estimate at the experiment's end, A per rad/s of
            speed change per cycle (:mod:`nfqdrive.control.load_estimate`, from no prior, with
            the band :meth:`band` suggests): a drive's inertia as a controller measures it.
    """

    reachable_speed: float
    current_range: float
    time_constant: float
    settled: bool
    trajectory: Trajectory
    speed_noise: float = 0.0
    speed_change_range: float = 0.0
    reachable_speeds: tuple[float, ...] = ()
    load_estimates: tuple[float, ...] = ()

    @property
    def seconds(self) -> float:
        """Plant time the experiment took, s."""
        return self.trajectory.decisions * self.trajectory.cycle_time

    def band(self) -> float:
        """The default band for this drive, rad/s (:func:`default_band` of what was
        measured)."""
        return default_band(self.reachable_speed, self.speed_noise)

    def input_magnitudes(self, task: SpeedTask) -> np.ndarray:
        """Nominal network input magnitudes (load signal [A or rad/s per cycle], U, E [rad/s],
        w [rad/s], dU) for this drive, the first for ``task``'s load signal (its input
        range: :meth:`SpeedTask.load_input_range`)."""
        signal = self.load_signal_range(task.config.load_signal)
        return nominal_magnitudes(self.reachable_speed, task.load_input_range(signal))

    def target_limits(self, fraction: float, n_motors: int,
                      limit: float | None = None) -> np.ndarray:
        """Each motor's training target range, rad/s, (n_motors,): ``limit`` for all, else
        ``fraction`` of each motor's own reachable speed (under different loads motors reach
        different speeds)."""
        reach = np.asarray(self.reachable_speeds or (self.reachable_speed,), dtype=float)
        chosen = fraction * reach if limit is None else float(limit)
        return np.broadcast_to(chosen, (int(n_motors),)).astype(float)

    def load_signal_range(self, load_signal: str) -> float:
        """The largest |value| of the state's first input seen: the current range (A), the
        speed-change range (rad/s per cycle) or the load estimate's (A per rad/s per cycle)."""
        return {"current": self.current_range,
                "speed_change": self.speed_change_range,
                "load_estimate": self.load_estimate_range}[load_signal]

    @property
    def load_estimate_range(self) -> float:
        """The load-estimate input's range, A per rad/s per cycle: the largest distance of a
        motor's estimate from :meth:`load_prior` (the input is the estimate less the prior),
        at least half the prior (motors that all read alike); 0 if none."""
        prior = self.load_prior()
        spread = max((abs(e - prior) for e in self.load_estimates), default=0.0)
        return max(spread, 0.5 * prior)

    def load_prior(self) -> float:
        """The load estimate's prior for a controller over these motors: their mean estimate,
        A per rad/s per cycle (0 if none)."""
        return float(np.mean(self.load_estimates)) if self.load_estimates else 0.0

    def advice(self, cycle_time: float) -> str | None:
        """A warning when the cycle time does not suit the drive's time constant, else None."""
        tau = self.time_constant
        if tau > 50 * cycle_time:
            return (f"the drive's time constant ({tau:.2f} s) spans {tau / cycle_time:.0f} "
                    f"cycles of {1e3 * cycle_time:g} ms: a cycle of about {1e3 * tau / 20:.0f} "
                    "ms would learn from fewer, more telling decisions")
        if not self.settled:
            return (f"the drive did not settle within {MAX_LEVEL_SECONDS:g} s at full duty: "
                    "its reachable speed is an underestimate")
        if tau < cycle_time / 4:
            return (f"the drive settles within a fraction of a {1e3 * cycle_time:g} ms cycle "
                    f"(time constant {1e3 * tau:.0f} ms): a cycle of about "
                    f"{max(1.0, 1e3 * 2 * tau):.0f} ms would let the controller act on its "
                    "transients")
        return None

    def to_dict(self) -> dict:
        """JSON-able summary (units in the keys)."""
        return {"reachable_speed_rad_s": self.reachable_speed,
                "current_range_a": self.current_range, "time_constant_s": self.time_constant,
                "settled": self.settled, "seconds": self.seconds,
                "speed_noise_rad_s": self.speed_noise, "band_rad_s": self.band(),
                "speed_change_range_rad_s": self.speed_change_range,
                "reachable_speeds_rad_s": list(self.reachable_speeds),
                "load_estimates_a_per_rad_s": list(self.load_estimates),
                "load_estimate_range_a_per_rad_s": self.load_estimate_range}


def default_band(reachable_speed: float, speed_noise: float = 0.0) -> float:
    """The default band of a drive, rad/s, to 0.1 rad/s: its reachable speed (rad/s) / 24 --
    the paper's 5 rad/s on the Tribot's free wheel -- but at least :data:`NOISE_BANDS` times
    its speed reading's noise (rad/s, standard deviation), and at least 0.1 rad/s."""
    return max(0.1, round(max(float(reachable_speed) * BAND_SHARE,
                              NOISE_BANDS * float(speed_noise)), 1))


def nominal_magnitudes(reachable_speed: float, load_signal_range: float) -> np.ndarray:
    """The network's nominal input magnitudes (load signal, U, E [rad/s], w [rad/s], dU) for a
    drive of this reachable speed (rad/s) whose first input reached +- ``load_signal_range``
    (the current range in A, or the compressed speed change's in rad/s per cycle:
    :meth:`SpeedTask.load_input_range`), e.g. from a log's header."""
    speed = float(reachable_speed) * SPEED_SHARE
    return np.array([max(float(load_signal_range) * CURRENT_SHARE, 1e-3), 0.5, speed, speed,
                     0.15])


def identify(plant: Plant, task: SpeedTask, collector=None, *, seed: int | None = None,
             start: Start | None = None, sink=None) -> Identification:
    """Run the experiment (see the module docstring) on ``plant`` in one run of ``collector``
    (default in-process; the runtime's paced collector drives a real plant at its rate),
    feeding its transitions to ``sink``."""
    from nfqdrive.learning.collection import in_process

    collector = collector if collector is not None else in_process
    cap = max(2 * WINDOW, math.ceil(MAX_LEVEL_SECONDS / plant.cycle_time))
    driver = StepDriver(task, cap)
    longest = len(LEVELS) * (cap + 8)  # every level capped, plus the ramps to it
    trajectory = collector(plant, driver, np.zeros((longest, int(plant.n_motors))), task,
                           start=start, seed=seed, sink=sink, until=driver.done)
    if not driver.done():
        raise IdentificationIncomplete(
            f"the identification stopped after {trajectory.decisions} cycles, before its steps "
            "were done", trajectory)
    steady = driver.steady
    each = np.minimum(steady[LEVELS[0]], -steady[LEVELS[1]])
    reach = float(np.min(each))
    current = float(np.nanmax(np.abs(trajectory.current)))
    speed_change = float(np.nanmax(np.abs(np.diff(trajectory.speed, axis=0)), initial=0.0))
    rise = trajectory.segment(0, driver.rise_end)
    noise = driver.speed_noise()
    estimates = load_estimates(trajectory.current, trajectory.speed, 0.0,
                               default_band(reach, noise))[-1]
    return Identification(reach, current, rise_time(rise, steady[LEVELS[0]]), driver.settled,
                          trajectory, noise, speed_change,
                          tuple(float(v) for v in np.atleast_1d(each)),
                          tuple(float(v) for v in np.atleast_1d(estimates)))


def rise_time(trajectory: Trajectory, final: np.ndarray) -> float:
    """The 63 % rise time (s) of a step of U towards +1 from the trajectory's start, the
    median over motors: the first reading past 63.2 % of the way to ``final`` (rad/s),
    interpolated between readings, less the delay of the integrating ramp (sum of 1 - U per
    decision until U = 1) and half a cycle (a reading is its cycle's mean speed). At least a
    third of a cycle: faster rises cannot be told apart at this cycle."""
    dt = trajectory.cycle_time
    taus = []
    for m in range(trajectory.n_motors):
        w = trajectory.speed[:, m]
        share = (w - w[0]) / (final[m] - w[0]) if final[m] != w[0] else np.ones_like(w)
        past = np.flatnonzero(share >= 1.0 - math.exp(-1.0))
        if past.size == 0:
            taus.append(math.inf)
            continue
        k = int(past[0])
        crossing = k if k == 0 else (k - 1) + (0.632 - share[k - 1]) / (share[k] - share[k - 1])
        u = trajectory.u[:, m]
        ramp = float(np.sum(np.clip(1.0 - u[:k], 0.0, 1.0)))
        taus.append(max(dt / 3, (crossing - ramp - 0.5) * dt))
    return float(np.median(taus))
