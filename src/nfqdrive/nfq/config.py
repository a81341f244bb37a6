"""NFQConfig: every knob of Neural Fitted Q Iteration in one frozen, JSON-able dataclass."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

HIDDEN_ACTIVATIONS = ("sigmoid", "tanh")
OUTPUT_ACTIVATIONS = ("sigmoid", "linear")
RPROP_VARIANTS = ("rprop+", "rprop-", "irprop+", "irprop-")
INPUT_SCALINGS = ("standard", "none")
INITIAL_Q = ("zero", "network")
DTYPES = ("float32", "float64")
# Fields older files may carry, with the value that behaved as today's code does: read at that
# value they are dropped (nothing changes); at any other the file asks for a removed option.
REMOVED_FIELDS = {"weight_decay": 0.0}


@dataclass(frozen=True)
class NFQConfig:
    """Network, Rprop and fitted-Q-iteration settings; the defaults are the paper's set-up.

    Every field is plain JSON (``to_dict``/``from_dict``), so a config travels with the
    Q-function file and with experiment results.
    """

    hidden: tuple[int, ...] = (10, 10)
    """Units per hidden layer. The paper: two layers of 10 (a 5-10-10-1 net for 4 state
    variables + 1 action value). ``()`` is a single-layer net."""

    activation: str = "sigmoid"
    """Hidden-unit activation: ``"sigmoid"`` (the paper, 1 / (1 + e^-z)) or ``"tanh"``."""

    output_activation: str = "sigmoid"
    """Output-unit activation: ``"sigmoid"`` (the paper; Q-targets must then fit (0, 1) after
    ``target_scale``) or ``"linear"`` (no range limit, no clipping)."""

    epochs: int = 300
    """Rprop epochs per NFQ iteration. An epoch is one full-batch gradient over the whole
    pattern set and one Rprop update (the paper: 300)."""

    rprop: str = "irprop-"
    """Rprop variant: ``"rprop+"`` (Riedmiller & Braun 1993, weight backtracking after a sign
    change), ``"rprop-"`` (no backtracking), ``"irprop+"`` (backtrack only if the error rose)
    or ``"irprop-"`` (no backtracking, gradient zeroed after a sign change; Igel & Huesken
    2000). ``torch.optim.Rprop`` is iRprop-."""

    delta0: float = 0.1
    """Initial Rprop step size, in weight units (the NFQ-era code: 0.1; torch's default 0.01)."""

    eta_plus: float = 1.2
    """Step-size growth factor when a partial derivative keeps its sign (> 1)."""

    eta_minus: float = 0.5
    """Step-size shrink factor after a partial derivative changes sign (in (0, 1))."""

    delta_min: float = 1e-6
    """Smallest Rprop step size, weight units."""

    delta_max: float = 50.0
    """Largest Rprop step size, weight units."""

    discount: float = 0.95
    """Discount gamma in target = c + gamma * min_b Q(s', b), in [0, 1]. 0.95 is a horizon of
    about 20 decisions (0.66 s at the paper's 33 ms cycle, longer than a speed step takes) and
    bounds Q by max cost / (1 - gamma) = 20 c: with the paper's c = 0.01 every target stays
    inside the sigmoid's range without scaling, and gamma < 1 keeps the fitted iteration a
    contraction on the paper's non-episodic task. Use 1.0 only for tasks that end in a
    terminal or zero-cost absorbing goal."""

    init_range: float = 0.5
    """Weights and biases start uniform in [-init_range, init_range] (original NFQ practice)."""

    input_scaling: str = "standard"
    """``"standard"``: network input = (x - mean) / std per input column, fitted on the
    transitions' (state, action value) pairs and stored with the Q-function (a column with
    std 0 is only centred); ``"none"``: inputs enter as they are."""

    target_scale: float = 1.0
    """Network target = target_scale * Q-target (cost units); Q = network output /
    target_scale. Raise it to use more of the sigmoid's range when costs are small, lower it
    when cumulated costs exceed 1. Must be > 0."""

    target_clip: tuple[float, float] | None = (0.005, 0.995)
    """Scaled targets are clipped to this range so the sigmoid output unit never has to
    saturate (targets of exactly 0 or 1 would drive the weights without bound). Only applies
    to a sigmoid output; ``None`` disables clipping."""

    reinit_each_iteration: bool = False
    """True: every NFQ iteration trains a freshly initialised network (and ``fit(q=...)``
    refits the input scaling on the new data). False (default): warm start, as fig. 3 reads
    (``init_MLP()`` once, then each ``Rprop_training`` continues from Q_k's weights).
    Measured here: MountainCar from 4 000 random transitions, 30 iterations, 5 seeds: warm
    start reached the goal from 100 % of starts in 29 decisions on average, re-initialising
    from 97 % in 33; on a 60-pattern chain, warm-started Rprop drove weights to ~1e4 and some
    iterations ended in a saturated net, re-initialised ones did not. Prefer True for very
    small pattern sets."""

    initial_q: str = "zero"
    """Q_0, the estimate the first iteration's targets bootstrap from: ``"zero"`` (targets are
    the costs alone, the usual fitted-Q start) or ``"network"`` (the freshly initialised
    network, literally the paper's fig. 3, which adds its arbitrary outputs (~0.5) to every
    first target). Ignored when ``fit`` continues from a given Q-function."""

    advantage_learning: float = 0.0
    """Advantage learning's alpha, in [0, 1) (0: the paper's targets): every target adds
    alpha * (Q_k(s, a) - min_b Q_k(s, b)). The optimal action's value is unchanged and every
    other action's gap to it grows by 1 / (1 - alpha) at the fixed point, so the greedy policy
    is the same, but actions whose values differ by less than the network's fit error (a
    long speed reversal started one cycle late) no longer swap places."""

    hint_to_goal: float = 0.0
    """Hint-to-goal: the number of artificial goal patterns (goal state, random action,
    target 0) added to every pattern set, as a fraction of the number of transitions
    (0.1 -> 10 % extra patterns); 0 disables. The goal states are passed to ``fit``."""

    dtype: str = "float32"
    """Training precision: ``"float32"`` (fast; the Q-function itself always evaluates in
    float64) or ``"float64"``."""

    seed: int = 0
    """Seeds every random draw of ``fit`` (weight initialisation, hint-to-goal sampling)."""

    def __post_init__(self) -> None:
        hidden = self.hidden
        if isinstance(hidden, int) or not all(
            isinstance(h, int) and not isinstance(h, bool) for h in hidden
        ):
            raise ValueError(f"hidden must be a tuple of layer widths (ints), got {hidden!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in hidden))
        if any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden layer widths must be >= 1, got {self.hidden}")
        _one_of("activation", self.activation, HIDDEN_ACTIVATIONS)
        _one_of("output_activation", self.output_activation, OUTPUT_ACTIVATIONS)
        _one_of("rprop", self.rprop, RPROP_VARIANTS)
        _one_of("input_scaling", self.input_scaling, INPUT_SCALINGS)
        _one_of("initial_q", self.initial_q, INITIAL_Q)
        _one_of("dtype", self.dtype, DTYPES)
        if not isinstance(self.epochs, int) or isinstance(self.epochs, bool) or self.epochs < 1:
            raise ValueError(f"epochs must be an int >= 1, got {self.epochs!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed must be an int, got {self.seed!r}")
        alpha = self.advantage_learning
        if isinstance(alpha, bool) or not isinstance(alpha, int | float) \
                or not 0.0 <= alpha < 1.0:
            raise ValueError(f"advantage_learning must be a number in [0, 1), got {alpha!r}")
        if not isinstance(self.reinit_each_iteration, bool):
            raise ValueError(
                f"reinit_each_iteration must be a bool, got {self.reinit_each_iteration!r}"
            )
        for name in ("delta0", "eta_plus", "eta_minus", "delta_min", "delta_max", "discount",
                     "init_range", "target_scale", "hint_to_goal"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(
                value
            ):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not self.eta_minus > 0 or not self.eta_minus < 1 < self.eta_plus:
            raise ValueError(
                "Rprop needs 0 < eta_minus < 1 < eta_plus, got "
                f"eta_minus={self.eta_minus}, eta_plus={self.eta_plus}"
            )
        if not 0 < self.delta_min <= self.delta0 <= self.delta_max:
            raise ValueError(
                "Rprop needs 0 < delta_min <= delta0 <= delta_max, got "
                f"delta_min={self.delta_min}, delta0={self.delta0}, delta_max={self.delta_max}"
            )
        if not 0 <= self.discount <= 1:
            raise ValueError(f"discount must lie in [0, 1], got {self.discount}")
        if not self.init_range > 0:
            raise ValueError(f"init_range must be > 0, got {self.init_range}")
        if not self.target_scale > 0:
            raise ValueError(f"target_scale must be > 0, got {self.target_scale}")
        if self.hint_to_goal < 0:
            raise ValueError(f"hint_to_goal must be >= 0 (a fraction), got {self.hint_to_goal}")
        if self.target_clip is not None:
            clip = tuple(self.target_clip)
            if (
                len(clip) != 2
                or not all(isinstance(v, int | float) and math.isfinite(v) for v in clip)
                or not clip[0] < clip[1]
            ):
                raise ValueError(
                    f"target_clip must be None or (low, high) with low < high, got "
                    f"{self.target_clip!r}"
                )
            object.__setattr__(self, "target_clip", (float(clip[0]), float(clip[1])))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every field (tuples become lists)."""
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["target_clip"] = None if self.target_clip is None else list(self.target_clip)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NFQConfig:
        """Inverse of ``to_dict``; missing fields take their defaults, unknown ones raise.

        A removed field (``REMOVED_FIELDS``: ``weight_decay``) at the value that behaved as
        the code does now (0) is dropped, so older Q-function files still load; at any other
        value it raises."""
        kwargs = dict(d)
        for name, neutral in REMOVED_FIELDS.items():
            if name in kwargs:
                if kwargs[name] != neutral:
                    raise ValueError(
                        f"NFQConfig field {name}={kwargs[name]!r} asks for an option that was "
                        f"removed (only {name}={neutral!r}, i.e. without it, can be read)")
                del kwargs[name]
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise ValueError(f"unknown NFQConfig field(s): {unknown}; known: {sorted(known)}")
        if "hidden" in kwargs:
            kwargs["hidden"] = tuple(kwargs["hidden"])
        if kwargs.get("target_clip") is not None:
            kwargs["target_clip"] = tuple(kwargs["target_clip"])
        return cls(**kwargs)


def _one_of(name: str, value: object, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
