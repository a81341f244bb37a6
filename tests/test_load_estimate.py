"""The load estimate: it measures a drive's inertia, holds while a speed is held, and the
transitions made from a log carry exactly what the controller saw."""

import numpy as np
import pytest

from nfqdrive import episodes
from nfqdrive.control.drivers import RandomIntegratingController
from nfqdrive.control.load_estimate import LoadEstimator, load_estimates
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.plants.dc_motor import DCMotor, MotorParams

LOADS = ("air", "floor", "heavy")


def random_run(task: SpeedTask, cycles: int = 600, seed: int = 0):
    plant = DCMotor(n_motors=len(LOADS), load=list(LOADS))
    driver = RandomIntegratingController(task, rng=np.random.default_rng(seed), hold_cycles=3)
    targets = np.zeros((cycles, len(LOADS)))
    return plant, driver, episodes.run(plant, driver, targets, seed=seed)


def test_the_estimate_is_each_loads_inertia_per_torque_and_cycle():
    params = MotorParams()
    _, _, run = random_run(SpeedTask(SpeedTaskConfig(band=5.0)))
    estimate = load_estimates(run.current, run.speed, prior=1.0, band=5.0)
    # J dw = T k (I - I_held): the estimate is J / (k T), A per rad/s of change per cycle
    inertia = params.drive_inertia + np.array([params.load(name).extra_inertia
                                               for name in LOADS])  # kg m^2
    expected = inertia / (params.torque_gain * params.cycle_time)
    settled = np.median(estimate[len(estimate) // 2:], axis=0)
    np.testing.assert_allclose(settled, expected, rtol=0.3)
    assert settled[0] < settled[1] < settled[2]
    assert settled[1] > 10 * settled[0]  # the free wheel is told from a loaded one by far


def test_the_estimate_holds_while_a_speed_is_held():
    plant = DCMotor(n_motors=len(LOADS), load=list(LOADS))
    estimator = LoadEstimator(prior=1.0, band=5.0)
    estimator.reset(len(LOADS))
    reading = plant.reset(seed=3)
    estimator(reading.current, reading.speed)
    for u in (0.5, -0.4, 0.3):  # steps that inform it, each held until the drive settles
        for _ in range(60):
            reading = plant.step(np.full(len(LOADS), u))
            after_steps = estimator(reading.current, reading.speed)
    for _ in range(100):  # a held speed: only the noise moves the readings
        reading = plant.step(np.full(len(LOADS), 0.3))
        held = estimator(reading.current, reading.speed)
    np.testing.assert_allclose(held, after_steps, rtol=0.02)
    assert not np.allclose(after_steps, 1.0, rtol=0.5)  # the steps moved it off the prior


def test_a_lost_reading_changes_nothing_and_the_next_change_is_not_counted():
    estimator = LoadEstimator(prior=2.0, band=5.0)
    estimator.reset(1)
    estimator(np.array([0.0]), np.array([0.0]))
    before = estimator(np.array([3.0]), np.array([20.0])).copy()
    assert estimator(np.array([np.nan]), np.array([np.nan])) == pytest.approx(before)
    # 100 rad/s since the lost reading spans two cycles: it must not count as one
    assert estimator(np.array([9.0]), np.array([120.0])) == pytest.approx(before)


def test_a_fresh_estimator_reads_its_prior_and_bad_arguments_are_refused():
    estimator = LoadEstimator(prior=2.5, band=5.0)
    estimator.reset(2)
    assert estimator(np.zeros(2), np.array([1.0, 2.0])).tolist() == [2.5, 2.5]
    for prior, band in ((-1.0, 5.0), (np.nan, 5.0), (1.0, 0.0), (1.0, np.inf)):
        with pytest.raises(ValueError):
            LoadEstimator(prior=prior, band=band)
    with pytest.raises(ValueError, match="load_prior"):
        SpeedTaskConfig(load_signal="load_estimate", load_prior=-0.5)


def test_the_transitions_of_a_run_carry_the_estimate_the_controller_saw():
    task = SpeedTask(SpeedTaskConfig(band=5.0, load_signal="load_estimate", load_prior=1.5))
    assert task.config.state_names[0] == "load_estimate"
    seen = []
    plant = DCMotor(n_motors=len(LOADS), load=list(LOADS))
    driver = RandomIntegratingController(task, rng=np.random.default_rng(1), hold_cycles=3)

    def record(*_):
        seen.append(driver.last_states[:, 0].copy())

    run = episodes.run(plant, driver, np.zeros((200, len(LOADS))), seed=1, observer=record)
    made = episodes.transitions(run, task)
    assert len(made) == 200 * len(LOADS)
    np.testing.assert_array_equal(made.transitions.states[:, 0],
                                  np.array(seen)[made.step, made.motor])
    assert np.array(seen)[0].tolist() == [0.0] * len(LOADS)  # the prior, less itself
    # a cycle the controller did not see ends what the log can vouch for in that run
    valid = run.valid.copy()
    valid[50] = False
    cut = episodes.transitions(
        episodes.Trajectory(run.speed, run.current, run.target, run.u, run.u_before,
                            run.actions, valid, run.cycle_time), task)
    assert cut.step.max() == 49
