"""NFQ's pattern material from recorded transitions: relabelled targets and the start network."""

from __future__ import annotations

import numpy as np

from nfqdrive.control.nfq_controller import untrained_q
from nfqdrive.control.task import SpeedTask
from nfqdrive.episodes import make_transitions
from nfqdrive.learning.recipe import Recipe
from nfqdrive.nfq import QFunction, Transitions


def with_targets(transitions: Transitions, task: SpeedTask, targets: np.ndarray) -> Transitions:
    """The same motor transitions measured against other targets (rad/s, one per row): E and
    the cost recomputed by the one maker, everything the motor did unchanged."""
    s, nxt = transitions.states, transitions.next_states
    return make_transitions(task, load_input=s[:, 0], u_previous=s[:, 1], speed=s[:, 3],
                            actions=transitions.actions, next_load_input=nxt[:, 0],
                            u=nxt[:, 1], next_speed=nxt[:, 3], target=targets)


def recorded_targets(transitions: Transitions) -> np.ndarray:
    """The target each recorded row was measured against, rad/s (E + w)."""
    return transitions.states[:, 2] + transitions.states[:, 3]


def spread_equivalent_actions(transitions: Transitions, task: SpeedTask,
                              rng: np.random.Generator) -> Transitions:
    """The rows, each whose action ran into a limit of U relabelled with one of the actions
    that reach the same U, drawn uniformly (at U = u_max every dU >= 0 leaves U at u_max).

    A controller that sits at a limit records the same step under one action only. The others
    are then never fitted there, and the targets' min over actions picks up whatever the
    network extrapolates for them; a low guess for one unfitted no-op spreads to the whole
    state and can hold U at the limit for good. Spreading the rows fits every equivalent
    action to the same outcome without adding rows, so the pattern weights stay as recorded.
    """
    u_previous, u = transitions.states[:, 1], transitions.next_states[:, 1]
    reached = task.integrate(u_previous[:, None], np.arange(task.n_actions)[None, :])
    same = np.abs(reached - u[:, None]) <= 1e-9  # the tolerance episodes.transitions keeps
    count = same.sum(axis=1)
    shared = count > 1
    if not shared.any():
        return transitions
    pick = rng.integers(0, count[shared])
    actions = transitions.actions.copy()
    actions[shared] = np.argmax(np.cumsum(same[shared], axis=1) > pick[:, None], axis=1)
    return Transitions(transitions.states, actions, transitions.costs,
                       transitions.next_states, transitions.terminal)


def relabel(transitions: Transitions, task: SpeedTask, copies: int, rng: np.random.Generator,
            *, near_fraction: float, limit: float | np.ndarray) -> Transitions:
    """The rows under ``task``'s cost, plus ``copies`` versions with random targets, each row
    that ran into a limit of U under one of its equivalent actions
    (:func:`spread_equivalent_actions`).

    A share ``near_fraction`` of the new targets lies near the recorded speed (normal, std
    three bands, clipped to the range), the rest uniform within +- ``limit`` rad/s (one for
    every row, or one per row: the range of the motor it was recorded on).
    """
    parts = [with_targets(transitions, task, recorded_targets(transitions))]
    n = len(transitions)
    limit = np.broadcast_to(np.asarray(limit, dtype=float), (n,))
    for _ in range(copies):
        targets = rng.uniform(-limit, limit, n)
        near = rng.random(n) < near_fraction
        targets[near] = np.clip(transitions.states[near, 3] + rng.normal(
            0.0, 3.0 * task.config.band, int(near.sum())), -limit[near], limit[near])
        parts.append(with_targets(transitions, task, targets))
    return spread_equivalent_actions(Transitions.concatenate(parts), task, rng)


def start_network(task: SpeedTask, recipe: Recipe, seed: int,
                  input_magnitudes: np.ndarray | None = None) -> QFunction:
    """The random network learning starts from: weights uniform in +-init_range, the recipe's
    hidden layers, inputs divided by ``input_magnitudes`` (I [A], U, E [rad/s], w [rad/s], dU;
    from the identification, :meth:`Identification.input_magnitudes`)."""
    return untrained_q(task, seed=seed, hidden=recipe.nfq.hidden,
                       init_range=recipe.nfq.init_range, input_magnitudes=input_magnitudes)


def data_magnitudes(transitions: Transitions) -> np.ndarray:
    """Input magnitudes from recorded data, by the identification's rule: current over half its
    largest |value|, speed and error over the largest |speed| / 2.4 (A, rad/s); "largest" is
    the 99.5th percentile, so a few wild readings do not squash the rest."""
    s = transitions.states
    speed = max(float(np.percentile(np.abs(s[:, 3]), 99.5)), 1e-3) / 2.4
    current = max(float(np.percentile(np.abs(s[:, 0]), 99.5)), 2e-3) / 2.0
    return np.array([current, 0.5, speed, speed, 0.15])


def silent_copy(q: QFunction, target_scale: float = 1.0) -> QFunction:
    """``q`` with its output unit driven to ~0 (bias -8): Q_0 = 0 for the first targets.

    The growing batch's first NFQ call warm-starts from the random network the episodes began
    with, so its nominal input scaling holds for the whole run (scaling fitted on the first,
    narrow episodes would squash everything seen later). Bootstrapping from that network's
    arbitrary outputs (~0.5) would bias every target by gamma^k * 0.5 for many iterations, so
    the first targets bootstrap from ~0 instead; Rprop's sign steps lift the saturated unit.
    """
    layers = [(w, b) for w, b in q.layers]
    w_out, _ = layers[-1]
    layers[-1] = (np.zeros_like(w_out), np.full(1, -8.0))
    return QFunction(layers, q.activations, q.action_values, input_offset=q.input_offset,
                     input_scale=q.input_scale, target_scale=target_scale, config=q.config)
