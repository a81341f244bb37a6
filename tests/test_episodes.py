"""Tests for the episode engine and the transition maker (nfqdrive.episodes)."""

import numpy as np
import pytest

from nfqdrive.control.drivers import RandomIntegratingController
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.episodes import NO_ACTION, Trajectory, make_transitions, run, transitions
from nfqdrive.plants.dc_motor import DCMotor
from user_plants import FirstOrderMotor


def test_run_records_what_the_controller_saw_and_sent_on_a_user_plant():
    plant = FirstOrderMotor(2)
    task = SpeedTask()
    ctl = RandomIntegratingController(task, rng=np.random.default_rng(1))
    traj = run(plant, ctl, np.array([20.0, -30.0]) * np.ones((12, 1)), seed=4)
    assert traj.speed.shape == (13, 2) and traj.u.shape == (12, 2)
    assert np.array_equal(traj.u_previous[1:], traj.u[:-1])
    assert np.allclose(traj.u, np.clip(traj.u_previous + task.action_values[traj.actions],
                                       -1, 1))
    again = run(FirstOrderMotor(2), RandomIntegratingController(
        task, rng=np.random.default_rng(1)), np.array([20.0, -30.0]) * np.ones((12, 1)), seed=4)
    assert np.array_equal(traj.speed, again.speed) and np.array_equal(traj.u, again.u)


def test_a_plain_callable_controller_records_no_actions_and_makes_no_transitions():
    traj = run(FirstOrderMotor(), lambda reading, target: np.array([0.2]), 5.0, cycles=4)
    assert np.all(traj.actions == NO_ACTION)
    made = transitions(traj, SpeedTask())
    assert made.transitions is None and made.dropped == 4


def test_transitions_follow_the_documented_convention_and_charge_s_prime():
    task = SpeedTask(SpeedTaskConfig(inband_cost=0.5))
    plant = DCMotor(n_motors=3)
    ctl = RandomIntegratingController(task, rng=np.random.default_rng(2))
    traj = run(plant, ctl, np.array([10.0, 40.0, -60.0]) * np.ones((20, 1)), seed=0)
    made = transitions(traj, task)
    t = made.transitions
    assert len(t) == 60 and made.dropped == 0
    assert made.step.tolist() == np.repeat(np.arange(20), 3).tolist()
    row = 3 * 7 + 2  # decision 7, motor 2
    assert t.states[row].tolist() == [traj.current[7, 2], traj.u[6, 2],
                                      -60.0 - traj.speed[7, 2], traj.speed[7, 2]]
    assert t.next_states[row].tolist() == [traj.current[8, 2], traj.u[7, 2],
                                           -60.0 - traj.speed[8, 2], traj.speed[8, 2]]
    assert np.array_equal(t.costs, task.cost(t.next_states))
    assert np.array_equal(t.actions, traj.actions.ravel())


@pytest.mark.parametrize("controller", ["nfq", "steering"])
def test_speed_change_transitions_hold_the_states_the_controller_saw(controller):
    from nfqdrive.control.drivers import SteeringDriver
    from nfqdrive.control.nfq_controller import NFQController, untrained_q
    from nfqdrive.control.task import compress_speed_change

    task = SpeedTask(SpeedTaskConfig(load_signal="speed_change"))
    ctl = (NFQController(untrained_q(task, seed=1), task, epsilon=0.3,
                         rng=np.random.default_rng(4)) if controller == "nfq"
           else SteeringDriver(task, rng=np.random.default_rng(4)))
    seen = []
    plant = DCMotor(n_motors=2)
    targets = np.array([60.0, -40.0]) * np.ones((25, 1))
    first = run(plant, ctl, targets, seed=3,
                observer=lambda *_: seen.append(ctl.last_states.copy()))
    second = run(plant, ctl, -targets, start=first.end,
                 observer=lambda *_: seen.append(ctl.last_states.copy()))
    rows = [transitions(part, task).transitions for part in (first, second)]
    states = np.concatenate([r.states for r in rows])
    assert np.array_equal(states, np.concatenate(seen).reshape(-1, 4))
    assert np.array_equal(rows[0].next_states[:-2], rows[0].states[2:])  # s' is the next s
    assert rows[1].states[:2, 0].tolist() == [0.0, 0.0]  # a new run's first decision
    assert np.allclose(rows[0].states[2:, 0], compress_speed_change(
        np.diff(first.speed[:-1], axis=0).ravel(), task.config.band))


def test_a_speed_change_needs_the_decision_before_to_be_valid():
    task = SpeedTask(SpeedTaskConfig(load_signal="speed_change"))
    traj = run(FirstOrderMotor(1), RandomIntegratingController(
        task, rng=np.random.default_rng(3)), 30.0, cycles=10, seed=1)
    valid = traj.valid.copy()
    valid[4] = False  # decision 5's speed change would span a cycle that was not its own
    broken = Trajectory(traj.speed, traj.current, traj.target, traj.u, traj.u_before,
                        traj.actions, valid, traj.cycle_time)
    assert sorted(set(range(10)) - set(transitions(broken, task).step.tolist())) == [4, 5]
    speed = traj.speed.copy()
    speed[4] = np.nan  # a lost reading: no change into it, out of it, nor the one after
    lost = Trajectory(speed, traj.current, traj.target, traj.u, traj.u_before, traj.actions,
                      traj.valid, traj.cycle_time)
    made = transitions(lost, task)
    assert sorted(set(range(10)) - set(made.step.tolist())) == [3, 4, 5]
    assert np.isfinite(made.transitions.states).all()
    paper = transitions(broken, SpeedTask())
    assert sorted(set(range(10)) - set(paper.step.tolist())) == [4]


def test_rows_the_plant_did_not_see_are_dropped():
    task = SpeedTask()
    traj = run(FirstOrderMotor(1), RandomIntegratingController(
        task, rng=np.random.default_rng(3)), 30.0, cycles=10, seed=1)
    speed = traj.speed.copy()
    speed[4] = np.nan  # a lost reading spoils the transitions into and out of it
    u = traj.u.copy()
    u[7] = 0.0 if u[7, 0] != 0.0 else 0.5  # an input the logged action does not explain
    valid = traj.valid.copy()
    valid[1] = False
    broken = Trajectory(speed, traj.current, traj.target, u, traj.u_before, traj.actions,
                        valid, traj.cycle_time)
    made = transitions(broken, task)
    assert sorted(set(range(10)) - set(made.step.tolist())) == [1, 3, 4, 7, 8]
    assert made.dropped == 5


def test_continuing_from_the_end_equals_one_long_run():
    task = SpeedTask()
    targets = np.concatenate([np.full(15, 25.0), np.full(15, -10.0)])
    whole = run(DCMotor(), RandomIntegratingController(task, rng=np.random.default_rng(5)),
                targets, seed=9)
    plant = DCMotor()
    ctl = RandomIntegratingController(task, rng=np.random.default_rng(5))
    first = run(plant, ctl, targets[:15], seed=9)
    second = run(plant, ctl, targets[15:], start=first.end)
    joined = Trajectory.concatenate([first, second])
    for name in ("speed", "current", "u", "actions", "target"):
        assert np.array_equal(getattr(joined, name), getattr(whole, name)), name
    assert np.array_equal(joined.segment(15, 30).speed, second.speed)
    assert np.array_equal(joined.segment(15, 30).u_before, first.u[-1])


def test_make_transitions_is_the_relabelling_formula():
    task = SpeedTask()
    t = make_transitions(task, load_input=np.array([1.0]), u_previous=np.array([0.2]),
                         speed=np.array([30.0]), actions=np.array([4]),
                         next_load_input=np.array([1.1]), u=np.array([0.21]),
                         next_speed=np.array([31.0]), target=np.array([40.0]))
    assert t.states.tolist() == [[1.0, 0.2, 10.0, 30.0]]
    assert t.next_states.tolist() == [[1.1, 0.21, 9.0, 31.0]]
    assert t.costs.tolist() == [0.01]


def test_bad_schedules_and_actions_raise():
    with pytest.raises(ValueError, match="finite"):
        run(FirstOrderMotor(), lambda r, t: np.zeros(1), [1.0, np.nan])
    with pytest.raises(ValueError, match="number of cycles"):
        run(FirstOrderMotor(), lambda r, t: np.zeros(1), 3.0)
    traj = run(FirstOrderMotor(), RandomIntegratingController(
        SpeedTask(), rng=np.random.default_rng(0)), 3.0, cycles=3)
    small = SpeedTask(SpeedTaskConfig(action_values=(-0.1, 0.0, 0.1)))
    bad = Trajectory(traj.speed, traj.current, traj.target, traj.u, traj.u_before,
                     np.full((3, 1), 6), traj.valid, traj.cycle_time)
    with pytest.raises(ValueError, match="outside the task"):
        transitions(bad, small)
