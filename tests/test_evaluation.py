"""Tests for task sets, rollouts, metrics and the optimality bound (nfqdrive.evaluation)."""

import numpy as np
import pytest

from nfqdrive.control.task import SpeedTask
from nfqdrive.evaluation.bound import (
    TransitionTable,
    bang_bang_steps,
    bound_for_tasks,
    min_steps_outside,
)
from nfqdrive.evaluation.evaluate import bound_reference, motor_bench
from nfqdrive.evaluation.metrics import combine, optimality_ratio, score, task_metrics
from nfqdrive.evaluation.rollout import Rollout, plan, rollout
from nfqdrive.evaluation.tasks import SteadyStateMap, TaskSet, make_task_set, sequence_task
from nfqdrive.plants.dc_motor import DCMotor
from nfqdrive.plants.protocol import Reading

ACTIONS = SpeedTask().action_values


def _instant_plant_table():
    """A plant whose speed is 100 * u at once: reachable sets can be worked out by hand."""
    grid = np.arange(-1500, 1501) * 0.1
    u = np.round(np.arange(-1.0, 1.0 + 1e-9, 0.01), 10)

    def step(speed, u_applied):
        return 100.0 * u_applied, 100.0 * u_applied

    return TransitionTable.build(step, grid, u)


def test_bound_is_exact_on_a_hand_solved_plant():
    table = _instant_plant_table()
    # 0 -> 45 rad/s with band 5: U must land in (0.40, 0.50). No single dU and no sum of two
    # dUs does (0.3 + 0.1 = 0.40 is on the edge, outside); 0.3 + 0.1 + 0.01 = 0.41 does. So
    # readings at decisions 0, 1, 2 are outside, decision 3 onwards inside: 3.
    steps = min_steps_outside(table, ACTIONS, 5.0, np.full((1, 50), 45.0),
                              np.zeros(1), np.zeros(1))
    assert steps.tolist() == [3]
    # 0 -> 30: one step of +0.3 lands inside: only decision 0 is outside.
    steps = min_steps_outside(table, ACTIONS, 5.0, np.full((1, 50), 30.0),
                              np.zeros(1), np.zeros(1))
    assert steps.tolist() == [1]
    # Already inside: zero.
    steps = min_steps_outside(table, ACTIONS, 5.0, np.full((1, 50), 2.0),
                              np.zeros(1), np.zeros(1))
    assert steps.tolist() == [0]


def test_bound_counts_a_set_point_change_in_the_middle():
    table = _instant_plant_table()
    targets = np.concatenate([np.full(20, 30.0), np.full(20, -30.0)])[None, :]
    # decision 0 outside (0 vs 30); at the change, U = 0.3 -> needs -0.6: two steps of -0.3,
    # so decisions 20 (reading 30 vs -30) and 21 (reading 0) are outside.
    steps = min_steps_outside(table, ACTIONS, 5.0, targets, np.zeros(1), np.zeros(1))
    assert steps.tolist() == [3]


def test_bound_rejects_actions_off_the_lattice():
    with pytest.raises(ValueError, match="lattice"):
        min_steps_outside(_instant_plant_table(), np.array([0.005]), 5.0, np.ones((1, 3)),
                          np.zeros(1), np.zeros(1))


class HoldController:
    """Always dU = 0: keeps its initial input."""

    def reset(self, u0):
        self.u = np.asarray(u0, dtype=float).copy()

    def __call__(self, reading: Reading, target):
        return self.u.copy()


def test_a_controller_that_never_acts_scores_as_badly_as_it_should():
    bench = motor_bench("floor", n_tasks=6, seed=3)
    metrics = task_metrics(rollout(HoldController(), bench.plant, bench.tasks, seed=0), 5.0)
    bound = bench.reference.steps
    # It never leaves rest, so every decision of every task (but at rest targets) is outside.
    assert metrics.steps_outside_band.tolist() == [bench.tasks.cycles] * bench.tasks.n_tasks
    assert not metrics.settled.any()
    assert optimality_ratio(metrics.steps_outside_band, bound) > 2.0
    assert np.all(bound < bench.tasks.cycles)


def test_metrics_agree_with_a_hand_computed_trace():
    speed = np.array([[0.0, 10.0, 18.0, 22.0, 21.0, 20.0, 19.0, 20.0]])
    target = np.full_like(speed, 20.0)
    run = Rollout(speed=speed, current=np.zeros_like(speed),
                  u=np.array([[0.1, 0.2, 0.2, 0.15, 0.15, 0.15, 0.15, 0.15]]),
                  target=target, initial_u=np.zeros(1), cycle_time=0.033)
    m = task_metrics(run, 5.0)
    assert m.steps_outside_band.tolist() == [2]  # |E| = 20, 10
    assert m.time_to_reach.tolist() == [2]
    assert m.settling_time.tolist() == [2]
    assert m.overshoot.tolist() == [2.0]
    assert m.effort.tolist() == pytest.approx([0.25])
    assert m.steady_state_error.tolist() == pytest.approx([np.mean([20, 10, 2, 2, 1, 0, 1, 0])])
    assert m.settled.tolist() == [False]  # the trace is shorter than the steady window


def test_task_sets_are_deterministic_and_chained():
    a, b = make_task_set(120.0, 5, seed=1), make_task_set(120.0, 5, seed=1)
    assert np.array_equal(a.targets, b.targets)
    assert not np.array_equal(a.targets, make_task_set(120.0, 5, seed=2).targets)
    assert np.all(np.abs(np.diff(a.targets[:, 0])) >= 10.0)
    assert a.is_chain() and a.starts[0] == 0.0
    assert np.abs(a.targets).max() <= 0.9 * 120.0


def test_bad_task_configuration_is_rejected():
    with pytest.raises(ValueError, match="cannot be told apart"):
        make_task_set(120.0, band=100.0)
    with pytest.raises(ValueError, match="band"):
        task_metrics(rollout(HoldController(), DCMotor(), sequence_task([10.0], 5)), 0.0)
    with pytest.raises(ValueError, match="one speed per task"):
        TaskSet("empty", np.zeros(0), np.zeros((0, 3)))
    tasks = TaskSet("apart", np.array([0.0, 50.0]), np.full((2, 5), 20.0))
    with pytest.raises(ValueError, match="chain"):
        plan(tasks, 1)


def test_a_chain_runs_on_any_number_of_motors_each_task_after_its_lead_in():
    tasks = make_task_set(100.0, 6, seed=4, cycles=10)
    for motors in (1, 2, 4, 6):
        p = plan(tasks, motors, lead_in=7)
        lead = 7 if motors > 1 else 0  # a single motor runs the chain from rest
        assert p.targets.shape == (lead + -(-6 // motors) * 10, motors)
        for k in range(6):
            rows = p.first[k] + np.arange(10)
            np.testing.assert_array_equal(p.targets[rows, p.motor[k]], tasks.targets[k])
            # every task is preceded by its start: the lead-in or the task before it
            if p.first[k] > 0:
                assert p.targets[p.first[k] - 1, p.motor[k]] == tasks.starts[k]


def test_rollouts_are_the_same_tasks_whichever_way_they_are_split():
    tasks = make_task_set(100.0, 4, seed=5, cycles=30)
    runs = [rollout(HoldController(), DCMotor(n_motors=m, load="floor"), tasks, seed=1)
            for m in (1, 4)]
    for run in runs:
        assert run.speed.shape == (4, 30)
        np.testing.assert_array_equal(run.target, tasks.targets)


def test_scores_share_one_schema_and_combine():
    bench = motor_bench("heavy", n_tasks=4, seed=2)
    s, _ = bench.score(HoldController())
    assert s["reference"] == "bound" and s["optimality_ratio"] > 1.0
    assert s["reference_steps_outside_band"] == int(bench.reference.steps.sum())
    both = combine([s, s])
    assert both["steps_outside_band"] == 2 * s["steps_outside_band"]
    assert both["optimality_ratio"] == pytest.approx(s["optimality_ratio"])
    with pytest.raises(ValueError, match="reference"):
        score(_, bench.reference.steps, 5.0, reference="guess")


def test_a_plant_without_models_has_no_bound():
    class Bare:
        cycle_time, n_motors = 0.033, 1

        def reset(self, *, seed=None):
            return Reading(np.zeros(1), np.zeros(1))

        def step(self, u):
            return Reading(np.zeros(1), np.zeros(1))

    with pytest.raises(ValueError, match="no drive models"):
        bound_reference(Bare(), sequence_task([10.0]), ACTIONS, 5.0)


def test_bang_bang_is_no_slower_than_the_integrating_bound():
    model = DCMotor(load="heavy").drive_models()[0]
    tasks = make_task_set(SteadyStateMap(model).reachable_speed, 4, seed=0)
    bang = bang_bang_steps(tasks, model, 5.0)
    bound = bound_for_tasks(tasks, model, ACTIONS, 5.0)
    assert np.all(bang <= bound)


def test_the_set_point_figure_draws_loads_whose_tasks_differ_in_length(tmp_path):
    """A heavier load's tasks last longer (evaluate.task_cycles); each run keeps its own axis."""
    from nfqdrive.evaluation.figures import plot_setpoints

    def run(cycles: int) -> Rollout:
        speed = np.linspace(0.0, 50.0, cycles)[None, :]
        return Rollout(speed=speed, current=np.zeros_like(speed), u=speed / 100.0,
                       target=np.full_like(speed, 50.0), initial_u=np.zeros(1),
                       cycle_time=0.033)

    path = plot_setpoints(tmp_path / "loads.png", {"free": run(100), "heavy": run(173)}, 5.0,
                          "two loads")
    assert path.exists() and path.stat().st_size > 0
