"""Tests for the identification experiment (nfqdrive.learning.identify)."""

import numpy as np
import pytest

from nfqdrive import episodes
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.evaluation.tasks import SteadyStateMap
from nfqdrive.learning.identify import (
    NOISE_BANDS,
    IdentificationIncomplete,
    default_band,
    identify,
)
from nfqdrive.plants.dc_motor import DCMotor, MotorParams
from nfqdrive.plants.motors import load_motor
from nfqdrive.plants.motors.measure import step_time_constant
from user_plants import FirstOrderMotor


def linear_floor_tau(params: MotorParams) -> float:
    """inertia / damping of the linear motor under the floor load, s."""
    load = params.load("floor")
    inertia = params.drive_inertia + load.extra_inertia
    viscous = params.viscous_wheel_side + load.viscous_torque
    return inertia / (params.torque_gain * params.back_emf_gain / params.resistance + viscous)


def test_it_recovers_reachable_speed_and_time_constant_of_a_linear_motor():
    params = MotorParams().linear()
    ident = identify(DCMotor(params, load="floor"), SpeedTask(), seed=0)
    reach = SteadyStateMap(DCMotor(params, load="floor").drive_models()[0]).reachable_speed
    assert ident.reachable_speed == pytest.approx(reach, rel=0.02)
    assert ident.time_constant == pytest.approx(linear_floor_tau(params), rel=0.1)
    assert ident.settled and ident.seconds < 10.0


@pytest.mark.parametrize(("preset", "load"), [("magmotor-c40-flywheel", "heavy"),
                                              ("tribot-re35", "heavy")])
def test_it_recovers_a_nonlinear_drive_within_ten_percent(preset, load):
    params = load_motor(preset).params
    ident = identify(DCMotor(params, n_motors=2, load=load), SpeedTask(), seed=1)
    reach = SteadyStateMap(DCMotor(params, load=load).drive_models()[0]).reachable_speed
    assert ident.reachable_speed == pytest.approx(reach, rel=0.1)
    assert ident.time_constant == pytest.approx(step_time_constant(params, load), rel=0.1)


def test_the_experiment_moves_u_only_by_the_actions_and_every_cycle_is_a_transition():
    task = SpeedTask()
    ident = identify(FirstOrderMotor(n_motors=2), task, seed=3)
    traj = ident.trajectory
    made = episodes.transitions(traj, task)
    assert len(made) == traj.decisions * 2 and made.dropped == 0
    assert traj.u.max() == 1.0 and traj.u.min() == -1.0
    assert ident.reachable_speed == pytest.approx(100.0, rel=0.01)
    assert ident.current_range > 1.5  # the reversal's current (2 u - 0.01 w)
    magnitudes = ident.input_magnitudes(task)
    assert magnitudes[2] == pytest.approx(ident.reachable_speed / 2.4)


def test_it_measures_the_largest_speed_change_for_the_speed_change_input():
    ident = identify(DCMotor(load="air"), SpeedTask(), seed=0)
    largest = np.max(np.abs(np.diff(ident.trajectory.speed, axis=0)))
    assert ident.speed_change_range == largest > 0.3 * ident.reachable_speed  # the reversal
    # the speed change's input scale is half its compressed range (band * asinh(x / band))
    changes = SpeedTask(SpeedTaskConfig(band=2.0, load_signal="speed_change"))
    assert ident.input_magnitudes(changes)[0] == pytest.approx(
        0.5 * 2.0 * np.arcsinh(largest / 2.0))
    assert ident.input_magnitudes(SpeedTask())[0] == pytest.approx(0.5 * ident.current_range)
    assert ident.to_dict()["speed_change_range_rad_s"] == largest


def test_it_measures_each_loads_estimate_and_the_prior_is_their_mean():
    params = MotorParams()
    plant = DCMotor(params, n_motors=3, load=["air", "floor", "heavy"])
    ident = identify(plant, SpeedTask(), seed=0)
    # the estimate is the inertia per torque and cycle, J / (k T): far apart for these loads
    inertia = params.drive_inertia + np.array([params.load(name).extra_inertia
                                               for name in ("air", "floor", "heavy")])  # kg m^2
    expected = inertia / (params.torque_gain * params.cycle_time)
    np.testing.assert_allclose(ident.load_estimates, expected, rtol=0.25)
    prior = ident.load_prior()
    assert prior == pytest.approx(np.mean(ident.load_estimates))
    assert ident.load_estimate_range == pytest.approx(
        max(abs(e - prior) for e in ident.load_estimates))
    estimating = SpeedTask(SpeedTaskConfig(load_signal="load_estimate", load_prior=prior))
    assert ident.input_magnitudes(estimating)[0] == pytest.approx(
        0.5 * ident.load_estimate_range)
    assert ident.to_dict()["load_estimates_a_per_rad_s"] == list(ident.load_estimates)
    one = identify(DCMotor(params, load="floor"), SpeedTask(), seed=0)
    # motors that all read alike: the input's range is half the prior, not 0
    assert one.load_prior() > 0
    assert one.load_estimate_range == pytest.approx(0.5 * one.load_prior())


def test_advice_on_the_cycle_time():
    slow = identify(DCMotor(load_motor("magmotor-c40-flywheel").params, load="heavy"),
                    SpeedTask(), seed=0)
    assert "time constant" in slow.advice(0.005)
    assert slow.advice(0.033) is None
    fast = identify(DCMotor(load_motor("faulhaber-2342-24cr").params), SpeedTask(), seed=0)
    assert "within a fraction" in fast.advice(0.2)


def test_a_run_that_ends_early_says_so_with_what_it_did():
    class Stops:
        cycle_time, n_motors = 0.033, 1

        def __init__(self):
            self.inner = FirstOrderMotor()

        def reset(self, *, seed=None):
            return self.inner.reset(seed=seed)

        def step(self, u):
            return self.inner.step(u)

    def short(plant, controller, targets, task, **kwargs):
        kwargs.pop("until")
        return episodes.run(plant, controller, targets[:7], start=kwargs["start"],
                            seed=kwargs["seed"])

    with pytest.raises(IdentificationIncomplete, match="7 cycles") as info:
        identify(Stops(), SpeedTask(), short)
    assert info.value.trajectory.decisions == 7
    np.testing.assert_allclose(info.value.trajectory.u[:4, 0], [0.3, 0.6, 0.9, 1.0])


@pytest.mark.parametrize("noise", [0.0, 0.3, 1.0])
def test_it_measures_the_speed_readings_noise(noise):
    # pooled over eight motors: the estimate's own spread is well inside the tolerance
    params = MotorParams(speed_noise=noise, encoder_counts=0)
    ident = identify(DCMotor(params, n_motors=8, load="floor"), SpeedTask(), seed=2)
    # abs: a settled level still creeps a little
    assert ident.speed_noise == pytest.approx(noise, rel=0.35, abs=0.05)
    assert ident.to_dict()["speed_noise_rad_s"] == ident.speed_noise


def test_the_default_band_keeps_clear_of_the_noise():
    assert default_band(120.8, 0.3) == 5.0  # the paper's band on the Tribot's free wheel
    assert default_band(33.0, 0.0) == 1.4  # reachable speed / 24
    assert default_band(33.0, 0.3) == pytest.approx(NOISE_BANDS * 0.3)
    assert default_band(0.5, 0.0) == 0.1
    noisy = identify(DCMotor(MotorParams(speed_noise=2.0), load="floor"), SpeedTask(), seed=0)
    assert noisy.band() == default_band(noisy.reachable_speed, noisy.speed_noise) > 5.0
