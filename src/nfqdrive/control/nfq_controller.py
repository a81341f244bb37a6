"""The integrating-output NFQ speed controller (paper fig. 2): the network picks dU, U sums it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nfqdrive.control.base import as_motor_vector, check_call
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.nfq.qfunction import QFunction
from nfqdrive.plants.protocol import Reading

#: ``QFunction.metadata`` key under which a controller file stores its task.
CONTROLLER_KEY = "controller"
CONTROLLER_KIND = "nfq-integrating-speed"
CONTROLLER_VERSION = 2
# Version 1 fed the speed-change load signal raw; version 2 compresses it beyond one band
# (task.compress_speed_change). A version-1 file on the current reads the same.

#: Nominal magnitudes of (I [A], U, E [rad/s], w [rad/s], dU) for a network that has not seen
#: data yet: they put an untrained network's inputs in the same range as a trained one's.
NOMINAL_INPUT_SCALE = np.array([5.0, 0.5, 50.0, 50.0, 0.15])


class NFQController:
    """Speed controller for ``n`` motors sharing one Q-network (as on the robot).

    Each cycle: state s = (I, U, E, w) per motor (I: the task's load signal, the current, the
    load estimate or the speed change since the last call, kept by :attr:`load_signal`),
    action a = argmin_b Q(s, b) (with probability ``epsilon`` a uniformly random action
    instead), U <- clip(U + dU[a]).
    The returned u is U. Construct, ``reset(u0)``, then call once per cycle.

    Args:
        q: The Q-function over the task's 4-D state and its action values.
        task: The speed task (action set, band, U limits) the Q-function was learned for.
        epsilon: Exploration probability per decision and motor, in [0, 1].
        rng: Generator for exploration (required when epsilon > 0).

    Attributes:
        load_signal: The memory that forms the state's first input reading by reading
            (:class:`~nfqdrive.control.task.LoadSignal`; ``reset`` clears it).
        last_states: States (n, 4) seen at the last call.
        last_actions: Action indices (n,) chosen at the last call.
    """

    def __init__(
        self,
        q: QFunction,
        task: SpeedTask | SpeedTaskConfig | None = None,
        *,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.task = task if isinstance(task, SpeedTask) else SpeedTask(task)
        if q.state_dim != 4:
            raise ValueError(f"the Q-function takes {q.state_dim}-D states; the task needs 4")
        q_actions = q.action_values[:, 0]
        if q_actions.shape != self.task.action_values.shape or not np.allclose(
            q_actions, self.task.action_values
        ):
            raise ValueError(
                f"Q-function action values {q.action_values[:, 0].tolist()} differ from the "
                f"task's {self.task.action_values.tolist()}"
            )
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if epsilon > 0.0 and rng is None:
            raise ValueError("exploration (epsilon > 0) needs a seeded rng")
        self.q = q
        self.epsilon = float(epsilon)
        self.rng = rng
        self.u = np.zeros(0)
        self.last_states = np.zeros((0, 4))
        self.last_actions = np.zeros(0, dtype=np.int64)
        self.load_signal = self.task.load_signal()  # the first input's memory

    def reset(self, u0: np.ndarray) -> None:
        """Start with integrated output U = u0 (normalised) for ``len(u0)`` motors."""
        u0 = np.atleast_1d(np.asarray(u0, dtype=float))
        self.u = np.clip(as_motor_vector(u0, u0.size, "u0"), self.task.config.u_min,
                         self.task.config.u_max)
        self.load_signal.reset(self.u.size)

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        """The next amplifier input u per motor (normalised) from the reading and targets."""
        n = self.u.size
        target = check_call(reading, target, n)
        states = self.task.state(reading, self.u, target, self.load_signal)
        actions = self.q.greedy(states)
        if self.epsilon > 0.0:
            explore = self.rng.random(n) < self.epsilon
            if explore.any():
                actions = actions.copy()
                actions[explore] = self.rng.integers(self.task.n_actions, size=int(explore.sum()))
        self.last_states = states
        self.last_actions = actions
        self.u = self.task.integrate(self.u, actions)
        return self.u.copy()

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the controller (Q-function, scaling, task) to one ``.npz`` file."""
        self.q.metadata[CONTROLLER_KEY] = {
            "kind": CONTROLLER_KIND,
            "version": CONTROLLER_VERSION,
            "task": self.task.config.to_dict(),
        }
        self.q.save(path)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str], **kwargs) -> NFQController:
        """Read a file written by :meth:`save` (NumPy only; no PyTorch needed)."""
        q = QFunction.load(path)
        info = q.metadata.get(CONTROLLER_KEY)
        if not isinstance(info, dict) or info.get("kind") != CONTROLLER_KIND:
            raise ValueError(f"{path} holds a Q-function but no NFQ speed controller")
        version = info.get("version")
        raw_speed_change = version == 1 and info["task"].get("load_signal") == "speed_change"
        if version not in (1, CONTROLLER_VERSION) or raw_speed_change:
            raise ValueError(
                f"{path} is controller version {version!r}"
                + (" learned on the raw speed change, which this nfqdrive compresses: learn "
                   "or train it again" if raw_speed_change else
                   f"; this nfqdrive reads version {CONTROLLER_VERSION} (and 1 on the current)")
            )
        return cls(q, SpeedTaskConfig.from_dict(info["task"]), **kwargs)


def untrained_q(task: SpeedTask, *, seed: int, hidden: tuple[int, ...] = (10, 10),
                init_range: float = 0.5,
                input_magnitudes: np.ndarray | None = None) -> QFunction:
    """A randomly initialised sigmoid network over (I, U, E, w, dU): the paper's starting point.

    Weights uniform in [-init_range, init_range]; each input is divided by its nominal
    magnitude (``input_magnitudes``, units of (I [A], U, E [rad/s], w [rad/s], dU); default
    ``NOMINAL_INPUT_SCALE``).
    """
    magnitudes = NOMINAL_INPUT_SCALE if input_magnitudes is None else np.asarray(
        input_magnitudes, dtype=float)
    if magnitudes.shape != (5,) or not (np.isfinite(magnitudes).all() and (magnitudes > 0).all()):
        raise ValueError(f"input_magnitudes must be 5 positive finite numbers, got {magnitudes}")
    rng = np.random.default_rng(seed)
    sizes = [5, *hidden, 1]
    layers = [
        (rng.uniform(-init_range, init_range, (n_out, n_in)),
         rng.uniform(-init_range, init_range, n_out))
        for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    return QFunction(layers, ["sigmoid"] * len(layers), task.action_values,
                     input_scale=1.0 / magnitudes)
