"""Section IV experiment: command outputs, collection log, fig. 10 targets, level driving."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.data import TransitionLog, read_log
from nfqdrive.experiments import robot as robot_exp
from nfqdrive.experiments.learning import LearningConfig
from nfqdrive.experiments.robot import (
    FIG10_COMMANDS,
    RandomLevelDriver,
    RobotExperimentConfig,
    collect_random,
    evaluation_chains,
    fit_to_wheels,
)
from nfqdrive.nfq import NFQConfig
from nfqdrive.plants.omni_robot import RobotParams, geometry_matrix, wheel_speeds
from nfqdrive.plants.protocol import Reading

TINY = RobotExperimentConfig(
    episodes=2, episode_cycles=20, iterations=2, nfq=NFQConfig(epochs=20), relabel_targets=1,
    eval_chains=1, eval_commands=2, eval_cycles=20, fig10_cycles=20, pid_budget=20,
    pid_tasks_per_load=2, free_motor=LearningConfig(load="air", episodes=2,
                                                    nfq=NFQConfig(epochs=20)))

REQUIRED = ("transitions", "interaction_seconds", "training_seconds", "nfq_iterations")
PER_CONTROLLER = ("optimality_ratio", "settled_fraction", "body_speed_rmse")


def test_command_writes_every_file_with_the_required_keys(tmp_path, monkeypatch):
    monkeypatch.setattr(robot_exp, "_cli_config", lambda: TINY)
    app = typer.Typer()
    robot_exp.register(app)

    @app.command("noop")
    def noop() -> None:  # a second command, so typer keeps "robot" as a subcommand
        pass

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["robot", "--out", str(out), "--seed", "3"])
    assert result.exit_code == 0, result.output
    for name in ("report.md", "fig10.png", "controller.npz", "config.json", "metrics.json"):
        assert (out / name).is_file(), name
    assert (out / "transitions.parquet").is_dir()
    metrics = json.loads((out / "metrics.json").read_text())
    for key in REQUIRED:
        assert key in metrics
    assert metrics["transitions"] == TINY.transitions
    assert metrics["nfq_iterations"] == TINY.iterations
    assert metrics["interaction_seconds"] == pytest.approx(2 * 20 * 0.033)
    for name in ("nfq_robot", "nfq_free_motor", "pid_joint", "bound"):
        for key in PER_CONTROLLER:
            assert key in metrics[name], (name, key)
    for name in ("nfq_robot", "nfq_free_motor", "pid_joint"):
        assert set(metrics[name]["body_speed_rmse"]) == {"vx", "vy", "omega"}
        assert 0.0 <= metrics[name]["settled_fraction"] <= 1.0
    assert set(metrics["collection_comparison"]) == {"levels", "delta_u", "mixed"}
    # the bound is the search's (or the model reference's) achieved count, never above either
    reference = metrics["controllers"]["model_reference"]
    bound = metrics["bound"]
    assert bound["achieved"] and not bound["approximation"]
    assert bound["steps_outside_band"] <= reference["steps_outside_band"]
    assert bound["steps_outside_band"] <= bound["search_steps_outside_band"]
    assert set(bound["decoupled_dp"]) == set(TINY.reference_loads)
    for name in ("nfq_robot", "nfq_free_motor", "pid_joint"):
        assert metrics[name]["ratio_to_model_reference"] == pytest.approx(
            metrics[name]["steps_outside_band"] / reference["steps_outside_band"])
        assert metrics[name]["optimality_ratio"] == pytest.approx(
            metrics[name]["steps_outside_band"] / bound["steps_outside_band"])
    report = (out / "report.md").read_text()
    assert "Model reference" in report and "rollout search" in report
    assert json.loads((out / "config.json").read_text())["seed"] == 3
    assert len(read_log(out / "transitions.parquet")) == TINY.transitions


def test_free_controller_file_is_used(tmp_path):
    from nfqdrive.control.nfq_controller import NFQController, untrained_q

    path = tmp_path / "free.npz"
    NFQController(untrained_q(SpeedTask(), seed=5), SpeedTask()).save(path)
    config = dataclasses.replace(TINY, compare_collections=False, reference_loads=())
    metrics = robot_exp.run_robot_experiment(tmp_path / "run", config, free_controller=path)
    assert metrics["baselines"]["nfq_free_motor"]["source"] == f"file {path}"


def test_collection_logs_three_wheels_per_cycle_as_it_goes(tmp_path):
    task = SpeedTask(SpeedTaskConfig(reachable_speed=90.0))
    config = dataclasses.replace(TINY, episodes=3, episode_cycles=15, collection="delta_u")
    path = tmp_path / "log.parquet"
    seen = []
    with TransitionLog(path, ["current", "u", "error", "speed"], task.action_values,
                       mode="w") as log:

        def after_episode(episode: int, total: int) -> None:
            log.flush()
            seen.append(len(read_log(path)))

        data = collect_random("delta_u", task, config, log=log,
                              rng=np.random.default_rng(0), progress=after_episode)
    assert seen == [45 * (k + 1) for k in range(3)]
    loaded = read_log(path)
    motor, episode, step = (loaded.column(c) for c in ("motor", "episode", "step"))
    keys = episode * 1000 + step
    assert len(loaded) == len(data) == 3 * 15 * 3
    for key in np.unique(keys):
        assert sorted(motor[keys == key].tolist()) == [0, 1, 2]
    np.testing.assert_allclose(loaded.to_transitions().states, data.states)


def test_fig10_targets_follow_the_inverse_kinematics():
    config = RobotExperimentConfig(eval_chains=1, eval_commands=2)
    params = RobotParams()
    fig10 = evaluation_chains(config, 80.0, params)[0]
    targets = fig10.wheel_targets(params)
    h, r = geometry_matrix(params), params.wheel_radius
    # forward 0.5 m/s: wheels 1 and 2 at +-cos(30 deg) v / r, the rear wheel still
    np.testing.assert_allclose(targets[0], h @ np.array([0.0, 0.5, 0.0]) / r)
    np.testing.assert_allclose(targets[0], [0.5 * np.cos(np.pi / 6) / r,
                                            -0.5 * np.cos(np.pi / 6) / r, 0.0], atol=1e-12)
    # rotation 2 rad/s: every wheel at L w / r
    np.testing.assert_allclose(targets[1], np.full(3, params.wheel_distance * 2.0 / r))
    np.testing.assert_allclose(fig10.twists, np.array(FIG10_COMMANDS))


def test_evaluation_commands_stay_within_the_wheel_limit():
    config = RobotExperimentConfig(eval_chains=3, eval_commands=6)
    chains = evaluation_chains(config, 60.0)[1:]
    for chain in chains:
        assert np.abs(chain.wheel_targets()).max() <= 60.0 + 1e-9
    # far too fast a command is scaled along its direction onto the limit
    fast = fit_to_wheels([[0.0, 10.0, 5.0]], 60.0)[0]
    assert np.abs(wheel_speeds(fast)).max() == pytest.approx(60.0)
    assert fast[2] / fast[1] == pytest.approx(0.5)


def test_level_driving_logs_only_the_actions_it_applied():
    task = SpeedTask()
    driver = RandomLevelDriver(task, rng=np.random.default_rng(1), hold=(2, 6))
    driver.reset(np.zeros(3))
    reading = Reading(current=np.zeros(3), speed=np.zeros(3))
    previous = driver.u.copy()
    holds = 0
    big = 0
    for _ in range(600):
        u = driver(reading, np.zeros(3))
        actions = driver.last_actions
        assert np.all((actions >= 0) & (actions < task.n_actions))
        np.testing.assert_allclose(u, np.clip(previous + task.action_values[actions], -1, 1))
        holds += int((task.action_values[actions] == 0.0).sum())
        big += int((np.abs(task.action_values[actions]) == 0.3).sum())
        previous = u
    assert holds > 600  # levels are held ...
    assert big > 100  # ... and reached with large steps


def test_level_driving_collection_has_valid_actions_only():
    task = SpeedTask(SpeedTaskConfig(reachable_speed=90.0))
    config = dataclasses.replace(TINY, episodes=2, episode_cycles=40)
    data = collect_random("levels", task, config, rng=np.random.default_rng(2))
    assert data.actions.min() >= 0 and data.actions.max() < task.n_actions
    # the next state's U is the state's U moved by the logged action
    np.testing.assert_allclose(
        data.next_states[:, 1],
        np.clip(data.states[:, 1] + task.action_values[data.actions], -1.0, 1.0))


@pytest.mark.parametrize("change", [
    {"episodes": 0}, {"iterations": 0}, {"collection": "gaussian"}, {"level_hold": (5, 2)},
    {"relabel_targets": -1}, {"relabel_near_fraction": 1.5}, {"wheel_fraction": 1.5},
    {"bound_load": "moon"},
    {"reference_loads": ("air", "ice")},
    {"hold_cycles": 0}, {"max_speed": 0.0}, {"episode_cycles": 2.5},
    {"bound_search": {"horizon": 5}},
])
def test_bad_config_errors(change):
    with pytest.raises(ValueError):
        RobotExperimentConfig(**change)


def test_bad_level_driver_errors():
    with pytest.raises(ValueError):
        RandomLevelDriver(SpeedTask(), rng=np.random.default_rng(0), hold=(0, 3))
    no_hold = SpeedTask(SpeedTaskConfig(action_values=(-0.1, 0.1)))
    with pytest.raises(ValueError):
        RandomLevelDriver(no_hold, rng=np.random.default_rng(0))
