"""The PID baseline tuned by an optimiser on the evaluation tasks, and the paper's fig. 9.

``notes/evaluation.md`` ("Baselines, fairly"): PI(D) with anti-windup on the same plant, cycle
time and U limits as the learned controller, its gains tuned by an optimiser on the same task
sets - once one gain set for all load conditions (what the learned controller must do too),
once per load (its best case) - and both applying u directly and restricted to the paper's
integrating action set. Then the paper's fig. 9 sequence, -28 then -82 rad/s, per load.

Tuning objective (per candidate gain set, summed over its tasks)::

    J = steps outside the band + tie_break * sum_t |E_t| / band

The first term is the figure every controller is scored on (eq. 2's cumulated cost / c); it is
piecewise constant in the gains, so the small second term orders candidates on its plateaus
(default weight 1e-4: a whole task of 100 cycles at 10 bands of error adds 0.1, less than one
step). The optimiser is scipy's differential evolution on log10 gains (global, derivative-free,
indifferent to plateaus), seeded, with every generation's population evaluated in one
vectorised rollout (candidates x tasks motors) in which each candidate sees exactly the plant
noise the evaluation rollout gives that task; then a short Nelder-Mead polish of the best.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from scipy import optimize

from nfqdrive.control.base import SpeedController
from nfqdrive.control.pid import PID, IntegratingPID, InverseSteadyState, PIDGains
from nfqdrive.control.task import SpeedTaskConfig
from nfqdrive.evaluation.rollout import Rollout
from nfqdrive.evaluation.tasks import SteadyStateMap, TaskSet
from nfqdrive.experiments.reporting import fmt, json_default
from nfqdrive.plants.dc_motor import DCMotor, MotorParams

#: Load conditions of the comparison, in the order of figures and tables.
LOAD_NAMES = ("air", "floor", "heavy")


@dataclass(frozen=True)
class TuningConfig:
    """How PID gains are tuned (differential evolution on log10 gains, then Nelder-Mead)."""

    budget: int = 1200
    """Candidate gain sets differential evolution evaluates per tuning run (population times
    generations, at least two generations)."""
    popsize: int = 10
    """Population size per tuned dimension (scipy's ``popsize``)."""
    polish_evaluations: int = 60
    """Nelder-Mead evaluations polishing the best candidate (0 = no polish)."""
    derivative: bool = True
    """Tune kd and the derivative filter too (PID); False tunes kp and ki only (PI)."""
    tie_break: float = 1e-4
    """Weight of sum |E| / band (per task and cycle) added to the steps outside the band."""
    kp_range: tuple[float, float] = (1e-4, 0.3)
    """Search range of kp, u per rad/s (log-uniform)."""
    ki_range: tuple[float, float] = (1e-3, 10.0)
    """Search range of ki, u per rad (per rad/s of error and s), log-uniform."""
    kd_range: tuple[float, float] = (1e-6, 1e-2)
    """Search range of kd, s per rad/s (log-uniform; the lower end is practically PI)."""
    filter_range: tuple[float, float] = (1e-3, 0.3)
    """Search range of the derivative filter time constant, s (log-uniform)."""
    start: PIDGains = PIDGains(kp=0.01, ki=0.1, kd=1e-5, derivative_filter=0.033)
    """Gains placed in the initial population (and the reference the tuner must beat)."""
    anti_windup: str = "conditional"
    """Anti-windup scheme of the tuned PID (see :data:`nfqdrive.control.pid.ANTI_WINDUP`)."""
    seed: int = 0
    """Seeds differential evolution's generator."""

    def __post_init__(self) -> None:
        if self.budget < 2 or self.popsize < 1 or self.polish_evaluations < 0:
            raise ValueError("need budget >= 2, popsize >= 1, polish_evaluations >= 0")
        if not (self.tie_break >= 0.0 and math.isfinite(self.tie_break)):
            raise ValueError(f"tie_break must be finite and >= 0, got {self.tie_break}")
        for name in ("kp_range", "ki_range", "kd_range", "filter_range"):
            low, high = getattr(self, name)
            if not 0.0 < low < high < math.inf:
                raise ValueError(f"TuningConfig.{name} must be 0 < low < high, got {low, high}")

    def to_dict(self) -> dict:
        """JSON-able dict of the fields."""
        data = dataclasses.asdict(self)
        data["start"] = self.start.to_dict()
        for name in ("kp_range", "ki_range", "kd_range", "filter_range"):
            data[name] = list(data[name])
        return data

    def bounds(self) -> list[tuple[float, float]]:
        """log10 bounds of the tuned parameters, in the order of :meth:`decode`."""
        ranges = [self.kp_range, self.ki_range]
        if self.derivative:
            ranges += [self.kd_range, self.filter_range]
        return [(math.log10(lo), math.log10(hi)) for lo, hi in ranges]

    def encode(self, gains: PIDGains) -> np.ndarray:
        """log10 parameter vector of a gain set, clipped into the bounds."""
        values = [gains.kp, gains.ki]
        if self.derivative:
            values += [gains.kd, gains.derivative_filter]
        x = np.log10(np.maximum(values, 1e-300))
        bounds = np.array(self.bounds())
        return np.clip(x, bounds[:, 0], bounds[:, 1])

    def decode(self, x: np.ndarray, feedforward: bool = False) -> PIDGains:
        """The gain set of a log10 parameter vector."""
        v = 10.0 ** np.asarray(x, dtype=float)
        if self.derivative:
            return PIDGains(float(v[0]), float(v[1]), float(v[2]), float(v[3]), feedforward)
        return PIDGains(float(v[0]), float(v[1]), feedforward=feedforward)


@dataclass(frozen=True)
class PIDVariant:
    """One PID baseline of the comparison."""

    name: str
    """Key in results (``pid_joint``, ``pid_per_load``, ...)."""
    integrating: bool
    """Restricted to the integrating action set (:class:`IntegratingPID`) or u directly."""
    joint: bool
    """One gain set for every load condition (True) or one per load (False)."""
    feedforward: bool = False
    """Static feedforward from a steady-state curve: per load its own curve, joint the mean
    of the loads' curves (the joint controller does not know the load)."""
    description: str = ""
    """One line for the report."""


#: The baselines :func:`run_pid_experiment` tunes and evaluates.
VARIANTS: tuple[PIDVariant, ...] = (
    PIDVariant("pid_joint", False, True, description="PID, u direct, one gain set for all loads"),
    PIDVariant("pid_per_load", False, False, description="PID, u direct, gains per load"),
    PIDVariant("pid_integrating_joint", True, True,
               description="PID restricted to the integrating actions dU, one gain set"),
    PIDVariant("pid_integrating_per_load", True, False,
               description="PID restricted to the integrating actions dU, gains per load"),
    PIDVariant("pid_ff_joint", False, True, True,
               description="PID + feedforward from the mean steady-state curve, one gain set"),
    PIDVariant("pid_ff_per_load", False, False, True,
               description="PID + feedforward from the load's own steady-state curve, per load"),
)


# ------------------------------------------------------------------ feedforward maps
def steady_state_feedforward(load: str | Sequence[str], params: MotorParams) -> InverseSteadyState:
    """Inverse steady-state curve of one load, or of the mean of several loads' curves."""
    names = [load] if isinstance(load, str) else list(load)
    maps = [SteadyStateMap(name, params) for name in names]
    speed = np.mean([m.speed for m in maps], axis=0)
    return InverseSteadyState(maps[0].u, speed)


class PerMotorFeedforward:
    """Feedforward with a map per motor, chosen by each motor's load condition."""

    def __init__(self, loads: Sequence[str], maps: dict[str, Callable]) -> None:
        self.loads = np.asarray(loads)
        self.maps = maps
        self._masks = {name: self.loads == name for name in maps}

    def __call__(self, speed: np.ndarray) -> np.ndarray:
        """Input per motor (normalised) holding ``speed`` (rad/s) under its load."""
        out = np.zeros_like(np.asarray(speed, dtype=float))
        for name, mask in self._masks.items():
            if mask.any():
                out[mask] = self.maps[name](speed[mask])
        return out


def make_pid(
    variant: PIDVariant,
    gains: PIDGains | dict[str, PIDGains] | Sequence[PIDGains],
    loads: Sequence[str],
    params: MotorParams,
    task: SpeedTaskConfig,
    anti_windup: str = "conditional",
) -> PID:
    """The controller of ``variant`` for motors under ``loads`` (one entry per motor).

    ``gains`` is one gain set, one per load condition (a dict; per-load variants) or one per
    motor (a sequence; for tuning many candidates at once).
    """
    loads = list(loads)
    if isinstance(gains, dict):
        per_motor = [gains[name] for name in loads]
    else:
        per_motor = gains
    ff = None
    if variant.feedforward:
        if variant.joint:
            ff = steady_state_feedforward(LOAD_NAMES, params)
        else:
            ff = PerMotorFeedforward(loads, {name: steady_state_feedforward(name, params)
                                             for name in dict.fromkeys(loads)})
    kwargs = {"cycle_time": params.cycle_time, "feedforward_map": ff, "anti_windup": anti_windup}
    if variant.integrating:
        return IntegratingPID(per_motor, task, **kwargs)
    return PID(per_motor, u_min=task.u_min, u_max=task.u_max, **kwargs)


# ------------------------------------------------------------------ rollouts of many copies
def rollout_copies(
    controller: SpeedController,
    tasks: TaskSet,
    copies: int,
    *,
    params: MotorParams | None = None,
    seed: int = 0,
    noise_blocks: Sequence[int] | None = None,
) -> Rollout:
    """:func:`~nfqdrive.evaluation.rollout.rollout` of ``copies`` stacked copies of a task set.

    Row ``c * n + i`` is copy c of task i; the controller must be built for all rows (e.g.
    one gain set per copy). Every copy sees exactly the sensor noise that ``rollout(block,
    seed=seed)`` gives its task, where the task set is split into consecutive blocks of
    ``noise_blocks`` tasks (default: one block) - the evaluation rolls out each load's task set
    on its own. The plant runs noise-free and each block's noise is drawn here as a seeded
    DCMotor of that many motors would draw it, then tiled over the copies (tested against
    ``rollout``, so a change in the plant's draws shows up).
    """
    params = params if params is not None else MotorParams()
    n, cycles = tasks.targets.shape
    blocks = [n] if noise_blocks is None else [int(b) for b in noise_blocks]
    if sum(blocks) != n or min(blocks) < 1:
        raise ValueError(f"noise_blocks {blocks} must be positive and add up to {n} tasks")
    stacked = TaskSet.concatenate([tasks] * copies, tasks.name)
    quiet = params.replace(speed_noise=0.0, current_noise=0.0)
    plant = DCMotor(quiet, n_motors=n * copies, load=list(stacked.loads))
    rngs = [np.random.default_rng(seed) for _ in blocks]

    def draw(scale: float) -> np.ndarray:
        return np.tile(np.concatenate([rng.normal(0.0, scale, b)
                                       for rng, b in zip(rngs, blocks, strict=True)]), copies)

    def noisy(reading):
        # the plant's order within a cycle: speed noise first, then current noise
        speed, current = reading.speed, reading.current
        if params.speed_noise:
            speed = speed + draw(params.speed_noise)
        if params.current_noise:
            current = current + draw(params.current_noise)
        return type(reading)(current=current, speed=speed)

    reading = noisy(plant.reset(seed=0, speed=stacked.initial_speed, u=stacked.initial_u))
    controller.reset(stacked.initial_u.copy())
    speed = np.empty((n * copies, cycles))
    current = np.empty((n * copies, cycles))
    u_log = np.empty((n * copies, cycles))
    for t in range(cycles):
        speed[:, t] = reading.speed
        current[:, t] = reading.current
        u = controller(reading, stacked.targets[:, t])
        u_log[:, t] = u
        reading = noisy(plant.step(u))
    return Rollout(speed, current, u_log, stacked.targets.copy(), stacked.initial_u.copy(),
                   plant.cycle_time)


# ------------------------------------------------------------------ tuning
@dataclass
class TuningResult:
    """What one tuning run found."""

    gains: PIDGains
    """The best gain set."""
    objective: float
    """Its objective J (steps outside the band + tie-break term)."""
    steps_outside_band: int
    """Its steps outside the band, summed over the tuning tasks."""
    start_objective: float
    """J of the configured start gains."""
    evaluations: int
    """Candidate gain sets evaluated (optimiser and polish)."""
    history: list[float] = field(default_factory=list)
    """Best J after each differential-evolution generation."""

    def to_dict(self) -> dict:
        """JSON-able dict."""
        return {"gains": self.gains.to_dict(), "objective": self.objective,
                "steps_outside_band": self.steps_outside_band,
                "start_objective": self.start_objective, "evaluations": self.evaluations,
                "history": list(self.history)}


class GainObjective:
    """J for many candidate gain sets at once on one task set (see the module docstring).

    Args:
        variant: Which controller structure the gains are for.
        tasks: The tuning tasks.
        config: Tuning settings (parametrisation, tie-break weight, anti-windup scheme).
        params: The plant.
        task: The speed task (band, action set, U limits).
        seed: Plant noise seed, as in the evaluation rollout.
        noise_blocks: Tasks per separately seeded evaluation rollout (:func:`rollout_copies`).
    """

    def __init__(self, variant: PIDVariant, tasks: TaskSet, config: TuningConfig,
                 params: MotorParams, task: SpeedTaskConfig, seed: int,
                 noise_blocks: Sequence[int] | None = None) -> None:
        self.noise_blocks = noise_blocks
        self.variant = variant
        self.tasks = tasks
        self.config = config
        self.params = params
        self.task = task
        self.seed = seed
        self.evaluations = 0

    def gains(self, x: np.ndarray) -> PIDGains:
        """The gain set of log10 parameters ``x``."""
        return self.config.decode(x, self.variant.feedforward)

    def evaluate(self, candidates: Sequence[PIDGains]) -> tuple[np.ndarray, np.ndarray]:
        """(J, steps outside the band) per candidate."""
        copies = len(candidates)
        n = self.tasks.n_tasks
        per_motor = [g for g in candidates for _ in range(n)]
        loads = list(self.tasks.loads) * copies
        controller = make_pid(self.variant, per_motor, loads, self.params, self.task,
                              self.config.anti_windup)
        run = rollout_copies(controller, self.tasks, copies, params=self.params, seed=self.seed,
                             noise_blocks=self.noise_blocks)
        error = np.abs(run.error).reshape(copies, n, -1)
        steps = (error >= self.task.band).sum(axis=(1, 2))
        self.evaluations += copies
        return steps + self.config.tie_break * error.sum(axis=(1, 2)) / self.task.band, steps

    def __call__(self, x: np.ndarray) -> np.ndarray | float:
        """J of log10 parameters: x of shape (D,) -> float, (D, S) -> (S,) (vectorised)."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            return float(self.evaluate([self.gains(x)])[0][0])
        return self.evaluate([self.gains(col) for col in x.T])[0]


def tune_gains(
    variant: PIDVariant,
    tasks: TaskSet,
    *,
    config: TuningConfig | None = None,
    params: MotorParams | None = None,
    task: SpeedTaskConfig | None = None,
    seed: int = 0,
    noise_blocks: Sequence[int] | None = None,
) -> TuningResult:
    """Tune one gain set of ``variant`` on ``tasks`` (all tasks, all their loads, jointly).

    Args:
        variant: Controller structure (actuator, feedforward); ``joint`` is not used here -
            pass one load's tasks for a per-load gain set.
        tasks: Tuning tasks (the evaluation's own task set, as the notes ask).
        config: Optimiser settings and budget.
        params: The plant (default: the Tribot's drive).
        task: The speed task (band, action set, U limits; default: the paper's).
        seed: Plant-noise seed of the rollouts (the evaluation's seed).
        noise_blocks: Tasks per separately seeded evaluation rollout (:func:`rollout_copies`;
            default: the evaluation rolls out ``tasks`` in one go).
    """
    config = config if config is not None else TuningConfig()
    params = params if params is not None else MotorParams()
    task = task if task is not None else SpeedTaskConfig()
    objective = GainObjective(variant, tasks, config, params, task, seed, noise_blocks)
    bounds = config.bounds()
    dim = len(bounds)
    population = config.popsize * dim
    maxiter = max(1, config.budget // population - 1)
    x0 = config.encode(config.start)
    start_objective = objective(x0)
    history: list[float] = []

    def record(intermediate_result) -> None:
        history.append(float(intermediate_result.fun))

    result = optimize.differential_evolution(
        objective, bounds, maxiter=maxiter, popsize=config.popsize, tol=1e-3,
        rng=np.random.default_rng(config.seed), x0=x0, polish=False, vectorized=True,
        updating="deferred", init="latinhypercube", callback=record,
    )
    best_x, best_j = np.asarray(result.x), float(result.fun)
    if config.polish_evaluations:
        lo, hi = np.array(bounds).T
        polished = optimize.minimize(
            lambda x: objective(np.clip(x, lo, hi)), best_x, method="Nelder-Mead",
            options={"maxfev": config.polish_evaluations, "initial_simplex": _simplex(best_x),
                     "xatol": 1e-3, "fatol": 1e-3},
        )
        if polished.fun < best_j:
            best_x, best_j = np.clip(polished.x, lo, hi), float(polished.fun)
    gains = objective.gains(best_x)
    _, steps = objective.evaluate([gains])
    return TuningResult(gains=gains, objective=best_j, steps_outside_band=int(steps[0]),
                        start_objective=start_objective, evaluations=objective.evaluations,
                        history=history)


def _simplex(x: np.ndarray, spread: float = 0.1) -> np.ndarray:
    """Nelder-Mead start simplex: ``spread`` decades (about 25 %) along each log-gain."""
    return np.vstack([x, x + spread * np.eye(x.size)])


def tune_variant(
    variant: PIDVariant,
    tasks_by_load: dict[str, TaskSet],
    *,
    config: TuningConfig,
    params: MotorParams,
    task: SpeedTaskConfig,
    seed: int,
) -> dict[str, TuningResult]:
    """Tuning results keyed by load (per-load variants) or ``"joint"`` (joint variants)."""
    if variant.joint:
        joint = TaskSet.concatenate(list(tasks_by_load.values()), "joint")
        blocks = [t.n_tasks for t in tasks_by_load.values()]
        return {"joint": tune_gains(variant, joint, config=config, params=params, task=task,
                                    seed=seed, noise_blocks=blocks)}
    return {load: tune_gains(variant, tasks, config=config, params=params, task=task, seed=seed)
            for load, tasks in tasks_by_load.items()}


# ------------------------------------------------------------------ the experiment
#: The paper's fig. 9 sequence: set points (rad/s) and cycles each (30 % -> 80 % of max speed).
FIG9_SET_POINTS = (-28.0, -82.0)
FIG9_CYCLES_EACH = 100
#: Controllers drawn in fig. 9: key -> (label, colour, line style).
FIG9_STYLE = {
    "pid_joint": ("PID, one gain set (tuned)", "tab:red", "-"),
    "pid_per_load": ("PID, gains per load (tuned)", "tab:orange", "--"),
    "nfq": ("NFQ (learned)", "tab:blue", "-"),
}
GAINS_FILE = "pid_gains.json"


def _progress(progress: Callable[[str], None] | None, message: str) -> None:
    if progress is not None:
        progress(message)


def load_or_tune(
    variants: Sequence[PIDVariant],
    tasks_by_load: dict[str, TaskSet],
    *,
    config: TuningConfig,
    params: MotorParams,
    task: SpeedTaskConfig,
    seed: int,
    path: Path,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict[str, TuningResult]]:
    """Tuning results per variant, read from ``path`` where it holds this very set-up, else
    tuned and written there (after each variant, so an interrupted run resumes)."""
    key = {
        "tuning": config.to_dict(),
        "params": dataclasses.asdict(params),
        # only what the PID's objective and actuator depend on (not the learner's settings)
        "task": {"band": task.band, "action_values": list(task.action_values),
                 "u_min": task.u_min, "u_max": task.u_max},
        "seed": seed,
        "tasks": {load: {"n": ts.n_tasks, "cycles": ts.cycles, "name": ts.name,
                         "targets": ts.targets[:, 0].round(6).tolist()}
                  for load, ts in tasks_by_load.items()},
    }
    key = json.loads(json.dumps(key))  # normalise tuples and floats as the file holds them
    cached: dict = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError:
            data = {}
        if data.get("key") == key:
            cached = data.get("variants", {})
    results: dict[str, dict[str, TuningResult]] = {}
    for variant in variants:
        entry = cached.get(variant.name)
        if entry is not None and entry.get("definition") == dataclasses.asdict(variant):
            results[variant.name] = {
                k: TuningResult(gains=PIDGains.from_dict(v["gains"]), objective=v["objective"],
                                steps_outside_band=v["steps_outside_band"],
                                start_objective=v["start_objective"],
                                evaluations=v["evaluations"], history=v["history"])
                for k, v in entry["results"].items()
            }
            _progress(progress, f"gains of {variant.name} read from {path}")
            continue
        _progress(progress, f"tuning {variant.name}")
        results[variant.name] = tune_variant(variant, tasks_by_load, config=config,
                                             params=params, task=task, seed=seed)
        cached[variant.name] = {"definition": dataclasses.asdict(variant),
                                "results": {k: r.to_dict()
                                            for k, r in results[variant.name].items()}}
        path.write_text(json.dumps({"key": key, "variants": cached}, indent=2))
    return results


def _gains_for(results: dict[str, TuningResult]) -> PIDGains | dict[str, PIDGains]:
    if "joint" in results:
        return results["joint"].gains
    return {load: r.gains for load, r in results.items()}


def _resolve_nfq(nfq, learning, params: MotorParams, out_dir: Path,
                 progress: Callable[[str], None] | None):
    """(controller, description) from a controller, a file, or a fresh learning run."""
    from nfqdrive.control.nfq_controller import NFQController

    if isinstance(nfq, NFQController):
        return nfq, {"source": "given controller"}
    if nfq is not None:
        return NFQController.load(nfq), {"source": f"file {nfq}"}
    from nfqdrive.experiments.learning import LearningConfig, learn_growing_batch

    config = learning if learning is not None else LearningConfig()
    _progress(progress, f"learning an NFQ controller ({config.episodes} episodes on "
                        f"{config.load})")
    result = learn_growing_batch(config, params)
    path = result.controller.save(out_dir / "nfq_controller.npz")
    return result.controller, {
        "source": f"learned here (growing batch, saved to {path.name})",
        "learning": config.to_dict(),
        "transitions": len(result.transitions),
        "interaction_seconds": result.interaction_seconds,
    }


def _figures(run: Rollout, bound_steps: np.ndarray, band: float) -> dict:
    from nfqdrive.evaluation.metrics import optimality_ratio, task_metrics

    metrics = task_metrics(run, band)
    summary = metrics.summary()
    return {
        "optimality_ratio": _finite(optimality_ratio(metrics.steps_outside_band, bound_steps)),
        "settled_fraction": summary["settled_fraction"],
        "overshoot": summary["max_overshoot"],
        "steps_outside_band": summary["steps_outside_band"],
        "mean_overshoot": summary["mean_overshoot"],
        "mean_time_to_reach": summary["mean_time_to_reach"],
        "mean_steady_state_error": summary["mean_steady_state_error"],
        "mean_effort": summary["mean_effort"],
        "tasks": summary["tasks"],
    }


def _evaluate(controllers: dict[str, Callable[[str, TaskSet], SpeedController]],
              tasks_by_load: dict[str, TaskSet], bound: dict[str, np.ndarray],
              params: MotorParams, band: float, seed: int) -> tuple[dict, dict]:
    """metrics[controller][load | "all"] and the rollouts, every controller on the same
    per-load task sets and noise seed."""
    from nfqdrive.evaluation.metrics import optimality_ratio
    from nfqdrive.evaluation.rollout import rollout

    metrics: dict[str, dict] = {}
    runs: dict[str, dict[str, Rollout]] = {}
    for name, factory in controllers.items():
        metrics[name], runs[name] = {}, {}
        for load, tasks in tasks_by_load.items():
            run = rollout(factory(load, tasks), tasks, params=params, seed=seed)
            runs[name][load] = run
            metrics[name][load] = _figures(run, bound[load], band)
        per = metrics[name]
        steps = sum(per[load]["steps_outside_band"] for load in tasks_by_load)
        n = sum(per[load]["tasks"] for load in tasks_by_load)
        metrics[name]["all"] = {
            "optimality_ratio": _finite(optimality_ratio(steps, sum(int(b.sum())
                                                                    for b in bound.values()))),
            "settled_fraction": sum(per[ld]["settled_fraction"] * per[ld]["tasks"]
                                    for ld in tasks_by_load) / n,
            "overshoot": max(per[load]["overshoot"] for load in tasks_by_load),
            "steps_outside_band": steps,
            "tasks": n,
        }
    metrics["bound"] = {load: {"optimality_ratio": 1.0, "settled_fraction": None,
                               "overshoot": None, "steps_outside_band": int(b.sum()),
                               "tasks": int(b.size)} for load, b in bound.items()}
    metrics["bound"]["all"] = {"optimality_ratio": 1.0, "settled_fraction": None,
                               "overshoot": None,
                               "steps_outside_band": int(sum(b.sum() for b in bound.values())),
                               "tasks": int(sum(b.size for b in bound.values()))}
    return metrics, runs


def _sequence_figures(run: Rollout, band: float, bound_steps: int) -> dict:
    """Fig. 9 numbers of a one-task two-set-point rollout."""
    speed, target = run.speed[0], run.target[0]
    change = int(np.flatnonzero(np.diff(target))[0]) + 1
    first, second = target[0], target[change]
    start = speed[0]
    sign1 = np.sign(first - start)
    sign2 = np.sign(second - first)
    inside = np.abs(target - speed) < band
    reach_first = np.flatnonzero(inside[:change])
    reach_second = np.flatnonzero(inside[change:])
    outside = ~inside
    return {
        "steps_outside_band": int(outside.sum()),
        "steps_outside_band_first": int(outside[:change].sum()),
        "steps_outside_band_second": int(outside[change:].sum()),
        "bound_steps_outside_band": int(bound_steps),
        "overshoot_first": float(max(0.0, np.max(sign1 * (speed[:change] - first)))),
        "overshoot_second": float(max(0.0, np.max(sign2 * (speed[change:] - second)))),
        "time_to_reach_first_cycles": int(reach_first[0]) if reach_first.size else None,
        "time_to_reach_second_cycles": int(reach_second[0]) if reach_second.size else None,
        "time_to_reach_second_s": (float(reach_second[0] * run.cycle_time)
                                   if reach_second.size else None),
        "steady_state_error_second": float(np.abs(target - speed)[-20:].mean()),
    }


def _plot_fig9(path: Path, runs: dict[str, dict[str, Rollout]], band: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loads = list(next(iter(runs.values())))
    fig, axes = plt.subplots(2, len(loads), figsize=(5 * len(loads), 6.5), sharex=True,
                             gridspec_kw={"height_ratios": [2.2, 1]}, squeeze=False)
    for col, load in enumerate(loads):
        top, bottom = axes[0, col], axes[1, col]
        any_run = runs[next(iter(runs))][load]
        time = np.arange(any_run.target.shape[1]) * any_run.cycle_time
        target = any_run.target[0]
        top.fill_between(time, target - band, target + band, color="0.85", step="post",
                         label=f"target +- {band:g} rad/s")
        top.step(time, target, where="post", color="0.4", lw=1, ls=":")
        for name, (label, color, ls) in FIG9_STYLE.items():
            if name not in runs:
                continue
            run = runs[name][load]
            top.plot(time, run.speed[0], color=color, ls=ls, lw=1.4, label=label)
            bottom.step(time, run.u[0], where="post", color=color, ls=ls, lw=1.2)
        top.set_title(f"load {load}")
        top.set_ylabel("wheel speed (rad/s)")
        bottom.set_ylabel("u (normalised)")
        bottom.set_xlabel("time (s)")
        top.grid(alpha=0.3)
        bottom.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    fig.suptitle("Paper fig. 9: PID vs learned controller, -28 then -82 rad/s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_pid_experiment(
    out_dir: Path,
    *,
    seed: int = 0,
    nfq=None,
    tasks_per_load: int = 20,
    tuning_budget: int | TuningConfig = 1200,
    learning=None,
    params: MotorParams | None = None,
    variants: Sequence[PIDVariant] = VARIANTS,
    held_out: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Tune the PID baselines, compare them with an NFQ controller, draw fig. 9, report.

    Args:
        out_dir: Output directory (created): ``fig9.png``, ``report.md``, ``metrics.json``,
            ``pid_gains.json`` (the tuned gains; reused when the set-up is unchanged), and
            ``nfq_controller.npz`` if the controller is learned here.
        seed: Seeds the task sets (``make_task_set(load, tasks_per_load, seed=seed)``), the
            plant noise of every evaluation rollout, the tuner and a learning run.
        nfq: An ``NFQController``, a path to a controller file, or None to learn one with
            ``learn_growing_batch(learning)``.
        tasks_per_load: Tasks per load condition (tuning and evaluation set).
        tuning_budget: Candidate gain sets per tuning run, or a full :class:`TuningConfig`.
        learning: ``LearningConfig`` of the learning run when ``nfq`` is None (default: the
            paper's 60 episodes on the free motor, seeded with ``seed``).
        params: The plant (default: the Tribot's drive, with its sensor noise).
        variants: PID baselines to tune and evaluate.
        held_out: Also evaluate everything on fresh task sets (seed + 1) the PIDs were not
            tuned on.
        progress: Called with a one-line message at each stage.

    Returns:
        The content of ``metrics.json``.
    """
    from nfqdrive.evaluation.bound import bang_bang_steps, bound_for_tasks
    from nfqdrive.evaluation.rollout import rollout
    from nfqdrive.evaluation.tasks import make_task_set, sequence_task

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    params = params if params is not None else MotorParams()
    if isinstance(tuning_budget, TuningConfig):
        tuning = tuning_budget
    else:
        tuning = TuningConfig(budget=int(tuning_budget), seed=seed)
    if learning is None and nfq is None:
        from nfqdrive.experiments.learning import LearningConfig

        learning = LearningConfig(seed=seed)
    controller, nfq_info = _resolve_nfq(nfq, learning, params, out_dir, progress)
    task = controller.task.config  # the band and actions the learned controller works with
    actions = np.asarray(task.action_values)

    tasks_by_load = {load: make_task_set(load, tasks_per_load, seed=seed, band=task.band,
                                         params=params) for load in LOAD_NAMES}
    tuned = load_or_tune(variants, tasks_by_load, config=tuning, params=params, task=task,
                         seed=seed, path=out_dir / GAINS_FILE, progress=progress)

    def pid_factory(variant: PIDVariant):
        gains = _gains_for(tuned[variant.name])
        return lambda load, tasks: make_pid(variant, gains, tasks.loads, params, task,
                                            tuning.anti_windup)

    def nfq_factory(load, tasks):
        return controller

    factories = {v.name: pid_factory(v) for v in variants}
    factories["nfq"] = nfq_factory

    _progress(progress, "computing the bound (dynamic programming on the noise-free plant)")
    bound = {load: bound_for_tasks(ts, actions, task.band, params)
             for load, ts in tasks_by_load.items()}
    _progress(progress, "evaluating on the tuning task sets")
    metrics, _ = _evaluate(factories, tasks_by_load, bound, params, task.band, seed)

    held = None
    if held_out:
        held_tasks = {load: make_task_set(load, tasks_per_load, seed=seed + 1, band=task.band,
                                          params=params) for load in LOAD_NAMES}
        _progress(progress, "evaluating on held-out task sets (seed + 1)")
        held_bound = {load: bound_for_tasks(ts, actions, task.band, params)
                      for load, ts in held_tasks.items()}
        held, _ = _evaluate(factories, held_tasks, held_bound, params, task.band, seed + 1)

    _progress(progress, "fig. 9 sequence")
    fig9: dict[str, dict] = {name: {} for name in [*factories, "bound"]}
    fig9_runs: dict[str, dict[str, Rollout]] = {name: {} for name in factories}
    for load in LOAD_NAMES:
        seq = sequence_task(load, list(FIG9_SET_POINTS), FIG9_CYCLES_EACH, params=params,
                            name=f"fig9-{load}")
        seq_bound = int(bound_for_tasks(seq, actions, task.band, params)[0])
        for name, factory in factories.items():
            run = rollout(factory(load, seq), seq, params=params, seed=seed)
            fig9_runs[name][load] = run
            fig9[name][load] = _sequence_figures(run, task.band, seq_bound)
        # the physical limit on the second set point: u = -1 from the first one's steady state
        second = sequence_task(load, [FIG9_SET_POINTS[1]], FIG9_CYCLES_EACH, params=params,
                               initial_speed=FIG9_SET_POINTS[0])
        reach = float(bang_bang_steps(second, task.band, params)[0])
        fig9["bound"][load] = {
            "steps_outside_band": seq_bound,
            "bang_bang_reach_second_s": (reach * params.cycle_time if math.isfinite(reach)
                                         else None),
        }
    _plot_fig9(out_dir / "fig9.png", fig9_runs, task.band)

    result = {
        "setup": {
            "seed": seed,
            "tasks_per_load": tasks_per_load,
            "loads": list(LOAD_NAMES),
            "band_rad_s": task.band,
            "action_values": list(task.action_values),
            "cycle_time_s": params.cycle_time,
            "speed_noise_rad_s": params.speed_noise,
            "tuning": tuning.to_dict(),
            "nfq": nfq_info,
            "variants": {v.name: dataclasses.asdict(v) for v in variants},
        },
        "gains": {name: {k: r.to_dict() for k, r in res.items()} for name, res in tuned.items()},
        "controllers": metrics,
        "held_out": held,
        "fig9": {"set_points_rad_s": list(FIG9_SET_POINTS), "cycles_each": FIG9_CYCLES_EACH,
                 "controllers": fig9},
    }
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2, allow_nan=False,
                                                     default=json_default))
    (out_dir / "report.md").write_text(render_report(result))
    _progress(progress, f"wrote {out_dir / 'fig9.png'}, report.md, metrics.json")
    return result


def _finite(value: float) -> float | None:
    """JSON has no infinity: an unbounded ratio (bound 0, controller not) becomes None."""
    return value if math.isfinite(value) else None


# ------------------------------------------------------------------ report

def _pid_names(result: dict) -> list[str]:
    return [name for name in result["setup"]["variants"]]


def where_pid_wins(result: dict, section: str = "controllers") -> list[str]:
    """Plain sentences: per load, the PID baselines with fewer steps outside the band than
    the learned controller (and those with more), on ``section``'s task sets."""
    metrics = result[section]
    lines = []
    for load in [*result["setup"]["loads"], "all"]:
        nfq = metrics["nfq"][load]["steps_outside_band"]
        better = [(name, metrics[name][load]["steps_outside_band"])
                  for name in _pid_names(result)
                  if metrics[name][load]["steps_outside_band"] < nfq]
        where = "all loads together" if load == "all" else f"load {load}"
        if better:
            listed = ", ".join(f"{name} ({steps})" for name, steps in
                               sorted(better, key=lambda item: item[1]))
            worse = [name for name in _pid_names(result)
                     if metrics[name][load]["steps_outside_band"] > nfq]
            tail = f"; NFQ beats {', '.join(worse)}" if worse else ""
            lines.append(f"On {where}, PID wins: {listed} spend fewer cycles outside the "
                         f"band than NFQ ({nfq}){tail}.")
        else:
            best = min(_pid_names(result), key=lambda n: metrics[n][load]["steps_outside_band"])
            lines.append(f"On {where}, NFQ ({nfq} cycles outside the band) beats every PID "
                         f"baseline; the best is {best} "
                         f"({metrics[best][load]['steps_outside_band']}).")
    return lines


def fig9_statements(result: dict) -> list[str]:
    """The paper's fig. 9 story (a linear PID overshoots -28 rad/s and is slow on -82) checked
    for the jointly tuned PID, against the learned controller and the full-voltage limit."""
    fig9 = result["fig9"]["controllers"]
    band = result["setup"]["band_rad_s"]
    lines = []
    for load in result["setup"]["loads"]:
        pid, nfq = fig9["pid_joint"][load], fig9["nfq"][load]
        limit = fig9["bound"][load].get("bang_bang_reach_second_s")
        reach_pid, reach_nfq = pid["time_to_reach_second_s"], nfq["time_to_reach_second_s"]
        if reach_nfq is None:
            slower = "NFQ never reaches it"
        elif reach_pid is None or reach_pid > reach_nfq:
            slower = "slower than NFQ"
        else:
            slower = "not slower than NFQ"
        overshoot = "past the band" if pid["overshoot_first"] >= band else "within the band"
        lines.append(
            f"Load {load}: pid_joint overshoots -28 rad/s by {pid['overshoot_first']:.1f} rad/s "
            f"({overshoot}; NFQ {nfq['overshoot_first']:.1f}) and reaches -82 rad/s "
            f"{fmt(reach_pid)} s after the change ({slower}: NFQ {fmt(reach_nfq)} s; "
            f"u = -1 at once: {fmt(limit)} s); cycles outside the band "
            f"{pid['steps_outside_band']} vs NFQ {nfq['steps_outside_band']} (bound "
            f"{fig9['bound'][load]['steps_outside_band']})."
        )
    return lines


def bound_statements(result: dict, section: str = "controllers") -> list[str]:
    """Sentences placing each PID baseline against the integrating-action bound."""
    metrics = result[section]
    loads = result["setup"]["loads"]
    lines = []
    for name in _pid_names(result):
        ratios = {load: metrics[name][load]["optimality_ratio"] for load in loads}
        near = [ld for ld, r in ratios.items() if r is not None and r <= 1.05]
        text = ", ".join(f"{ld} {fmt(r)}" for ld, r in ratios.items())
        line = f"{name}: optimality ratio {text}"
        if near:
            line += f"; at the bound (<= 1.05) on {', '.join(near)}"
        if not result["setup"]["variants"][name]["integrating"]:
            below = [ld for ld, r in ratios.items() if r is not None and r < 1.0]
            if below:
                line += (f"; below 1 on {', '.join(below)} because it sets u directly, "
                         "free of the integrating actuator's 0.3-per-cycle rate limit")
        lines.append(line + ".")
    return lines


def render_report(result: dict) -> str:
    """``report.md`` from the content of ``metrics.json``."""
    setup = result["setup"]
    loads = setup["loads"]
    tuning = setup["tuning"]
    out = ["# PID baseline and fig. 9", ""]
    out += [
        "## What was run",
        "",
        f"- Plant: simulated Tribot drive (`DCMotor`, sensor noise {setup['speed_noise_rad_s']} "
        f"rad/s), cycle {setup['cycle_time_s'] * 1000:.0f} ms, loads {', '.join(loads)}.",
        f"- Tasks: `make_task_set(load, {setup['tasks_per_load']}, seed={setup['seed']})` per "
        f"load, 100 cycles each; band {setup['band_rad_s']} rad/s; every controller is rolled "
        f"out on each load's task set with plant-noise seed {setup['seed']}.",
        f"- NFQ controller: {setup['nfq']['source']}"
        + (f", {setup['nfq']['transitions']} transitions "
           f"({setup['nfq']['interaction_seconds']:.0f} s of interaction)"
           if "transitions" in setup["nfq"] else "") + ".",
        f"- PID tuning: differential evolution on log10 gains (budget {tuning['budget']} "
        f"candidates, population {tuning['popsize']} per dimension, seed {tuning['seed']}), "
        f"then Nelder-Mead ({tuning['polish_evaluations']} evaluations); objective = steps "
        f"outside the band + {tuning['tie_break']:g} x sum |E|/band, on the same task sets "
        f"and noise as the evaluation; anti-windup `{tuning['anti_windup']}`; derivative "
        f"{'tuned' if tuning['derivative'] else 'off (PI)'}.",
        "- Bound: fewest cycles outside the band any controller with the integrating actions "
        f"{setup['action_values']} can reach on the noise-free plant (dynamic programming). "
        "PIDs that apply u directly are not held to that actuator and can beat it.",
        "",
        "## Tuned gains",
        "",
        "| controller | load | kp (1/(rad/s)) | ki (1/rad) | kd (s/(rad/s)) | Tf (s) | ff | "
        "J start -> tuned | evaluations |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, per in result["gains"].items():
        for load, r in per.items():
            g = r["gains"]
            out.append(
                f"| {name} | {load} | {g['kp']:.4g} | {g['ki']:.4g} | {g['kd']:.3g} | "
                f"{g['derivative_filter']:.3g} | {'yes' if g['feedforward'] else 'no'} | "
                f"{r['start_objective']:.1f} -> {r['objective']:.1f} | {r['evaluations']} |")
    out += ["", "## Metrics (tuning task sets)", "",
            "Steps outside the band (optimality ratio to the bound) / settled fraction / "
            "max overshoot (rad/s).", ""]
    out += _metrics_table(result["controllers"], loads, setup)
    if result.get("held_out"):
        out += ["", "## Held-out task sets (seed + 1; the PIDs were not tuned on these)", ""]
        out += _metrics_table(result["held_out"], loads, setup)
    out += ["", "## Fig. 9: -28 then -82 rad/s", "", "![fig. 9](fig9.png)", "",
            "| controller | load | outside band | overshoot on -28 (rad/s) | "
            "time to reach -82 (s) | mean abs(E) last 20 cycles (rad/s) |",
            "|---|---|---|---|---|---|"]
    fig9 = result["fig9"]["controllers"]
    for name in [*_pid_names(result), "nfq"]:
        for load in loads:
            f = fig9[name][load]
            out.append(f"| {name} | {load} | {f['steps_outside_band']} | "
                       f"{f['overshoot_first']:.1f} | {fmt(f['time_to_reach_second_s'])} | "
                       f"{f['steady_state_error_second']:.2f} |")
    for load in loads:
        limit = fmt(fig9["bound"][load].get("bang_bang_reach_second_s"))
        out.append(f"| bound | {load} | {fig9['bound'][load]['steps_outside_band']} | - | "
                   f"{limit} (u = -1 at once) | - |")
    out += ["", *[f"- {line}" for line in fig9_statements(result)]]
    out += ["", "## Where PID wins", ""]
    out += [f"- {line}" for line in where_pid_wins(result)]
    out += [f"- {line}" for line in bound_statements(result)]
    if result.get("held_out"):
        out += ["", "Held out:", ""]
        out += [f"- {line}" for line in where_pid_wins(result, "held_out")]
    out += ["", "The PID gains were fitted to the very task sets of the first table (the notes "
            "ask for it: the baseline's best case); the learned controller saw none of them. "
            "A PID winning somewhere is a finding, not a failure.", ""]
    return "\n".join(out)


def _metrics_table(metrics: dict, loads: Sequence[str], setup: dict) -> list[str]:
    header = "| controller | " + " | ".join([*loads, "all"]) + " |"
    rows = [header, "|---|" + "---|" * (len(loads) + 1)]
    for name in [*setup["variants"], "nfq", "bound"]:
        cells = []
        for load in [*loads, "all"]:
            m = metrics[name][load]
            cell = f"{m['steps_outside_band']} ({fmt(m['optimality_ratio'])})"
            if m.get("settled_fraction") is not None:
                cell += f" / {m['settled_fraction']:.2f} / {fmt(m['overshoot'], 1)}"
            cells.append(cell)
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return rows


# ------------------------------------------------------------------ command line
def register(app: typer.Typer) -> None:
    """Add ``pid`` to a typer ``app`` (``nfqdrive pid --out DIR [--seed N]``)."""

    def pid(
        out: Annotated[Path, typer.Option("--out", help="Output directory (created).")] = Path(
            "runs/pid"),
        seed: Annotated[int, typer.Option("--seed", help="Seed of every random draw.")] = 0,
        nfq: Annotated[Path | None, typer.Option(
            "--nfq", exists=True, dir_okay=False,
            help="NFQ controller file (.npz); default: learn one (60 episodes).")] = None,
        tasks_per_load: Annotated[int, typer.Option(
            min=1, help="Tasks per load condition (tuning and evaluation set).")] = 20,
        budget: Annotated[int, typer.Option(
            min=2, help="Candidate gain sets per tuning run (differential evolution).")] = 1200,
        held_out: Annotated[bool, typer.Option(
            help="Also evaluate on fresh task sets (seed + 1).")] = True,
    ) -> None:
        """Paper fig. 9 and the PID baseline: PID gains tuned by differential evolution on the
        evaluation task sets (one set for all loads, and one per load; u direct and restricted
        to the integrating actions), compared with an NFQ controller and the bound. Writes
        OUT/fig9.png, OUT/report.md, OUT/metrics.json and OUT/pid_gains.json (reused while
        the set-up is unchanged)."""
        result = run_pid_experiment(out, seed=seed, nfq=nfq, tasks_per_load=tasks_per_load,
                                    tuning_budget=budget, held_out=held_out,
                                    progress=typer.echo)
        for line in where_pid_wins(result):
            typer.echo(line)

    app.command("pid")(pid)
