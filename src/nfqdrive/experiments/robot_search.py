"""A rollout search over the three wheels' joint actions on the noise-free robot: its bound.

The single motor's bound is an exact dynamic programme over (speed, U). The robot's wheels are
coupled through the platform (9 continuous states and 7**3 joint actions per cycle), so there
is no exact programme; this search is what the evaluation notes prescribe instead -- the same
integrating actions tried on a perfect, noise-free copy of the plant -- run as a rollout:

1. A base policy, :class:`~nfqdrive.evaluation.dp_policy.DPPolicyController` (greedy on the
   single-drive DP's cost-to-go under ``model_load``), ranks each wheel's seven actions.
2. Each cycle the search combines every wheel's ``candidates_per_wheel`` best actions into
   joint candidates (the base policy's own choice among them) and simulates each on a copy of
   the robot (:meth:`~nfqdrive.plants.omni_robot.OmniRobot.snapshot`) for ``horizon`` cycles:
   the candidate first, the base policy after it, the targets of the chain as they come.
3. A candidate scores the readings outside the band over that look-ahead plus the base
   model's cost-to-go of each wheel's end state; the best is applied to the robot (ties: the
   base policy's choice).

Every count it reports was achieved by a controller with the task's actions on that robot, so
it is an upper limit of the robot's optimum: the true fewest cycles can only be lower. How
close it is can be seen by searching harder (a longer horizon, more candidates): a bound that
no longer moves is near the optimum (``python -m benchmarks.robot_search``).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

import numpy as np

from nfqdrive.evaluation.dp_policy import DPPolicyController
from nfqdrive.plants.dc_motor import LOADS, MotorParams
from nfqdrive.plants.omni_robot import OmniRobot, RobotParams
from nfqdrive.plants.protocol import Reading


@dataclass(frozen=True)
class RolloutSearchConfig:
    """How hard the search looks (the defaults: ~40 ms per cycle of the chain here; the README
    shows the bound at other settings)."""

    horizon: int = 30
    """Cycles each joint candidate is simulated ahead (>= 1): its own cycle, then the base
    policy's."""
    candidates_per_wheel: int = 3
    """Best actions per wheel (by the base policy's values) combined over the three wheels:
    ``candidates_per_wheel ** 3`` joint candidates per cycle (1 = the base policy alone)."""
    model_load: str = "floor"
    """Load of the single-drive model behind the base policy and the tail's cost-to-go."""

    def __post_init__(self) -> None:
        for name in ("horizon", "candidates_per_wheel"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RolloutSearchConfig.{name} must be an int >= 1, got "
                                 f"{value!r}")
        if self.model_load not in LOADS:
            raise ValueError(f"model_load must be one of {tuple(LOADS)}, got "
                             f"{self.model_load!r}")

    def to_dict(self) -> dict:
        """JSON-able dict."""
        return asdict(self)


def search_drive(targets: np.ndarray, action_values, band: float, params: RobotParams,
                 config: RolloutSearchConfig | None = None, *, seed: int = 0,
                 motor: MotorParams | None = None) -> dict[str, np.ndarray]:
    """Drive wheel targets ``targets`` (rad/s, one row per cycle, shape (T, 3)) from rest with
    the rollout search on a robot with ``params`` (use the ideal robot for the bound).

    Args:
        targets: Wheel target speeds per decision, rad/s, (T, 3).
        action_values: Integrating actions dU (normalised, multiples of 0.01).
        band: Tolerance of eq. (2), rad/s.
        params: The robot searched on (its noise, if any, is part of what is searched).
        config: Horizon, candidates and model load.
        seed: Seed of the robot's reset (roller phases, noise).
        motor: Motor parameters of the base policy's single-drive model (default: the
            robot's own motor).

    Returns:
        ``speed``, ``current`` (readings at each decision), ``u`` (inputs applied), ``twist``
        (true body twist after each cycle), each (T, 3).
    """
    config = config if config is not None else RolloutSearchConfig()
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 2 or targets.shape[1] != 3 or not np.all(np.isfinite(targets)):
        raise ValueError(f"targets must be finite wheel speeds of shape (T, 3), got "
                         f"{targets.shape}")
    motor = motor if motor is not None else params.motor
    base = DPPolicyController(action_values, band, config.model_load, motor)
    base.reset(np.zeros(3))
    count = min(config.candidates_per_wheel, len(base.action_values))
    n_cand = count**3
    robot = OmniRobot(params)
    reading = robot.reset(seed=seed)
    copies = [OmniRobot(params) for _ in range(n_cand)]
    ahead = DPPolicyController(action_values, band, config.model_load, motor)
    ahead.reset(np.zeros(3 * n_cand))
    total = targets.shape[0]
    out = {k: np.empty((total, 3)) for k in ("speed", "current", "u", "twist")}
    for t in range(total):
        out["speed"][t], out["current"][t] = reading.speed, reading.current
        ranked = base.ranked_inputs(reading, targets[t], count)
        # candidate 0 is the base policy's own choice (column 0 of every wheel)
        candidates = np.array(list(itertools.product(*ranked)))
        if n_cand == 1:
            u = candidates[0]
        else:
            u = candidates[_best_candidate(robot.snapshot(), copies, ahead, candidates,
                                           targets, t, band, config.horizon)]
        base.u = u.copy()
        out["u"][t] = u
        reading = robot.step(u)
        out["twist"][t] = robot.twist
    return out


def _best_candidate(snapshot, copies, ahead: DPPolicyController, candidates: np.ndarray,
                    targets: np.ndarray, t: int, band: float, horizon: int) -> int:
    """Index of the candidate with the fewest readings outside the band over the look-ahead
    plus the model's cost-to-go from where it ends (first index among equals)."""
    n_cand = len(candidates)
    total = targets.shape[0]
    cost = np.zeros(n_cand)
    u = candidates.copy()
    speed = np.empty((n_cand, 3))
    current = np.empty((n_cand, 3))
    for copy in copies:
        copy.restore(snapshot)
    end = t
    for h in range(horizon):
        if t + h >= total:
            break
        if h:
            reading = Reading(current=current.reshape(-1), speed=speed.reshape(-1))
            ahead.u = u.reshape(-1).copy()
            u = ahead(reading, np.tile(targets[t + h], n_cand)).reshape(n_cand, 3)
        for c, copy in enumerate(copies):
            r = copy.step(u[c])
            speed[c], current[c] = r.speed, r.current
        end = t + h + 1
        if end < total:  # the reading the next decision sees is what eq. (2) charges
            cost += np.sum(np.abs(targets[end] - speed) >= band, axis=1)
    if end < total:  # past the chain's end nothing is counted
        tail = ahead.cost_to_go(speed.reshape(-1), u.reshape(-1), np.tile(targets[end], n_cand))
        cost += tail.reshape(n_cand, 3).sum(axis=1)
    return int(np.argmin(cost))
