"""Run a speed controller on a task set, all tasks at once on one vectorised simulated plant."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfqdrive.control.base import SpeedController
from nfqdrive.evaluation.tasks import TaskSet
from nfqdrive.plants.dc_motor import DCMotor, MotorParams


@dataclass(frozen=True)
class Rollout:
    """What happened in each task, cycle by cycle (n tasks, T cycles).

    Attributes:
        speed: Measured wheel speed the controller saw at decision t, rad/s, (n, T).
        current: Measured current at decision t, A, (n, T).
        u: Amplifier input chosen at decision t (held during cycle t), normalised, (n, T).
        target: Target speed at decision t, rad/s, (n, T).
        initial_u: Input held before the first decision, (n,).
        cycle_time: s per cycle.
    """

    speed: np.ndarray
    current: np.ndarray
    u: np.ndarray
    target: np.ndarray
    initial_u: np.ndarray
    cycle_time: float

    @property
    def error(self) -> np.ndarray:
        """E = target - speed, rad/s, (n, T)."""
        return self.target - self.speed

    @property
    def delta_u(self) -> np.ndarray:
        """Change of the amplifier input at each decision, (n, T)."""
        return np.diff(np.column_stack([self.initial_u, self.u]), axis=1)


def rollout(
    controller: SpeedController,
    tasks: TaskSet,
    *,
    params: MotorParams | None = None,
    seed: int = 0,
) -> Rollout:
    """Run ``controller`` on every task of ``tasks`` at once; one simulated motor per task.

    Each motor starts in equilibrium at its task's initial speed and input, the controller is
    reset with that input (bumpless), and sensor noise is seeded by ``seed``.
    """
    plant = DCMotor(params, n_motors=tasks.n_tasks, load=list(tasks.loads))
    return rollout_on_plant(controller, plant, tasks, seed=seed)


def rollout_on_plant(
    controller: SpeedController,
    plant: DCMotor,
    tasks: TaskSet,
    *,
    seed: int = 0,
) -> Rollout:
    """:func:`rollout` on a given plant with one motor per task."""
    n, cycles = tasks.targets.shape
    reading = plant.reset(seed=seed, speed=tasks.initial_speed, u=tasks.initial_u)
    controller.reset(tasks.initial_u.copy())
    speed = np.empty((n, cycles))
    current = np.empty((n, cycles))
    u_log = np.empty((n, cycles))
    for t in range(cycles):
        speed[:, t] = reading.speed
        current[:, t] = reading.current
        u = controller(reading, tasks.targets[:, t])
        u_log[:, t] = u
        reading = plant.step(u)
    return Rollout(speed, current, u_log, tasks.targets.copy(), tasks.initial_u.copy(),
                   plant.cycle_time)
