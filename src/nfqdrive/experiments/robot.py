"""The paper's section IV on the simulated Tribot: NFQ from 4 minutes of random driving, fig. 10.

Collection: 50 episodes x 150 cycles of random control signals on all three wheels at once
(22 500 motor transitions, 250 s), one network for the three motors, 30 NFQ iterations. Two
kinds of "random" are implemented and compared (:data:`COLLECTIONS`):

- ``delta_u``: uniformly random dU from the action set through the integrating output (each
  draw held for ``hold_cycles`` cycles); U is a random walk clipped at +-1.
- ``levels``: random input levels, uniform on the 0.01 lattice of U in [-1, 1], each held for a
  random number of cycles. A jump to a new level is not one of the seven actions, so the
  driver moves U there through the integrating actions (each cycle the action whose result is
  nearest to the level: +-0.3 steps, then finer) and then holds it with dU = 0. Every logged
  transition is therefore exactly U' = clip(U + dU[a]) for its logged action a: nothing is
  dropped, nothing is relabelled to a "nearest" action that was not applied.

Evaluation drives the robot with body commands (vx, vy, w) whose wheel targets come from the
inverse kinematics (nominal geometry, as the robot's software knows it): the paper's fig. 10
(forward 0.5 m/s, then rotate 2 rad/s) and seeded chains of commands across the robot's range.
Each wheel during each command is one task for :func:`~nfqdrive.evaluation.metrics.task_metrics`.

The bound is a search (:mod:`nfqdrive.experiments.robot_search`): the same integrating
actions tried on the noise-free robot, a rollout over the three wheels' joint actions with the
single-drive DP policy as its base, per chain the fewer of the search's and the DP policy's
counts. Both were achieved on that robot, so the bound is an upper limit of the robot's
optimum (no exact programme exists for the coupled wheels). Beside it, the decoupled
single-drive DP bounds (each wheel's command as a single drive under the ``floor`` or
``heavy`` load) -- neither a bound of the coupled robot: a translation loads a wheel about
twice as much as the floor load, a rotation less.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from nfqdrive.control.base import SpeedController
from nfqdrive.control.nfq_controller import (
    NFQController,
    RandomIntegratingController,
    untrained_q,
)
from nfqdrive.control.task import STATE_NAMES, SpeedTask, SpeedTaskConfig
from nfqdrive.data import TransitionLog
from nfqdrive.evaluation.bound import bound_for_tasks
from nfqdrive.evaluation.dp_policy import DPPolicyController
from nfqdrive.evaluation.metrics import optimality_ratio, task_metrics
from nfqdrive.evaluation.rollout import Rollout
from nfqdrive.evaluation.tasks import SteadyStateMap, TaskSet
from nfqdrive.experiments.learning import LearningConfig, relabel, silent_copy
from nfqdrive.experiments.reporting import fmt, json_default
from nfqdrive.experiments.robot_search import RolloutSearchConfig, search_drive
from nfqdrive.nfq import NFQConfig, QFunction, Transitions
from nfqdrive.plants.omni_robot import OmniRobot, RobotParams, reachable_speed, wheel_speeds

#: The kinds of random driving :func:`collect_random` implements (``mixed``: episodes
#: alternate between ``delta_u`` and ``levels``).
COLLECTIONS = ("delta_u", "levels", "mixed")
#: The paper's fig. 10: forward 0.5 m/s (robot frame: y forward), then rotate at 2 rad/s.
FIG10_COMMANDS = ((0.0, 0.5, 0.0), (0.0, 0.0, 2.0))
#: Controllers of the comparison, in table order.
CONTROLLER_NAMES = ("nfq_robot", "nfq_free_motor", "pid_joint")


@dataclass(frozen=True)
class RobotExperimentConfig:
    """What ``nfqdrive robot`` runs (defaults: the paper's section IV plus evaluation)."""

    episodes: int = 50
    """Episodes of random driving (the paper: 50)."""
    episode_cycles: int = 150
    """Cycles per episode (the paper: 150 x 33 ms = 5 s); the robot restarts from rest at
    each episode, with a new random target per wheel (targets only set the E column)."""
    collection: str = "delta_u"
    """Kind of random driving the reported controller learns from (:data:`COLLECTIONS`).
    ``delta_u`` measured best (ratios here against the decoupled floor-load DP, the bound
    before the search): without relabelling over seeds 0-4, median optimality ratio 1.74
    against 1.79 for ``levels`` (which failed outright on seed 0: 15.6) and 1.87 for
    ``mixed``; with 4 relabelled copies on seed 0: 1.66, 1.75, 1.73."""
    hold_cycles: int = 1
    """``delta_u`` driving: cycles each random dU is repeated (1 = a fresh draw each cycle)."""
    level_hold: tuple[int, int] = (5, 40)
    """``levels`` driving: range (inclusive) of cycles a level is held once reached."""
    compare_collections: bool = True
    """Also learn from the other kind of random driving (same budget, seed) and report both."""
    iterations: int = 30
    """NFQ iterations on the pooled transitions (the paper: 30). Measured over seeds 0-7
    (against the floor-load DP): 40 iterations gave a median optimality ratio of 1.75
    against 1.80 and every task settled in 5 of 8 seeds against 2 of 8 - better, not
    decisively; the paper's value stays."""
    relabel_targets: int = 4
    """Extra copies of every transition with other random targets (0 = the paper's method).
    Measured on seeds 0, 3, 4, 6, 7 (against the floor-load DP): 4 copies gave ratios
    1.61-1.69 (median 1.66) where none gave 1.70-3.24 (median 2.07), for 3.3x the training
    time (~40 s against ~12 s here); 2 copies: no clear gain on seeds 3, 6, 7."""
    relabel_near_fraction: float = 0.0
    """Share of the relabelled targets drawn near the recorded wheel speed (normal, std three
    bands) instead of uniform over the range (as ``LearningConfig.relabel_near_fraction``)."""
    silent_start: bool = False
    """Bootstrap the first NFQ targets from Q_0 ~ 0 (the random start network's output unit
    driven to ~0) instead of the random network's arbitrary ~0.5."""
    nfq: NFQConfig = field(default_factory=NFQConfig)
    """Network and Rprop settings (the paper: 5-10-10-1 sigmoid, 300 Rprop epochs)."""
    task: SpeedTaskConfig = field(default_factory=SpeedTaskConfig)
    """Actions dU, band (rad/s), cost c; ``reachable_speed`` is replaced by the robot's."""
    eval_chains: int = 4
    """Seeded chains of evaluation commands, each starting from rest."""
    eval_commands: int = 5
    """Commands per chain; each starts where the previous one left the robot."""
    eval_cycles: int = 100
    """Cycles each evaluation command is held (100 x 33 ms = 3.3 s)."""
    fig10_cycles: int = 90
    """Cycles each of fig. 10's two commands is held (~3 s, as in the paper)."""
    max_speed: float = 3.0
    """Largest translational command |(vx, vy)|, m/s."""
    max_rotation: float = 3.0
    """Largest rotational command |w|, rad/s."""
    wheel_fraction: float = 0.9
    """Commands are scaled down until every wheel target is within this fraction of the
    robot's reachable wheel speed (:func:`~nfqdrive.plants.omni_robot.reachable_speed`)."""
    bound_search: RolloutSearchConfig | None = field(default_factory=RolloutSearchConfig)
    """The robot's bound: the rollout search on the noise-free robot (per chain the fewer of
    its and the model reference's counts). None: the decoupled single-drive DP under
    ``bound_load`` stands in (an approximation, not a bound of the coupled robot)."""
    bound_load: str = "floor"
    """Single-motor load of the model reference's drive model and of the decoupled DP."""
    model_reference: bool = True
    """Also drive the commands with :class:`~nfqdrive.evaluation.dp_policy.DPPolicyController`
    (the DP policy of the ``bound_load`` single drive) on the noise-free robot: the search's
    base policy, an achievable count; every controller's steps are reported against it too."""
    reference_loads: tuple[str, ...] = ("floor", "heavy")
    """Single-motor loads whose decoupled DP bounds are reported beside (the robot's wheel
    loads lie around them: rotation below floor, translation above)."""
    free_motor: LearningConfig = field(
        default_factory=lambda: LearningConfig(load="air", relabel_targets=4))
    """Learning run of the section III controller on the free motor (when none is given);
    its seed is replaced by the experiment's."""
    pid_budget: int = 1200
    """Candidate gain sets of the joint PID tuning (differential evolution, pid module)."""
    pid_tasks_per_load: int = 20
    """Single-motor tasks per load (air, floor, heavy) the joint PID is tuned on."""
    seed: int = 0
    """Seeds collection, targets, relabelling, the network and the free-motor learning."""
    eval_seed: int = 1000
    """Seeds the evaluation commands and the robot's noise in evaluation (never learning)."""

    def __post_init__(self) -> None:
        for name in ("episodes", "episode_cycles", "hold_cycles", "iterations", "eval_chains",
                     "eval_commands", "eval_cycles", "fig10_cycles", "pid_budget",
                     "pid_tasks_per_load"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RobotExperimentConfig.{name} must be an int >= 1, "
                                 f"got {value!r}")
        if self.collection not in COLLECTIONS:
            raise ValueError(f"collection must be one of {COLLECTIONS}, got {self.collection!r}")
        low, high = self.level_hold
        if not 1 <= low <= high:
            raise ValueError(f"level_hold must be (low, high) with 1 <= low <= high, got "
                             f"{self.level_hold}")
        if self.relabel_targets < 0:
            raise ValueError(f"relabel_targets must be >= 0, got {self.relabel_targets}")
        if not 0.0 <= self.relabel_near_fraction <= 1.0:
            raise ValueError("relabel_near_fraction must be in [0, 1], got "
                             f"{self.relabel_near_fraction}")
        if not (self.max_speed > 0.0 and self.max_rotation > 0.0):
            raise ValueError("max_speed (m/s) and max_rotation (rad/s) must be > 0")
        if not 0.0 < self.wheel_fraction <= 1.0:
            raise ValueError(f"wheel_fraction must be in (0, 1], got {self.wheel_fraction}")
        for load in (self.bound_load, *self.reference_loads):
            if load not in ("air", "floor", "heavy"):
                raise ValueError(f"bound loads must be air, floor or heavy, got {load!r}")
        if self.bound_search is not None and not isinstance(self.bound_search,
                                                            RolloutSearchConfig):
            raise ValueError("bound_search must be a RolloutSearchConfig or None, got "
                             f"{self.bound_search!r}")

    @property
    def transitions(self) -> int:
        """Motor transitions collected (episodes x cycles x 3 motors)."""
        return self.episodes * self.episode_cycles * 3

    def to_dict(self) -> dict:
        """JSON-able dict (nested configs included)."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["level_hold"] = list(self.level_hold)
        data["reference_loads"] = list(self.reference_loads)
        data["bound_search"] = (None if self.bound_search is None
                                else self.bound_search.to_dict())
        data["nfq"] = self.nfq.to_dict()
        data["task"] = self.task.to_dict()
        data["free_motor"] = self.free_motor.to_dict()
        return data


# ------------------------------------------------------------------ random driving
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

    def _draw(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.task.config
        steps = np.arange(np.ceil(cfg.u_min / self.lattice - 1e-9),
                          np.floor(cfg.u_max / self.lattice + 1e-9) + 1)
        level = self.rng.choice(steps, size=n) * self.lattice
        return np.round(level, 10), self.rng.integers(self.hold[0], self.hold[1] + 1, size=n)

    def reset(self, u0: np.ndarray) -> None:
        """Start from integrated output u0 (normalised), with fresh levels."""
        u0 = np.atleast_1d(np.asarray(u0, dtype=float))
        self.u = np.clip(u0, self.task.config.u_min, self.task.config.u_max)
        self.level, self.remaining = self._draw(self.u.size)

    def __call__(self, reading, target: np.ndarray) -> np.ndarray:
        """The next amplifier input: U moved towards (or held at) each wheel's level."""
        n = self.u.size
        target = np.broadcast_to(np.asarray(target, dtype=float), (n,))
        self.last_states = self.task.state(reading, self.u, target)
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


def make_driver(kind: str, task: SpeedTask, rng: np.random.Generator,
                config: RobotExperimentConfig):
    """The random driver of ``kind`` (:data:`COLLECTIONS`)."""
    if kind == "delta_u":
        return RandomIntegratingController(task, rng=rng, hold_cycles=config.hold_cycles)
    if kind == "levels":
        return RandomLevelDriver(task, rng=rng, hold=config.level_hold)
    raise ValueError(f"unknown collection {kind!r}; choose one of {COLLECTIONS}")


def collect_random(
    kind: str,
    task: SpeedTask,
    config: RobotExperimentConfig,
    *,
    params: RobotParams | None = None,
    log: TransitionLog | None = None,
    rng: np.random.Generator,
    progress: Callable[[int, int], None] | None = None,
) -> Transitions:
    """Random driving of all three wheels at once; every cycle's 3 transitions go to ``log``.

    Each episode restarts the robot from rest (a fresh noise seed), draws a random target per
    wheel and drives ``config.episode_cycles`` cycles. Rows are ordered cycle by cycle, wheel
    by wheel; the log's ids are (episode, step = cycle, motor = wheel).
    """
    robot = OmniRobot(params)
    if kind == "mixed":
        drivers = [make_driver(k, task, rng, config) for k in ("delta_u", "levels")]
    else:
        drivers = [make_driver(kind, task, rng, config)]
    cycles = config.episode_cycles
    parts = []
    wheels = np.arange(3)
    for episode in range(config.episodes):
        reading = robot.reset(seed=int(rng.integers(2**31)))
        driver = drivers[episode % len(drivers)]
        driver.reset(np.zeros(3))
        target = task.sample_targets(rng, 3)
        states = np.empty((cycles, 3, 4))
        next_states = np.empty((cycles, 3, 4))
        actions = np.empty((cycles, 3), dtype=np.int64)
        for t in range(cycles):
            u = driver(reading, target)
            states[t] = driver.last_states
            actions[t] = driver.last_actions
            reading = robot.step(u)
            next_states[t] = task.state(reading, driver.u, target)
            if log is not None:
                log.append(states[t], actions[t], task.transition_cost(states[t], next_states[t]),
                           next_states[t], episode=episode, step=t, motor=wheels)
        s = states.reshape(-1, 4)
        nxt = next_states.reshape(-1, 4)
        parts.append(Transitions(s, actions.ravel(), task.transition_cost(s, nxt), nxt,
                                 np.zeros(len(s), dtype=bool)))
        if progress is not None:
            progress(episode + 1, config.episodes)
    return Transitions.concatenate(parts)


def train(data: Transitions, task: SpeedTask, config: RobotExperimentConfig,
          rng: np.random.Generator) -> QFunction:
    """NFQ on the pooled transitions of the three wheels (plus relabelled copies)."""
    from nfqdrive.nfq import fit  # PyTorch only when training: the CLI works without it

    patterns = relabel(data, task, config.relabel_targets, rng, config.relabel_near_fraction)
    # Warm start from a random network with nominal input scaling: scaling fitted to the data
    # (the fit's default) was worse on the single motor (see the class docs of untrained_q).
    q0 = untrained_q(task, seed=config.seed, hidden=config.nfq.hidden,
                     init_range=config.nfq.init_range)
    if config.silent_start:
        q0 = silent_copy(q0, q0.target_scale)
    return fit(patterns, task.action_values, config.nfq, config.iterations, q=q0)


# ------------------------------------------------------------------ commands
@dataclass(frozen=True)
class CommandChain:
    """Body commands driven one after another from rest.

    Attributes:
        name: Label for reports.
        twists: Commands (vx m/s, vy m/s, w rad/s) in the robot frame, (K, 3).
        cycles: Cycles each command is held.
        seed: Seed of the robot's noise in this chain's rollouts.
    """

    name: str
    twists: np.ndarray
    cycles: int
    seed: int

    def wheel_targets(self, params: RobotParams | None = None) -> np.ndarray:
        """Wheel target speeds from the inverse kinematics (nominal geometry), rad/s, (K, 3)."""
        return wheel_speeds(self.twists, params)


def fit_to_wheels(twists: np.ndarray, limit: float, params: RobotParams | None = None
                  ) -> np.ndarray:
    """Commands scaled down (direction kept) so that no wheel target exceeds ``limit`` rad/s."""
    twists = np.atleast_2d(np.asarray(twists, dtype=float))
    peak = np.abs(wheel_speeds(twists, params)).max(axis=1)
    scale = np.minimum(1.0, limit / np.maximum(peak, 1e-12))
    return twists * scale[:, None]


def holdable(twist: np.ndarray, band: float, params: RobotParams | None = None, *,
             u_limit: float = 0.9, cycles: int = 300, gain: float = 0.004) -> bool:
    """Whether the noise-free robot can hold command ``twist`` with every |u| <= ``u_limit``.

    A search, not a controller under test: each wheel's input integrates its speed error
    (``gain`` per rad/s and cycle) for ``cycles`` cycles from rest; the command is holdable if
    every wheel ends within band / 2 of its target with inputs inside the limit. Needed because
    :func:`~nfqdrive.plants.omni_robot.reachable_speed` bounds the patterns where no wheel
    fights the others: a fast translation that loads all three wheels (rollers rolling
    sideways against friction) saturates the motors far below 90 % of it (measured: x at
    2.7 m/s needs |u| > 1 on two wheels).
    """
    p = params if params is not None else RobotParams()
    quiet = p.replace(motor=p.motor.noise_free().replace(latency_cycles=0))
    robot = OmniRobot(quiet)
    robot.reset(seed=0)
    targets = wheel_speeds(twist, p)
    u = np.zeros(3)
    for _ in range(cycles):
        reading = robot.step(u)
        u = np.clip(u + gain * (targets - reading.speed), -1.0, 1.0)
    return bool(np.all(np.abs(targets - robot.true_speed) < 0.5 * band)
                and np.all(np.abs(u) <= u_limit))


def random_commands(rng: np.random.Generator, n: int, config: RobotExperimentConfig,
                    limit: float, params: RobotParams | None = None) -> np.ndarray:
    """``n`` commands across the robot's range: translations, rotations and combinations.

    Kinds in turn (random order): translation in a random direction at up to ``max_speed``;
    rotation at up to ``max_rotation``; both together. Each is scaled into the wheels' range
    (:func:`fit_to_wheels`), then scaled down by 15 % steps (direction kept) until the robot
    can hold it (:func:`holdable`). A command whose wheel targets all lie within two bands of
    the previous command's is redrawn (it would measure nothing).
    """
    band = config.task.band
    kinds = rng.permutation(np.arange(n) % 3)
    out = np.zeros((n, 3))
    previous = np.zeros(3)
    for i, kind in enumerate(kinds):
        while True:
            speed = rng.uniform(0.1, 1.0) * config.max_speed
            heading = rng.uniform(-np.pi, np.pi)
            rotation = rng.uniform(-1.0, 1.0) * config.max_rotation
            twist = np.array([speed * np.cos(heading), speed * np.sin(heading), rotation])
            if kind == 0:
                twist[2] = 0.0
            elif kind == 1:
                twist[:2] = 0.0
            twist = fit_to_wheels(twist, limit, params)[0]
            while not holdable(twist, band, params):
                twist = 0.85 * twist
            wheels = wheel_speeds(twist, params)
            if np.abs(wheels - previous).max() >= 2 * band:
                break
        out[i] = twist
        previous = wheels
    return out


def evaluation_chains(config: RobotExperimentConfig, limit: float,
                      params: RobotParams | None = None) -> list[CommandChain]:
    """Fig. 10 and ``eval_chains`` seeded chains of random commands (same for every
    controller)."""
    rng = np.random.default_rng(config.eval_seed)
    chains = [CommandChain("fig10", np.array(FIG10_COMMANDS), config.fig10_cycles,
                           config.eval_seed)]
    for c in range(config.eval_chains):
        chains.append(CommandChain(f"chain{c}", random_commands(
            rng, config.eval_commands, config, limit, params), config.eval_cycles,
            config.eval_seed + 1 + c))
    return chains


# ------------------------------------------------------------------ driving and scoring
@dataclass(frozen=True)
class DriveRun:
    """One chain driven by one controller, cycle by cycle (T = K x cycles).

    Attributes:
        speed: Measured wheel speeds the controller saw at decision t, rad/s, (T, 3).
        current: Measured currents at decision t, A, (T, 3).
        u: Amplifier input chosen at decision t, normalised, (T, 3).
        target: Wheel targets at decision t, rad/s, (T, 3).
        command: Body command at decision t (vx, vy, w), (T, 3).
        twist: True body twist at the end of cycle t (vx m/s, vy m/s, w rad/s), (T, 3).
        cycles: Cycles per command.
        cycle_time: s per cycle.
    """

    speed: np.ndarray
    current: np.ndarray
    u: np.ndarray
    target: np.ndarray
    command: np.ndarray
    twist: np.ndarray
    cycles: int
    cycle_time: float

    def segments(self) -> Rollout:
        """One task per (command, wheel): rows ordered command by command, wheel by wheel."""
        k = self.speed.shape[0] // self.cycles

        def rows(a: np.ndarray) -> np.ndarray:
            return a.reshape(k, self.cycles, 3).transpose(0, 2, 1).reshape(k * 3, self.cycles)

        u_before = np.vstack([np.zeros((1, 3)), self.u[:-1]])
        initial_u = u_before.reshape(k, self.cycles, 3)[:, 0, :].reshape(-1)
        return Rollout(rows(self.speed), rows(self.current), rows(self.u), rows(self.target),
                       initial_u, self.cycle_time)


def drive(controller: SpeedController, chain: CommandChain,
          params: RobotParams | None = None) -> DriveRun:
    """Drive ``chain`` from rest with ``controller`` on a robot seeded with ``chain.seed``."""
    robot = OmniRobot(params)
    reading = robot.reset(seed=chain.seed)
    controller.reset(np.zeros(3))
    targets = chain.wheel_targets(params)
    total = len(chain.twists) * chain.cycles
    out = {k: np.empty((total, 3)) for k in ("speed", "current", "u", "twist")}
    for t in range(total):
        out["speed"][t] = reading.speed
        out["current"][t] = reading.current
        u = controller(reading, targets[t // chain.cycles])
        out["u"][t] = u
        reading = robot.step(u)
        out["twist"][t] = robot.twist
    command = np.repeat(chain.twists, chain.cycles, axis=0)
    return DriveRun(target=np.repeat(targets, chain.cycles, axis=0), command=command,
                    cycles=chain.cycles, cycle_time=robot.cycle_time, **out)


def chain_bound(chain: CommandChain, task: SpeedTaskConfig, load: str,
                params: RobotParams | None = None) -> np.ndarray:
    """The approximate bound per (command, wheel) task, ordered as :meth:`DriveRun.segments`.

    Each wheel's command is a single-drive task under ``load``, starting in that load's steady
    state at the previous command's target (rest for the first), as make_task_set's chains do.
    """
    p = params if params is not None else RobotParams()
    steady = SteadyStateMap(load, p.motor)
    targets = chain.wheel_targets(p).reshape(-1)
    previous = np.concatenate([np.zeros(3), targets[:-3]])
    initial_u = steady.input_for(previous)
    initial_u[:3] = 0.0
    tasks = TaskSet(f"{chain.name}-{load}", (load,) * targets.size, initial_u,
                    steady.speed_for(initial_u),
                    np.repeat(targets[:, None], chain.cycles, axis=1))
    return bound_for_tasks(tasks, np.asarray(task.action_values), task.band, p.motor)


def search_run(chain: CommandChain, task: SpeedTaskConfig, search: RolloutSearchConfig,
               params: RobotParams | None = None) -> DriveRun:
    """``chain`` driven by the rollout search on the noise-free copy of the robot."""
    p = params if params is not None else RobotParams()
    targets = np.repeat(chain.wheel_targets(p), chain.cycles, axis=0)
    out = search_drive(targets, task.action_values, task.band, p.ideal(), search,
                       seed=chain.seed, motor=p.motor)
    return DriveRun(target=targets, command=np.repeat(chain.twists, chain.cycles, axis=0),
                    cycles=chain.cycles, cycle_time=p.motor.cycle_time, **out)


def search_bounds(searched: list[DriveRun], reference: list[DriveRun] | None,
                  band: float) -> tuple[list[np.ndarray], dict]:
    """Per chain the steps per task of the better drive (search or model reference): the
    robot's bound, each count achieved on the noise-free robot."""
    bounds, chosen, search_steps = [], [], 0
    for c, run in enumerate(searched):
        candidates = [("search", run)] + ([("model_reference", reference[c])]
                                          if reference is not None else [])
        steps = [task_metrics(r.segments(), band).steps_outside_band for _, r in candidates]
        search_steps += int(steps[0].sum())
        best = int(np.argmin([s.sum() for s in steps]))
        bounds.append(steps[best])
        chosen.append(candidates[best][0])
    info = {"method": "rollout search over joint actions on the noise-free robot (achieved: "
                      "an upper limit of the optimum)",
            "approximation": False, "achieved": True, "chain_source": chosen,
            "search_steps_outside_band": search_steps}
    return bounds, info


def score(runs: list[DriveRun], bounds: list[np.ndarray], band: float) -> dict:
    """Per-wheel and body-velocity figures of one controller over all chains (JSON-able)."""
    segments = [r.segments() for r in runs]
    steps, settled, overshoot, sse, settle = [], [], [], [], []
    for seg in segments:
        m = task_metrics(seg, band)
        steps.append(m.steps_outside_band)
        settled.append(m.settled)
        overshoot.append(m.overshoot)
        sse.append(m.steady_state_error)
        settle.append(m.settling_time)
    steps_all = np.concatenate(steps)
    bound_all = np.concatenate(bounds)
    settled_all = np.concatenate(settled)
    settle_all = np.concatenate(settle)
    err = np.concatenate([r.twist - r.command for r in runs])
    rmse = np.sqrt(np.mean(err**2, axis=0))
    finite = settle_all[np.isfinite(settle_all)]
    per_wheel = np.concatenate(steps).reshape(-1, 3).sum(axis=0)
    return {
        "tasks": int(steps_all.size),
        "steps_outside_band": int(steps_all.sum()),
        "steps_outside_band_per_wheel": per_wheel.tolist(),
        "optimality_ratio": optimality_ratio(steps_all, bound_all),
        "settled_fraction": float(settled_all.mean()),
        "unsettled_tasks": int((~settled_all).sum()),
        "mean_settling_cycles": float(finite.mean()) if finite.size else None,
        "max_overshoot": float(np.concatenate(overshoot).max()),
        "mean_overshoot": float(np.concatenate(overshoot).mean()),
        "mean_steady_state_error": float(np.concatenate(sse).mean()),
        "max_steady_state_error": float(np.concatenate(sse).max()),
        "body_speed_rmse": {"vx": float(rmse[0]), "vy": float(rmse[1]), "omega": float(rmse[2])},
    }


def per_chain(run: DriveRun, bound: np.ndarray, band: float) -> dict:
    """Figures of one chain (fig. 10 in the report)."""
    return score([run], [bound], band)


# ------------------------------------------------------------------ baselines
def free_motor_controller(config: RobotExperimentConfig, path: Path | None,
                          say: Callable[[str], None]) -> tuple[NFQController, dict]:
    """The section III controller: from ``path``, or learned on the free motor here."""
    if path is not None:
        return NFQController.load(path), {"source": f"file {path}"}
    from nfqdrive.experiments.learning import learn_growing_batch

    learning = dataclasses.replace(config.free_motor, seed=config.seed)
    say(f"learning the free-motor controller ({learning.episodes} episodes on "
        f"{learning.load!r})")
    start = time.perf_counter()
    result = learn_growing_batch(learning, RobotParams().motor)
    return result.controller, {"source": "learned here (growing batch, section III)",
                               "learning": learning.to_dict(),
                               "wall_seconds": time.perf_counter() - start}


def joint_pid(config: RobotExperimentConfig, task: SpeedTaskConfig, out_dir: Path,
              say: Callable[[str], None]):
    """The PID with one gain set for every load, tuned by the pid module on single-motor tasks
    of all three loads (cached in ``out_dir/pid_gains.json``)."""
    from nfqdrive.control.pid import PID
    from nfqdrive.evaluation.tasks import make_task_set
    from nfqdrive.experiments.pid import (
        GAINS_FILE,
        LOAD_NAMES,
        VARIANTS,
        TuningConfig,
        load_or_tune,
    )

    motor = RobotParams().motor
    variant = next(v for v in VARIANTS if v.name == "pid_joint")
    tuning = TuningConfig(budget=config.pid_budget, seed=config.seed)
    tasks_by_load = {load: make_task_set(load, config.pid_tasks_per_load, seed=config.seed,
                                         band=task.band, params=motor) for load in LOAD_NAMES}
    start = time.perf_counter()
    tuned = load_or_tune([variant], tasks_by_load, config=tuning, params=motor, task=task,
                         seed=config.seed, path=out_dir / GAINS_FILE, progress=say)
    gains = tuned[variant.name]["joint"].gains
    controller = PID(gains, cycle_time=motor.cycle_time, u_min=task.u_min, u_max=task.u_max,
                     anti_windup=tuning.anti_windup)
    return controller, {"source": "pid module: pid_joint tuned by differential evolution on "
                                  f"{config.pid_tasks_per_load} single-motor tasks per load "
                                  f"({', '.join(LOAD_NAMES)})",
                        "gains": gains.to_dict(), "budget": config.pid_budget,
                        "wall_seconds": time.perf_counter() - start}


# ------------------------------------------------------------------ the experiment
def learn_on_robot(kind: str, task: SpeedTask, config: RobotExperimentConfig,
                   log_path: Path | None = None,
                   progress: Callable[[int, int], None] | None = None) -> dict:
    """Collect with ``kind`` and train: the controller, data and timings."""
    rng = np.random.default_rng(config.seed)
    log = None
    params = RobotParams()
    if log_path is not None:
        log = TransitionLog(log_path, STATE_NAMES, task.action_values, mode="w", metadata={
            "plant": "OmniRobot", "collection": kind, "cycle_time_s": params.motor.cycle_time,
            "units": {"current": "A", "u": "normalised", "error": "rad/s", "speed": "rad/s"},
            "ids": "episode = episode, step = cycle in the episode, motor = wheel (0-2)",
            "experiment": config.to_dict()})
    start = time.perf_counter()
    try:
        data = collect_random(kind, task, config, params=params, log=log, rng=rng,
                              progress=progress)
    finally:
        if log is not None:
            log.close()
    collect_seconds = time.perf_counter() - start
    start = time.perf_counter()
    q = train(data, task, config, rng)
    training_seconds = time.perf_counter() - start
    return {"controller": NFQController(q, task), "data": data,
            "collection_seconds": collect_seconds, "training_seconds": training_seconds}


def run_robot_experiment(
    out_dir: Path,
    config: RobotExperimentConfig | None = None,
    free_controller: NFQController | str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run section IV end to end; write report, fig. 10, controller, log, config and metrics.

    Args:
        out_dir: Output directory (created).
        config: The experiment (default: the paper's section IV).
        free_controller: The section III controller to compare (a controller or its file);
            None learns one on the free motor (``config.free_motor``).
        progress: Called with a one-line message at each stage.

    Returns:
        The content of ``metrics.json``.
    """
    config = config if config is not None else RobotExperimentConfig()
    say = progress or (lambda message: None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    params = RobotParams()
    reach = reachable_speed(params)
    task = SpeedTask(dataclasses.replace(config.task, reachable_speed=float(reach.min())))
    band = task.config.band
    limit = config.wheel_fraction * float(reach.min())
    chains = evaluation_chains(config, limit, params)

    start = time.perf_counter()
    say(f"decoupled single-drive DP bounds ({', '.join(config.reference_loads)})")
    # the bound_load DP is needed as well only when it stands in for the bound
    loads = (config.reference_loads if config.bound_search is not None
             else (config.bound_load, *config.reference_loads))
    decoupled = {load: [chain_bound(c, task.config, load, params) for c in chains]
                 for load in dict.fromkeys(loads)}
    reference_runs = None
    if config.model_reference or config.bound_search is not None:
        say(f"model reference (the {config.bound_load} drive's DP policy on the ideal robot)")
        reference_runs = [drive(DPPolicyController(task.action_values, band, config.bound_load,
                                                   params.motor), c, params.ideal())
                          for c in chains]
    if config.bound_search is not None:
        say("the bound: rollout search on the ideal robot")
        searched = [search_run(c, task.config, config.bound_search, params) for c in chains]
        bounds, bound_info = search_bounds(searched, reference_runs, band)
        bound_info["search"] = config.bound_search.to_dict()
    else:
        bounds = decoupled[config.bound_load]
        bound_info = {"method": f"decoupled single-drive DP ({config.bound_load} load), "
                                "an approximation", "approximation": True}
    reference = score(reference_runs, bounds, band) if config.model_reference else None
    bound_seconds = time.perf_counter() - start

    # --- section IV proper: collect, train, evaluate (timed) ---------------------------------
    section_start = time.perf_counter()
    say(f"random driving ({config.collection}): {config.episodes} episodes x "
        f"{config.episode_cycles} cycles x 3 wheels")
    learned = learn_on_robot(config.collection, task, config, out_dir / "transitions.parquet",
                             lambda e, n: say(f"episode {e}/{n}") if e % 10 == 0 else None)
    controller = learned["controller"]
    controller.save(out_dir / "controller.npz")
    say(f"NFQ: {config.iterations} iterations took {learned['training_seconds']:.1f} s")
    say("evaluation")
    runs: dict[str, list[DriveRun]] = {"nfq_robot": [drive(controller, c, params)
                                                     for c in chains]}
    scores = {"nfq_robot": score(runs["nfq_robot"], bounds, band)}
    section_seconds = time.perf_counter() - section_start

    # --- the other kind of random driving, same budget ----------------------------------------
    comparison = {config.collection: _collection_entry(learned, scores["nfq_robot"])}
    if config.compare_collections:
        for kind in COLLECTIONS:
            if kind == config.collection:
                continue
            say(f"comparison: learning from {kind} random driving")
            other = learn_on_robot(kind, task, config)
            other_runs = [drive(other["controller"], c, params) for c in chains]
            comparison[kind] = _collection_entry(other, score(other_runs, bounds, band))

    # --- baselines ----------------------------------------------------------------------------
    if isinstance(free_controller, NFQController):
        free, free_info = free_controller, {"source": "given controller"}
    else:
        free, free_info = free_motor_controller(
            config, Path(free_controller) if free_controller is not None else None, say)
    pid, pid_info = joint_pid(config, task.config, out_dir, say)
    for name, ctrl in (("nfq_free_motor", free), ("pid_joint", pid)):
        say(f"evaluating {name}")
        runs[name] = [drive(ctrl, c, params) for c in chains]
        scores[name] = score(runs[name], bounds, band)
    bound_steps = int(sum(int(b.sum()) for b in bounds))
    scores["bound"] = {"steps_outside_band": bound_steps, "optimality_ratio": 1.0,
                       "settled_fraction": None, "body_speed_rmse": None, **bound_info,
                       "decoupled_dp": {load: int(sum(int(b.sum()) for b in decoupled[load]))
                                        for load in config.reference_loads}}
    for name in CONTROLLER_NAMES:
        scores[name]["ratio_against_decoupled_dp"] = {
            load: optimality_ratio(scores[name]["steps_outside_band"], steps)
            for load, steps in scores["bound"]["decoupled_dp"].items()}
    if reference is not None:
        reference["robot"] = "ideal (noise-free) copy"
        reference["model_load"] = config.bound_load
        scores["model_reference"] = reference
        for name in CONTROLLER_NAMES:
            scores[name]["ratio_to_model_reference"] = optimality_ratio(
                scores[name]["steps_outside_band"], reference["steps_outside_band"])

    fig10 = {name: per_chain(r[0], bounds[0], band) for name, r in runs.items()}
    fig10["bound"] = {"steps_outside_band": int(bounds[0].sum())}
    metrics = {
        "transitions": len(learned["data"]),
        "interaction_seconds": config.episodes * config.episode_cycles
        * params.motor.cycle_time,
        "training_seconds": learned["training_seconds"],
        "collection_wall_seconds": learned["collection_seconds"],
        "section_iv_wall_seconds": section_seconds,
        "bound_wall_seconds": bound_seconds,
        "nfq_iterations": config.iterations,
        "collection": config.collection,
        "reachable_wheel_speed": reach.tolist(),
        "wheel_target_limit": limit,
        "commands": {c.name: {"twists": c.twists.tolist(), "cycles": c.cycles,
                              "seed": c.seed, "wheel_targets": c.wheel_targets(params).tolist()}
                     for c in chains},
        "controllers": scores,
        "fig10": fig10,
        "collection_comparison": comparison,
        "baselines": {"nfq_free_motor": free_info, "pid_joint": pid_info},
    }
    metrics.update({name: scores[name] for name in (*CONTROLLER_NAMES, "bound")})
    say("figures")
    plot_fig10(out_dir / "fig10.png", runs, band)
    plot_commands(out_dir / "commands.png", runs["nfq_robot"][1:], band)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=json_default))
    (out_dir / "report.md").write_text(render_report(metrics, config))
    return metrics


def _collection_entry(learned: dict, summary: dict) -> dict:
    data: Transitions = learned["data"]
    values = np.asarray(learned["controller"].task.action_values)
    return {"transitions": len(data),
            "action_histogram": np.bincount(data.actions, minlength=values.size).tolist(),
            "u_abs_mean": float(np.abs(data.states[:, 1]).mean()),
            "u_at_limit_fraction": float((np.abs(data.states[:, 1]) >= 0.999).mean()),
            "speed_abs_mean": float(np.abs(data.states[:, 3]).mean()),
            "training_seconds": learned["training_seconds"],
            "optimality_ratio": summary["optimality_ratio"],
            "settled_fraction": summary["settled_fraction"],
            "body_speed_rmse": summary["body_speed_rmse"]}


# ------------------------------------------------------------------ figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_STYLE = {"nfq_robot": ("NFQ learned on the robot", "tab:blue", "-"),
          "nfq_free_motor": ("NFQ learned on the free motor", "tab:orange", "--"),
          "pid_joint": ("PID, joint gains (tuned)", "tab:red", ":")}


def plot_fig10(path: Path, runs: dict[str, list[DriveRun]], band: float) -> Path:
    """Paper fig. 10: each wheel's target, band and speed; the body's commanded and true twist."""
    plt = _plt()
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    first = runs["nfq_robot"][0]
    t = np.arange(first.speed.shape[0]) * first.cycle_time
    for w in range(3):
        ax = axes[w]
        ax.fill_between(t, first.target[:, w] - band, first.target[:, w] + band, color="0.85",
                        step="post", label=f"target +- {band:g} rad/s")
        ax.step(t, first.target[:, w], where="post", color="0.3", lw=0.8, ls="--")
        for name, chain_runs in runs.items():
            label, color, style = _STYLE[name]
            ax.plot(t, chain_runs[0].speed[:, w], color=color, ls=style, lw=1, label=label)
        ax.set_ylabel(f"wheel {w + 1} (rad/s)")
    axes[0].set_title("Paper fig. 10: forward 0.5 m/s, then rotate 2 rad/s (measured speeds)")
    axes[0].legend(fontsize=7, loc="upper right")
    for i, (ax, unit) in enumerate(((axes[3], "m/s"), (axes[4], "rad/s"))):
        comps = ((0, "vx"), (1, "vy")) if i == 0 else ((2, "omega"),)
        for c, label in comps:
            ax.step(t, first.command[:, c], where="post", color="0.3", ls="--", lw=0.8)
            ax.plot(t, first.twist[:, c], lw=1, label=f"{label} true (NFQ robot)")
            free = runs.get("nfq_free_motor")
            if free is not None:
                ax.plot(t, free[0].twist[:, c], lw=0.8, ls="--",
                        label=f"{label} true (free-motor NFQ)")
        ax.set_ylabel(f"body ({unit})")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s); dashed grey: command")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_commands(path: Path, runs: list[DriveRun], band: float) -> Path:
    """The evaluation chains (NFQ learned on the robot): wheels and body twist, end to end."""
    plt = _plt()
    if not runs:
        return path
    speed = np.concatenate([r.speed for r in runs])
    target = np.concatenate([r.target for r in runs])
    twist = np.concatenate([r.twist for r in runs])
    command = np.concatenate([r.command for r in runs])
    t = np.arange(speed.shape[0]) * runs[0].cycle_time
    fig, axes = plt.subplots(5, 1, figsize=(12, 11), sharex=True)
    for w in range(3):
        ax = axes[w]
        ax.fill_between(t, target[:, w] - band, target[:, w] + band, color="0.85", step="post")
        ax.plot(t, speed[:, w], color="tab:blue", lw=0.8)
        ax.set_ylabel(f"wheel {w + 1} (rad/s)")
    axes[0].set_title("Evaluation commands, NFQ learned on the robot (chains from rest)")
    for c, label in ((0, "vx"), (1, "vy")):
        axes[3].step(t, command[:, c], where="post", color="0.3", ls="--", lw=0.8)
        axes[3].plot(t, twist[:, c], lw=0.9, label=label)
    axes[3].set_ylabel("body (m/s)")
    axes[3].legend(fontsize=7)
    axes[4].step(t, command[:, 2], where="post", color="0.3", ls="--", lw=0.8)
    axes[4].plot(t, twist[:, 2], lw=0.9, color="tab:green", label="omega")
    axes[4].set_ylabel("body (rad/s)")
    axes[4].set_xlabel("time (s); dashed grey: command")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ------------------------------------------------------------------ report

def _rmse(value: dict | None) -> str:
    if value is None:
        return "-"
    return f"{value['vx']:.3f} / {value['vy']:.3f} / {value['omega']:.3f}"


def render_report(metrics: dict, config: RobotExperimentConfig) -> str:
    """Markdown report of a section IV run."""
    c = metrics["controllers"]
    n_chains = len(metrics["commands"])
    lines = [
        "# Section IV: NFQ on the simulated Tribot from random driving",
        "",
        f"Random driving (`{config.collection}`) of all three wheels at once: {config.episodes} "
        f"episodes x {config.episode_cycles} cycles = {metrics['transitions']} motor transitions "
        f"({metrics['interaction_seconds']:.0f} s); one network for the three wheels, "
        f"{config.iterations} NFQ iterations of {config.nfq.epochs} Rprop epochs; "
        f"relabelled targets per transition: {config.relabel_targets}; seed {config.seed}.",
        "",
        f"- NFQ training: {metrics['training_seconds']:.1f} s; collection (simulated): "
        f"{metrics['collection_wall_seconds']:.1f} s; section IV end to end (collection, "
        f"training, evaluation): {metrics['section_iv_wall_seconds']:.1f} s; the bound "
        f"(computed once for all controllers): {metrics['bound_wall_seconds']:.1f} s",
        f"- evaluation: fig. 10 plus {n_chains - 1} seeded chains of {config.eval_commands} "
        f"commands ({config.eval_cycles} cycles each), every chain from rest; commands up to "
        f"{config.max_speed:g} m/s and {config.max_rotation:g} rad/s, scaled so every wheel "
        f"target is within {metrics['wheel_target_limit']:.1f} rad/s "
        f"({config.wheel_fraction:.0%} of the reachable wheel speed); each wheel in each "
        "command is one task (band +- "
        f"{config.task.band:g} rad/s).",
        "",
        "## Comparison (same commands, same noise seeds)",
        "",
        "| controller | steps outside band | optimality ratio | settled | unsettled tasks "
        "| max overshoot (rad/s) | mean steady-state error (rad/s) "
        "| body RMSE vx / vy (m/s) / omega (rad/s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in CONTROLLER_NAMES:
        m = c[name]
        lines.append(
            f"| {name} | {m['steps_outside_band']} | {fmt(m['optimality_ratio'])} | "
            f"{fmt(m['settled_fraction'])} | {m['unsettled_tasks']} | "
            f"{fmt(m['max_overshoot'], 1)} | {fmt(m['mean_steady_state_error'], 2)} | "
            f"{_rmse(m['body_speed_rmse'])} |")
    bound = c["bound"]
    if bound.get("achieved"):
        label = "bound (rollout search, noise-free robot)"
    else:
        label = f"bound (APPROXIMATION: single drive, `{config.bound_load}` load)"
    lines.append(f"| {label} | {bound['steps_outside_band']} | 1.00 | - | - | - | - | - |")
    if "model_reference" in c:
        ref = c["model_reference"]
        ratios = ", ".join(f"{name} {fmt(c[name]['ratio_to_model_reference'])}"
                           for name in CONTROLLER_NAMES)
        lines += [
            "", f"Model reference: the `{config.bound_load}` drive's DP policy (greedy on the "
            "single-drive DP's cost-to-go, `DPPolicyController`) driving the noise-free robot: "
            f"{ref['steps_outside_band']} steps (ratio {fmt(ref['optimality_ratio'])} to the "
            f"bound), settled {fmt(ref['settled_fraction'])}; steps against it: {ratios}."]
    if bound.get("achieved"):
        search = bound["search"]
        lines += [
            "", "The bound is a search, as the evaluation notes define the limit: the task's "
            "integrating actions tried on a noise-free copy of the robot. Each cycle every "
            f"wheel's {search['candidates_per_wheel']} best actions by the DP policy are combined "
            f"({search['candidates_per_wheel'] ** 3} joint candidates), each simulated "
            f"{search['horizon']} cycles ahead on a copy of the robot (then the DP policy), "
            "scored by the readings outside the band plus the DP's cost-to-go; per chain the "
            "fewer of the search's and the model reference's counts "
            f"(search alone: {bound['search_steps_outside_band']} steps; chains from: "
            f"{', '.join(bound['chain_source'])}). Every count was achieved by a controller "
            "on that robot, so the robot's optimum is at most the bound: a controller's true "
            "optimality ratio is at least the one shown (`python -m benchmarks.robot_search` "
            "measures how the bound moves when the search looks harder)."]
    if bound.get("decoupled_dp"):
        ratios = "; ".join(
            f"`{load}` {steps} steps (" + ", ".join(
                f"{name} {fmt(c[name]['ratio_against_decoupled_dp'][load])}"
                for name in CONTROLLER_NAMES) + ")"
            for load, steps in bound["decoupled_dp"].items())
        lines += [
            "", "Decoupled single-drive DP (each wheel's command scored as a single drive "
            "under one load, dynamic programming on the noise-free drive, from that load's "
            f"steady state at the previous target), with each controller's ratio: {ratios}. "
            "Neither is a bound of the coupled robot: a translation shares the robot's mass "
            "over three wheels at 120 deg and loads each about twice as much as the floor "
            "load, a rotation less (`python -m benchmarks.robot_reach`)."]
    lines += [
        "",
        f"Free-motor controller: {metrics['baselines']['nfq_free_motor']['source']}. PID: "
        f"{metrics['baselines']['pid_joint']['source']}; gains "
        f"{metrics['baselines']['pid_joint']['gains']}.",
        "",
        "## Fig. 10 (forward 0.5 m/s, then rotate 2 rad/s)",
        "",
        "| controller | steps outside band | settled | body RMSE vx / vy / omega |",
        "|---|---|---|---|",
    ]
    for name in CONTROLLER_NAMES:
        m = metrics["fig10"][name]
        lines.append(f"| {name} | {m['steps_outside_band']} | {fmt(m['settled_fraction'])} | "
                     f"{_rmse(m['body_speed_rmse'])} |")
    lines += [f"| bound | {metrics['fig10']['bound']['steps_outside_band']} "
              "| - | - |", "",
              "## Which random driving", "",
              "| collection | optimality ratio | settled | body RMSE vx / vy / omega "
              "| mean abs U | U at a limit | mean abs speed (rad/s) |",
              "|---|---|---|---|---|---|---|"]
    for kind, m in metrics["collection_comparison"].items():
        lines.append(f"| {kind} | {fmt(m['optimality_ratio'])} | "
                     f"{fmt(m['settled_fraction'])} | {_rmse(m['body_speed_rmse'])} | "
                     f"{m['u_abs_mean']:.2f} | {m['u_at_limit_fraction']:.0%} | "
                     f"{m['speed_abs_mean']:.1f} |")
    lines += ["", "`delta_u`: uniformly random dU through the integrating output "
              f"(held {config.hold_cycles} cycle(s)); `levels`: random levels of U held "
              f"{config.level_hold[0]}-{config.level_hold[1]} cycles, reached through the "
              "integrating actions (every logged action is the one applied); `mixed`: "
              "episodes alternate between the two. Same budget and seed for each.", "",
              "## Figures", "", "![fig10](fig10.png)", "", "![commands](commands.png)", ""]
    return "\n".join(lines)


# ------------------------------------------------------------------ command line
def register(app: typer.Typer) -> None:
    """Add ``robot`` to a typer ``app`` (``nfqdrive robot --out DIR [--seed N]
    [--free-controller PATH]``)."""

    def robot(
        out: Annotated[Path, typer.Option("--out", help="Output directory (created).")] = Path(
            "runs/robot"),
        seed: Annotated[int, typer.Option("--seed", help="Seed of collection and learning.")] = 0,
        free_controller: Annotated[Path | None, typer.Option(
            "--free-controller", exists=True, dir_okay=False,
            help="Section III controller file (.npz); default: learn one on the free "
                 "motor.")] = None,
    ) -> None:
        """Paper section IV: NFQ learned on the simulated robot from 50 x 150 cycles of random
        driving, compared on drive commands (fig. 10 and a seeded set) with the free-motor
        controller, a jointly tuned PID and an approximate bound. Writes OUT/report.md,
        OUT/fig10.png, OUT/controller.npz, OUT/transitions.parquet, OUT/config.json and
        OUT/metrics.json."""
        config = dataclasses.replace(_cli_config(), seed=seed)
        result = run_robot_experiment(out, config, free_controller,
                                      progress=lambda m: typer.echo(m, err=True))
        for name in CONTROLLER_NAMES:
            m = result[name]
            typer.echo(f"{name}: optimality ratio {fmt(m['optimality_ratio'])}, settled "
                       f"{fmt(m['settled_fraction'])}, body RMSE {_rmse(m['body_speed_rmse'])}")
        typer.echo(f"wrote {out / 'report.md'}")

    app.command("robot")(robot)


def _cli_config() -> RobotExperimentConfig:
    """The configuration of the ``robot`` command (tests replace it with a tiny one)."""
    return RobotExperimentConfig()
