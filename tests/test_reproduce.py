"""Tests for `nfqdrive reproduce`: every part runs and the report sets claims beside figures."""

import json

from nfqdrive.experiments.learning import LearningConfig
from nfqdrive.experiments.motor import MotorExperimentConfig
from nfqdrive.experiments.reproduce import run_reproduce
from nfqdrive.experiments.robot import RobotExperimentConfig
from nfqdrive.nfq import NFQConfig

TINY_LEARNING = LearningConfig(episodes=2, relabel_targets=1, nfq=NFQConfig(epochs=10))


def test_reproduce_writes_every_part_and_a_claims_table(tmp_path):
    motor = MotorExperimentConfig(learning=TINY_LEARNING, eval_tasks=2, curve_seeds=0)
    robot = RobotExperimentConfig(
        episodes=2, episode_cycles=20, iterations=1, nfq=NFQConfig(epochs=10),
        compare_collections=False, eval_chains=1, eval_commands=2, eval_cycles=20,
        fig10_cycles=20, pid_budget=4, pid_tasks_per_load=2, free_motor=TINY_LEARNING)
    summary = run_reproduce(tmp_path, motor=motor, robot=robot, pid_budget=4, pid_tasks=2)
    for part in ("fig4/curve.png", "motor/report.md", "pid/fig9.png", "robot/fig10.png",
                 "report.md", "summary.json"):
        assert (tmp_path / part).exists(), part
    claims = [row["claim"] for row in summary["claims"]]
    assert any(c.startswith("Fig. 4") for c in claims)
    assert any(c.startswith("Fig. 9") for c in claims)
    assert sum(c.startswith("Sec. IV") for c in claims) == 2
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["timings_s"]["total"] >= saved["timings_s"]["motor"] > 0
    report = (tmp_path / "report.md").read_text()
    assert "| claim | paper | nfqdrive |" in report
    motor_metrics = json.loads((tmp_path / "motor" / "metrics.json").read_text())
    assert f"{motor_metrics['transitions']} transitions" in report
