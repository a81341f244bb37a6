"""The episode engine: any controller on any plant over a target schedule, and the one maker of
(s, a, c, s') transitions from what happened.

Every path that steps a plant in-process goes through :func:`run` (collection, the growing
batch, evaluation, the PID tuner, the robot's search); the fixed-rate runtime keeps its own
paced loop but turns what it recorded into a :class:`Trajectory` too. :func:`transitions` is
the only place that turns a trajectory and a task into NFQ's transitions, and
:func:`make_transitions` the only formula for them (relabelling calls it with other targets).

Conventions (n motors, T decisions):

- decision t sees reading t (``speed[t]``, ``current[t]``) and the target ``target[t]``, and
  sends the amplifier input ``u[t]``, held during cycle t; reading t + 1 is what the plant
  returned at the end of that cycle, so readings have T + 1 rows;
- an integrating controller's state s_t = (I_t, U_{t-1}, E_t = w*_t - w_t, w_t) holds the
  input it sent the cycle before (``u_before`` for t = 0); its action a_t moved U by dU[a_t];
  with the speed change as the load signal, I_t is w_t - w_{t-1} (0 at t = 0);
- s'_t = (I_{t+1}, U_t, w*_t - w_{t+1}, w_{t+1}): the next state measured against the same
  target, so the last transition of an episode is complete too; the cost is the task's cost
  of s' (the state the action leads to).

A transition is made only where it is exactly what the plant saw: the cycle is ``valid`` (the
fixed-rate runtime clears it when a decision was not the controller's or a reading was lost),
both readings are finite, the controller reported an action, and the input sent is the one
that action gives, ``u_t == clip(U_{t-1} + dU[a_t])`` (and, with the speed change as the
load signal, decision t - 1 was valid too, so the change spans one cycle).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from nfqdrive.control.task import SpeedTask
from nfqdrive.nfq.transitions import Transitions
from nfqdrive.plants.protocol import Plant, Reading, check_amplifier_input

#: Action index recorded where the controller reported none (PID, replayed inputs, or a cycle
#: whose decision was not the controller's).
NO_ACTION = -1

#: Called after each step as ``observer(t, reading_seen, target, u, reading_after)``.
Observer = Callable[[int, Reading, np.ndarray, np.ndarray, Reading], Any]


@dataclass(frozen=True)
class Start:
    """Where a run begins on a plant that is already running.

    Attributes:
        reading: The reading the first decision sees (current A, speed rad/s per motor).
        u: The amplifier input held before the first decision, normalised, shape (n,); the
            controller is reset to it (bumpless).
    """

    reading: Reading
    u: np.ndarray


@dataclass(frozen=True, eq=False)
class Trajectory:
    """What one run did, decision by decision (T decisions, n motors).

    Attributes:
        speed: Wheel speed per reading, rad/s, (T + 1, n); row t is what decision t saw, row
            T what the plant returned after the last cycle; NaN where no valid reading.
        current: Current per reading, A, (T + 1, n); NaN where no valid reading.
        target: Target wheel speed at each decision, rad/s, (T, n).
        u: Amplifier input sent at each decision (held for its cycle), normalised, (T, n).
        u_before: Amplifier input held before decision 0, normalised, (n,).
        actions: The controller's action index at each decision, int64, (T, n);
            :data:`NO_ACTION` where it reported none.
        valid: Whether the cycle's decision was the controller's and its readings are what the
            plant returned (always true in-process; the runtime clears it on overruns,
            watchdog trips and forced zero outputs), bool, (T,).
        cycle_time: Seconds per cycle.
    """

    speed: np.ndarray
    current: np.ndarray
    target: np.ndarray
    u: np.ndarray
    u_before: np.ndarray
    actions: np.ndarray
    valid: np.ndarray
    cycle_time: float

    def __post_init__(self) -> None:
        t, n = self.u.shape
        for name, shape in (("speed", (t + 1, n)), ("current", (t + 1, n)),
                            ("target", (t, n)), ("actions", (t, n)), ("u_before", (n,)),
                            ("valid", (t,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"Trajectory.{name} must have shape {shape}, got "
                                 f"{getattr(self, name).shape}")

    @property
    def decisions(self) -> int:
        """Number of decisions T."""
        return int(self.u.shape[0])

    @property
    def n_motors(self) -> int:
        """Number of motors n."""
        return int(self.u.shape[1])

    @property
    def u_previous(self) -> np.ndarray:
        """The input held before each decision (the state's U), normalised, (T, n)."""
        return np.vstack([self.u_before[None, :], self.u[:-1]])

    @property
    def end(self) -> Start:
        """Where the plant is after the last cycle: continue a run from here."""
        return Start(Reading(current=self.current[-1].copy(), speed=self.speed[-1].copy()),
                     (self.u[-1] if self.decisions else self.u_before).copy())

    def segment(self, first: int, stop: int) -> Trajectory:
        """Decisions ``first`` .. ``stop - 1`` (and the readings that bracket them)."""
        if not 0 <= first <= stop <= self.decisions:
            raise ValueError(f"segment [{first}, {stop}) outside 0..{self.decisions}")
        before = self.u_before if first == 0 else self.u[first - 1]
        return Trajectory(self.speed[first:stop + 1], self.current[first:stop + 1],
                          self.target[first:stop], self.u[first:stop], before.copy(),
                          self.actions[first:stop], self.valid[first:stop], self.cycle_time)

    @staticmethod
    def concatenate(parts: list[Trajectory]) -> Trajectory:
        """Consecutive runs on one plant as one trajectory (each part starts at the previous
        part's :attr:`end`)."""
        if not parts:
            raise ValueError("Trajectory.concatenate needs at least one part")
        return Trajectory(
            np.vstack([p.speed[:-1] for p in parts] + [parts[-1].speed[-1:]]),
            np.vstack([p.current[:-1] for p in parts] + [parts[-1].current[-1:]]),
            np.vstack([p.target for p in parts]), np.vstack([p.u for p in parts]),
            parts[0].u_before.copy(), np.vstack([p.actions for p in parts]),
            np.concatenate([p.valid for p in parts]), parts[0].cycle_time)


def target_schedule(targets: Any, n_motors: int, cycles: int | None = None) -> np.ndarray:
    """Targets (rad/s) as a read-only (T, n_motors) array.

    ``targets`` is (T, n_motors), (T,) (the same for every motor) or a scalar (needs
    ``cycles``); ``cycles`` truncates a longer schedule. Non-finite targets raise.
    """
    arr = np.asarray(targets, dtype=float)
    if arr.ndim == 0:
        if cycles is None:
            raise ValueError("a constant target needs the number of cycles")
        arr = np.full((cycles, n_motors), float(arr))
    elif arr.ndim == 1:
        arr = np.repeat(arr[:, None], n_motors, axis=1)
    elif arr.ndim != 2 or arr.shape[1] != n_motors:
        raise ValueError(f"targets must have shape (cycles, {n_motors}), (cycles,) or (), got "
                         f"{arr.shape}")
    if cycles is not None:
        if cycles > arr.shape[0]:
            raise ValueError(f"targets cover {arr.shape[0]} cycles, {cycles} requested")
        arr = arr[:cycles]
    if not np.all(np.isfinite(arr)):
        raise ValueError("targets must be finite (rad/s)")
    arr = np.ascontiguousarray(arr)
    arr.setflags(write=False)  # controllers get row views; they must not edit the schedule
    return arr


def run(
    plant: Plant,
    controller: Any,
    targets: Any,
    *,
    seed: int | None = None,
    start: Start | None = None,
    cycles: int | None = None,
    observer: Observer | None = None,
    until: Callable[[], bool] | None = None,
) -> Trajectory:
    """Run ``controller`` on ``plant`` over a schedule of targets, as fast as the plant goes.

    Args:
        plant: Any :class:`~nfqdrive.plants.Plant`.
        controller: A :class:`~nfqdrive.control.SpeedController` (``reset(u0)`` is called
            before the first decision) or a plain callable ``(reading, target) -> u``. If it
            has ``last_actions`` (the integrating controllers do), the action index of each
            decision is recorded.
        targets: Target wheel speeds, rad/s (see :func:`target_schedule`).
        seed: Seeds ``plant.reset`` when ``start`` is None.
        start: Continue a running plant from here instead of resetting it (the plant must not
            have been stepped since the reading was taken).
        cycles: Number of decisions (default: the length of ``targets``).
        observer: Called after every step (e.g. a live view).
        until: Checked after every step; True ends the run there (an experiment that decides
            from its readings when it has seen enough).

    Returns:
        The :class:`Trajectory` (every cycle valid), as long as the run went.
    """
    n = int(plant.n_motors)
    schedule = target_schedule(targets, n, cycles)
    total = schedule.shape[0]
    if start is None:
        reading = plant.reset(seed=seed)
        u_before = np.zeros(n)
    else:
        reading = start.reading
        u_before = np.array(check_amplifier_input(start.u, n))
    reset = getattr(controller, "reset", None)
    if callable(reset):
        reset(u_before.copy())
    reports = hasattr(controller, "last_actions")
    speed = np.empty((total + 1, n))
    current = np.empty((total + 1, n))
    sent = np.empty((total, n))
    actions = np.full((total, n), NO_ACTION, dtype=np.int64)
    for t in range(total):
        speed[t] = reading.speed
        current[t] = reading.current
        u = check_amplifier_input(controller(reading, schedule[t]), n)
        sent[t] = u
        if reports:
            actions[t] = controller.last_actions
        after = plant.step(u)
        if observer is not None:
            observer(t, reading, schedule[t], sent[t], after)
        reading = after
        if until is not None and until():
            total = t + 1
            break
    speed[total] = reading.speed
    current[total] = reading.current
    return Trajectory(speed[:total + 1], current[:total + 1], np.array(schedule[:total]),
                      sent[:total], u_before, actions[:total], np.ones(total, dtype=bool),
                      float(plant.cycle_time))


def make_transitions(
    task: SpeedTask,
    *,
    load_input: np.ndarray,
    u_previous: np.ndarray,
    speed: np.ndarray,
    actions: np.ndarray,
    next_load_input: np.ndarray,
    u: np.ndarray,
    next_speed: np.ndarray,
    target: np.ndarray,
) -> Transitions:
    """The task's transitions from motor records, one row per entry (1-D arrays of equal length).

    s = (L, U_prev, target - w, w), a, c = task.cost(s'), s' = (L', U, target - w', w'), with L
    the task's load signal (:meth:`SpeedTask.load_inputs`: current in A, load estimate in A
    per rad/s per cycle, or speed change in rad/s per cycle); speeds and targets in rad/s,
    inputs normalised. Not terminal: the speed task never ends.
    """
    states = task.state_from(load_input, u_previous, target, speed)
    next_states = task.state_from(next_load_input, u, target, next_speed)
    return Transitions(states, actions, task.cost(next_states), next_states,
                       np.zeros(len(states), dtype=bool))


@dataclass(frozen=True, eq=False)
class MadeTransitions:
    """The transitions made from a trajectory and where they came from.

    Attributes:
        transitions: The rows, ordered decision by decision, motor by motor (None if none).
        step: Decision index of each row, (N,).
        motor: Motor index of each row, (N,).
        dropped: Motor-cycles that gave no transition (not valid, a lost reading, no action,
            or an input the action does not explain).
    """

    transitions: Transitions | None
    step: np.ndarray
    motor: np.ndarray
    dropped: int

    def __len__(self) -> int:
        return 0 if self.transitions is None else len(self.transitions)


def transitions(trajectory: Trajectory, task: SpeedTask) -> MadeTransitions:
    """Every (s, a, c, s') of ``trajectory`` under ``task`` that is exactly what the plant saw
    (see the module docstring)."""
    tr = trajectory
    u_prev = tr.u_previous
    known = tr.actions >= 0
    if known.any() and int(tr.actions.max()) >= task.n_actions:
        raise ValueError(f"action index {int(tr.actions.max())} outside the task's "
                         f"{task.n_actions} actions")
    delta = task.action_values[np.where(known, tr.actions, 0)]
    explained = np.abs(np.clip(u_prev + delta, task.config.u_min, task.config.u_max) - tr.u)
    finite = np.isfinite(tr.speed) & np.isfinite(tr.current)
    keep = (tr.valid[:, None] & known & (explained <= 1e-9) & finite[:-1] & finite[1:])
    if task.config.speed_change_input:
        # the speed change a controller saw spans one decision only if the decision before
        # was its own too (a run's first decision sees none: 0)
        before_ok = np.ones_like(keep)
        before_ok[1:] = tr.valid[:-1, None] & finite[:-2]
        keep &= before_ok
    elif task.config.load_signal == "load_estimate":
        # the estimate remembers the whole run: the one recomputed here is the controller's
        # only while every cycle before was its own (a watchdog resets the controller, an
        # overrun skips it)
        keep &= np.cumprod(tr.valid[:, None] & finite[:-1], axis=0).astype(bool)
    step, motor = np.nonzero(keep)
    dropped = int(keep.size - step.size)
    if step.size == 0:
        return MadeTransitions(None, step, motor, dropped)
    load = task.load_inputs(np.where(finite, tr.current, np.nan),
                            np.where(finite, tr.speed, np.nan))
    speed, next_speed = tr.speed[step, motor], tr.speed[step + 1, motor]
    made = make_transitions(
        task, load_input=load[step, motor],
        u_previous=u_prev[step, motor], speed=speed, actions=tr.actions[step, motor],
        next_load_input=load[step + 1, motor],
        u=tr.u[step, motor], next_speed=next_speed, target=tr.target[step, motor])
    return MadeTransitions(made, step, motor, dropped)
