"""Standalone NFQ speed controller written by ``nfqdrive export --format numpy``: NumPy only.

This file and the controller file beside it (same name, ``.npz``) are all a host needs; it
does not import nfqdrive or PyTorch. Usage::

    import nfq_policy

    policy = nfq_policy.load()           # reads nfq_policy.npz next to this file
    policy.reset(0.0)                    # integrated output U at the start (normalised)
    while running:
        u = policy.step(current, speed, target)   # A, rad/s, rad/s -> amplifier input u
        send_to_amplifier(u)                      # normalised PWM duty in [u_min, u_max]

Each ``step`` forms the state s = (load signal, U [normalised], E = target - speed [rad/s],
speed [rad/s]), picks the action a = argmin_a Q(s, a) (ties: the lowest index) and returns
U <- clip(U + dU[a], u_min, u_max). The decisions are those of nfqdrive's NFQController
for the same file (the network is evaluated in float64, as there).

The load signal, the state's first column, is the one the controller was learned with; the
controller file names it (task "load_signal"; files without the key are "current"), and
``policy.load_signal`` / ``policy.state_names`` / ``policy.state_units`` tell which:

- "current": the measured armature current I in A (the paper's layout);
- "speed_change": the speed change since the previous ``step``, compressed beyond one band
  per cycle: ``band * asinh((speed - previous_speed) / band)`` in rad/s per cycle, with the
  task's band in rad/s (``policy.task["band"]``), so the change itself up to about one band
  and growing with its logarithm beyond; 0 at the first step after ``reset``. ``step``
  keeps the previous speed itself; the ``current`` argument is then not an input (it is
  still checked to be finite, so the call is the same for every controller);
- "load_estimate": the load estimate less the task's prior (``policy.task["load_prior"]``),
  A per rad/s of speed change per cycle: the current above what holding the speed draws, per
  unit of the speed change, over the steps whose speed changes by at least 0.4 bands
  (exponentially weighted least squares, 0.95 per such step, the prior weighted as one
  change of one band); the steps in between update the held current (0.9 per step, one per
  direction of travel). ``step`` keeps this memory itself; 0 at the first step after
  ``reset``. As nfqdrive's ``nfqdrive.control.load_estimate``, operation for operation.

``step`` takes the same three readings for both, so code calling it need not know which.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

#: The controller file format this loader reads (nfqdrive's QFunction file, version 1, with
#: an integrating speed controller in its metadata, version 2). Other formats and versions
#: are refused, except controller version 1 on the current, which reads the same: version 1
#: fed the speed-change input raw, version 2 compresses it (LOAD_SIGNALS).
FORMAT_NAME = "nfqdrive.qfunction"
FORMAT_VERSION = 1
CONTROLLER_KIND = "nfq-integrating-speed"
CONTROLLER_VERSION = 2

#: State columns in order, with units, of the paper's layout (load signal "current"). A
#: file's own layout is ``Policy.state_names`` / ``Policy.state_units``: only the first column
#: differs, by LOAD_SIGNALS.
STATE_NAMES = ("current", "u", "error", "speed")
STATE_UNITS = ("A", "normalised", "rad/s", "rad/s")
#: The state's first column for each load signal a controller file can name (task
#: "load_signal"): (name, unit, meaning). The same table as nfqdrive.control.task's.
LOAD_SIGNALS = {
    "current": ("current", "A", "measured armature current I"),
    "speed_change": ("speed_change", "rad/s per cycle",
                     "speed change since the last cycle, compressed beyond one band: "
                     "band * asinh((w_t - w_(t-1)) / band)"),
    "load_estimate": ("load_estimate", "A per rad/s per cycle",
                      "the load estimate (current per unit of speed change over a cycle, "
                      "load_estimate.py) less the task's load_prior"),
}
#: The load estimate's constants, as nfqdrive.control.load_estimate's: a step informs it when
#: its speed changes by at least CHANGE_BANDS bands; earlier informative steps keep FORGETTING
#: of their weight at each new one, the held current HELD_SMOOTHING at each held step.
CHANGE_BANDS, FORGETTING, HELD_SMOOTHING = 0.4, 0.95, 0.9
#: What a task without "load_signal" (a file written before the key existed) means.
DEFAULT_LOAD_SIGNAL = "current"

# (s, a, c) with act(p) = a * tanh(s * p) + c: the sigmoid is 0.5 * tanh(p / 2) + 0.5 exactly.
_TANH_FORM = {"sigmoid": (0.5, 0.5, 0.5), "tanh": (1.0, 1.0, 0.0)}


def _diagonal_blocks(wt: np.ndarray) -> np.ndarray:
    """``wt`` (in, out) as its most equal diagonal blocks, (k, in / k, out / k), when every
    weight outside them is exactly 0 (an averaged controller's later layers: one block per
    averaged network), else ``wt`` itself."""
    n_in, n_out = wt.shape
    rows, cols = np.indices(wt.shape)
    for k in range(math.gcd(n_in, n_out), 1, -1):
        if n_in % k == 0 and n_out % k == 0 and not np.any(
                wt[rows // (n_in // k) != cols // (n_out // k)]):
            a, c = n_in // k, n_out // k
            return np.stack([wt[m * a:(m + 1) * a, m * c:(m + 1) * c] for m in range(k)])
    return wt


def _layer(h: np.ndarray, w: np.ndarray) -> np.ndarray:
    """h @ w for a dense ``w`` (in, out) or one stored as diagonal blocks (k, in/k, out/k)."""
    if w.ndim == 2:
        return h @ w
    k, n_in, n_out = w.shape
    lead = h.shape[:-1]
    return (h.reshape(*lead, k, 1, n_in) @ w).reshape(*lead, k * n_out)


class PolicyFileError(ValueError):
    """The controller file is unreadable, of another format or version, or inconsistent."""


class Policy:
    """The greedy integrating speed controller of one controller file, for one motor.

    Attributes:
        action_values: dU of each action (normalised amplifier input per cycle).
        u_min, u_max: Limits of the integrated output U (normalised).
        u: The integrated output U (normalised).
        previous_speed: Speed (rad/s) at the last ``step``, None after ``reset``: the
            speed-change input is measured from it (kept for the current layout too).
        last_action: Action index chosen by the last ``step`` (-1 before the first).
        task: The task configuration stored in the file (band in rad/s, ...).
        load_signal: The state's first column, "current", "speed_change" or "load_estimate"
            (LOAD_SIGNALS).
        state_names, state_units: The state's columns in order, as ``step`` forms them and
            ``q_values`` / ``greedy`` expect them.
    """

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], activations: list[str],
                 action_values: np.ndarray, input_offset: np.ndarray, input_scale: np.ndarray,
                 target_scale: float, task: dict[str, Any]) -> None:
        self.action_values = np.asarray(action_values, dtype=np.float64).reshape(-1)
        self.u_min = float(task["u_min"])
        self.u_max = float(task["u_max"])
        self.task = dict(task)
        self.load_signal = str(task.get("load_signal", DEFAULT_LOAD_SIGNAL))
        if self.load_signal not in LOAD_SIGNALS:
            raise PolicyFileError(
                f"unknown load_signal {self.load_signal!r} in the file's task: this loader "
                f"knows {', '.join(sorted(LOAD_SIGNALS))}")
        name, unit, _ = LOAD_SIGNALS[self.load_signal]
        self.state_names = (name, *STATE_NAMES[1:])
        self.state_units = (unit, *STATE_UNITS[1:])
        self._speed_change = self.load_signal == "speed_change"
        self._estimate = self.load_signal == "load_estimate"
        # The task's band (rad/s): the speed-change input is compressed beyond it, and it
        # scales the load estimate's informative change and its prior's weight.
        self._band = float(task["band"]) if self._speed_change or self._estimate else math.nan
        if (self._speed_change or self._estimate) and not (
                math.isfinite(self._band) and self._band > 0.0):
            raise PolicyFileError(f"the task's band must be finite and > 0 rad/s, got "
                                  f"{task['band']!r}")
        self._prior = float(task.get("load_prior") or 0.0)  # A per rad/s per cycle
        if self._estimate and not (math.isfinite(self._prior) and self._prior >= 0.0):
            raise PolicyFileError(f"the task's load_prior must be finite and >= 0, got "
                                  f"{task.get('load_prior')!r}")
        self.target_scale = float(target_scale)
        self.output = activations[-1]
        # Fold input scaling, the action input and the sigmoid's 0.5 factors into the weights,
        # so the state part of the first layer is computed once per decision, not per action.
        gain = np.asarray(input_scale, dtype=np.float64)
        shift = -np.asarray(input_offset, dtype=np.float64) * gain
        folded = []
        for i, ((w, b), act) in enumerate(zip(layers, activations, strict=True)):
            last = i == len(layers) - 1
            s = 1.0 if last else _TANH_FORM[act][0]
            folded.append((np.ascontiguousarray((s * w * gain[None, :]).T), s * (w @ shift + b)))
            if not last:
                _, a, c = _TANH_FORM[act]
                gain = np.full(w.shape[0], a)
                shift = np.full(w.shape[0], c)
        w0t, b0 = folded[0]
        self._w_state = np.ascontiguousarray(w0t[:4])  # (4, h1)
        self._bias = b0[None, :] + self.action_values[:, None] @ w0t[4:]  # (n_actions, h1)
        self._rest = [(_diagonal_blocks(w), b) for w, b in folded[1:]]
        self._du = [float(v) for v in self.action_values]
        self._state = np.zeros(4)
        self.u = 0.0
        self.previous_speed: float | None = None
        self.last_action = -1
        self._forget_load()

    def _forget_load(self) -> None:
        weight = self._band * self._band if self._estimate else 1.0
        self._change_square = weight  # weighted sum of squared speed changes, (rad/s)^2
        self._current_change = self._prior * weight  # ... of current excess x change, A rad/s
        self._held = [0.0, 0.0]  # held current forwards, backwards, A

    def _load_estimate(self, current: float, speed: float) -> float:
        if self.previous_speed is not None:
            change = speed - self.previous_speed
            side = 1 if speed + self.previous_speed < 0.0 else 0
            before = self._held[side]
            if abs(change) >= CHANGE_BANDS * self._band:
                self._current_change = (FORGETTING * self._current_change
                                        + (current - before) * change)
                self._change_square = FORGETTING * self._change_square + change * change
            else:
                self._held[side] = HELD_SMOOTHING * before + (1.0 - HELD_SMOOTHING) * current
        return self._current_change / self._change_square - self._prior

    @property
    def n_actions(self) -> int:
        """Number of actions."""
        return len(self._du)

    def _z(self, states: np.ndarray) -> np.ndarray:
        h = (states @ self._w_state)[..., None, :] + self._bias
        for w, b in self._rest:
            np.tanh(h, out=h)
            h = _layer(h, w)
            h += b
        return h[..., 0]

    def _check(self, states: Any) -> np.ndarray:
        x = np.asarray(states, dtype=np.float64)
        if x.ndim not in (1, 2) or x.shape[-1] != 4:
            raise ValueError(f"states must have shape (N, 4) or (4,), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("states contain NaN or inf")
        return x

    def q_values(self, states: Any) -> np.ndarray:
        """Q(s, a) in cost units (lower is better), shape (N, n_actions) for states (N, 4)
        laid out as ``state_names`` (load signal, U, E [rad/s], speed [rad/s]); the caller
        forms the first column by ``load_signal``."""
        z = self._z(self._check(states))
        if self.output == "sigmoid":
            z = 0.5 * np.tanh(0.5 * z) + 0.5
        return z / self.target_scale

    def greedy(self, states: Any) -> np.ndarray:
        """argmin_a Q(s, a) for states (N, 4) laid out as ``state_names``, shape (N,); ties go
        to the lowest index."""
        # The output unit is increasing, so its pre-activation orders the actions as Q does.
        return np.argmin(self._z(self._check(states)), axis=-1)

    def reset(self, u0: float = 0.0) -> None:
        """Start with integrated output U = u0 (normalised, clipped to [u_min, u_max]), no
        previous speed and the load estimate at its prior: the next step's speed change and
        load estimate input are 0, as NFQController's after reset."""
        if not math.isfinite(u0):
            raise ValueError(f"u0 must be finite, got {u0}")
        self.u = min(max(float(u0), self.u_min), self.u_max)
        self.previous_speed = None
        self.last_action = -1
        self._forget_load()

    def step(self, current: float, speed: float, target: float) -> float:
        """One control cycle: measured current (A), measured speed (rad/s) and target speed
        (rad/s) in, the next amplifier input u = U (normalised) out.

        state[0] is ``current``; for load signal "speed_change", ``speed`` minus the speed
        of the previous step compressed beyond one band, ``band * asinh(change / band)``
        (0 at the first step after ``reset``); for "load_estimate" the load estimate after
        this reading less the prior (the module docstring). All three readings must be
        finite for either layout (ValueError otherwise, and nothing changes): one rule for
        every controller file, as the C export's.
        """
        if not (math.isfinite(current) and math.isfinite(speed) and math.isfinite(target)):
            raise ValueError(f"non-finite reading: current={current}, speed={speed}, "
                             f"target={target}")
        s = self._state
        if self._speed_change:
            previous = speed if self.previous_speed is None else self.previous_speed
            # as nfqdrive.control.task.compress_speed_change, operation for operation
            s[0] = self._band * np.arcsinh((speed - previous) / self._band)
        elif self._estimate:
            s[0] = self._load_estimate(float(current), float(speed))
        else:
            s[0] = current
        self.previous_speed = float(speed)
        s[1] = self.u
        s[2] = target - speed
        s[3] = speed
        h = s @ self._w_state + self._bias
        for w, b in self._rest:
            np.tanh(h, out=h)
            h = _layer(h, w)
            h += b
        a = int(h.argmin())
        self.last_action = a
        self.u = min(max(self.u + self._du[a], self.u_min), self.u_max)
        return self.u


def load(path: str | os.PathLike[str] | None = None) -> Policy:
    """Read a controller file (default: the ``.npz`` beside this module, same name).

    Raises PolicyFileError (a ValueError) naming the problem for a corrupt or truncated file,
    another format or format version, or a file without an integrating speed controller.
    """
    path = Path(__file__).with_suffix(".npz") if path is None else Path(path)
    if not path.is_file():
        raise PolicyFileError(f"controller file {path} does not exist or is not a file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise PolicyFileError(f"cannot read controller file {path}: {exc}") from exc
    try:
        if not raw.startswith(b"PK"):  # every zip archive, and so every .npz, starts so
            raise ValueError("the file is empty" if not raw else "not a .npz (zip) archive")
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            header = json.loads(str(z["header"][()]))
            arrays = {name: np.asarray(z[name]) for name in z.files if name != "header"}
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError, TypeError) as exc:
        # NumPy's text for a pickled entry advises loading it unsafely: never needed here
        problem = ("it holds pickled Python objects, which no controller file contains"
                   if "pickle" in str(exc).lower() else str(exc))
        raise PolicyFileError(
            f"{path} is not a readable controller file (corrupt, truncated or not an nfqdrive "
            f".npz): {problem}") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        found = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise PolicyFileError(f"{path} is not an nfqdrive controller file (format {found!r})")
    if header.get("version") != FORMAT_VERSION:
        raise PolicyFileError(
            f"{path} is file format version {header.get('version')!r}; this loader reads "
            f"version {FORMAT_VERSION}")
    info = (header.get("metadata") or {}).get("controller")
    if not isinstance(info, dict) or info.get("kind") != CONTROLLER_KIND:
        raise PolicyFileError(f"{path} holds a Q-function but no NFQ speed controller")
    version = info.get("version")
    task = info.get("task")
    raw_speed_change = (version == 1 and isinstance(task, dict)
                        and task.get("load_signal") == "speed_change")
    if raw_speed_change:
        raise PolicyFileError(
            f"{path} is controller version 1, learned on the raw speed change, which this "
            f"loader compresses (version {CONTROLLER_VERSION}): learn or train it again")
    if version not in (1, CONTROLLER_VERSION):
        raise PolicyFileError(
            f"{path} is controller version {version!r}; this loader reads version "
            f"{CONTROLLER_VERSION} (and 1 on the current)")
    try:
        acts = [str(a) for a in header["activations"]]
        layers = [(np.asarray(arrays[f"W{i}"], dtype=np.float64),
                   np.asarray(arrays[f"b{i}"], dtype=np.float64).reshape(-1))
                  for i in range(len(acts))]
        action_values = np.asarray(arrays["action_values"], dtype=np.float64)
        offset = np.asarray(arrays["input_offset"], dtype=np.float64).reshape(-1)
        scale = np.asarray(arrays["input_scale"], dtype=np.float64).reshape(-1)
        _validate(layers, acts, action_values, offset, scale, header["target_scale"])
        if not isinstance(info.get("task"), dict):
            raise ValueError("the controller has no task configuration")
        return Policy(layers, acts, action_values, offset, scale, float(header["target_scale"]),
                      info["task"])
    except PolicyFileError as exc:  # already says what is wrong; add the file
        raise PolicyFileError(f"{path}: {exc}") from exc
    except (KeyError, ValueError, TypeError) as exc:
        raise PolicyFileError(f"{path}: inconsistent controller file: {exc}") from exc


def _validate(layers: list[tuple[np.ndarray, np.ndarray]], acts: list[str],
              action_values: np.ndarray, offset: np.ndarray, scale: np.ndarray,
              target_scale: Any) -> None:
    if not layers:
        raise ValueError("no layers")
    n_in = 5
    for i, (w, b) in enumerate(layers):
        if w.ndim != 2 or w.shape[1] != n_in or b.shape != (w.shape[0],):
            raise ValueError(f"layer {i}: shapes W {w.shape}, b {b.shape} do not chain")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ValueError(f"layer {i}: weights contain NaN or inf")
        n_in = w.shape[0]
    if n_in != 1:
        raise ValueError("the last layer must have one output unit")
    if any(a not in _TANH_FORM for a in acts[:-1]) or acts[-1] not in ("sigmoid", "linear"):
        raise ValueError(f"unsupported activations {acts}")
    if action_values.ndim not in (1, 2) or action_values.size != action_values.shape[0]:
        raise ValueError(f"need one action input, action_values has shape {action_values.shape}")
    if offset.shape != (5,) or scale.shape != (5,):
        raise ValueError("input_offset and input_scale must have 5 entries (4 state + dU)")
    if not (isinstance(target_scale, int | float) and math.isfinite(target_scale)
            and target_scale > 0):
        raise ValueError(f"target_scale must be finite and > 0, got {target_scale!r}")
