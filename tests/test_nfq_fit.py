"""fit(): NFQ against dynamic programming, determinism, continuation, hint-to-goal, errors."""

import numpy as np
import pytest

from nfqdrive.nfq import NFQConfig, QFunction, Transitions, fit

# --- a chain with a known optimal Q ---------------------------------------------------------
N_CELLS = 21  # cells 0..20, encoded as the continuous state x = i / 20
GOAL = 14
CLIFF = 0  # entering cell 0 is a terminal failure
MOVES = np.array([-1, 0, 1])
GAMMA = 0.9
STEP_COST = 0.05
FAIL_COST = 0.5
CELLS = np.arange(1, N_CELLS)
# Reinitialised 20-20 nets: on a pattern set this small (60 patterns) warm-started Rprop
# lets weights run to ~1e4 and an iteration now and then ends in a saturated net (measured:
# 10 seeds, worst max |Q - Q*| 0.95 warm vs 0.04 reinitialised).
CHAIN = NFQConfig(hidden=(20, 20), discount=GAMMA, reinit_each_iteration=True)


def chain_step(i, a, episodic):
    """Cell i, action a -> (next cell, cost, terminal). Episodic: reaching the goal ends the
    task; otherwise the goal is a zero-cost cell the walker may stay in (like the paper's
    speed band)."""
    j = min(max(i + MOVES[a], 0), N_CELLS - 1)
    if j == CLIFF:
        return j, FAIL_COST, True
    if episodic:
        return j, STEP_COST, j == GOAL
    return j, (0.0 if i == GOAL else STEP_COST), False


def chain_optimal_q(episodic):
    """Q*(i, a) for every cell (row i) by value iteration to machine precision."""
    v = np.zeros(N_CELLS)
    for _ in range(1000):
        q = np.zeros((N_CELLS, 3))
        for i in range(1, N_CELLS):
            for a in range(3):
                j, c, term = chain_step(i, a, episodic)
                q[i, a] = c + (0.0 if term else GAMMA * v[j])
        v = q.min(axis=1)
    return q


def start_cells(episodic):
    return CELLS[CELLS != GOAL] if episodic else CELLS


def chain_transitions(episodic=True):
    """Every (cell, action) pair once."""
    rows = [(i, a, *chain_step(i, a, episodic)) for i in start_cells(episodic) for a in range(3)]
    i, a, j, c, term = (np.array(col) for col in zip(*rows, strict=True))
    scale = N_CELLS - 1
    return Transitions(i[:, None] / scale, a, c, j[:, None] / scale, term.astype(bool))


def encode(cells):
    return np.asarray(cells)[:, None] / (N_CELLS - 1)


def check_against_dp(q, episodic, max_tol, mean_tol):
    cells = start_cells(episodic)
    q_star = chain_optimal_q(episodic)[cells]
    ranked = np.sort(q_star, axis=1)
    assert (ranked[:, 1] - ranked[:, 0]).min() > 0.01  # unique optima: "matches" is defined
    values = q(encode(cells))
    assert (q.greedy(encode(cells)) == q_star.argmin(axis=1)).mean() >= 0.95
    err = np.abs(values - q_star)
    assert err.max() < max_tol, err.max()
    assert err.mean() < mean_tol, err.mean()


def test_chain_greedy_policy_and_q_values_match_dynamic_programming():
    """Episodic chain (the goal ends the task, the cliff is a failure), 40 NFQ iterations.

    Tolerances: the greedy action equals the unique optimal one in >= 95 % of the 19 start
    cells, every Q-value is within 0.05 of Q* (Q* spans [0.05, 0.5]; the smallest gap between
    the best and second-best action is 0.013) and the mean error is below 0.012 (10 seeds
    measured: all policies exact, worst max error 0.038, worst mean 0.006).
    """
    q = fit(chain_transitions(episodic=True), MOVES.astype(float), CHAIN, 40)
    check_against_dp(q, True, max_tol=0.05, mean_tol=0.012)


def test_zero_cost_goal_with_hint_to_goal_matches_dynamic_programming():
    """Non-episodic chain: the goal is a zero-cost cell (like the paper's band), so any
    fitting error at the goal is amplified by 1 / (1 - gamma) through its self-loop;
    hint-to-goal patterns pin Q(goal) to 0. Tolerances: >= 95 % greedy matches, max error
    0.06, mean 0.015 (10 seeds measured: worst 0.95 / 0.043 / 0.012)."""
    goal = encode([GOAL])
    cfg = NFQConfig(**{**CHAIN.to_dict(), "hint_to_goal": 0.1})
    q = fit(chain_transitions(episodic=False), MOVES.astype(float), cfg, 40, goal_states=goal)
    check_against_dp(q, False, max_tol=0.06, mean_tol=0.015)


def test_advantage_learning_widens_every_gap_and_keeps_the_policy():
    """alpha = 0.5 on the episodic chain: the fixed point is V* + (Q* - V*) / (1 - alpha),
    every action's gap to the best doubled, the greedy policy Q*'s. Tolerances: >= 95 % greedy
    matches, max error 0.08, mean 0.02 (10 seeds measured: all policies exact, worst max
    0.034, worst mean 0.008); the paper's targets would sit at Q*, up to 0.127 away."""
    alpha = 0.5
    q_star = chain_optimal_q(True)[start_cells(True)]
    v_star = q_star.min(axis=1, keepdims=True)
    widened = v_star + (q_star - v_star) / (1.0 - alpha)
    cfg = NFQConfig(**{**CHAIN.to_dict(), "advantage_learning": alpha})
    q = fit(chain_transitions(episodic=True), MOVES.astype(float), cfg, 40)
    cells = encode(start_cells(True))
    assert (q.greedy(cells) == q_star.argmin(axis=1)).mean() >= 0.95
    err = np.abs(q(cells) - widened)
    assert err.max() < 0.08, err.max()
    assert err.mean() < 0.02, err.mean()
    assert np.abs(q_star - widened).max() > 0.1


def test_terminal_transitions_are_not_bootstrapped():
    """With the cliff flagged terminal its Q is the failure cost; if NFQ bootstrapped through
    it, Q(1, left) would exceed 0.5 by gamma * Q(cliff)."""
    t = chain_transitions()
    q = fit(t, MOVES.astype(float), CHAIN, 15)
    assert q(encode([1]))[0, 0] == pytest.approx(FAIL_COST, abs=0.05)
    not_terminal = Transitions(t.states, t.actions, t.costs, t.next_states,
                               np.zeros(len(t), bool))
    q2 = fit(not_terminal, MOVES.astype(float), CHAIN, 15)
    assert q2(encode([1]))[0, 0] > FAIL_COST + 0.1


def test_same_seed_same_q_function_and_different_seed_different():
    t = chain_transitions()
    cfg = NFQConfig(discount=GAMMA, epochs=30, seed=7)
    a = fit(t, MOVES.astype(float), cfg, 3)
    b = fit(t, MOVES.astype(float), cfg, 3)
    c = fit(t, MOVES.astype(float), NFQConfig(discount=GAMMA, epochs=30, seed=8), 3)
    for (wa, ba), (wb, bb) in zip(a.layers, b.layers, strict=True):
        np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(ba, bb)
    assert not np.array_equal(a.layers[0][0], c.layers[0][0])
    assert not np.allclose(a(encode(CELLS)), c(encode(CELLS)))


def test_continuing_from_q_equals_running_longer_when_warm_starting():
    """fit(q=...) carries Q_k, weights and scaling on: 2 + 3 iterations == 5 iterations."""
    t = chain_transitions()
    cfg = NFQConfig(discount=GAMMA, epochs=40, seed=3)
    five = fit(t, MOVES.astype(float), cfg, 5)
    two = fit(t, MOVES.astype(float), cfg, 2)
    then_three = fit(t, MOVES.astype(float), cfg, 3, q=two)
    x = encode(CELLS)
    np.testing.assert_allclose(then_three(x), five(x), rtol=1e-5, atol=1e-6)
    assert then_three.metadata["fit"]["iterations"] == 5
    assert len(then_three.metadata["fit"]["train_errors"]) == 5
    np.testing.assert_array_equal(then_three.input_scale, two.input_scale)


def test_growing_batch_with_reinit_refits_scaling_on_the_new_data():
    t = chain_transitions()
    first = Transitions(t.states[:12], t.actions[:12], t.costs[:12], t.next_states[:12],
                        t.terminal[:12])
    cfg = NFQConfig(discount=GAMMA, epochs=20, reinit_each_iteration=True)
    q1 = fit(first, MOVES.astype(float), cfg, 2)
    q2 = fit(t, MOVES.astype(float), cfg, 2, q=q1)
    assert not np.allclose(q1.input_offset, q2.input_offset)
    with pytest.raises(ValueError, match="different action values"):
        fit(t, [-2.0, 0.0, 2.0], cfg, 1, q=q1)
    with pytest.raises(ValueError, match="cannot warm-start"):
        fit(t, MOVES.astype(float), NFQConfig(hidden=(5,), epochs=5), 1, q=q1)


def test_hint_to_goal_pulls_unvisited_goal_states_to_zero():
    """No transition starts in the (zero-cost) goal cell; hint patterns still teach
    Q(goal) ~ 0, where without them its value is whatever the net extrapolates."""
    t = chain_transitions(episodic=False)
    goal = encode([GOAL])
    keep = t.states[:, 0] != goal[0, 0]
    t = Transitions(t.states[keep], t.actions[keep], t.costs[keep], t.next_states[keep],
                    t.terminal[keep])
    plain = fit(t, MOVES.astype(float), CHAIN, 5)
    hinted = fit(t, MOVES.astype(float), NFQConfig(**{**CHAIN.to_dict(), "hint_to_goal": 0.2}),
                 5, goal_states=goal)
    assert hinted.metadata["fit"]["n_hint_patterns"] == round(0.2 * len(t))
    # 10 seeds measured: hinted at most 0.023, plain at least 0.195.
    assert hinted(goal).max() < 0.05
    assert plain(goal).min() > 0.1


def test_callback_progress_and_training_error_history(capsys):
    seen = []
    q = fit(chain_transitions(), MOVES.astype(float), NFQConfig(discount=GAMMA, epochs=50), 4,
            progress=True, callback=lambda k, e: seen.append((k, e)))
    assert [k for k, _ in seen] == [0, 1, 2, 3]
    assert all(np.isfinite(e) and e >= 0 for _, e in seen)
    assert q.metadata["fit"]["train_errors"] == [e for _, e in seen]
    assert "NFQ" in capsys.readouterr().out


def test_fit_runs_the_paper_workload():
    """One iteration of 300 epochs on 22 500 patterns, 5-10-10-1: a smoke test, with a
    deliberately generous time limit (the benchmark measures speed)."""
    import time

    rng = np.random.default_rng(0)
    n = 22_500
    s = rng.normal(size=(n, 4))
    t = Transitions(s, rng.integers(7, size=n), rng.uniform(0, 0.01, n), s + 0.1, np.zeros(n))
    t0 = time.perf_counter()
    q = fit(t, np.linspace(-0.3, 0.3, 7), NFQConfig(), 1)
    assert time.perf_counter() - t0 < 20.0
    assert q(s[:3]).shape == (3, 7)


def test_thread_count_does_not_change_the_result():
    """Big enough for chunked gradients and multi-threaded ops; a few epochs only. (MKL may
    pick its own split of a long sum under load, so only closeness is asserted; the runs
    measured here were bitwise equal.)"""
    import torch

    rng = np.random.default_rng(1)
    n = 9000
    s = rng.normal(size=(n, 3))
    t = Transitions(s, rng.integers(3, size=n), rng.uniform(0, 0.05, n), s * 0.9, np.zeros(n))
    cfg = NFQConfig(epochs=3)
    before = torch.get_num_threads()
    one = fit(t, [-1.0, 0.0, 1.0], cfg, 2, threads=1)
    two = fit(t, [-1.0, 0.0, 1.0], cfg, 2, threads=2)
    assert torch.get_num_threads() == before  # restored
    for (wa, ba), (wb, bb) in zip(one.layers, two.layers, strict=True):
        np.testing.assert_allclose(wa, wb, atol=1e-4)
        np.testing.assert_allclose(ba, bb, atol=1e-4)
    with pytest.raises(ValueError, match="threads"):
        fit(t, [-1.0, 0.0, 1.0], cfg, 1, threads=0)


def test_torch_forward_pass_used_for_targets_agrees_with_the_numpy_qfunction():
    from nfqdrive.nfq import RpropTrainer

    t = chain_transitions()
    q = fit(t, MOVES.astype(float), NFQConfig(discount=GAMMA, epochs=50), 2)
    rng = np.random.default_rng(0)
    states = rng.uniform(0, 1, size=(40, 1))
    actions = rng.integers(3, size=40)
    x = np.hstack([states, MOVES[actions, None]])
    cfg = q.config
    ev = RpropTrainer((x - q.input_offset) * q.input_scale, [2, 10, 10, 1], q.activations, cfg,
                      train=False)
    np.testing.assert_allclose(ev.outputs(q.layers) / q.target_scale,
                               q(states)[np.arange(40), actions], atol=2e-6)
    with pytest.raises(ValueError, match="train=False"):
        ev.train(q.layers, np.zeros(40), 1)


# --- errors ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(action_values=[0.0, 1.0]), r"action index 2 is out of range for 2 action values"),
        (dict(action_values=np.zeros((3, 2, 1))), r"action_values must have shape"),
        (dict(action_values=[]), r"action_values must have shape"),
        (dict(action_values=[0.0, np.nan, 1.0]), r"NaN"),
        (dict(iterations=0), r"iterations must be an int >= 1"),
        (dict(goal_states=np.zeros((1, 1))), r"goal_states given but config.hint_to_goal is 0"),
        (dict(config=NFQConfig(hint_to_goal=0.1)), r"needs goal_states"),
        (dict(config=NFQConfig(hint_to_goal=0.1), goal_states=np.zeros((2, 3))),
         r"goal_states must have shape \(M, 1\)"),
    ],
)
def test_bad_inputs_raise_clear_errors(kwargs, match):
    args = dict(transitions=chain_transitions(), action_values=MOVES.astype(float),
                config=NFQConfig(epochs=2), iterations=1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        fit(**args)


def test_costs_outside_the_sigmoid_range_are_rejected():
    t = chain_transitions()
    neg = Transitions(t.states, t.actions, t.costs - 0.1, t.next_states, t.terminal)
    with pytest.raises(ValueError, match=r"cost -0.05 at row 1 .* must lie in \[0, 1\]"):
        fit(neg, MOVES.astype(float), NFQConfig(epochs=2), 1)
    with pytest.raises(ValueError, match=r"target_scale \(4.0\)"):
        fit(t, MOVES.astype(float), NFQConfig(epochs=2, target_scale=4.0), 1)
    # A linear output unit has no range to respect.
    q = fit(neg, MOVES.astype(float), NFQConfig(epochs=2, output_activation="linear"), 1)
    assert isinstance(q, QFunction)
    with pytest.raises(TypeError, match="Transitions"):
        fit(t.states, MOVES.astype(float), NFQConfig(), 1)
