"""Neural Fitted Q Iteration (the paper's fig. 3): pattern set, targets, Rprop epochs, one file.

Read top to bottom: ``fit`` is the NFQ main loop for one network and ``fit_many`` the same loop
for K independent networks trained in one batched pass; ``RpropTrainer`` is
``Rprop_training(P)``, full-batch training of K MLPs of one shape with hand-written
forward/backward passes and the four Rprop variants, written for speed on the paper's workload
(300 epochs x 22 500 patterns) and the motor learning's (300 epochs x 60 000 patterns, K seeds).
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import torch

from nfqdrive.nfq.config import NFQConfig
from nfqdrive.nfq.qfunction import QFunction
from nfqdrive.nfq.transitions import Transitions

Callback = Callable[[int, float], Any]
ManyCallback = Callable[[int, list[float]], Any]
Layers = list[tuple[np.ndarray, np.ndarray]]
_Op = tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]  # (function, args, kwargs)

SHARED_FIELDS = ("hidden", "activation", "output_activation", "epochs", "hint_to_goal", "dtype")
"""NFQConfig fields every member of ``fit_many`` must share: the network's shape and unit
types, the epoch count, the number of patterns per Rprop run (``hint_to_goal`` adds patterns)
and the training precision."""

MEMBER_FIELDS = ("seed", "rprop", "delta0", "eta_plus", "eta_minus", "delta_min", "delta_max",
                 "discount", "init_range", "input_scaling", "target_scale", "target_clip",
                 "reinit_each_iteration", "initial_q",
                 "advantage_learning")
"""NFQConfig fields in which members of ``fit_many`` may differ."""


def fit(
    transitions: Transitions,
    action_values: Sequence[float] | np.ndarray,
    config: NFQConfig,
    iterations: int,
    q: QFunction | None = None,
    *,
    goal_states: np.ndarray | None = None,
    progress: bool = False,
    callback: Callback | None = None,
    threads: int | None = 1,
) -> QFunction:
    """Run ``iterations`` NFQ iterations on a fixed set of transitions; return Q_N.

    Args:
        transitions: The sample set D (states ``(N, d)``, action indices, costs, next states,
            terminal flags).
        action_values: The value that enters the network for each action index, shape
            ``(n_actions,)`` or ``(n_actions, k)``; e.g. the paper's dU set of 7 values.
        config: Network, Rprop and iteration settings.
        iterations: Number of NFQ iterations (pattern set -> Rprop training), >= 1.
        q: Continue from this Q-function (the growing batch): its estimate gives the first
            iteration's targets; unless ``config.reinit_each_iteration``, training also starts
            from its weights and keeps its input scaling and target scale, which those weights
            were trained for. Its action values and, when warm-starting, its architecture
            must match.
        goal_states: States inside the goal region, shape ``(M, d)``, for hint-to-goal
            (``config.hint_to_goal`` > 0): that fraction of extra patterns (goal state,
            random action, target 0) joins every pattern set.
        progress: Show a progress bar (rich) with the training error.
        callback: Called as ``callback(iteration, train_error)`` after every iteration;
            ``train_error`` is the mean squared error of the network output against the
            scaled, clipped targets after the last epoch (network units).
        threads: Python threads sharing the pattern set's blocks while training (every
            torch op single-threaded; they meet once per epoch for the Rprop update); ``None``
            uses ``torch.get_num_threads()``. The result is bitwise the same for every thread
            count. 2 threads are faster when the second core is free, and can be slower
            when other work holds it (both measured in ``benchmarks/bench_batched.py``);
            torch's own OpenMP threads, which wait in every op, are far slower then.

    Returns:
        The final Q-function; ``q.metadata["fit"]`` records the iteration count and errors.
    """
    if not isinstance(transitions, Transitions):
        raise TypeError(f"transitions must be a Transitions, got {type(transitions).__name__}")
    if not isinstance(config, NFQConfig):
        raise TypeError(f"config must be an NFQConfig, got {type(config).__name__}")
    per_member = None if callback is None else _first_error(callback)
    return fit_many([transitions], action_values, [config], iterations, q=[q],
                    goal_states=[goal_states], progress=progress, callback=per_member,
                    threads=threads)[0]


def fit_many(
    transitions: Transitions | Sequence[Transitions],
    action_values: Sequence[float] | np.ndarray,
    configs: NFQConfig | Sequence[NFQConfig],
    iterations: int,
    q: QFunction | Sequence[QFunction | None] | None = None,
    *,
    goal_states: np.ndarray | Sequence[np.ndarray | None] | None = None,
    progress: bool = False,
    callback: ManyCallback | None = None,
    threads: int | None = 1,
) -> list[QFunction]:
    """``fit`` for K independent networks ("members") in one batched pass.

    Member k's result is bit for bit the QFunction ``fit(transitions[k], action_values,
    configs[k], iterations, q=q[k], goal_states=goal_states[k])`` returns: each member runs
    fig. 3 on its own (its pattern set, its targets c + gamma * min_b Q_k(s', b) from its own
    Q_k, its own initialisation from ``configs[k].seed`` or warm start from ``q[k]``); only
    the Rprop epochs run batched, which is exact because Rprop moves every weight by its own
    gradient's sign.

    K is the length of the arguments given as sequences (one entry per member); the others
    are shared by every member. At least one of ``transitions``, ``configs``, ``q`` and
    ``goal_states`` must be a sequence, and all sequences must have the same length.

    Args:
        transitions: One Transitions for every member, or one per member. Every member's
            set must hold the same number of transitions N (the batch trains pattern sets of
            one size) of the same state dimension.
        action_values: As in ``fit``; shared by every member.
        configs: One NFQConfig for every member, or one per member. Members may differ in
            ``MEMBER_FIELDS`` (seed, rprop variant, delta0, eta_plus, eta_minus, delta_min,
            delta_max, discount, init_range, input_scaling, target_scale, target_clip,
            reinit_each_iteration, initial_q, advantage_learning) and must agree in
            ``SHARED_FIELDS`` (hidden, activation, output_activation, epochs, hint_to_goal,
            dtype); a difference there raises ``ValueError`` naming the member and field.
        iterations: NFQ iterations, the same for every member, >= 1.
        q: None, one QFunction every member continues from, or one per member (an entry may
            be None: that member starts afresh); as ``fit``'s ``q``.
        goal_states: For hint-to-goal: one array ``(M, d)`` for every member, or a list with
            one array (or None) per member; as ``fit``'s ``goal_states``.
        progress: Show a progress bar (rich) with the members' training errors.
        callback: Called as ``callback(iteration, train_errors)`` after every iteration, with
            one training error per member (as ``fit``'s).
        threads: As in ``fit``. Batching already makes every op K times larger, so 2 threads
            gain more here than for one network (``benchmarks/bench_batched.py``).

    Returns:
        K ordinary QFunctions in member order (e.g. for ``QFunction.average``), each with its
        own ``metadata["fit"]``.
    """
    per_member: dict[str, list[Any]] = {}
    for name, value, shared in (
        ("transitions", transitions, isinstance(transitions, Transitions)),
        ("configs", configs, isinstance(configs, NFQConfig)),
        ("q", q, q is None or isinstance(q, QFunction)),
        ("goal_states", goal_states, goal_states is None or isinstance(goal_states, np.ndarray)),
    ):
        if shared:
            continue
        if isinstance(value, str | bytes) or not isinstance(value, Sequence):
            raise TypeError(f"fit_many: {name} must be one value for every member or a sequence "
                            f"with one per member, got {type(value).__name__}")
        per_member[name] = list(value)
    if not per_member:
        raise ValueError("fit_many needs to know K: give at least one of transitions, configs, "
                         "q or goal_states as a sequence with one entry per member")
    lengths = {name: len(values) for name, values in per_member.items()}
    n_members = next(iter(lengths.values()))
    if any(length != n_members for length in lengths.values()):
        raise ValueError("fit_many: the per-member sequences differ in length ("
                         + ", ".join(f"{name}: {length}" for name, length in lengths.items())
                         + "); give exactly one entry per member")
    if n_members == 0:
        raise ValueError("fit_many needs at least one member, got empty sequences")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be an int >= 1, got {iterations!r}")

    def entries(name: str, shared: Any) -> list[Any]:
        return per_member.get(name, [shared] * n_members)

    members = []
    for i, args in enumerate(zip(entries("transitions", transitions), entries("configs", configs),
                                 entries("q", q), entries("goal_states", goal_states),
                                 strict=True)):
        try:
            members.append(_Member(args[0], action_values, *args[1:]))
        except (TypeError, ValueError) as exc:
            if n_members == 1:
                raise
            raise type(exc)(f"fit_many member {i}: {exc}") from exc
    _check_batch(members)

    first = members[0]
    member_configs = [m.config for m in members]
    trainer = RpropTrainer(np.stack([m.inputs for m in members]), first.sizes,
                           first.activations, member_configs, threads=threads)
    # Q_k(s', b) for every next state and every action b of every member: the same torch
    # forward pass as training (float32: ~5x faster than the NumPy path).
    evaluator = RpropTrainer(first.next_state_inputs(), first.sizes, first.activations,
                             member_configs, threads=threads, train=False)
    for i, m in enumerate(members[1:], start=1):  # one at a time: ~20 MB each at 60 000
        evaluator.load_inputs(m.next_state_inputs(), member=i)
    # Q_k(s, b) at every pattern's own state, for advantage learning's action gap.
    here = None
    if any(m.config.advantage_learning > 0 for m in members):
        here = RpropTrainer(first.state_inputs(), first.sizes, first.activations,
                            member_configs, threads=threads, train=False)
        for i, m in enumerate(members[1:], start=1):
            here.load_inputs(m.state_inputs(), member=i)

    bar = _Progress(iterations) if progress else None
    try:
        for k in range(iterations):
            next_q = (evaluator.outputs_many([m.layers for m in members])
                      if any(m.bootstraps_from_net(k) for m in members) else None)
            here_q = (here.outputs_many([m.layers for m in members])
                      if here is not None and next_q is not None else None)
            targets = np.stack([m.pattern_targets(k, None if next_q is None else next_q[i],
                                                  None if here_q is None else here_q[i])
                                for i, m in enumerate(members)])
            for m in members:
                if m.config.reinit_each_iteration and k > 0:
                    m.layers = init_layers(m.sizes, m.config.init_range, m.rng)
            results = trainer.train_many([m.layers for m in members], targets, first.config.epochs)
            errors = []
            for m, (layers, error) in zip(members, results, strict=True):
                m.layers = layers
                m.history.append(error)
                errors.append(error)
            if callback is not None:
                callback(k, errors)
            if bar is not None:
                bar.advance(errors)
    finally:
        if bar is not None:
            bar.close()
    return [m.result(iterations) for m in members]


def init_layers(
    sizes: Sequence[int], init_range: float, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Weights and biases uniform in [-init_range, init_range], layer by layer (W then b)."""
    layers = []
    for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=True):
        w = rng.uniform(-init_range, init_range, size=(n_out, n_in))
        b = rng.uniform(-init_range, init_range, size=n_out)
        layers.append((w, b))
    return layers


class _Member:
    """One network's fig. 3: checked inputs, its pattern inputs, scaling, Q_0 and history."""

    def __init__(self, transitions: Transitions, action_values: Any, config: NFQConfig,
                 q: QFunction | None, goal_states: Any) -> None:
        # --- check inputs: every error names the problem --------------------------------------
        if not isinstance(transitions, Transitions):
            raise TypeError(
                f"transitions must be a Transitions, got {type(transitions).__name__}")
        if not isinstance(config, NFQConfig):
            raise TypeError(f"config must be an NFQConfig, got {type(config).__name__}")
        av = _check_action_values(action_values, transitions)
        if q is not None:
            _check_continuation(q, av, transitions, config)
        warm_q = q if q is not None and not config.reinit_each_iteration else None
        target_scale = warm_q.target_scale if warm_q is not None else config.target_scale
        _check_costs(transitions, config, target_scale)
        goals = _check_goal_states(goal_states, transitions, config)
        self.rng = rng = np.random.default_rng(config.seed)

        # --- the pattern inputs (s, a) are the same in every iteration -----------------------
        inputs = np.hstack([transitions.states, av[transitions.actions]])
        n_actions = av.shape[0]
        n = len(transitions)
        self.n_hint = 0
        if goals is not None:
            # Hint-to-goal: artificial patterns from the goal region, target Q = 0.
            self.n_hint = max(1, round(config.hint_to_goal * n))
            rows = rng.integers(goals.shape[0], size=self.n_hint)
            hint_actions = rng.integers(n_actions, size=self.n_hint)
            inputs = np.vstack([inputs, np.hstack([goals[rows], av[hint_actions]])])
        if warm_q is not None:
            offset, scale = warm_q.input_offset, warm_q.input_scale
        else:
            offset, scale = _input_scaling(inputs[:n], config.input_scaling)
        self.inputs = (inputs - offset) * scale
        self.sizes = [inputs.shape[1], *config.hidden, 1]
        self.activations = [config.activation] * len(config.hidden) + [config.output_activation]

        # --- init_MLP() -> Q_0 ------------------------------------------------------------------
        self.layers = (warm_q.layers if warm_q is not None
                       else init_layers(self.sizes, config.init_range, rng))
        # Q_0 is the given q (evaluated by itself if re-initialising: its scaling is not this
        # fit's), its weights when warm-starting, the fresh network, or zero.
        self.q_0_is_net = warm_q is not None or config.initial_q == "network"
        self.config, self.transitions, self.q, self.warm_q = config, transitions, q, warm_q
        self.av, self.n, self.offset, self.scale = av, n, offset, scale
        self.target_scale = target_scale
        self.history = (list(q.metadata.get("fit", {}).get("train_errors", []))
                        if q is not None else [])

    def next_state_inputs(self) -> np.ndarray:
        """Row i * n_actions + b: the scaled network input (s'_i, action b), for
        min_b Q_k(s'_i, b)."""
        t, n_actions = self.transitions, self.av.shape[0]
        x = np.hstack([np.repeat(t.next_states, n_actions, axis=0), np.tile(self.av, (self.n, 1))])
        return (x - self.offset) * self.scale

    def state_inputs(self) -> np.ndarray:
        """As :meth:`next_state_inputs` for the patterns' own states s_i."""
        t, n_actions = self.transitions, self.av.shape[0]
        x = np.hstack([np.repeat(t.states, n_actions, axis=0), np.tile(self.av, (self.n, 1))])
        return (x - self.offset) * self.scale

    def bootstraps_from_net(self, k: int) -> bool:
        """Whether iteration k's targets need this network's Q_k(s', b)."""
        return not (k == 0 and (self.q is not None and self.warm_q is None
                                or not self.q_0_is_net))

    def pattern_targets(self, k: int, next_q: np.ndarray | None,
                        here_q: np.ndarray | None = None) -> np.ndarray:
        """generate_pattern_set of iteration k: target = c + gamma * min_b Q_k(s', b)
        (+ alpha * (Q_k(s, a) - min_b Q_k(s, b)) under advantage learning), in network units
        (scaled and clipped), hint patterns last; ``next_q`` and ``here_q``: the network's
        outputs on ``next_state_inputs`` and ``state_inputs`` when ``bootstraps_from_net(k)``."""
        t, config = self.transitions, self.config
        here = None  # Q_k(s_i, b), cost units; None where Q_k is zero
        if k == 0 and self.q is not None and self.warm_q is None:
            bootstrap = self.q(t.next_states).min(axis=1)
            if config.advantage_learning > 0:
                here = self.q(t.states)
        elif k == 0 and not self.q_0_is_net:
            bootstrap = np.zeros(self.n)
        else:
            assert next_q is not None
            bootstrap = next_q.reshape(self.n, -1).min(axis=1) / self.target_scale
            if config.advantage_learning > 0:
                assert here_q is not None
                here = here_q.reshape(self.n, -1) / self.target_scale
        # A terminal s' ends the task: its target is the transition's cost alone.
        bootstrap[t.terminal] = 0.0
        targets = t.costs + config.discount * bootstrap
        if here is not None:
            targets += config.advantage_learning * (here[np.arange(self.n), t.actions]
                                                    - here.min(axis=1))
        net_targets = np.concatenate([targets, np.zeros(self.n_hint)]) * self.target_scale
        if config.output_activation == "sigmoid" and config.target_clip is not None:
            np.clip(net_targets, *config.target_clip, out=net_targets)
        return net_targets

    def result(self, iterations: int) -> QFunction:
        q_k = QFunction(self.layers, self.activations, self.av, input_offset=self.offset,
                        input_scale=self.scale, target_scale=self.target_scale,
                        config=self.config)
        previous = (self.q.metadata.get("fit", {}).get("iterations", 0)
                    if self.q is not None else 0)
        q_k.metadata["fit"] = {
            "iterations": int(previous) + iterations,
            "train_errors": [float(e) for e in self.history],
            "n_transitions": self.n,
            "n_hint_patterns": self.n_hint,
        }
        return q_k


def _check_batch(members: list[_Member]) -> None:
    """Members train in one batch: one network shape, one epoch count, equal pattern counts."""
    first = members[0]
    for k, m in enumerate(members[1:], start=1):
        for name in SHARED_FIELDS:
            mine, theirs = getattr(m.config, name), getattr(first.config, name)
            if mine != theirs:
                raise ValueError(
                    f"fit_many: member {k}'s config differs from member 0's in {name} "
                    f"({mine!r} vs {theirs!r}); members train in one batch and may differ only "
                    f"in {', '.join(MEMBER_FIELDS)}")
        if m.transitions.state_dim != first.transitions.state_dim:
            raise ValueError(
                f"fit_many: member {k}'s states have dim {m.transitions.state_dim}, member 0's "
                f"{first.transitions.state_dim}; every member must learn the same task shape")
        if m.n != first.n:
            raise ValueError(
                f"fit_many: member {k} has {m.n} transitions, member 0 has {first.n}; members "
                "train in one batch, so every member needs a pattern set of the same size")


def _first_error(callback: Callback) -> ManyCallback:
    def per_member(k: int, errors: list[float]) -> None:
        callback(k, errors[0])

    return per_member


class RpropTrainer:
    """Full-batch training with Rprop of K independent MLPs of one shape ("members"), each on
    its own fixed input matrix (a pattern set's inputs), in one batched computation.

    Built once per ``fit``/``fit_many`` (the inputs never change between NFQ iterations);
    ``train_many`` takes every member's initial weights and targets and runs the epochs
    (``train`` is the one-member form). Members may differ in their Rprop settings (variant,
    delta0, eta_plus, eta_minus, delta_min, delta_max) but share the shape, the unit types and
    the precision. Why it is fast (numbers in ``benchmarks/bench_nfq.py`` and
    ``benchmarks/bench_batched.py``):

    - the patterns are cut into chunks, and buffers are chunk-major (chunks, members, units,
      patterns per chunk), so one batched matmul per layer covers every member and chunk;
    - an epoch runs block by block (~1 MB of scratch each; with threads, two blocks each)
      through the forward and backward pass, each block's ops built once as a flat list of
      calls, and only inputs, targets, outputs and errors are kept for every pattern: hidden
      activations and deltas live in one small scratch area per thread that every block
      reuses, so they stay in the cache instead of streaming through memory (K members of
      60 000 patterns would need ~110 MB of them);
    - biases folded into the matmuls through a constant row of ones in each input buffer;
    - no autograd: the backward pass is written out with torch's fused ``tanh_backward``,
      each layer's deltas overwriting its activations;
    - hidden units run in tanh form: a sigmoid unit keeps u = tanh(z / 2) (sigmoid(z) =
      (1 + u) / 2), whose affine part is folded into the next layer's weights each epoch
      (``_effective_weights``). u saturates to exactly +-1, where sigmoid's outputs (and
      deltas) become subnormal floats that slow every later op down ~10-100x. torch's tanh
      runs MKL's vector math, ~3x slower than torch's sigmoid on AMD CPUs, yet u as
      2 sigmoid(2 s z) - 1 fits worse (its rounding error is absolute, not relative to u;
      docs/benchmarks.md);
    - the single output unit's weights are folded into the tiny matrices too, so its deltas
      reach the last hidden layer without an outer-product pass;
    - weight gradients (sums over all patterns into tiny matrices) are batched matmuls per
      chunk, in up to two pieces each computed in the orientation (dW or dW transposed) MKL
      runs faster for its shape, then one sequential NumPy sum over the chunks;
    - threads share the blocks: each Python thread takes the next block left and runs it
      (every torch op single-threaded, the GIL released inside ops), and the threads meet
      once per epoch for the Rprop update, instead of an OpenMP barrier in every op (which,
      on a busy machine, waits for a descheduled thread in every op);
    - all parameters live in one flat (members, weights) array, so the Rprop update is a
      handful of NumPy ops on ~K x 600 numbers.

    Gradients are exact up to one positive factor per layer (the MSE's 2/N, sigmoid's 1/4):
    Rprop only uses their signs, so the weights follow textbook Rprop exactly
    (``tests/test_nfq_rprop.py``). No op mixes members, and the chunking depends on the
    pattern count alone, so a member's weights come out bitwise as if it were trained alone,
    with any thread count (``tests/test_nfq_batched.py``).
    """

    _CHUNKS = 16
    _MIN_CHUNK = 512  # below 16 chunks of this size one chunk is as fast
    _SPLIT_PATTERNS = True  # False: ``threads`` become torch intra-op (OpenMP) threads
    # Chunk lengths are multiples of this: torch's CPU loops compute a loop's last few
    # elements (fewer than two SIMD vectors) with the scalar function, whose tanh and
    # sigmoid round differently, so whole steps everywhere make every element's arithmetic
    # independent of how many members an op spans and of how threads split the chunks.
    _ALIGN = 64
    # Scratch bytes per block (half a core's L2): a block is as many chunks as fit, >= 1.
    _BLOCK_BYTES = 2**20
    _BLOCKS_PER_THREAD = 2  # with threads, blocks are large enough for at most this many each
    _MAX_BLOCK_BYTES = 32 * 2**20  # ... but hold at most this much scratch, if > 1 chunk
    _TRANSPOSE_GRADIENTS = True  # False: every weight gradient as one dW = delta @ a^T

    # Per hidden activation: (s, alpha, beta) with u = tanh(s * z) and output h = alpha * u
    # + beta: sigmoid(z) = 0.5 * tanh(z / 2) + 0.5.
    _TANH_FORM = {"sigmoid": (0.5, 0.5, 0.5), "tanh": (1.0, 1.0, 0.0)}

    def __init__(
        self,
        inputs: np.ndarray,
        sizes: Sequence[int],
        activations: Sequence[str],
        config: NFQConfig | Sequence[NFQConfig],
        threads: int | None = 1,
        *,
        train: bool = True,
    ) -> None:
        """``inputs``: one member's (or every member's shared) ``(N, sizes[0])`` matrix, or
        ``(K, N, sizes[0])`` with one per member; ``config``: one NFQConfig for every member
        or one per member (K is the larger of the two counts)."""
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int)
                                    or threads < 1):
            raise ValueError(f"threads must be None or an int >= 1, got {threads!r}")
        configs = [config] if isinstance(config, NFQConfig) else list(config)
        if not configs or not all(isinstance(c, NFQConfig) for c in configs):
            raise TypeError("config must be an NFQConfig or a non-empty sequence of them")
        x = np.asarray(inputs)
        if x.ndim == 2:
            x = x[None]
        if x.ndim != 3:
            raise ValueError(f"inputs must have shape (N, n_in) or (K, N, n_in), got {x.shape}")
        n_members = max(x.shape[0], len(configs))
        if len(configs) == 1:
            configs = configs * n_members
        if len(configs) != n_members or x.shape[0] not in (1, n_members):
            raise ValueError(f"{x.shape[0]} input matrices do not fit {len(configs)} configs")
        if len({c.dtype for c in configs}) > 1:
            raise ValueError("all members must train in one dtype, got "
                             f"{sorted({c.dtype for c in configs})}")
        threads = torch.get_num_threads() if threads is None else threads
        self.configs = configs
        self.members = n_members
        self.dtype = dtype = {"float32": torch.float32, "float64": torch.float64}[configs[0].dtype]
        self.np_dtype = np.float32 if dtype == torch.float32 else np.float64
        n, n_in = x.shape[1:]
        if n_in != sizes[0] or sizes[-1] != 1:
            raise ValueError(f"inputs of width {n_in} do not fit layer sizes {list(sizes)}")
        if len(activations) != len(sizes) - 1 or activations[-1] not in ("sigmoid", "linear"):
            raise ValueError(f"activations {list(activations)} do not fit sizes {list(sizes)}")
        if self._SPLIT_PATTERNS:
            self._split_threads, self._intra_op_threads = threads, 1
        else:
            self._split_threads, self._intra_op_threads = 1, threads
        self._pool: ThreadPoolExecutor | None = None
        # single-threaded (unless OpenMP is asked for): on a busy machine torch's two-thread
        # copies and fills here took ~20x longer
        with _torch_threads(self._intra_op_threads):
            self._build(x, sizes, activations, train)

    def _build(self, x: np.ndarray, sizes: Sequence[int], activations: Sequence[str],
               train: bool) -> None:
        """Buffers, parameter views, Rprop settings and every block's op sequences."""
        n, n_in = x.shape[1:]
        k_members, dtype = self.members, self.dtype
        self.n = n
        self.sizes = list(sizes)
        self.activations = list(activations)
        self.n_layers = n_layers = len(sizes) - 1
        chunks = self._CHUNKS if n >= self._CHUNKS * self._MIN_CHUNK else 1
        # patterns per chunk, padded (with zero error) to whole vectorised steps; see _ALIGN
        chunk = -(-n // (chunks * self._ALIGN)) * self._ALIGN
        self.chunks, self.chunk = chunks, chunk
        # (chunk, first pattern, end) of every chunk holding real patterns
        self._filled = [(c, c * chunk, min((c + 1) * chunk, n)) for c in range(chunks)
                        if c * chunk < n]

        def buffer(rows: int, members: int = k_members, length: int = chunks) -> torch.Tensor:
            return torch.zeros(length, members, rows, chunk, dtype=dtype)

        # Kept for every pattern: the inputs x (then a row of ones, the bias input) and the
        # output y; when training (during which y is overwritten by dE/dz of the output
        # unit) also the error y - target (0 on the padding) and the targets.
        self.x = buffer(n_in + 1)
        self.x[:, :, n_in] = 1.0
        self.load_inputs(x)
        self.y = buffer(1)
        if train:
            self.err = buffer(1)
            self.neg_targets = buffer(1)
            self.mask = buffer(1, members=1)
            real = (torch.arange(chunks * chunk) < n).to(dtype).view(chunks, 1, 1, chunk)
            self.mask.copy_(real)

        # h_{l-1} = alpha[l] * a[l] + beta[l] is what layer l's weights multiply.
        self.alpha = [1.0] + [self._TANH_FORM[a][1] for a in activations[:-1]]
        self.beta = [0.0] + [self._TANH_FORM[a][2] for a in activations[:-1]]
        self.s = [self._TANH_FORM[a][0] for a in activations[:-1]] + [1.0]

        shapes = [(sizes[l + 1], sizes[l] + 1) for l in range(n_layers)]
        self._pieces = [self._gradient_pieces(r, c) for r, c in shapes]
        n_params = sum(r * c for r, c in shapes)
        # [W_l | b_l] flattened, all l, one row per member
        self.p_np = np.zeros((k_members, n_params), dtype=self.np_dtype)
        self.g_np = np.zeros((k_members, n_params), dtype=self.np_dtype)
        self.w, self.g, self.m, self.m_np, self.mx, self.gsum, self.partial = (
            [], [], [], [], [], [], [])
        self.gaug = [np.zeros((k_members, r, c), self.np_dtype) for r, c in shapes]
        offset = 0
        for (r, c), pieces in zip(shapes, self._pieces, strict=True):
            self.w.append(self.p_np[:, offset : offset + r * c].reshape(k_members, r, c))
            self.g.append(self.g_np[:, offset : offset + r * c].reshape(k_members, r, c))
            m = torch.zeros(k_members, r, c, dtype=dtype)  # effective weights on [a; 1]
            self.m.append(m)
            self.m_np.append(m.numpy())
            # the effective weights once per chunk, for one batched matmul over chunks
            self.mx.append(m[None] if chunks == 1 else torch.zeros(chunks, k_members, r, c,
                                                                   dtype=dtype))
            if train:  # per chunk and piece dE/d(effective weights) up to a factor, and sums
                partial = [torch.zeros(chunks, k_members, *((j1 - j0, r) if transposed else
                                                            (r, j1 - j0)), dtype=dtype)
                           for j0, j1, transposed in pieces]
                self.partial.append(partial)
                self.gsum.append([p[0] if chunks == 1 else torch.zeros_like(p[0])
                                  for p in partial])
            offset += r * c
        # back[l - 1] carries deltas from hidden layer l down to hidden layer l - 1: W_l's
        # transpose without the bias column, refreshed from the weights every epoch.
        self.back_np = [np.zeros((k_members, sizes[l], sizes[l + 1]), self.np_dtype)
                        for l in range(1, n_layers - 1)]
        self.back = [torch.from_numpy(b) for b in self.back_np]
        self.backx = [b[None] if chunks == 1 else torch.zeros(chunks, *b.shape, dtype=dtype)
                      for b in self.back]
        self._trains = train
        self._rprop_settings()

        parts = min(self._split_threads, chunks)
        # Scratch rows per pattern and member: each hidden layer's activations (then a row of
        # ones), and when training one buffer for deltas passed down between hidden layers.
        hidden = sizes[1:-1]
        tmp_rows = max(hidden[:-1], default=0) if train else 0
        rows = sum(h + 1 for h in hidden) + tmp_rows
        per_chunk = max(1, rows * k_members * chunk * self.np_dtype().itemsize)
        block = max(1, min(chunks, self._BLOCK_BYTES // per_chunk))
        if parts > 1:  # fewer, larger ops: every op call takes the GIL
            block = max(block, min(-(-chunks // (self._BLOCKS_PER_THREAD * parts)),
                                   self._MAX_BLOCK_BYTES // per_chunk))
        starts = range(0, chunks, block)
        n_threads = min(parts, len(starts))
        # ops[t][b]: block b's (forward pass, training epoch) op sequences, on thread t's
        # own scratch area
        self._ops: list[list[tuple[list[_Op], list[_Op]]]] = []
        for _ in range(n_threads):
            scratch = ([buffer(h + 1, length=block) for h in hidden],
                       buffer(tmp_rows, length=block) if tmp_rows else None)
            for hs in scratch[0]:
                hs[:, :, -1] = 1.0
            self._ops.append([self._block_ops(c0, min(c0 + block, chunks), *scratch)
                              for c0 in starts])

    def load_inputs(self, inputs: np.ndarray, member: int | None = None) -> None:
        """Replace the input matrices: ``(N, n_in)`` for every member (or only ``member``),
        or ``(K, N, n_in)`` with one per member."""
        x = np.asarray(inputs)
        n_in = self.x.shape[2] - 1
        if x.ndim == 2:
            x = x[None]
        shapes = [(1, self.n, n_in)] if member is not None else [(1, self.n, n_in),
                                                                  (self.members, self.n, n_in)]
        if x.shape not in shapes:
            raise ValueError(f"inputs must have shape ({self.n}, {n_in})"
                             + ("" if member is not None else
                                f" or ({self.members}, {self.n}, {n_in})") + f", got {x.shape}")
        if member is not None and not 0 <= member < self.members:
            raise ValueError(f"member must be in 0..{self.members - 1}, got {member}")
        rows = slice(None) if member is None else slice(member, member + 1)
        # transposed by NumPy: torch's strided transposing copy is ~10x slower here
        src = torch.from_numpy(np.ascontiguousarray(np.swapaxes(x, 1, 2), dtype=self.np_dtype))
        with _torch_threads(self._intra_op_threads):
            for c, lo, hi in self._filled:
                self.x[c, rows, :n_in, : hi - lo] = src[:, :, lo:hi]

    def _block_ops(self, c0: int, c1: int, hidden: list[torch.Tensor],
                   tmp: torch.Tensor | None) -> tuple[list[_Op], list[_Op]]:
        """The forward pass and the training epoch (forward and backward pass) over chunks
        c0..c1-1 of every member, as op sequences on views built once: the kept buffers' own
        chunks and the scratch buffers' first c1 - c0 chunks, batched over (chunks, members).
        """

        def flat(t: torch.Tensor) -> torch.Tensor:
            view = t.flatten(0, 1)
            assert view.data_ptr() == t.data_ptr()  # a view: ops write in place
            return view

        nb = c1 - c0
        top = self.n_layers - 1
        a4 = [self.x[c0:c1]] + [h[:nb] for h in hidden]  # layer l's input [a; 1]
        a = [flat(t) for t in a4]
        u4 = [h[:nb, :, :-1] for h in hidden]  # hidden activations, then their deltas
        u = [flat(t) for t in u4]
        mx = [flat(m[c0:c1]) for m in self.mx]
        y4 = self.y[c0:c1]
        sigmoid_out = self.activations[-1] == "sigmoid"

        forward: list[_Op] = []
        for l in range(top):
            forward += [(torch.bmm, (mx[l], a[l]), {"out": u[l]}), (torch.tanh_, (u4[l],), {})]
        forward.append((torch.bmm, (mx[top], a[top]), {"out": flat(y4)}))
        if sigmoid_out:
            forward.append((torch.sigmoid_, (y4,), {}))
        if not self._trains:
            return forward, []
        # err = (y - target) on real patterns, 0 on the padding
        err4 = self.err[c0:c1]
        forward.append((torch.addcmul, (self.neg_targets[c0:c1], y4, self.mask[c0:c1]),
                        {"out": err4}))

        def weight_gradient(l: int, d: torch.Tensor) -> list[_Op]:
            ops = []
            for (j0, j1, transposed), p in zip(self._pieces[l], self.partial[l], strict=True):
                rows = a[l][:, j0:j1]
                pair = (rows, d.transpose(1, 2)) if transposed else (d, rows.transpose(1, 2))
                ops.append((torch.bmm, pair, {"out": flat(p[c0:c1])}))
            return ops

        train = list(forward)
        if sigmoid_out:  # dE/dy -> dE/dz of the output unit, into y (err stays for iRprop+)
            train.append((torch.ops.aten.sigmoid_backward.grad_input, (err4, y4),
                          {"grad_input": y4}))
            dz4 = y4
        else:
            dz4 = err4
        train += weight_gradient(top, flat(dz4))
        deltas_in = [tmp[:nb, :, :h] for h in self.sizes[1:-2]] if tmp is not None else []
        for l in range(top - 1, -1, -1):
            # P = (1 - u^2) times the delta from above; for the last hidden layer that delta
            # is w_out[i] * d (an outer product), whose w_out factor is folded into the tiny
            # matrices (back[l - 1] and the gradient's rows) instead of a full pass.
            above = dz4.expand(-1, -1, self.sizes[l + 1], -1) if l == top - 1 else deltas_in[l]
            train.append((torch.ops.aten.tanh_backward.grad_input, (above, u4[l]),
                          {"grad_input": u4[l]}))
            train += weight_gradient(l, u[l])
            if l > 0:
                train.append((torch.bmm, (flat(self.backx[l - 1][c0:c1]), u[l]),
                              {"out": flat(deltas_in[l - 1])}))
        return forward, train

    @classmethod
    def _gradient_pieces(cls, r: int, c: int) -> list[tuple[int, int, bool]]:
        """How dW (r, c) = delta (r, m) @ a^T is computed: pieces (j0, j1, transposed), each
        dW[:, j0:j1] as delta @ a[j0:j1]^T or, transposed, as a[j0:j1] @ delta^T.

        A fixed rule of the shape (so the arithmetic never depends on timing), from MKL's
        speeds on 3 776-pattern chunks here (``benchmarks/bench_batched.py --explore``):
        the output unit's (1, c) as it stands; (20, 7) transposed, 2.4x faster; (20, 21) as
        16 columns plus 5 transposed, 1.3x faster; widths up to 16 or rows in multiples of 16
        transposed (1.5x for (16, 17), 1.4x for (32, 33))."""
        if not cls._TRANSPOSE_GRADIENTS or r == 1:
            return [(0, c, False)]
        if c <= 16 or r % 16 == 0:
            return [(0, c, True)]
        split = c // 16 * 16
        return [(0, split, False), (split, c, True)]

    def _rprop_settings(self) -> None:
        def column(name: str) -> np.ndarray:
            return np.array([[getattr(c, name)] for c in self.configs], dtype=self.np_dtype)

        self._delta0 = column("delta0")
        self._eta_plus, self._eta_minus = column("eta_plus"), column("eta_minus")
        self._delta_min, self._delta_max = column("delta_min"), column("delta_max")
        variants = [c.rprop for c in self.configs]
        # per member, shape (K, 1): zero the gradient after a sign change (all but Rprop-),
        # backtrack always (Rprop+) or if the error rose (iRprop+)
        self._zero_after_change = np.array([[v != "rprop-"] for v in variants])
        self._always_undo = np.array([v == "rprop+" for v in variants])
        self._undo_if_worse = np.array([v == "irprop+" for v in variants])
        self._backtracks = bool(self._always_undo.any() or self._undo_if_worse.any())

    # --- the network --------------------------------------------------------------------
    def _effective_weights(self) -> None:
        # Layer l computes s * z_l = s * (W h + b) with h = alpha * a + beta, so it multiplies
        # its input buffer [a; 1] by s * [alpha * W | b + beta * W 1].
        for l in range(self.n_layers):
            w, m, s = self.w[l], self.m_np[l], self.s[l]
            np.multiply(w[..., :-1], s * self.alpha[l], out=m[..., :-1])
            m[..., -1] = s * (w[..., -1] + self.beta[l] * w[..., :-1].sum(axis=-1))
        for l in range(1, self.n_layers - 1):
            self.back_np[l - 1][...] = self.w[l][..., :-1].transpose(0, 2, 1)
        if self.n_layers > 2:  # the last hidden layer's deltas are w_out[i] * P (below)
            self.back_np[-1] *= self.w[-1][:, :, :-1]
        if self.chunks > 1:
            for m, mx in zip(self.m, self.mx, strict=True):
                mx.copy_(m.expand_as(mx))
            for b, bx in zip(self.back, self.backx, strict=True):
                bx.copy_(b.expand_as(bx))

    def _gradient(self) -> None:
        """Sum the chunks' gradients and map dE/d(effective weights) back onto [W_l | b_l]
        (dropping positive factors), every member at once."""
        top = self.n_layers - 1
        for l in range(self.n_layers):
            gaug = self.gaug[l]
            for (j0, j1, transposed), partial, total in zip(
                    self._pieces[l], self.partial[l], self.gsum[l], strict=True):
                total = total.numpy()
                if self.chunks > 1:
                    # NumPy adds the chunks one after another for every element, so a member
                    # gets the same sum in any batch (torch.sum's order depends on the shape)
                    np.add.reduce(partial.numpy(), axis=0, out=total)
                gaug[..., j0:j1] = total.transpose(0, 2, 1) if transposed else total
            g = self.g[l]
            if l == top - 1:
                gaug *= self.w[-1][:, 0, :-1][:, :, None]
            np.multiply(gaug[..., :-1], self.alpha[l], out=g[..., :-1])
            if self.beta[l]:
                g[..., :-1] += self.beta[l] * gaug[..., -1:]
            g[..., -1] = gaug[..., -1]

    def _sum_squared_errors(self) -> np.ndarray:
        out = np.empty(self.members)
        for k in range(self.members):
            e = self.err[:, k].reshape(-1)  # a copy with the patterns in order (chunks > 1)
            out[k] = float(torch.dot(e, e))
        return out

    def _run(self, train: bool) -> None:
        """Run every block's forward pass (or training epoch); with threads, each takes the
        next block left, so a thread the machine holds back leaves its share to the others."""
        which = 1 if train else 0

        def run_block(ops: tuple[list[_Op], list[_Op]]) -> None:
            for op, args, kwargs in ops[which]:
                op(*args, **kwargs)

        if self._pool is None:
            for ops in self._ops[0]:
                run_block(ops)
            return
        blocks = iter(range(len(self._ops[0])))
        lock = threading.Lock()

        def thread(own: list[tuple[list[_Op], list[_Op]]]) -> None:
            while True:
                with lock:
                    b = next(blocks, None)
                if b is None:
                    return
                run_block(own[b])

        others = [self._pool.submit(thread, own) for own in self._ops[1:]]
        thread(self._ops[0])
        for future in others:
            future.result()

    @contextlib.contextmanager
    def _threads(self) -> Iterator[None]:
        with _torch_threads(self._intra_op_threads):
            if len(self._ops) == 1:
                yield
                return
            with ThreadPoolExecutor(len(self._ops) - 1, initializer=torch.set_num_threads,
                                    initargs=(1,)) as pool:
                self._pool = pool
                try:
                    yield
                finally:
                    self._pool = None

    def outputs(self, layers: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """The network's output for every input row with these weights, float64, (N,);
        one member (or every member's shared weights)."""
        return self.outputs_many([layers] * self.members)[0]

    def outputs_many(self, members: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]]
                     ) -> np.ndarray:
        """Every member's outputs with its weights, float64, (K, N)."""
        with self._threads():
            self._load(members)
            self._effective_weights()
            self._run(train=False)
            y = self.y[:, :, 0].transpose(0, 1).reshape(self.members, -1)
            return y[:, : self.n].numpy().astype(np.float64)

    def _load(self, members: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]]) -> None:
        if len(members) != self.members:
            raise ValueError(f"need weights for {self.members} members, got {len(members)}")
        for k, layers in enumerate(members):
            for view, (w, b) in zip(self.w, layers, strict=True):
                view[k, :, :-1] = w
                view[k, :, -1] = b

    # --- Rprop_training(P) ----------------------------------------------------------------
    def train(
        self,
        layers: Sequence[tuple[np.ndarray, np.ndarray]],
        targets: np.ndarray,
        epochs: int,
    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], float]:
        """Train one member from ``layers`` on ``targets`` (N,) for ``epochs`` full-batch
        Rprop epochs. Returns the trained layers (float64) and the final mean squared error."""
        if self.members != 1:
            raise ValueError(f"train is for one member, this trainer has {self.members}; use "
                             "train_many")
        return self.train_many([layers], np.asarray(targets)[None], epochs)[0]

    def train_many(
        self,
        members: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]],
        targets: np.ndarray,
        epochs: int,
    ) -> list[tuple[Layers, float]]:
        """Train every member k from ``members[k]`` on ``targets[k]`` (targets: (K, N)) for
        ``epochs`` full-batch Rprop epochs. Returns per member the trained layers (float64)
        and the final mean squared error."""
        if not self._trains:
            raise ValueError("this RpropTrainer was built with train=False (outputs only)")
        targets = np.asarray(targets)
        if targets.shape != (self.members, self.n):
            raise ValueError(f"targets must have shape ({self.members}, {self.n}), got "
                             f"{targets.shape}")
        with self._threads():
            return self._train(members, targets, epochs)

    def _train(
        self,
        members: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]],
        targets: np.ndarray,
        epochs: int,
    ) -> list[tuple[Layers, float]]:
        self._load(members)
        neg = torch.from_numpy(-targets.astype(self.np_dtype))
        for c, lo, hi in self._filled:
            self.neg_targets[c, :, 0, : hi - lo] = neg[:, lo:hi]

        # Rprop state restarts with every pattern set, as in Rprop_training(P) of fig. 3.
        p, g = self.p_np, self.g_np
        step = np.empty_like(p)
        step[...] = self._delta0
        g_prev = np.zeros_like(p)
        dw, dw_prev, prod = np.empty_like(p), np.zeros_like(p), np.empty_like(p)
        up, down = np.empty(p.shape, bool), np.empty(p.shape, bool)
        zero = np.empty(p.shape, bool)
        err_prev = np.full(self.members, math.inf)
        zero_any = bool(self._zero_after_change.any())
        for _ in range(epochs):
            self._effective_weights()
            self._run(train=True)
            self._gradient()
            np.multiply(g, g_prev, out=prod)
            np.greater(prod, 0, out=up)
            np.less(prod, 0, out=down)
            np.multiply(step, self._eta_plus, out=step, where=up)
            np.multiply(step, self._eta_minus, out=step, where=down)
            np.clip(step, self._delta_min, self._delta_max, out=step)
            if zero_any:
                np.logical_and(down, self._zero_after_change, out=zero)
                g[zero] = 0.0  # no step now, and no sign comparison next epoch
            np.sign(g, out=dw)
            dw *= step
            np.negative(dw, out=dw)
            if self._backtracks:
                # Rprop+: always undo the last step after a sign change; iRprop+: only if
                # the error rose.
                undo = self._always_undo
                if self._undo_if_worse.any():
                    err = self._sum_squared_errors()
                    undo = undo | (self._undo_if_worse & (err > err_prev))
                    err_prev = err
                np.logical_and(down, undo[:, None], out=zero)
                np.negative(dw_prev, out=dw, where=zero)
                dw_prev[...] = dw
            p += dw
            g_prev[...] = g
        self._effective_weights()
        self._run(train=False)
        errors = self._sum_squared_errors() / self.n
        return [([(w[k, :, :-1].astype(np.float64), w[k, :, -1].astype(np.float64))
                  for w in self.w], float(errors[k])) for k in range(self.members)]


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    old = torch.get_num_threads()
    if n is None or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


# --- input checks ---------------------------------------------------------------------------
def _check_action_values(action_values: Any, t: Transitions) -> np.ndarray:
    try:
        av = np.array(action_values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"action_values must be numeric: {exc}") from exc
    if av.ndim == 1:
        av = av[:, None]
    if av.ndim != 2 or av.shape[0] == 0 or av.shape[1] == 0:
        raise ValueError(
            "action_values must have shape (n_actions,) or (n_actions, k) with n_actions >= 1, "
            f"got shape {np.shape(action_values)}"
        )
    if not np.isfinite(av).all():
        raise ValueError("action_values contain NaN or inf")
    top = int(t.actions.max())
    if top >= av.shape[0]:
        row = int(np.flatnonzero(t.actions >= av.shape[0])[0])
        raise ValueError(
            f"action index {top} is out of range for {av.shape[0]} action values (first at "
            f"transition row {row}); actions must be indices 0..{av.shape[0] - 1}"
        )
    return av


def _check_costs(t: Transitions, config: NFQConfig, target_scale: float) -> None:
    if config.output_activation != "sigmoid":
        return
    scaled = t.costs * target_scale
    bad = (scaled < 0) | (scaled > 1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"cost {t.costs[row]} at row {row} cannot be a target of the sigmoid output unit: "
            f"costs * target_scale ({target_scale}) must lie in [0, 1] (costs found in "
            f"[{t.costs.min()}, {t.costs.max()}]); rescale the costs, lower "
            "config.target_scale or use output_activation='linear'"
        )


def _check_continuation(
    q: QFunction, av: np.ndarray, t: Transitions, config: NFQConfig
) -> None:
    if not isinstance(q, QFunction):
        raise TypeError(f"q must be a QFunction, got {type(q).__name__}")
    if q.action_values.shape != av.shape or not np.array_equal(q.action_values, av):
        raise ValueError(
            "q was trained with different action values "
            f"{q.action_values.tolist()} than given {av.tolist()}"
        )
    if q.state_dim != t.state_dim:
        raise ValueError(f"q takes states of dim {q.state_dim}, transitions have {t.state_dim}")
    if not config.reinit_each_iteration:
        sizes = [q.layers[0][0].shape[1]] + [w.shape[0] for w, _ in q.layers]
        wanted = [t.state_dim + av.shape[1], *config.hidden, 1]
        acts = [config.activation] * len(config.hidden) + [config.output_activation]
        if sizes != wanted or q.activations != acts:
            raise ValueError(
                f"cannot warm-start from q: it is a {sizes} {q.activations} network, config "
                f"asks for {wanted} {acts} (set reinit_each_iteration=True to start afresh)"
            )


def _check_goal_states(goal_states: Any, t: Transitions, config: NFQConfig) -> np.ndarray | None:
    if config.hint_to_goal == 0:
        if goal_states is not None:
            raise ValueError(
                "goal_states given but config.hint_to_goal is 0; set hint_to_goal (a fraction "
                "of the transition count, e.g. 0.1) to use them"
            )
        return None
    if goal_states is None:
        raise ValueError(
            f"config.hint_to_goal={config.hint_to_goal} needs goal_states (M, state_dim)"
        )
    goals = np.asarray(goal_states, dtype=np.float64)
    if goals.ndim != 2 or goals.shape[0] == 0 or goals.shape[1] != t.state_dim:
        raise ValueError(
            f"goal_states must have shape (M, {t.state_dim}) with M >= 1, got {goals.shape}"
        )
    if not np.isfinite(goals).all():
        raise ValueError("goal_states contain NaN or inf")
    return goals


def _input_scaling(x: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    n = x.shape[1]
    if kind == "none":
        return np.zeros(n), np.ones(n)
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    scale = np.ones(n)
    # A constant column (e.g. a single action in the data) is only centred.
    varying = std > 1e-12 * np.maximum(1.0, np.abs(mean))
    scale[varying] = 1.0 / std[varying]
    return mean, scale


class _Progress:
    """A rich progress bar over NFQ iterations showing the last training error(s)."""

    def __init__(self, total: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("NFQ"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[err]}"),
            TimeElapsedColumn(), TimeRemainingColumn(), transient=False,
        )
        self._task = self._bar.add_task("nfq", total=total, err="")
        self._bar.start()

    def advance(self, errors: list[float]) -> None:
        text = (f"{errors[0]:.3g}" if len(errors) == 1
                else f"{min(errors):.3g}-{max(errors):.3g} ({len(errors)} members)")
        self._bar.update(self._task, advance=1, err=f"train MSE {text}")

    def close(self) -> None:
        self._bar.stop()
