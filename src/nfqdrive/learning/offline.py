"""NFQ on a fixed set of recorded transitions (paper section IV, and ``nfqdrive train``).

The recipe applies as in the growing batch: every recorded transition is re-costed under the
recipe's task and joined by its relabelled copies; NFQ then runs ``offline_iterations``
iterations in calls of ``iterations_per_fit``, warm-started from a random network whose input
scaling follows the log's identification (else the data, by the identification's rule:
:func:`~nfqdrive.learning.patterns.data_magnitudes`) and whose output starts silent, as the
growing batch's does; the controller averages the last ``average_last`` calls' Q-functions
of this network and of the recipe's ``final_networks`` more, trained alongside it the same way,
each from its own random network and relabelled targets (:func:`fit_networks`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.learning.collection import Streams
from nfqdrive.learning.patterns import data_magnitudes, relabel, silent_copy, start_network
from nfqdrive.learning.recipe import Recipe
from nfqdrive.nfq import QFunction, Transitions


@dataclass(frozen=True)
class LogTask:
    """What a transition log's header says training on it needs (:func:`log_task`)."""

    task: SpeedTaskConfig
    """The task its transitions were recorded with, the band replaced as chosen."""
    cycle_time: float
    """The cycle time the transitions were recorded at, s."""
    target_limit: float
    """Relabelled targets are drawn within +- this, rad/s (the collection's target range)."""
    input_magnitudes: np.ndarray | None
    """The network's nominal input magnitudes from the log's identification; None without
    one (then :func:`train` takes them from the data)."""
    time_constant: float = 0.0
    """The drive's time constant from the log's identification, s (sets a slow drive's
    discount); 0 without one."""
    motor_limits: tuple[float, ...] = ()
    """Each motor's training target range, rad/s, where the log records one per motor
    (motors under different loads reach different speeds); empty: ``target_limit`` for all."""

    def row_limits(self, motors: np.ndarray) -> float | np.ndarray:
        """The relabelling range of each row recorded on motor ``motors[i]``, rad/s: its
        motor's, or ``target_limit`` when the log has no per-motor ranges."""
        motors = np.asarray(motors, dtype=np.int64)
        if not self.motor_limits:
            return self.target_limit
        if motors.size and (motors.min() < 0 or motors.max() >= len(self.motor_limits)):
            raise ValueError(f"the log has rows of motor {int(motors.max())} but target ranges "
                             f"for {len(self.motor_limits)} motors")
        return np.asarray(self.motor_limits, dtype=float)[motors]


def log_task(metadata: dict, transitions: Transitions, band: float | None = None) -> LogTask:
    """Read a log's header (``TransitionLog.metadata``) as ``train`` needs it: the task, the
    cycle time (default the paper's 33 ms), the target range (an interrupted log without one:
    the span of the speeds its targets reached) and the identification's input magnitudes and
    time constant.
    The band is ``band`` (rad/s), else the one the run controlled to (the header's
    ``band_rad_s``: ``--band``, or the identification's suggestion), else the one the log's
    identification suggests, else the log's task's."""
    from nfqdrive.learning.identify import LOAD_SIGNAL_RANGE_KEYS, nominal_magnitudes
    from nfqdrive.learning.recipe import PAPER_CYCLE_TIME

    task = (SpeedTaskConfig.from_dict(metadata["task"]) if "task" in metadata
            else SpeedTaskConfig())
    identified = metadata.get("identification") or {}
    chosen = band if band is not None else metadata.get("band_rad_s",
                                                        identified.get("band_rad_s"))
    if chosen is not None:
        task = SpeedTaskConfig.from_dict({**task.to_dict(), "band": float(chosen)})
    limit = metadata.get("target_limit_rad_s") or None
    if limit is None:
        limit = float(np.abs(transitions.states[:, 2] + transitions.states[:, 3]).max())
    magnitudes = None
    signal_range = LOAD_SIGNAL_RANGE_KEYS[task.load_signal]
    if {"reachable_speed_rad_s", signal_range} <= identified.keys():
        magnitudes = nominal_magnitudes(identified["reachable_speed_rad_s"],
                                        SpeedTask(task).load_input_range(
                                            identified[signal_range]))
    per_motor = tuple(float(v) for v in metadata.get("target_limits_rad_s") or ())
    return LogTask(task, float(metadata.get("cycle_time_s", PAPER_CYCLE_TIME)), float(limit),
                   magnitudes, float(identified.get("time_constant_s") or 0.0), per_motor)


@dataclass
class TrainingResult:
    """What offline training produced."""

    controller: NFQController
    """The learned controller (averaged over the last calls)."""
    patterns: int
    """Patterns per NFQ iteration (recorded transitions plus relabelled copies)."""
    training_seconds: float
    """Wall time spent in NFQ, s."""
    snapshots: list[tuple[int, QFunction]]
    """(iterations so far, averaged Q-function) after every NFQ call."""


def train(
    transitions: Transitions,
    task: SpeedTaskConfig,
    recipe: Recipe,
    *,
    cycle_time: float,
    target_limit: float | np.ndarray,
    seed: int = 0,
    iterations: int | None = None,
    input_magnitudes: np.ndarray | None = None,
    time_constant: float = 0.0,
    progress: Callable[[int, int], None] | None = None,
) -> TrainingResult:
    """Learn a controller from recorded transitions with the recipe.

    Args:
        transitions: Recorded (s, a, c, s') of the task's state layout (I, U, E, w); their
            costs are recomputed under the recipe's task.
        task: The control task the transitions were recorded with (actions dU, band).
        recipe: How to learn.
        cycle_time: The cycle time the transitions were recorded at, s (sets the discount).
        target_limit: Relabelled targets are drawn within +- this, rad/s (the collection's
            target range): one for all rows, or one per row (:meth:`LogTask.row_limits`).
        seed: Seeds relabelling and the network (the further networks of
            ``recipe.final_networks`` from seeds spawned from it: :func:`member_seeds`).
        iterations: NFQ iterations (default ``recipe.offline_iterations``).
        input_magnitudes: The network's nominal input magnitudes (I [A], U, E [rad/s],
            w [rad/s], dU); default: from the data.
        time_constant: The drive's identified time constant, s (a slow drive's discount is
            longer: :meth:`Recipe.horizon`); 0: the recipe's ``discount_horizon``.
        progress: Called as ``progress(iterations_done, iterations)`` after every call.
    """
    total = recipe.offline_iterations if iterations is None else int(iterations)
    if total < 1:
        raise ValueError(f"iterations must be >= 1, got {total}")
    learning_task = SpeedTask(recipe.learning_task(task))
    if transitions.state_dim != 4:
        raise ValueError(f"the speed task's transitions have 4 state columns (I, U, E, w), got "
                         f"{transitions.state_dim}")
    if int(transitions.actions.max()) >= learning_task.n_actions:
        raise ValueError(f"action index {int(transitions.actions.max())} outside the task's "
                         f"{learning_task.n_actions} actions")
    magnitudes = (data_magnitudes(transitions) if input_magnitudes is None
                  else np.asarray(input_magnitudes, dtype=float))
    fitted = fit_networks(transitions, learning_task, recipe,
                          member_seeds(seed, 1 + recipe.final_networks),
                          cycle_time=cycle_time, target_limit=target_limit,
                          input_magnitudes=magnitudes, time_constant=time_constant,
                          iterations=total, progress=progress)
    return TrainingResult(NFQController(fitted.snapshots[-1][1], learning_task),
                          fitted.patterns, fitted.seconds, fitted.snapshots)


def member_seeds(seed: int, count: int) -> list[int]:
    """Seeds of a run's ``count`` independently trained networks: the run's ``seed`` first
    (so one network trains exactly as it always did), then seeds spawned from it."""
    Streams.from_seed(seed)  # the same check of the seed as every stream's
    spawned = np.random.SeedSequence(int(seed)).spawn(max(0, count - 1))
    return [seed, *(int(s.generate_state(1)[0]) for s in spawned)]


@dataclass
class FittedNetworks:
    """What :func:`fit_networks` produced."""

    newest: list[QFunction]
    """Every network's last ``average_last`` calls' Q-functions, network by network."""
    snapshots: list[tuple[int, QFunction]]
    """(iterations so far, the average over every network) after every NFQ call."""
    patterns: int
    """Patterns per NFQ iteration of one network."""
    seconds: float
    """Wall time spent in NFQ, s."""


def fit_networks(transitions: Transitions, learning_task: SpeedTask, recipe: Recipe,
                 seeds: list[int], *, cycle_time: float, target_limit: float | np.ndarray,
                 input_magnitudes: np.ndarray, time_constant: float, iterations: int,
                 progress: Callable[[int, int], None] | None = None) -> FittedNetworks:
    """Train one network per seed on ``transitions`` from its own silent random network, each
    with its own relabelled targets, in calls of ``recipe.iterations_per_fit`` iterations (all
    networks of a call in one batched pass); each network's controller averages its last
    ``recipe.average_last`` calls."""
    from nfqdrive.nfq import fit, fit_many  # PyTorch only when training

    streams = [Streams.from_seed(s) for s in seeds]
    patterns = [relabel(transitions, learning_task, recipe.relabel_targets, stream.patterns,
                        near_fraction=recipe.relabel_near_fraction, limit=target_limit)
                for stream in streams]
    configs = [recipe.nfq_config(cycle_time, s, time_constant) for s in seeds]
    # as in the growing batch, the first targets bootstrap from ~0, not from the random
    # network's arbitrary outputs (~0.5, a bias that 30 iterations do not wash out)
    qs = [silent_copy(start_network(learning_task, recipe, stream.network_seed,
                                    input_magnitudes), config.target_scale)
          for stream, config in zip(streams, configs, strict=True)]
    newest: list[list[QFunction]] = [[] for _ in seeds]
    snapshots: list[tuple[int, QFunction]] = []
    seconds = 0.0
    done = 0
    while done < iterations:
        step = min(recipe.iterations_per_fit, iterations - done)
        clock = time.perf_counter()
        if len(qs) == 1:
            qs = [fit(patterns[0], learning_task.action_values, configs[0], step, q=qs[0])]
        else:
            qs = fit_many(patterns, learning_task.action_values, configs, step, q=qs)
        seconds += time.perf_counter() - clock
        done += step
        newest = [[*kept, q][-recipe.average_last:] for kept, q in zip(newest, qs, strict=True)]
        snapshots.append((done, QFunction.average([q for kept in newest for q in kept])))
        if progress is not None:
            progress(done, iterations)
    return FittedNetworks([q for kept in newest for q in kept], snapshots, len(patterns[0]),
                          seconds)
