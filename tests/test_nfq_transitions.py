"""Transitions: validation errors name the array and row; concatenation; immutability."""

import numpy as np
import pytest

from nfqdrive.nfq import Transitions


def make(n=5, d=2, seed=0):
    rng = np.random.default_rng(seed)
    return Transitions(
        rng.normal(size=(n, d)),
        rng.integers(3, size=n),
        rng.uniform(0, 0.1, size=n),
        rng.normal(size=(n, d)),
        np.zeros(n, dtype=bool),
    )


def test_basic_properties_and_copies_are_read_only():
    states = np.zeros((4, 3))
    t = Transitions(states, [0, 1, 2, 0], np.zeros(4), np.ones((4, 3)), [0, 0, 1, 0])
    assert len(t) == 4 and t.state_dim == 3
    assert t.actions.dtype == np.int64 and t.terminal.dtype == bool
    assert t.terminal.tolist() == [False, False, True, False]
    states[0, 0] = 7.0  # the caller's array is copied
    assert t.states[0, 0] == 0.0
    with pytest.raises(ValueError):
        t.states[0, 0] = 1.0


@pytest.mark.parametrize("name", ["states", "next_states", "costs"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_name_the_array_and_first_bad_row(name, bad):
    t = make(6)
    kwargs = dict(states=t.states.copy(), actions=t.actions, costs=t.costs.copy(),
                  next_states=t.next_states.copy(), terminal=t.terminal)
    arr = kwargs[name]
    if arr.ndim == 2:
        arr[3, 1] = bad
        arr[5, 0] = bad
    else:
        arr[3] = bad
        arr[5] = bad
    with pytest.raises(ValueError, match=rf"Transitions\.{name} contains NaN or inf.*row 3"):
        Transitions(**kwargs)


def test_mismatched_lengths_empty_and_ndim():
    t = make(5)
    with pytest.raises(ValueError, match=r"costs has 4 rows but states has 5"):
        Transitions(t.states, t.actions, t.costs[:4], t.next_states, t.terminal)
    with pytest.raises(ValueError, match=r"actions has 6 rows"):
        Transitions(t.states, np.zeros(6, int), t.costs, t.next_states, t.terminal)
    with pytest.raises(ValueError, match=r"next_states has 3 columns but states has 2"):
        Transitions(t.states, t.actions, t.costs, np.zeros((5, 3)), t.terminal)
    with pytest.raises(ValueError, match="empty"):
        Transitions(np.zeros((0, 2)), [], [], np.zeros((0, 2)), [])
    with pytest.raises(ValueError, match=r"states must be 2-D.*reshape\(-1, 1\)"):
        Transitions(np.zeros(5), t.actions, t.costs, t.next_states, t.terminal)
    with pytest.raises(ValueError, match=r"costs must be 1-D"):
        Transitions(t.states, t.actions, t.costs[:, None], t.next_states, t.terminal)
    with pytest.raises(ValueError, match=r"terminal must be 1-D"):
        Transitions(t.states, t.actions, t.costs, t.next_states, np.zeros((5, 1), bool))


def test_actions_must_be_non_negative_integer_indices():
    t = make(4)
    with pytest.raises(ValueError, match=r"row 2 holds 0.5"):
        Transitions(t.states, [0, 1, 0.5, 2], t.costs, t.next_states, t.terminal)
    with pytest.raises(ValueError, match=r">= 0.*row 1"):
        Transitions(t.states, [0, -1, 0, 2], t.costs, t.next_states, t.terminal)
    with pytest.raises(ValueError, match=r"integer action indices"):
        Transitions(t.states, np.array([True, False, True, False]), t.costs, t.next_states,
                    t.terminal)
    ok = Transitions(t.states, np.array([0.0, 1.0, 2.0, 1.0]), t.costs, t.next_states,
                     t.terminal)
    assert ok.actions.tolist() == [0, 1, 2, 1]
    with pytest.raises(ValueError, match="terminal must be bool"):
        Transitions(t.states, t.actions, t.costs, t.next_states, [0, 2, 0, 0])


def test_concatenate_and_add_keep_order():
    a, b = make(3, seed=1), make(4, seed=2)
    c = Transitions.concatenate([a, b])
    d = a + b
    assert len(c) == len(d) == 7
    for x in (c, d):
        np.testing.assert_array_equal(x.states, np.vstack([a.states, b.states]))
        np.testing.assert_array_equal(x.actions, np.concatenate([a.actions, b.actions]))
        np.testing.assert_array_equal(x.costs, np.concatenate([a.costs, b.costs]))
    with pytest.raises(ValueError, match="state dims"):
        a + make(2, d=3)
    with pytest.raises(ValueError, match="at least one"):
        Transitions.concatenate([])
