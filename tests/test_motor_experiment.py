"""Tests for the section III experiment and ``nfqdrive motor``."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from nfqdrive.cli import app
from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.data import read_log
from nfqdrive.experiments.motor import run_motor_experiment
from nfqdrive.learning import Recipe


def test_motor_command_writes_report_metrics_figures_controller_and_log(tmp_path):
    config = tmp_path / "recipe.json"
    config.write_text(json.dumps({"episodes": 4, "relabel_targets": 1, "average_last": 2,
                                  "relabel_near_fraction": 0.25, "inband_cost": 0.5,
                                  "nfq": {"epochs": 20, "hidden": [6, 5]}}))
    out = tmp_path / "motor"
    result = CliRunner().invoke(app, ["motor", "--out", str(out), "--config", str(config),
                                      "--curve-seeds", "2", "--eval-tasks", "3"])
    assert result.exit_code == 0, result.output
    saved = json.loads((out / "config.json").read_text())
    recipe = Recipe.from_dict(saved["recipe"])
    assert recipe.nfq.hidden == (6, 5) and recipe.relabel_near_fraction == 0.25
    assert recipe.target_fraction == Recipe().target_fraction  # the rest stays the default
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0 < metrics["identification"]["seconds"] < 3.3
    assert metrics["transitions"] == 400  # 4 episodes' budget, the identification included
    for key in ("interaction_seconds", "training_seconds"):
        assert metrics[key] > 0
    for load in ("air", "floor", "heavy"):
        m = metrics["controllers"]["nfq"][load]
        for key in ("optimality_ratio", "settled_fraction", "steps_outside_band",
                    "reference_steps_outside_band", "mean_shortfall"):
            assert key in m
        assert m["reference"] == "bound"
        assert m["reference_steps_outside_band"] <= m["steps_outside_band"]
    assert len(metrics["learning_curve"]["optimality_ratio"]) == 2
    for name in ("fig5_early_learning.png", "fig6_wide_range.png", "fig7_8_setpoints.png",
                 "learning_curve.png", "free_controller_under_load.png", "report.md",
                 "controller.npz", "config.json"):
        assert (out / name).exists(), name
    NFQController.load(out / "controller.npz")
    log = read_log(out / "transitions.parquet")
    assert len(log) == metrics["transitions"] and log.metadata["task"]["inband_cost"] == 0.5
    report = (out / "report.md").read_text()
    assert ("5-6-5-1 sigmoid over (current, u, error, speed, dU), the controller averaging "
            "the last 2") in report
    assert "c * 0.5 * (E / band)^2 inside" in report


def test_motor_command_rejects_an_unknown_load_and_a_bad_config(tmp_path):
    result = CliRunner().invoke(app, ["motor", "--out", str(tmp_path), "--load", "moon"])
    assert result.exit_code == 2 and "--load" in result.output
    bad = tmp_path / "bad.json"
    bad.write_text('{"hidden": [10, 10]}')
    result = CliRunner().invoke(app, ["motor", "--out", str(tmp_path), "--config", str(bad)])
    assert result.exit_code == 2 and "unknown recipe field" in result.output


def test_a_short_run_on_another_preset_beats_the_untrained_network(tmp_path):
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.experiments.motor import MotorExperimentConfig, bench, setup
    from nfqdrive.learning.patterns import start_network
    from nfqdrive.nfq import NFQConfig

    # 20 episodes: at 12 the outcome is a draw over seeds (1.4 to 14 against 21.6 untrained)
    recipe = Recipe(episodes=20, relabel_targets=4, average_last=1,
                    nfq=NFQConfig(hidden=(10, 10), epochs=300))
    config = MotorExperimentConfig(recipe=recipe, motor="faulhaber-2342-24cr",
                                   loads=("nominal",), eval_tasks=8, curve_seeds=0)
    metrics = run_motor_experiment(tmp_path, config)
    s = setup(config)
    assert metrics["band_rad_s"] == s.task.band < 3.0  # 57 rad/s / 24: not the Tribot's 5
    learned = NFQController.load(tmp_path / "controller.npz")
    untrained = NFQController(start_network(learned.task, recipe, 0,
                                            1.0 / learned.q.input_scale), learned.task)
    nominal = bench(s.params.load("nominal"), config, s)
    ratio = metrics["controllers"]["nfq"]["nominal"]["optimality_ratio"]
    assert ratio < 0.5 * nominal.score(untrained)[0]["optimality_ratio"]


def test_pooled_loads_learn_one_network_and_are_scored_on_a_held_out_load(tmp_path):
    from nfqdrive.experiments.motor import MotorExperimentConfig, setup
    from nfqdrive.nfq import NFQConfig

    recipe = Recipe(episodes=6, relabel_targets=1, offline_iterations=4,
                    nfq=NFQConfig(hidden=(6, 5), epochs=10))
    config = MotorExperimentConfig(recipe=recipe, loads=("air", "floor", "heavy"),
                                   eval_tasks=3, curve_seeds=0)
    s = setup(config)
    assert s.recipe.episodes == 3  # 1.5 x 6 episodes spread over three loads
    assert s.recipe.final_networks == 2  # pooled: two networks fitted afresh at the end
    assert setup(MotorExperimentConfig(loads=("floor",))).recipe.final_networks == 0
    more = Recipe(final_networks=3)
    assert setup(MotorExperimentConfig(recipe=more, loads=config.loads)).recipe.final_networks == 3
    with pytest.raises(ValueError, match="pooled_final_networks"):
        MotorExperimentConfig(pooled_final_networks=-1)
    assert s.task.load_signal == "load_estimate"  # the current alone cannot tell the loads apart
    assert setup(MotorExperimentConfig(loads=("floor",))).task.load_signal == "current"
    metrics = run_motor_experiment(tmp_path, config)
    scored = set(metrics["controllers"]["nfq"])
    assert {"air", "floor", "heavy", "floor-heavy"} == scored  # the held-out load
    assert metrics["trained_on"] == "air+floor+heavy"
    log = read_log(tmp_path / "transitions.parquet")
    assert set(log.column("motor")) == {0, 1, 2}  # one motor per load, one network
    assert log.state_names[0] == "load_estimate"
    assert "sigmoid over (load_estimate, u, error, speed, dU)" in (
        tmp_path / "report.md").read_text()
    learned = NFQController.load(tmp_path / "controller.npz").task.config
    estimates = metrics["identification"]["load_estimates_a_per_rad_s"]
    assert learned.load_signal == "load_estimate"
    # the free wheel's inertia is a fraction of a loaded wheel's; the prior is their mean
    assert estimates[0] < 0.2 * min(estimates[1:])
    assert learned.load_prior == pytest.approx(np.mean(estimates))


def test_the_learning_curve_seeds_learned_in_a_second_process_equal_their_own_runs(tmp_path):
    from nfqdrive.experiments.motor import MotorExperimentConfig, curve_scores
    from nfqdrive.nfq import NFQConfig

    recipe = Recipe(episodes=4, relabel_targets=1, average_last=2,
                    nfq=NFQConfig(hidden=(6, 5), epochs=20))
    config = MotorExperimentConfig(recipe=recipe, eval_tasks=2, curve_seeds=3,
                                   eval_loads=("air",))
    curve = run_motor_experiment(tmp_path, config)["learning_curve"]
    alone = curve_scores(config, [0, 2], {})  # in this process, seed 0 not the main run's
    for seed in (0, 2):
        assert curve["optimality_ratio"][seed] == alone[seed]["optimality_ratio"]
        assert curve["settled_fraction"][seed] == alone[seed]["settled_fraction"]
    assert len(curve["optimality_ratio"]) == 3 and curve["transitions"] == alone[0]["transitions"]
