"""Drivers for data collection without a learned policy, through the integrating output.

All follow the speed controllers' call protocol and report ``last_states``/``last_actions``
like :class:`~nfqdrive.control.nfq_controller.NFQController`, so every input they send is
exactly ``clip(U + dU[a])`` of the action they report (the transition maker checks it).
"""

from __future__ import annotations

import numpy as np

from nfqdrive.control.base import check_call
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.plants.protocol import Reading


class RandomIntegratingController:
    """Uniformly random dU through the integrating output (data collection without a policy).

    ``hold_cycles`` > 1 repeats each random action for that many cycles, which lets U wander
    further than an unbiased random walk of single steps.
    """

    def __init__(self, task: SpeedTask | SpeedTaskConfig | None = None, *,
                 rng: np.random.Generator, hold_cycles: int = 1) -> None:
        self.task = task if isinstance(task, SpeedTask) else SpeedTask(task)
        if hold_cycles < 1:
            raise ValueError(f"hold_cycles must be >= 1, got {hold_cycles}")
        self.rng = rng
        self.hold_cycles = int(hold_cycles)
        self.u = np.zeros(0)
        self.last_states = np.zeros((0, 4))
        self.last_actions = np.zeros(0, dtype=np.int64)
        self.load_signal = self.task.load_signal()  # the first input's memory
        self._cycle = 0

    def reset(self, u0: np.ndarray) -> None:
        """Start from integrated output u0 (normalised)."""
        u0 = np.atleast_1d(np.asarray(u0, dtype=float))
        self.u = np.clip(u0, self.task.config.u_min, self.task.config.u_max)
        self.load_signal.reset(self.u.size)
        self._cycle = 0

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        """The next amplifier input: U plus a random dU."""
        n = self.u.size
        target = check_call(reading, target, n)
        self.last_states = self.task.state(reading, self.u, target, self.load_signal)
        if self._cycle % self.hold_cycles == 0:
            self.last_actions = self.rng.integers(self.task.n_actions, size=n)
        self._cycle += 1
        self.u = self.task.integrate(self.u, self.last_actions)
        return self.u.copy()


class RandomLevelDriver:
    """Random input levels held for random durations, reached through the integrating actions.

    Per wheel: draw a level uniformly on the 0.01 lattice of [u_min, u_max]; each cycle apply
    the action dU whose result clip(U + dU) is nearest to the level (ties: the smaller |dU|)
    until U is there, then dU = 0 for a random ``hold`` cycles; repeat. The nearest result is
    strictly nearer each cycle while the smallest non-zero |dU| fits, so the level is reached in
    a few cycles (2.0 apart: 7 cycles with the paper's actions). Same call protocol as
    :class:`~nfqdrive.control.nfq_controller.RandomIntegratingController`.
    """

    def __init__(self, task: SpeedTask | SpeedTaskConfig | None = None, *,
                 rng: np.random.Generator, hold: tuple[int, int] = (5, 40),
                 lattice: float = 0.01) -> None:
        self.task = task if isinstance(task, SpeedTask) else SpeedTask(task)
        if not 1 <= hold[0] <= hold[1]:
            raise ValueError(f"hold must be (low, high) cycles with 1 <= low <= high, got {hold}")
        if 0.0 not in self.task.action_values:
            raise ValueError("level driving needs the action dU = 0 to hold a level")
        self.rng = rng
        self.hold = (int(hold[0]), int(hold[1]))
        self.lattice = float(lattice)
        order = np.argsort(np.abs(self.task.action_values), kind="stable")
        self._order = order  # actions by |dU|: argmin's first minimum is the smaller step
        self.u = np.zeros(0)
        self.level = np.zeros(0)
        self.remaining = np.zeros(0, dtype=np.int64)
        self.last_states = np.zeros((0, 4))
        self.last_actions = np.zeros(0, dtype=np.int64)
        self.load_signal = self.task.load_signal()  # the first input's memory

    def _draw(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Fresh levels (on the lattice) and hold times for ``n`` motors."""
        cfg = self.task.config
        steps = np.arange(np.ceil(cfg.u_min / self.lattice - 1e-9),
                          np.floor(cfg.u_max / self.lattice + 1e-9) + 1)
        level = self.rng.choice(steps, size=n) * self.lattice
        return np.round(level, 10), self.rng.integers(self.hold[0], self.hold[1] + 1, size=n)

    def reset(self, u0: np.ndarray) -> None:
        """Start from integrated output u0 (normalised), with fresh levels."""
        u0 = np.atleast_1d(np.asarray(u0, dtype=float))
        self.u = np.clip(u0, self.task.config.u_min, self.task.config.u_max)
        self.load_signal.reset(self.u.size)
        self.level, self.remaining = self._draw(self.u.size)

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        """The next amplifier input: U moved towards (or held at) each wheel's level."""
        n = self.u.size
        target = check_call(reading, target, n)
        self.last_states = self.task.state(reading, self.u, target, self.load_signal)
        at_level = np.abs(self.u - self.level) < 0.5 * self.lattice
        done = at_level & (self.remaining <= 0)
        if done.any():
            self.level[done], self.remaining[done] = self._draw(int(done.sum()))
            at_level = np.abs(self.u - self.level) < 0.5 * self.lattice
        cfg = self.task.config
        values = self.task.action_values[self._order]
        reach = np.clip(self.u[:, None] + values[None, :], cfg.u_min, cfg.u_max)
        best = np.abs(reach - self.level[:, None]).argmin(axis=1)
        self.last_actions = self._order[best]
        self.remaining = np.where(at_level, self.remaining - 1, self.remaining)
        self.u = self.task.integrate(self.u, self.last_actions)
        return self.u.copy()


class SteeringDriver:
    """Steers U towards each wheel's target by the sign and size of the error, with random
    actions: exploration for a fixed log that looks like a controller's (approaches, holds
    and corrections around every target) without a model of the drive.

    Each cycle and wheel, with probability ``epsilon`` a uniformly random action; otherwise,
    with the error E = target - speed in bands of the task: beyond 6 bands the largest |dU|
    towards the target, beyond 2 bands the second largest, beyond 0.3 bands the smallest
    non-zero one, else the action nearest dU = 0 (hold). It needs only that more U gives more
    speed. The thresholds are in bands, so the behaviour scales with the band a drive's
    identification suggests. Same call protocol as :class:`RandomIntegratingController`.
    """

    #: |E| in bands beyond which the largest, second-largest and smallest non-zero |dU| apply.
    THRESHOLDS = (6.0, 2.0, 0.3)

    def __init__(self, task: SpeedTask | SpeedTaskConfig | None = None, *,
                 rng: np.random.Generator, epsilon: float = 0.2) -> None:
        self.task = task if isinstance(task, SpeedTask) else SpeedTask(task)
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.rng = rng
        self.epsilon = float(epsilon)
        sizes = np.unique(np.abs(self.task.action_values[self.task.action_values != 0]))
        if sizes.size == 0:
            raise ValueError("steering needs at least one non-zero action dU")
        # |dU| wanted per error class: largest, second largest, smallest non-zero, none
        self._sizes = np.array([sizes[-1], sizes[max(0, sizes.size - 2)], sizes[0], 0.0])
        self.u = np.zeros(0)
        self.last_states = np.zeros((0, 4))
        self.last_actions = np.zeros(0, dtype=np.int64)
        self.load_signal = self.task.load_signal()  # the first input's memory

    def reset(self, u0: np.ndarray) -> None:
        """Start from integrated output u0 (normalised)."""
        u0 = np.atleast_1d(np.asarray(u0, dtype=float))
        self.u = np.clip(u0, self.task.config.u_min, self.task.config.u_max)
        self.load_signal.reset(self.u.size)

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        """The next amplifier input: U plus a dU towards the target (or a random one)."""
        n = self.u.size
        target = check_call(reading, target, n)
        self.last_states = self.task.state(reading, self.u, target, self.load_signal)
        error = self.last_states[:, 2] / self.task.config.band
        size_class = np.searchsorted(-np.array(self.THRESHOLDS), -np.abs(error))
        wanted = np.sign(error) * self._sizes[size_class]
        actions = np.abs(self.task.action_values[None, :] - wanted[:, None]).argmin(axis=1)
        explore = self.rng.random(n) < self.epsilon
        actions[explore] = self.rng.integers(self.task.n_actions, size=int(explore.sum()))
        self.last_actions = actions
        self.u = self.task.integrate(self.u, actions)
        return self.u.copy()
