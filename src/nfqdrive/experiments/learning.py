"""Growing-batch NFQ on a single motor (paper section III-A): act, log, refit every 2 episodes."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfqdrive.control.nfq_controller import NOMINAL_INPUT_SCALE, NFQController, untrained_q
from nfqdrive.control.task import STATE_NAMES, SpeedTask, SpeedTaskConfig
from nfqdrive.data import TransitionLog
from nfqdrive.nfq import NFQConfig, QFunction, Transitions
from nfqdrive.plants.dc_motor import DCMotor, MotorParams


@dataclass(frozen=True)
class LearningConfig:
    """The growing-batch learning run of paper section III-A (defaults: the paper's)."""

    load: str = "air"
    """Load condition the motor learns on (the paper: the free motor, L0 ``air``)."""
    episodes: int = 60
    """Episodes of interaction (the paper: 60 x 100 cycles = 6 000 transitions, 198 s)."""
    episodes_per_fit: int = 2
    """NFQ runs on all data so far after every this many episodes (the paper: 2)."""
    epsilon: float = 0.2
    """Probability of a random action per decision while collecting (the paper: 20 %)."""
    iterations_per_fit: int = 2
    """NFQ iterations (pattern set + Rprop training) per NFQ call; warm-started from the last
    Q-function, so the 30 calls of a 60-episode run add up to 60 iterations."""
    relabel_targets: int = 0
    """Extra copies of every recorded motor transition with other random targets
    (E = w_d - w recomputed, cost recomputed): the target does not change the motor's
    dynamics, so this adds patterns without interaction. 0 = the paper's method."""
    relabel_near_fraction: float = 0.0
    """Share of relabelled targets drawn near the recorded speed (normal, std 3 bands) rather
    than uniform over the range: precision matters where the speed is close to its target."""
    low_target_share: float = 0.0
    """Share of episodes whose random target is drawn within +-20 % of the target range
    instead of the whole range (more data where the free wheel's diodes cannot brake);
    0 = every episode uniform over the range (the paper)."""
    hint_to_goal: float = 0.0
    """Fraction of hint-to-goal patterns (states inside the band, target 0); 0 = off."""
    hold_patterns: float = 0.0
    """Artificial "hold" transitions per NFQ call, as a fraction of the pattern set; 0 = off
    (the paper's method). Each takes a recorded state, moves it inside the band (E uniform in
    +-band/2) and adds (s, dU = 0, cost 0, s' = s): a self-loop teaching that only holding U
    at the goal costs nothing. Unlike ``hint_to_goal`` (random actions with target 0, wrong
    here since a +-0.3 step leaves the band) it needs the action 0.0 in ``task``."""
    error_magnitude: float = 50.0
    """E (rad/s) that maps to one network input unit; the other inputs keep their nominal
    magnitudes (I 5 A, U 0.5, w 50 rad/s, dU 0.15). A smaller value spreads the band
    (|E| < 5 rad/s) over more of the first layer's sigmoid range."""
    average_last: int = 1
    """The controller (and every learning-curve point) averages the Q-functions of the last
    this many NFQ calls (:meth:`~nfqdrive.nfq.QFunction.average`: one network, N times as
    wide); collection still acts on the newest. 1 = the newest alone (the paper)."""
    task: SpeedTaskConfig = field(default_factory=SpeedTaskConfig)
    """The control task (actions dU, band, cost c, episode length, target range)."""
    nfq: NFQConfig = field(default_factory=NFQConfig)
    """Network and Rprop settings (the paper: 5-10-10-1 sigmoid, 300 epochs, Rprop)."""
    seed: int = 0
    """Seeds the plant noise, targets, exploration and network initialisation."""

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.episodes_per_fit < 1 or self.iterations_per_fit < 1:
            raise ValueError("episodes, episodes_per_fit and iterations_per_fit must be >= 1")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")
        if not 0.0 <= self.relabel_near_fraction <= 1.0:
            raise ValueError("relabel_near_fraction must be in [0, 1]")
        if not self.error_magnitude > 0:
            raise ValueError(f"error_magnitude must be > 0 rad/s, got {self.error_magnitude}")
        if not 0.0 <= self.low_target_share <= 1.0:
            raise ValueError(f"low_target_share must be in [0, 1], got {self.low_target_share}")
        if self.relabel_targets < 0:
            raise ValueError(f"relabel_targets must be >= 0, got {self.relabel_targets}")
        if isinstance(self.average_last, bool) or not isinstance(self.average_last, int) \
                or self.average_last < 1:
            raise ValueError(f"average_last must be an int >= 1, got {self.average_last!r}")
        if self.hold_patterns < 0:
            raise ValueError(f"hold_patterns must be >= 0, got {self.hold_patterns}")
        if self.hold_patterns > 0 and 0.0 not in self.task.action_values:
            raise ValueError("hold_patterns needs the action dU = 0.0 in task.action_values")

    def to_dict(self) -> dict:
        """JSON-able dict (nested configs included)."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["task"] = self.task.to_dict()
        data["nfq"] = self.nfq.to_dict()
        return data


@dataclass
class LearningResult:
    """What a learning run produced."""

    controller: NFQController
    transitions: Transitions
    interaction_seconds: float
    """Simulated plant time of all episodes, s."""
    training_seconds: float
    """Wall time spent in NFQ, s."""
    snapshots: list[tuple[int, QFunction]]
    """(transitions so far, Q-function) after every NFQ call, for learning curves (averaged
    over the last ``average_last`` calls, as the controller)."""
    early_trace: dict[str, np.ndarray]
    """The first episodes' speed, target, U and chosen dU (paper fig. 5)."""


def relabel(transitions: Transitions, task: SpeedTask, copies: int,
            rng: np.random.Generator, near_fraction: float = 0.0) -> Transitions:
    """``copies`` extra versions of each transition with random targets (state column E).

    A share ``near_fraction`` of the new targets lies near the recorded speed (normal, std
    three bands), the rest uniform over the task's target range.
    """
    if copies == 0:
        return transitions
    parts = [transitions]
    limit = task.config.target_fraction * task.config.reachable_speed
    for _ in range(copies):
        targets = task.sample_targets(rng, len(transitions))
        near = rng.random(len(transitions)) < near_fraction
        targets[near] = np.clip(transitions.states[near, 3] + rng.normal(
            0.0, 3.0 * task.config.band, int(near.sum())), -limit, limit)
        states = transitions.states.copy()
        nxt = transitions.next_states.copy()
        states[:, 2] = targets - states[:, 3]
        nxt[:, 2] = targets - nxt[:, 3]
        parts.append(Transitions(states, transitions.actions,
                                 task.transition_cost(states, nxt), nxt, transitions.terminal))
    return Transitions.concatenate(parts)


def goal_states(transitions: Transitions, task: SpeedTask, rng: np.random.Generator):
    """Recorded states moved inside the band (|E| < band / 2): the hint-to-goal region."""
    states = transitions.states.copy()
    states[:, 2] = rng.uniform(-0.5, 0.5, len(states)) * task.config.band
    return states


def hold_transitions(transitions: Transitions, task: SpeedTask, count: int,
                     rng: np.random.Generator) -> Transitions:
    """``count`` artificial hold patterns: (s in the band, dU = 0, the task's cost, s' = s).

    States are drawn from ``transitions`` with E replaced by a uniform value in +-band/2;
    each is a self-loop under the action 0.0, so its NFQ target is its in-band cost (0 under
    eq. (2)) + gamma * min_b Q(s, b).
    """
    rows = rng.integers(len(transitions), size=count)
    states = transitions.states[rows].copy()
    states[:, 2] = rng.uniform(-0.5, 0.5, count) * task.config.band
    hold = int(np.flatnonzero(task.action_values == 0.0)[0])
    return Transitions(states, np.full(count, hold, dtype=np.int64),
                       task.transition_cost(states, states), states.copy(),
                       np.zeros(count, dtype=bool))


def silent_copy(q: QFunction, target_scale: float = 1.0) -> QFunction:
    """``q`` with its output unit driven to ~0 (bias -8): Q_0 = 0 for the first targets.

    The first NFQ call warm-starts from the random network the episodes began with, so its
    nominal input scaling holds for the whole run (scaling fitted on the first, narrow
    episodes would squash everything seen later). Bootstrapping from that network's arbitrary
    outputs (~0.5) would bias every target by gamma^k * 0.5 for many iterations, so the first
    targets bootstrap from ~0 instead; Rprop's sign-based steps lift the saturated unit at once.
    """
    layers = [(w, b) for w, b in q.layers]
    w_out, _ = layers[-1]
    layers[-1] = (np.zeros_like(w_out), np.full(1, -8.0))
    return QFunction(layers, q.activations, q.action_values, input_offset=q.input_offset,
                     input_scale=q.input_scale, target_scale=target_scale, config=q.config)


def learn_growing_batch(
    config: LearningConfig,
    params: MotorParams | None = None,
    *,
    log_path: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> LearningResult:
    """Learn a speed controller from scratch on one simulated motor (paper section III-A).

    Start from a random network; each episode holds a new random target for
    ``task.episode_cycles`` cycles, acting epsilon-greedily; the motor runs on between episodes
    as a real one would. After every ``episodes_per_fit`` episodes NFQ runs on all data so far.
    Transitions go to ``log_path`` (a transition log) as they are collected.
    """
    from nfqdrive.nfq import fit  # PyTorch only when training: the CLI works without it

    params = params if params is not None else MotorParams()
    task = SpeedTask(config.task)
    rng = np.random.default_rng(config.seed)
    plant = DCMotor(params, load=config.load)
    reading = plant.reset(seed=int(rng.integers(2**31)))
    magnitudes = NOMINAL_INPUT_SCALE.copy()
    magnitudes[2] = config.error_magnitude
    q = untrained_q(task, seed=config.seed, hidden=config.nfq.hidden,
                    init_range=config.nfq.init_range, input_magnitudes=magnitudes)
    controller = NFQController(q, task, epsilon=config.epsilon, rng=rng)
    controller.reset(np.zeros(1))
    nfq_config = dataclasses.replace(config.nfq, hint_to_goal=config.hint_to_goal)
    log = None
    if log_path is not None:
        log = TransitionLog(log_path, STATE_NAMES, task.action_values, mode="w", metadata={
            "plant": "DCMotor", "load": config.load, "cycle_time_s": params.cycle_time,
            "units": {"current": "A", "u": "normalised", "error": "rad/s", "speed": "rad/s"},
            "learning": config.to_dict(),
        })
    recorded: list[Transitions] = []
    patterns: list[Transitions] = []  # recorded plus relabelled copies, fixed once made
    snapshots: list[tuple[int, QFunction]] = []
    newest: list[QFunction] = []  # the last average_last calls' Q-functions
    trace = {k: [] for k in ("speed", "target", "u", "delta_u")}
    training_seconds = 0.0
    trained: QFunction | None = None
    cycles = config.task.episode_cycles
    try:
        for episode in range(config.episodes):
            target = task.sample_targets(rng, 1)
            if config.low_target_share > 0 and rng.random() < config.low_target_share:
                target *= 0.2  # uniform within +-20 % of the range: the low-speed region
            states = np.empty((cycles, 4))
            next_states = np.empty((cycles, 4))
            actions = np.empty(cycles, dtype=np.int64)
            for t in range(cycles):
                u = controller(reading, target)
                states[t] = controller.last_states[0]
                actions[t] = controller.last_actions[0]
                reading = plant.step(u)
                next_states[t] = task.state(reading, controller.u, target)[0]
                if episode < 2:
                    trace["speed"].append(reading.speed[0])
                    trace["target"].append(target[0])
                    trace["u"].append(u[0])
                    trace["delta_u"].append(task.action_values[actions[t]])
            batch = Transitions(states, actions, task.transition_cost(states, next_states),
                                next_states, np.zeros(cycles, dtype=bool))
            recorded.append(batch)
            patterns.append(relabel(batch, task, config.relabel_targets, rng,
                                    config.relabel_near_fraction))
            if log is not None:
                log.append(batch.states, batch.actions, batch.costs, batch.next_states,
                           episode=episode, step=np.arange(cycles))
            if (episode + 1) % config.episodes_per_fit == 0 or episode + 1 == config.episodes:
                pattern_set = Transitions.concatenate(patterns)
                goals = goal_states(pattern_set, task, rng) if config.hint_to_goal > 0 else None
                if config.hold_patterns > 0:
                    count = max(1, round(config.hold_patterns * len(pattern_set)))
                    pattern_set = Transitions.concatenate(
                        [pattern_set, hold_transitions(Transitions.concatenate(recorded),
                                                       task, count, rng)])
                start = time.perf_counter()
                start_q = trained if trained is not None else silent_copy(
                    q, nfq_config.target_scale)
                trained = fit(pattern_set, task.action_values, nfq_config,
                              config.iterations_per_fit, q=start_q, goal_states=goals)
                training_seconds += time.perf_counter() - start
                newest = [*newest, trained][-config.average_last:]
                snapshots.append((sum(len(r) for r in recorded), QFunction.average(newest)))
                controller.q = trained
            if progress is not None:
                progress(episode + 1, config.episodes)
    finally:
        if log is not None:
            log.close()
    data = Transitions.concatenate(recorded)
    final = NFQController(snapshots[-1][1] if snapshots else q, task)
    return LearningResult(
        controller=final,
        transitions=data,
        interaction_seconds=config.episodes * cycles * params.cycle_time,
        training_seconds=training_seconds,
        snapshots=snapshots,
        early_trace={k: np.array(v) for k, v in trace.items()},
    )
