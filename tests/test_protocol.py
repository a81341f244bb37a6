"""Tests for the plant protocol's Reading and input validation."""

import numpy as np
import pytest

from nfqdrive.plants import Reading, check_amplifier_input


def test_reading_converts_and_counts_motors():
    r = Reading(current=[1, 2], speed=[3.0, 4.0])
    assert r.n_motors == 2
    assert r.current.dtype == float


def test_reading_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="equal length"):
        Reading(current=np.zeros(2), speed=np.zeros(3))


@pytest.mark.parametrize(
    ("u", "match"),
    [
        (np.array([np.nan]), "finite"),
        (np.array([np.inf]), "finite"),
        (np.zeros(2), r"shape \(1,\)"),
        ("fast", "numeric"),
    ],
)
def test_amplifier_input_errors_say_what_is_wrong(u, match):
    with pytest.raises(ValueError, match=match):
        check_amplifier_input(u, 1)


def test_scalar_input_accepted_for_one_motor():
    assert check_amplifier_input(0.5, 1).shape == (1,)
