"""Tests for the rollout search on the robot (nfqdrive.experiments.robot_search)."""

import numpy as np
import pytest

from nfqdrive.control import SpeedTask
from nfqdrive.evaluation.dp_policy import DPPolicyController
from nfqdrive.evaluation.metrics import task_metrics
from nfqdrive.evaluation.rollout import Rollout
from nfqdrive.experiments.robot_search import RolloutSearchConfig, search_drive
from nfqdrive.plants.omni_robot import OmniRobot, RobotParams, wheel_speeds

ACTIONS = SpeedTask().action_values
PARAMS = RobotParams()
IDEAL = PARAMS.ideal()


def _targets(cycles=25):
    twists = np.array([[0.0, 0.6, 0.0], [0.4, -0.2, 1.5]])
    return np.repeat(wheel_speeds(twists, PARAMS), cycles, axis=0)


def _steps(out, targets):
    run = Rollout(speed=out["speed"].T, current=out["current"].T, u=out["u"].T,
                  target=targets.T, initial_u=np.zeros(3), cycle_time=0.033)
    return int(task_metrics(run, 5.0).steps_outside_band.sum())


def test_one_candidate_per_wheel_is_the_dp_policy_itself():
    targets = _targets()
    out = search_drive(targets, ACTIONS, 5.0, IDEAL, RolloutSearchConfig(candidates_per_wheel=1),
                       seed=4, motor=PARAMS.motor)
    policy = DPPolicyController(ACTIONS, 5.0, "floor", PARAMS.motor)
    policy.reset(np.zeros(3))
    robot = OmniRobot(IDEAL)
    reading = robot.reset(seed=4)
    for t in range(targets.shape[0]):
        np.testing.assert_array_equal(out["speed"][t], reading.speed)
        u = policy(reading, targets[t])
        np.testing.assert_array_equal(out["u"][t], u)
        reading = robot.step(u)


def test_the_searched_inputs_replayed_on_a_fresh_robot_give_the_same_run():
    # the count is achieved: the inputs alone reproduce it (no look-ahead leaks into the run)
    targets = _targets()
    out = search_drive(targets, ACTIONS, 5.0, IDEAL, RolloutSearchConfig(horizon=4), seed=2,
                       motor=PARAMS.motor)
    robot = OmniRobot(IDEAL)
    reading = robot.reset(seed=2)
    for t in range(targets.shape[0]):
        np.testing.assert_array_equal(out["speed"][t], reading.speed)
        reading = robot.step(out["u"][t])
        np.testing.assert_array_equal(out["twist"][t], robot.twist)
    steps = np.round(np.diff(np.vstack([np.zeros(3), out["u"]]), axis=0), 6)
    assert np.all(np.isclose(steps[..., None], ACTIONS).any(axis=-1))  # actions of the set


def test_looking_ahead_does_better_than_the_base_policy_here():
    targets = _targets(40)
    base = search_drive(targets, ACTIONS, 5.0, IDEAL, RolloutSearchConfig(candidates_per_wheel=1),
                        motor=PARAMS.motor)
    searched = search_drive(targets, ACTIONS, 5.0, IDEAL, RolloutSearchConfig(horizon=8),
                            motor=PARAMS.motor)
    assert _steps(searched, targets) < _steps(base, targets)


@pytest.mark.parametrize("kwargs", [{"horizon": 0}, {"candidates_per_wheel": 0},
                                    {"horizon": 2.5}, {"model_load": "ice"}])
def test_bad_search_configuration_gets_a_clear_error(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        RolloutSearchConfig(**kwargs)


def test_bad_targets_are_rejected():
    with pytest.raises(ValueError, match="targets"):
        search_drive(np.zeros((5, 2)), ACTIONS, 5.0, IDEAL)
