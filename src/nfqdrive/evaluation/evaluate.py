"""Evaluate any controller on any plant against a reference: the bound where the plant has
models, a tuned baseline where it has none."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nfqdrive.evaluation.bound import bound_for_tasks
from nfqdrive.evaluation.metrics import score
from nfqdrive.evaluation.rollout import LEAD_IN, Rollout, plan, rollout
from nfqdrive.evaluation.tasks import TaskSet
from nfqdrive.plants.model import DriveModel, drive_models
from nfqdrive.plants.protocol import Plant


@dataclass(frozen=True)
class Reference:
    """What a controller's steps outside the band are divided by.

    Attributes:
        steps: The reference's steps outside the band per task, (n,).
        kind: ``"bound"`` (dynamic programming on the plant's models: no controller with the
            same actions does better), ``"search"`` (achieved by a search on a noise-free copy:
            an upper limit of the optimum) or ``"baseline"`` (a tuned baseline controller on
            the plant itself: no bound, labelled as such).
        description: One line for reports.
    """

    steps: np.ndarray
    kind: str
    description: str


def task_models(plant: Plant, tasks: TaskSet, lead_in: int = LEAD_IN) -> list[DriveModel] | None:
    """The model of the motor each task runs on (as :func:`~nfqdrive.evaluation.rollout.plan`
    assigns them), or None when the plant offers no models."""
    models = drive_models(plant)
    if models is None:
        return None
    assignment = plan(tasks, int(plant.n_motors), lead_in).motor
    return [models[m] for m in assignment]


def bound_reference(plant: Plant, tasks: TaskSet, action_values, band: float) -> Reference:
    """The bound of ``tasks`` on ``plant``'s models (ValueError if it has none)."""
    models = task_models(plant, tasks)
    if models is None:
        raise ValueError(f"{type(plant).__name__} offers no drive models (the optional "
                         "drive_models() of nfqdrive.plants.model): no bound can be computed; "
                         "use a baseline reference")
    steps = bound_for_tasks(tasks, models, np.asarray(action_values), band)
    return Reference(steps, "bound", "fewest cycles outside the band any controller with the "
                     "same integrating actions achieves on the plant's noise-free model "
                     "(dynamic programming)")


def baseline_reference(controller, plant: Plant, tasks: TaskSet, band: float, *, seed: int,
                       name: str) -> Reference:
    """A baseline controller's own steps on ``plant`` as the reference (no bound)."""
    from nfqdrive.evaluation.metrics import task_metrics

    run = rollout(controller, plant, tasks, seed=seed)
    return Reference(task_metrics(run, band).steps_outside_band, "baseline",
                     f"{name} on the plant itself (a reference, not a bound)")


def evaluate(controller, plant: Plant, tasks: TaskSet, reference: Reference, band: float, *,
             seed: int, lead_in: int = LEAD_IN) -> tuple[dict, Rollout]:
    """The controller's :func:`~nfqdrive.evaluation.metrics.score` on ``tasks`` on ``plant``
    (reset with ``seed``) against ``reference``, and its rollout."""
    run = rollout(controller, plant, tasks, seed=seed, lead_in=lead_in)
    return score(run, reference.steps, band, reference=reference.kind), run


@dataclass(frozen=True)
class Bench:
    """One evaluation set-up: a plant, the tasks it runs, the reference and the noise seed.

    Attributes:
        name: Label (e.g. the load condition).
        plant: The plant the tasks run on (reset with ``seed`` for every controller).
        tasks: The tasks.
        reference: What the steps outside the band are divided by.
        band: Tolerance, rad/s.
        seed: Plant-noise seed of every rollout.
        reachable_speed: The drive's largest holdable |speed|, rad/s (None if unknown).
        lead_in: Cycles each motor is driven to its first task's start before scoring.
    """

    name: str
    plant: Plant
    tasks: TaskSet
    reference: Reference
    band: float
    seed: int
    reachable_speed: float | None = None
    lead_in: int = LEAD_IN

    def score(self, controller) -> tuple[dict, Rollout]:
        """The controller's score and rollout on this bench."""
        return evaluate(controller, self.plant, self.tasks, self.reference, self.band,
                        seed=self.seed, lead_in=self.lead_in)


#: A task lasts at least this many of the drive's 63 % step times, so a slow drive can reach
#: and hold each target: the paper's 100 cycles of 33 ms are 3.9 of the Tribot's under its
#: heavy load (0.85 s), the slowest it was evaluated on.
TASK_TIME_CONSTANTS = 3.9


def drive_band(params) -> float:
    """A simulated drive's (``MotorParams``) default band, rad/s:
    :func:`~nfqdrive.learning.identify.default_band` of its free reachable speed and its speed
    noise (the paper's 5 rad/s on the Tribot), whatever load it learns on, so every load of
    one drive is judged against one band."""
    from nfqdrive.evaluation.tasks import SteadyStateMap
    from nfqdrive.learning.identify import default_band
    from nfqdrive.plants.dc_motor import DCMotor

    reach = SteadyStateMap(DCMotor(params).drive_models()[0]).reachable_speed
    return default_band(reach, params.speed_noise)


def task_cycles(params, load, minimum: int = 100) -> int:
    """Cycles per evaluation task for a simulated drive: ``minimum``, or more for a slow one
    (:data:`TASK_TIME_CONSTANTS` of its 63 % step time at full duty)."""
    from nfqdrive.plants.motors.measure import step_time_constant

    tau = step_time_constant(params, load)
    return max(minimum, math.ceil(TASK_TIME_CONSTANTS * tau / params.cycle_time))


def motor_bench(load, params=None, *, n_tasks: int = 20, seed: int = 1000,
                task_seed: int | None = None, action_values=None, band: float = 5.0,
                target_fraction: float = 0.9, cycles: int | None = None) -> Bench:
    """The simulated drive's bench for one load (a name in ``params.loads`` or a
    LoadCondition): a chain of ``n_tasks`` set-point changes over ``target_fraction`` of its
    reachable speed (task seed ``task_seed``, default ``seed``) of ``cycles`` cycles each
    (default :func:`task_cycles`), one simulated motor per task, sensor noise seeded with
    ``seed``, and the bound."""
    from nfqdrive.control.task import SpeedTaskConfig
    from nfqdrive.evaluation.tasks import SteadyStateMap, make_task_set
    from nfqdrive.plants.dc_motor import DCMotor, MotorParams

    params = params if params is not None else MotorParams()
    cycles = cycles if cycles is not None else task_cycles(params, load)
    plant = DCMotor(params, n_motors=n_tasks, load=load)
    name = plant.loads[0].name
    reach = SteadyStateMap(plant.drive_models()[0]).reachable_speed
    tasks = make_task_set(reach, n_tasks, seed=seed if task_seed is None else task_seed,
                          band=band, target_fraction=target_fraction, name=name, cycles=cycles)
    actions = SpeedTaskConfig().action_values if action_values is None else action_values
    return Bench(name, plant, tasks, bound_reference(plant, tasks, actions, band), band, seed,
                 reach, lead_in=cycles)
