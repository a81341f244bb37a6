"""The speed-control task as a Gymnasium environment, run as ``nfqdrive motor`` evaluates it, so
any RL library learns and is judged on the same protocol."""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from nfqdrive.control.load_estimate import CHANGE_BANDS
from nfqdrive.control.nfq_controller import NOMINAL_INPUT_SCALE
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.plants.dc_motor import DCMotor, MotorParams

ENV_ID = "nfqdrive/SpeedControl-v0"
#: Steps per episode of the registered environment (100 x 33 ms = 3.3 s: one evaluation task).
EPISODE_STEPS = 100
#: How an episode starts (see :class:`SpeedControlEnv`).
STARTS = ("equilibrium", "continue")
#: Observation scalings (see :class:`SpeedControlEnv`).
OBSERVATIONS = ("raw", "nominal")
#: Spacing of the inputs an equilibrium start holds: the integrating actions' lattice (the
#: evaluation's ``nfqdrive.evaluation.tasks.U_LATTICE_STEP``).
U_LATTICE_STEP = 0.01


class SpeedControlEnv(gym.Env):
    """Regulate one simulated DC motor to a chain of target speeds with integrating actions,
    episode by episode as the evaluation's task sets run (``nfqdrive motor``, ``Bench.score``).

    ## Episodes (the evaluation's protocol)
    Each episode is one task: a target held for ``EPISODE_STEPS`` (100) steps of 33 ms. Targets
    are uniform within +- ``target_fraction`` (0.9) of the load's reachable speed (the largest
    speed its drive model holds both ways, as the evaluation computes it), redrawn while
    closer than two bands to the previous target, and each episode starts from the previous
    episode's target: the first after ``reset(seed=...)`` from rest (U = 0, 0 rad/s), each
    later one in equilibrium at the previous target (``start="equilibrium"``: the drive
    model's steady speed of the lattice input U nearest to holding it, U = that input, as the
    bound starts its tasks) or wherever the previous episode left the motor
    (``start="continue"``: as the evaluation's chain runs a controller).

    ## Observation
    | index | quantity | unit (raw) | range (raw) |
    |---|---|---|---|
    | 0 | armature current I (the task's load signal) | A | [-current_limit, current_limit] |
    | 1 | integrated output U (the input held before this step) | normalised | [u_min, u_max] |
    | 2 | error E = target - speed | rad/s | about +-2.2 x max speed |
    | 3 | wheel speed w | rad/s | about +-1.2 x max speed |

    With ``task.load_signal == "speed_change"`` index 0 is instead the speed change since the
    last step, w_t - w_{t-1} in rad/s per step (0 after ``reset``), within +-2 x 1.2 x max speed;
    with ``"load_estimate"`` the load estimate less the task's prior, A per rad/s per step
    (:mod:`nfqdrive.control.load_estimate`; 0 after a ``reset`` that restarts the motor).

    ``observation="nominal"`` divides each by the NFQ network's nominal input scale
    (:data:`~nfqdrive.control.nfq_controller.NOMINAL_INPUT_SCALE`: 5 A, 0.5, 50 rad/s,
    50 rad/s), so all four are of order 1.

    ## Action
    ``Discrete(len(action_values))``: index into the dU set (paper: 7 actions); the amplifier
    input is U_t = clip(U_{t-1} + dU, u_min, u_max).

    ## Reward
    Minus the task's cost of the state the action led to: -c while |E| >= band, else 0 (eq. 2);
    with ``inband_cost`` k > 0, -c k (E / band)^2 inside the band (the learning recipe's
    shaping: ``Recipe().inband_cost`` = 0.95). The evaluation counts steps outside the band.

    ## Episode end
    Never terminates; the registered id truncates after ``EPISODE_STEPS`` (100) steps.

    ## Arguments
    task: The speed task (:class:`SpeedTaskConfig`: action set dU, band in rad/s, cost c,
        U limits); default the paper's.
    params: The motor (:class:`MotorParams`; default the Tribot's drive).
    load: Load condition name in ``params.loads`` (the Tribot's: air, floor, heavy).
    target_fraction: Targets span +- this fraction of the reachable speed (0.9: the
        evaluation's; the learning recipe trains within 0.82).
    start: ``"equilibrium"`` or ``"continue"`` (see Episodes).
    observation: ``"raw"`` (units above) or ``"nominal"`` (scaled, see Observation).
    inband_cost: Shaping inside the band, in [0, 1) (None: the task's own, 0 by default).

    ``reset(seed=...)`` seeds the targets and the sensor noise and restarts the chain from
    rest; ``reset()`` goes on to the next task. ``info`` holds ``target`` (rad/s) and ``u``.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: SpeedTaskConfig | None = None, params: MotorParams | None = None,
                 load: str = "air", target_fraction: float = 0.9, start: str = "equilibrium",
                 observation: str = "raw", inband_cost: float | None = None) -> None:
        if start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}, got {start!r}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {observation!r}")
        if not (isinstance(target_fraction, int | float) and 0.0 < target_fraction <= 1.0):
            raise ValueError(f"target_fraction must be in (0, 1], got {target_fraction!r}")
        config = task if task is not None else SpeedTaskConfig()
        if inband_cost is not None:
            config = dataclasses.replace(config, inband_cost=float(inband_cost))
        self.task = SpeedTask(config)
        self.params = params if params is not None else MotorParams()
        self.motor = DCMotor(self.params, load=load)
        self.start = start
        self.observation = observation
        model = self.motor.drive_models()[0]
        self._lattice = np.round(np.arange(-1.0, 1.0 + 1e-9, U_LATTICE_STEP), 10)
        self._steady = np.asarray(model.steady_speed(self._lattice), dtype=float)
        self.reachable_speed = float(min(self._steady[-1], -self._steady[0]))
        """The largest speed the drive holds both ways, rad/s."""
        self.target_limit = float(target_fraction) * self.reachable_speed
        """Targets are uniform within +- this, rad/s."""
        if not self.target_limit > 2 * config.band:
            raise ValueError(f"the drive reaches only {self.reachable_speed:.1f} rad/s: targets "
                             f"within +-{self.target_limit:.1f} rad/s cannot be told apart with "
                             f"a band of {config.band} rad/s")
        self._scale = (NOMINAL_INPUT_SCALE[:4] if observation == "nominal"
                       else np.ones(4)).astype(np.float32)
        speed_limit = 1.2 * self.params.max_speed
        current = self.params.current_limit + 1.0
        if config.speed_change_input:
            signal = 2 * speed_limit
        elif config.load_signal == "load_estimate":
            # the estimate is a weighted mean of current excesses per informative change
            signal = 2 * current / (CHANGE_BANDS * config.band) + config.prior
        else:
            signal = current
        high = np.array([signal, config.u_max, 2 * speed_limit, speed_limit], dtype=np.float32)
        low = np.array([-signal, config.u_min, -2 * speed_limit, -speed_limit],
                       dtype=np.float32)
        self.observation_space = spaces.Box(low=low / self._scale, high=high / self._scale,
                                            dtype=np.float32)
        self.action_space = spaces.Discrete(self.task.n_actions)
        self._u = np.zeros(1)
        self._target = np.zeros(1)
        self._state = np.zeros((1, 4))
        self._reading = None
        self._signal = self.task.load_signal()
        self._previous: float | None = None

    def equilibrium(self, speed: float) -> tuple[float, float]:
        """(wheel speed rad/s, U) of the equilibrium nearest ``speed`` on the input lattice:
        exactly rest for 0 (the bound's ``equilibrium_starts``)."""
        if speed == 0.0:
            return 0.0, 0.0
        i = int(np.abs(self._steady - speed).argmin())
        return float(self._steady[i]), float(self._lattice[i])

    def _draw_target(self, previous: float) -> float:
        band = self.task.config.band
        target = self.np_random.uniform(-self.target_limit, self.target_limit)
        while abs(target - previous) < 2 * band:
            target = self.np_random.uniform(-self.target_limit, self.target_limit)
        return float(target)

    def _observation(self) -> np.ndarray:
        obs = (self._state[0] / self._scale).astype(np.float32)
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        chain_starts = seed is not None or self._previous is None
        previous = 0.0 if chain_starts else self._previous
        if chain_starts or self.start == "equilibrium":
            speed, u = self.equilibrium(previous)
            self._reading = self.motor.reset(seed=int(self.np_random.integers(2**31)),
                                             speed=speed, u=u)
            self._u = np.array([u])
            self._signal.reset(1)
        self._target = np.array([self._draw_target(previous)])
        self._previous = float(self._target[0])
        self._state = self.task.state(self._reading, self._u, self._target, self._signal)
        return self._observation(), {"target": float(self._target[0]), "u": float(self._u[0])}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in {self.action_space}, got {action!r}")
        if self._reading is None:
            raise RuntimeError("call reset() before step()")
        self._u = self.task.integrate(self._u, np.array([int(action)]))
        self._reading = self.motor.step(self._u)
        self._state = self.task.state(self._reading, self._u, self._target, self._signal)
        cost = float(self.task.cost(self._state)[0])
        return self._observation(), -cost, False, False, {"target": float(self._target[0]),
                                                          "u": float(self._u[0])}


def register() -> None:
    """Register :data:`ENV_ID` with Gymnasium (100-step episodes); safe to call twice.

    ``gym.make(ENV_ID, **kwargs)`` passes the :class:`SpeedControlEnv` arguments: ``task``,
    ``params``, ``load`` (air, floor, heavy), ``target_fraction`` (0.9), ``start``
    (``"equilibrium"`` or ``"continue"``), ``observation`` (``"raw"`` or ``"nominal"``) and
    ``inband_cost`` (None or [0, 1)).
    """
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="nfqdrive.control.gym_env:SpeedControlEnv",
                     max_episode_steps=EPISODE_STEPS)


register()
