"""Deterministic, seeded speed-control task sets over each load's reachable range."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from nfqdrive.plants.dc_motor import LOADS, MotorParams, steady_state_speeds

#: Spacing of the integrated output U reachable with the paper's actions (0.01 = smallest dU).
U_LATTICE_STEP = 0.01


@lru_cache(maxsize=32)
def _steady_map(load: str, params: MotorParams) -> tuple[np.ndarray, np.ndarray]:
    u = np.round(np.arange(-1.0, 1.0 + 1e-9, U_LATTICE_STEP), 10)
    return u, steady_state_speeds(u, load, params)


@dataclass(frozen=True)
class SteadyStateMap:
    """Steady-state wheel speed (rad/s) of a noise-free drive for every U on the 0.01 lattice."""

    load: str
    params: MotorParams

    @property
    def u(self) -> np.ndarray:
        """Amplifier inputs on the lattice, normalised."""
        return _steady_map(self.load, self.params.noise_free())[0]

    @property
    def speed(self) -> np.ndarray:
        """Steady-state speed for each u, rad/s."""
        return _steady_map(self.load, self.params.noise_free())[1]

    @property
    def reachable_speed(self) -> float:
        """Largest speed the drive holds in both directions, rad/s."""
        return float(min(self.speed[-1], -self.speed[0]))

    def input_for(self, speed: np.ndarray) -> np.ndarray:
        """The lattice input whose steady-state speed is nearest to each ``speed``."""
        speed = np.asarray(speed, dtype=float)
        idx = np.abs(self.speed[None, :] - speed.reshape(-1, 1)).argmin(axis=1)
        return self.u[idx].reshape(speed.shape)

    def speed_for(self, u: np.ndarray) -> np.ndarray:
        """Steady-state speed of lattice inputs ``u`` (rad/s)."""
        idx = np.rint((np.asarray(u, dtype=float) + 1.0) / U_LATTICE_STEP).astype(int)
        return self.speed[np.clip(idx, 0, self.u.size - 1)]


@dataclass(frozen=True)
class TaskSet:
    """Speed-control tasks evaluated together (one simulated motor per task).

    Attributes:
        name: Label for reports.
        loads: Load condition name per task, length n.
        initial_u: Amplifier input held before the task (on the 0.01 lattice), shape (n,).
        initial_speed: Steady-state speed of ``initial_u``, rad/s, shape (n,).
        targets: Target wheel speed per task and cycle, rad/s, shape (n, T).
    """

    name: str
    loads: tuple[str, ...]
    initial_u: np.ndarray
    initial_speed: np.ndarray
    targets: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.loads)
        if n == 0:
            raise ValueError("a task set needs at least one task")
        if self.targets.ndim != 2 or self.targets.shape[0] != n:
            raise ValueError(f"targets must have shape ({n}, T), got {self.targets.shape}")
        if self.initial_u.shape != (n,) or self.initial_speed.shape != (n,):
            raise ValueError("initial_u and initial_speed need one entry per task")
        if not np.all(np.isfinite(self.targets)):
            raise ValueError("targets must be finite")

    @property
    def n_tasks(self) -> int:
        """Number of tasks."""
        return len(self.loads)

    @property
    def cycles(self) -> int:
        """Cycles per task."""
        return int(self.targets.shape[1])

    def subset(self, mask: np.ndarray, name: str | None = None) -> TaskSet:
        """The tasks where ``mask`` is true."""
        idx = np.flatnonzero(mask)
        return TaskSet(
            name or self.name, tuple(self.loads[i] for i in idx), self.initial_u[idx],
            self.initial_speed[idx], self.targets[idx],
        )

    @staticmethod
    def concatenate(sets: list[TaskSet], name: str) -> TaskSet:
        """One task set holding all tasks of ``sets`` (equal cycle counts)."""
        return TaskSet(
            name, tuple(ld for s in sets for ld in s.loads),
            np.concatenate([s.initial_u for s in sets]),
            np.concatenate([s.initial_speed for s in sets]),
            np.concatenate([s.targets for s in sets]),
        )


def make_task_set(
    load: str,
    n_tasks: int = 20,
    *,
    seed: int = 0,
    cycles: int = 100,
    target_fraction: float = 0.9,
    band: float = 5.0,
    params: MotorParams | None = None,
) -> TaskSet:
    """A chain of ``n_tasks`` set-point changes under one load.

    Targets are uniform within +- ``target_fraction`` of the load's reachable speed; each task
    starts in equilibrium at the previous task's target (the first at rest), so the set covers
    small and large steps, reversals and both directions. Targets closer than two bands to the
    previous one are redrawn: a task that starts inside the band measures nothing.
    """
    if load not in LOADS:
        raise ValueError(f"unknown load {load!r}; choose one of {sorted(LOADS)}")
    if n_tasks < 1 or cycles < 1:
        raise ValueError("n_tasks and cycles must be >= 1")
    params = params if params is not None else MotorParams()
    steady = SteadyStateMap(load, params)
    limit = target_fraction * steady.reachable_speed
    if limit <= 2 * band:
        raise ValueError(
            f"load {load!r} reaches only {steady.reachable_speed:.1f} rad/s: targets within "
            f"+-{limit:.1f} rad/s cannot be told apart with a band of {band} rad/s"
        )
    rng = np.random.default_rng(seed)
    previous = 0.0
    targets, starts = [], []
    for _ in range(n_tasks):
        target = rng.uniform(-limit, limit)
        while abs(target - previous) < 2 * band:
            target = rng.uniform(-limit, limit)
        starts.append(previous)
        targets.append(target)
        previous = target
    initial_u = steady.input_for(np.array(starts))
    initial_u[0] = 0.0
    return TaskSet(
        name=f"{load}-seed{seed}",
        loads=(load,) * n_tasks,
        initial_u=initial_u,
        initial_speed=steady.speed_for(initial_u),
        targets=np.repeat(np.array(targets)[:, None], cycles, axis=1),
    )


def sequence_task(
    load: str,
    set_points: list[float],
    cycles_each: int = 100,
    *,
    initial_speed: float = 0.0,
    params: MotorParams | None = None,
    name: str | None = None,
) -> TaskSet:
    """One task holding each set point (rad/s) for ``cycles_each`` cycles (figs. 7-10)."""
    steady = SteadyStateMap(load, params if params is not None else MotorParams())
    u0 = steady.input_for(np.array([initial_speed]))
    targets = np.repeat(np.asarray(set_points, dtype=float), cycles_each)[None, :]
    return TaskSet(name or f"{load}-sequence", (load,), u0, steady.speed_for(u0), targets)
