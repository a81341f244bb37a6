"""Tests for the speed task and the integrating-output NFQ controller (nfqdrive.control)."""

import numpy as np
import pytest

from nfqdrive.control import SpeedController, SpeedTask, SpeedTaskConfig
from nfqdrive.control.drivers import RandomIntegratingController, SteeringDriver
from nfqdrive.control.nfq_controller import (
    CONTROLLER_KEY,
    NOMINAL_INPUT_SCALE,
    NFQController,
    untrained_q,
)
from nfqdrive.control.task import compress_speed_change
from nfqdrive.plants.protocol import Reading


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"action_values": ()}, "at least one action"),
        ({"band": 0.0}, "band"),
        ({"band": -1.0}, "band"),
        ({"step_cost": 0.0}, "step_cost"),
        ({"u_min": 0.5, "u_max": 0.1}, "u_min"),
        ({"action_values": (0.1, 0.1)}, "distinct"),
        ({"inband_cost": 1.0}, "inband_cost"),
        ({"inband_cost": -0.1}, "inband_cost"),
        ({"load_signal": "torque"}, "load_signal"),
    ],
)
def test_bad_task_configuration_gets_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpeedTaskConfig(**kwargs)


def test_cost_is_eq_2():
    task = SpeedTask()
    inside = np.array([[0.0, 0.0, 4.9, 0.0]])
    outside = np.array([[0.0, 0.0, -5.0, 0.0]])
    assert task.cost(inside).tolist() == [0.0]
    assert task.cost(outside).tolist() == [0.01]


def test_files_that_name_the_old_cost_convention_still_load():
    data = SpeedTaskConfig(band=3.0).to_dict()
    assert SpeedTaskConfig.from_dict({**data, "cost_on": "next"}) == SpeedTaskConfig(band=3.0)


def test_inband_shaping_grows_quadratically_to_the_edge_and_leaves_outside_cost_alone():
    task = SpeedTask(SpeedTaskConfig(inband_cost=0.4))
    states = np.zeros((4, 4))
    states[:, 2] = [0.0, 2.5, -4.0, 6.0]
    assert np.allclose(task.cost(states), [0.0, 0.01 * 0.4 * 0.25, 0.01 * 0.4 * 0.64, 0.01])


def test_integration_clips_and_rejects_bad_indices():
    task = SpeedTask()
    assert task.integrate(np.array([0.95, -0.95]), np.array([6, 0])).tolist() == [1.0, -1.0]
    with pytest.raises(ValueError, match="out of range"):
        task.integrate(np.zeros(1), np.array([7]))


def test_task_config_round_trips_through_dict():
    cfg = SpeedTaskConfig(band=3.0, action_values=(-0.1, 0.0, 0.1))
    assert SpeedTaskConfig.from_dict(cfg.to_dict()) == cfg


def _reading(n):
    return Reading(current=np.zeros(n), speed=np.linspace(-50, 50, n))


def test_nfq_controller_follows_the_protocol_and_integrates_greedy_actions():
    task = SpeedTask()
    q = untrained_q(task, seed=0)
    controller = NFQController(q, task)
    assert isinstance(controller, SpeedController)
    controller.reset(np.full(4, 0.2))
    reading = _reading(4)
    target = np.array([10.0, -10.0, 0.0, 80.0])
    u = controller(reading, target)
    states = task.state(reading, np.full(4, 0.2), target)
    expected = np.clip(0.2 + task.action_values[q.greedy(states)], -1, 1)
    assert np.allclose(u, expected)
    assert np.array_equal(controller.last_actions, q.greedy(states))


def test_exploration_is_seeded_and_needs_a_generator():
    task = SpeedTask()
    q = untrained_q(task, seed=0)
    with pytest.raises(ValueError, match="rng"):
        NFQController(q, task, epsilon=0.2)

    def actions(seed):
        c = NFQController(q, task, epsilon=1.0, rng=np.random.default_rng(seed))
        c.reset(np.zeros(50))
        c(_reading(50), np.zeros(50))
        return c.last_actions

    assert np.array_equal(actions(1), actions(1))
    assert len(set(actions(1).tolist())) > 3  # epsilon = 1: uniform over the 7 actions


def test_controller_file_round_trip_and_errors(tmp_path):
    task = SpeedTask(SpeedTaskConfig(band=4.0))
    controller = NFQController(untrained_q(task, seed=3), task)
    path = controller.save(tmp_path / "controller.npz")
    loaded = NFQController.load(path)
    assert loaded.task.config == task.config
    states = np.random.default_rng(0).normal(size=(20, 4)) * [3, 0.5, 40, 40]
    assert np.array_equal(loaded.q.greedy(states), controller.q.greedy(states))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="corrupt|truncated|readable"):
        NFQController.load(truncated)


def test_controller_rejects_a_q_function_of_another_action_set():
    q = untrained_q(SpeedTask(SpeedTaskConfig(action_values=(-0.1, 0.0, 0.1))), seed=0)
    with pytest.raises(ValueError, match="action values"):
        NFQController(q, SpeedTask())


def test_random_controller_only_takes_actions_of_the_set():
    task = SpeedTask()
    c = RandomIntegratingController(task, rng=np.random.default_rng(0), hold_cycles=3)
    c.reset(np.zeros(2))
    us = [c(_reading(2), np.zeros(2)) for _ in range(30)]
    steps = np.diff(np.vstack([np.zeros(2), *us]), axis=0)
    on_set = np.isclose(steps[..., None], task.action_values).any(axis=-1)
    assert on_set[np.abs(np.vstack(us)) < 1.0].all()


def test_untrained_q_divides_each_input_by_its_magnitude():
    task = SpeedTask()
    magnitudes = np.array([5.0, 0.5, 10.0, 50.0, 0.15])
    q = untrained_q(task, seed=0, input_magnitudes=magnitudes)
    assert np.allclose(q.input_scale, 1.0 / magnitudes)
    assert np.allclose(untrained_q(task, seed=0).input_scale, 1.0 / NOMINAL_INPUT_SCALE)
    for bad in ([1.0, 2.0], [5.0, 0.5, 0.0, 50.0, 0.15], [5.0, 0.5, np.nan, 50.0, 0.15]):
        with pytest.raises(ValueError, match="input_magnitudes"):
            untrained_q(task, seed=0, input_magnitudes=np.array(bad))


def test_steering_driver_moves_u_towards_the_target_by_the_error_in_bands():
    task = SpeedTask(SpeedTaskConfig(band=5.0))
    driver = SteeringDriver(task, rng=np.random.default_rng(0), epsilon=0.0)
    driver.reset(np.zeros(5))
    reading = Reading(current=np.zeros(5), speed=np.zeros(5))
    # errors of 40, -15, 2, 1 and 0 rad/s: 8, 3, 0.4, 0.2 and 0 bands
    u = driver(reading, np.array([40.0, -15.0, 2.0, 1.0, 0.0]))
    np.testing.assert_allclose(u, [0.3, -0.1, 0.01, 0.0, 0.0])
    np.testing.assert_array_equal(task.action_values[driver.last_actions], u)
    np.testing.assert_allclose(driver.last_states[:, 2], [40.0, -15.0, 2.0, 1.0, 0.0])


def test_steering_driver_explores_with_epsilon_and_is_seeded():
    task = SpeedTask()

    def actions(seed: int, epsilon: float) -> np.ndarray:
        driver = SteeringDriver(task, rng=np.random.default_rng(seed), epsilon=epsilon)
        driver.reset(np.zeros(200))
        driver(Reading(current=np.zeros(200), speed=np.zeros(200)), np.full(200, 100.0))
        return driver.last_actions

    assert (actions(0, 0.0) == 6).all()  # the largest step up, far below the target
    explored = actions(0, 0.5)
    assert 0.3 < np.mean(explored != 6) < 0.6  # half random, a seventh of those agree
    np.testing.assert_array_equal(explored, actions(0, 0.5))
    with pytest.raises(ValueError, match="epsilon"):
        SteeringDriver(task, rng=np.random.default_rng(0), epsilon=1.5)
    with pytest.raises(ValueError, match="non-zero"):
        SteeringDriver(SpeedTaskConfig(action_values=(0.0,)), rng=np.random.default_rng(0))


def test_the_speed_change_load_signal_is_0_after_reset_then_the_change_per_decision():
    task = SpeedTask(SpeedTaskConfig(band=5.0, load_signal="speed_change"))
    assert task.config.state_names == ("speed_change", "u", "error", "speed")
    assert task.config.state_units[0] == "rad/s per cycle"
    ctl = RandomIntegratingController(task, rng=np.random.default_rng(0))
    ctl.reset(np.zeros(2))
    for speed, change in (([10.0, -3.0], [0.0, 0.0]), ([12.5, -4.0], [2.5, -1.0]),
                          ([11.0, -4.0], [-1.5, 0.0]), ([111.0, -4.0], [100.0, 0.0])):
        ctl(Reading(current=np.array([7.0, 7.0]), speed=np.array(speed)), np.zeros(2))
        # compressed beyond one band: 5 asinh(change / 5)
        np.testing.assert_allclose(ctl.last_states[:, 0], 5.0 * np.arcsinh(np.divide(change, 5)))
    assert ctl.last_states[0, 0] == pytest.approx(18.44, abs=0.01)  # 100 rad/s in one cycle
    assert compress_speed_change(0.5, 5.0) == pytest.approx(0.5, rel=2e-3)  # ~raw below a band
    assert task.load_input_range(100.0) == pytest.approx(18.44, abs=0.01)
    assert SpeedTask().load_input_range(3.0) == 3.0  # the current's range is its own
    ctl.reset(np.zeros(2))  # a new run has seen no speed yet
    ctl(Reading(current=np.zeros(2), speed=np.array([50.0, 50.0])), np.zeros(2))
    assert ctl.last_states[:, 0].tolist() == [0.0, 0.0]
    paper = SpeedTask()
    assert paper.state(Reading(current=np.array([7.0]), speed=np.array([3.0])), np.zeros(1),
                       np.zeros(1))[0, 0] == 7.0


def test_a_version_1_file_on_the_raw_speed_change_is_refused_one_on_the_current_read(tmp_path):
    from nfqdrive.nfq import QFunction

    for signal in ("current", "speed_change"):
        task = SpeedTask(SpeedTaskConfig(load_signal=signal))
        path = tmp_path / f"{signal}.npz"
        NFQController(untrained_q(task, seed=0), task).save(path)
        q = QFunction.load(path)
        q.metadata[CONTROLLER_KEY]["version"] = 1  # as the nfqdrive before the compression
        q.save(path)
        if signal == "current":
            assert NFQController.load(path).task.config.load_signal == "current"
        else:
            with pytest.raises(ValueError, match="raw speed change"):
                NFQController.load(path)
