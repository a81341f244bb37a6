"""Tests for the section III experiment: the learning loop and `nfqdrive motor`."""

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from nfqdrive.cli import app
from nfqdrive.control.nfq_controller import NFQController, untrained_q
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.data import read_log
from nfqdrive.evaluation.bound import bound_for_tasks
from nfqdrive.evaluation.metrics import optimality_ratio, task_metrics
from nfqdrive.evaluation.rollout import rollout
from nfqdrive.evaluation.tasks import make_task_set
from nfqdrive.experiments.learning import (
    LearningConfig,
    hold_transitions,
    learn_growing_batch,
    relabel,
)
from nfqdrive.experiments.motor import default_learning
from nfqdrive.nfq import NFQConfig


def _ratio(controller, tasks, bound):
    return optimality_ratio(task_metrics(rollout(controller, tasks, seed=1), 5.0)
                            .steps_outside_band, bound)


def test_short_learning_run_beats_the_untrained_network(tmp_path):
    config = LearningConfig(episodes=8, relabel_targets=4, seed=1,
                            nfq=NFQConfig(epochs=150))
    result = learn_growing_batch(config, log_path=tmp_path / "log.parquet")
    tasks = make_task_set("air", 10, seed=7)
    bound = bound_for_tasks(tasks, result.controller.task.action_values, 5.0)
    untrained = NFQController(untrained_q(result.controller.task, seed=1),
                              result.controller.task)
    assert _ratio(result.controller, tasks, bound) < 0.8 * _ratio(untrained, tasks, bound)
    # The log holds every recorded transition (not the relabelled copies).
    log = read_log(tmp_path / "log.parquet")
    assert len(log) == len(result.transitions) == 800
    assert result.interaction_seconds == 800 * 0.033


def test_relabelling_keeps_the_dynamics_and_recomputes_error_and_cost():
    result = learn_growing_batch(LearningConfig(episodes=1, nfq=NFQConfig(epochs=2)))
    task = result.controller.task
    data = result.transitions
    more = relabel(data, task, 2, np.random.default_rng(0))
    assert len(more) == 3 * len(data)
    copy = slice(len(data), 2 * len(data))
    assert np.array_equal(more.states[copy, [0, 1, 3]], data.states[:, [0, 1, 3]])
    assert np.array_equal(more.actions[copy], data.actions)
    # E is target - speed with one target per transition for s and s'
    implied = more.states[copy, 2] + more.states[copy, 3]
    assert np.allclose(implied, more.next_states[copy, 2] + more.next_states[copy, 3])
    assert np.array_equal(more.costs, task.transition_cost(more.states, more.next_states))


def test_hold_patterns_are_zero_cost_self_loops_under_the_hold_action_inside_the_band():
    result = learn_growing_batch(LearningConfig(episodes=1, nfq=NFQConfig(epochs=2)))
    task = result.controller.task
    data = result.transitions
    hold = hold_transitions(data, task, 500, np.random.default_rng(0))
    assert len(hold) == 500
    assert np.all(task.action_values[hold.actions] == 0.0)
    assert np.all(hold.costs == 0.0)
    assert np.array_equal(hold.next_states, hold.states)
    assert not hold.terminal.any()
    assert np.all(np.abs(hold.states[:, 2]) <= task.config.band / 2)
    # The other state columns are recorded ones.
    recorded = {tuple(row) for row in data.states[:, [0, 1, 3]]}
    assert all(tuple(row) in recorded for row in hold.states[:, [0, 1, 3]])
    # With in-band shaping a hold costs what the task charges there, not zero.
    shaped = SpeedTask(SpeedTaskConfig(inband_cost=0.5))
    hold = hold_transitions(data, shaped, 50, np.random.default_rng(1))
    np.testing.assert_allclose(hold.costs, 0.01 * 0.5 * (hold.states[:, 2] / 5.0) ** 2)
    assert hold.costs.max() > 0.0
    # The learning loop runs with them.
    learn_growing_batch(LearningConfig(episodes=2, hold_patterns=0.5, nfq=NFQConfig(epochs=2)))
    with pytest.raises(ValueError):
        LearningConfig(hold_patterns=-0.1)


def test_error_magnitude_sets_the_network_scaling_of_e():
    result = learn_growing_batch(LearningConfig(episodes=1, error_magnitude=10.0,
                                                nfq=NFQConfig(epochs=2)))
    assert result.controller.q.input_scale[2] == pytest.approx(0.1)
    assert result.controller.q.input_scale[3] == pytest.approx(1 / 50.0)
    with pytest.raises(ValueError, match="error_magnitude"):
        LearningConfig(error_magnitude=0.0)


def test_motor_command_writes_report_metrics_figures_controller_and_log(tmp_path):
    result = CliRunner().invoke(app, [
        "motor", "--out", str(tmp_path), "--episodes", "4", "--epochs", "20",
        "--relabel", "1", "--curve-seeds", "2", "--eval-tasks", "3", "--hidden", "6,5",
        "--relabel-near", "0.25", "--inband-cost", "0.5", "--average-last", "2"])
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["learning"]["nfq"]["hidden"] == [6, 5]
    assert config["learning"]["relabel_near_fraction"] == 0.25
    assert config["learning"]["task"]["target_fraction"] == default_learning().task.target_fraction
    assert config["learning"]["task"]["inband_cost"] == 0.5
    assert config["learning"]["average_last"] == 2
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["transitions"] == 400
    for key in ("interaction_seconds", "training_seconds"):
        assert metrics[key] > 0
    for load in ("air", "floor", "heavy"):
        m = metrics["controllers"]["nfq"][load]
        for key in ("optimality_ratio", "settled_fraction", "steps_outside_band",
                    "bound_steps_outside_band"):
            assert key in m
        assert m["bound_steps_outside_band"] <= m["steps_outside_band"]
    assert len(metrics["learning_curve"]["optimality_ratio"]) == 2
    for name in ("fig5_early_learning.png", "fig6_wide_range.png", "fig7_8_setpoints.png",
                 "learning_curve.png", "free_controller_under_load.png", "report.md",
                 "controller.npz", "config.json"):
        assert (tmp_path / name).exists(), name
    NFQController.load(tmp_path / "controller.npz")
    assert len(read_log(tmp_path / "transitions.parquet")) == 400
    report = (tmp_path / "report.md").read_text()
    assert "5-6-5-1 sigmoid, the controller averaging the last 2" in report
    assert "c * 0.5 * (E / band)^2 inside" in report


def test_motor_command_rejects_an_unknown_load(tmp_path):
    result = CliRunner().invoke(app, ["motor", "--out", str(tmp_path), "--load", "moon"])
    assert result.exit_code != 0


@pytest.mark.parametrize("hidden", ["ten", "10,0", ""])
def test_motor_command_rejects_bad_hidden_widths(tmp_path, hidden):
    result = CliRunner().invoke(app, ["motor", "--out", str(tmp_path), "--hidden", hidden])
    assert result.exit_code != 0
    assert "--hidden" in result.output


def test_low_target_share_draws_episode_targets_near_zero():
    config = LearningConfig(episodes=3, low_target_share=1.0, nfq=NFQConfig(epochs=2))
    result = learn_growing_batch(config)
    states = result.transitions.states
    targets = states[:, 2] + states[:, 3]  # E + w
    limit = config.task.target_fraction * config.task.reachable_speed
    assert np.abs(targets).max() <= 0.2 * limit + 1e-9
    uniform = learn_growing_batch(LearningConfig(episodes=3, nfq=NFQConfig(epochs=2)))
    assert np.abs(uniform.transitions.states[:, 2] + uniform.transitions.states[:, 3]).max() \
        > 0.2 * limit
    with pytest.raises(ValueError, match="low_target_share"):
        LearningConfig(low_target_share=1.5)


def test_average_last_averages_the_newest_q_functions_and_leaves_collection_alone():
    config = LearningConfig(episodes=6, nfq=NFQConfig(epochs=5, hidden=(4, 3)), seed=2)
    plain = learn_growing_batch(config)
    averaged = learn_growing_batch(dataclasses.replace(config, average_last=2))
    np.testing.assert_array_equal(averaged.transitions.states, plain.transitions.states)
    states = plain.transitions.states[:200]
    qs = [q for _, q in plain.snapshots]
    np.testing.assert_allclose(averaged.controller.q(states),
                               (qs[-1](states) + qs[-2](states)) / 2, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(averaged.snapshots[0][1](states), qs[0](states), rtol=1e-12)
    with pytest.raises(ValueError, match="average_last"):
        LearningConfig(average_last=0)
