"""The exportable form of an NFQ speed controller: folded weights, one tanh per hidden unit."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import LOAD_SIGNALS, STATE_NAMES, SpeedTaskConfig

# (s, a, c) with act(p) = a * tanh(s * p) + c: the sigmoid is 0.5 * tanh(p / 2) + 0.5 exactly.
_TANH_FORM = {"sigmoid": (0.5, 0.5, 0.5), "tanh": (1.0, 1.0, 0.0)}


@dataclass(frozen=True)
class FoldedPolicy:
    """The greedy policy of an :class:`NFQController` rewritten for cheap evaluation.

    Evaluation for one state s = (load signal, U, E [rad/s], w [rad/s]) and action index a,
    where the load signal is the task's (:attr:`load_signal`: the current I in A, the load
    estimate in A per rad/s per cycle, or the speed change since the last decision in rad/s
    per cycle); the network only sees the number, so
    folding does not depend on the layout, but whoever forms s must::

        h = tanh(w_state @ s + bias_per_action[a])        # first layer
        h = tanh(W @ h + b)   for (W, b) in rest[:-1]      # further hidden layers
        z = W @ h + b         for (W, b) = rest[-1]        # z has one element
        Q = out(z) / target_scale                          # out = sigmoid or identity

    (with no hidden layer, ``rest`` is empty and z = w_state @ s + bias_per_action[a]).
    The input scaling, the action input and the sigmoid's 0.5 factors are folded into the
    weights, so the state part of the first layer is computed once per decision, not once per
    action. The greedy action is argmin_a z (ties: lowest index); because ``out`` is strictly
    increasing this equals argmin_a Q without the sigmoid's rounding to 1.0 far from 0.

    Attributes:
        w_state: First-layer weights on the 4 state inputs (:attr:`state_names`), shape
            (h1, 4), float64.
        bias_per_action: First-layer bias for each action, shape (n_actions, h1), float64.
        rest: ``((W (out, in), b (out,)), ...)`` of the later layers, float64.
        output: "sigmoid" or "linear": the output unit of the network.
        target_scale: Network output = target_scale * Q (Q in cost units), > 0.
        action_values: dU of each action (normalised amplifier input per cycle), (n_actions,).
        u_min, u_max: Limits of the integrated output U (normalised).
        task: The controller's task configuration as a JSON-able dict
            (``SpeedTaskConfig.to_dict()``; it names the load signal).
    """

    w_state: np.ndarray
    bias_per_action: np.ndarray
    rest: tuple[tuple[np.ndarray, np.ndarray], ...]
    output: str
    target_scale: float
    action_values: np.ndarray
    u_min: float
    u_max: float
    task: dict[str, Any]

    @property
    def n_actions(self) -> int:
        """Number of actions."""
        return int(self.action_values.shape[0])

    @property
    def task_config(self) -> SpeedTaskConfig:
        """:attr:`task` as a :class:`SpeedTaskConfig` (a dict without "load_signal", as
        written before that key existed, means the current)."""
        return SpeedTaskConfig.from_dict(self.task)

    @property
    def load_signal(self) -> str:
        """The state's first input: "current" (A), "load_estimate" (A per rad/s per cycle) or
        "speed_change" (rad/s per cycle)."""
        return self.task_config.load_signal

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the 4 state columns, in order (the first by :attr:`load_signal`)."""
        return self.task_config.state_names

    @property
    def state_units(self) -> tuple[str, ...]:
        """Units of the 4 state columns, in order."""
        return self.task_config.state_units

    @property
    def load_meaning(self) -> str:
        """What the first state column is, in words (task.LOAD_SIGNALS)."""
        return LOAD_SIGNALS[self.load_signal][2]

    @property
    def layer_sizes(self) -> list[int]:
        """Units per layer after the 4 state inputs, e.g. [10, 10, 1]."""
        return [self.w_state.shape[0]] + [w.shape[0] for w, _ in self.rest]

    def preactivation(self, states: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
        """z for every (state, action), shape (N, n_actions), computed in ``dtype``.

        ``states`` has shape (N, 4), laid out as :attr:`state_names` in :attr:`state_units`.
        """
        x = np.asarray(states, dtype=dtype)
        h = (x @ self.w_state.T.astype(dtype))[:, None, :] + self.bias_per_action.astype(dtype)
        for w, b in self.rest:
            np.tanh(h, out=h)
            h = h @ w.T.astype(dtype) + b.astype(dtype)
        return h[..., 0]

    def q_values(self, states: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
        """Q in cost units, shape (N, n_actions); lower is better."""
        z = self.preactivation(states, dtype)
        if self.output == "sigmoid":
            z = 0.5 * np.tanh(0.5 * z) + 0.5
        return z / z.dtype.type(self.target_scale)

    def rounding_scale(self, states: np.ndarray) -> np.ndarray:
        """Per state, the size of the terms summed into z: |b_L| + max_a sum_j |W_L,j h_j|.

        Rounding errors of an evaluation in float32 are a small multiple of 1.2e-7 times this
        (unitless, network units), shape (N,). Exports call two actions tied when their z
        differ by less than 1e-6 times it (see docs/export.md).
        """
        x = np.asarray(states, dtype=np.float64)
        h = (x @ self.w_state.T)[:, None, :] + self.bias_per_action
        if not self.rest:
            return np.abs(x) @ np.abs(self.w_state[0]) + np.abs(self.bias_per_action[:, 0]).max()
        for w, b in self.rest[:-1]:
            h = np.tanh(h) @ w.T + b
        w, b = self.rest[-1]
        return abs(float(b[0])) + (np.abs(np.tanh(h)) @ np.abs(w[0])).max(axis=1)

    def greedy(self, states: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
        """argmin_a z, shape (N,); ties go to the lowest index."""
        return np.argmin(self.preactivation(states, dtype), axis=1)


def fold(controller: NFQController) -> FoldedPolicy:
    """The :class:`FoldedPolicy` of ``controller`` (same decisions, same Q up to rounding)."""
    q = controller.q
    if q.state_dim != len(STATE_NAMES) or q.action_dim != 1:
        raise ValueError(
            f"exports need a Q-function over the {len(STATE_NAMES)}-D speed state and one "
            f"action input, got state_dim={q.state_dim}, action_dim={q.action_dim}"
        )
    scale = np.asarray(q.input_scale, dtype=np.float64)
    gain = scale
    shift = -np.asarray(q.input_offset, dtype=np.float64) * scale
    folded: list[tuple[np.ndarray, np.ndarray]] = []
    n = len(q.layers)
    for i, ((w, b), act) in enumerate(zip(q.layers, q.activations, strict=True)):
        s = 1.0 if i == n - 1 else _TANH_FORM[act][0]
        folded.append((s * w * gain[None, :], s * (w @ shift + b)))
        if i < n - 1:
            _, a, c = _TANH_FORM[act]
            gain = np.full(w.shape[0], a)
            shift = np.full(w.shape[0], c)
    w0, b0 = folded[0]
    d = q.state_dim
    av = np.asarray(q.action_values, dtype=np.float64)
    cfg = controller.task.config
    return FoldedPolicy(
        w_state=np.ascontiguousarray(w0[:, :d]),
        bias_per_action=b0[None, :] + av @ w0[:, d:].T,
        rest=tuple(folded[1:]),
        output=q.activations[-1],
        target_scale=float(q.target_scale),
        action_values=av[:, 0].copy(),
        u_min=float(cfg.u_min),
        u_max=float(cfg.u_max),
        task=cfg.to_dict(),
    )


def fingerprint(policy: FoldedPolicy) -> str:
    """First 16 hex digits of the SHA-256 of the float32 weights, as written to C and ONNX."""
    h = hashlib.sha256()
    for arr in (policy.w_state, policy.bias_per_action, *(x for wb in policy.rest for x in wb),
                policy.action_values):
        h.update(np.ascontiguousarray(arr, dtype=np.float32).tobytes())
    return h.hexdigest()[:16]
