"""Tests for `nfqdrive reproduce`: every part runs and the report sets claims beside figures."""

import dataclasses
import json

from nfqdrive.experiments.motor import MotorExperimentConfig
from nfqdrive.experiments.reproduce import run_reproduce, update_readme
from nfqdrive.learning import Recipe
from nfqdrive.nfq import NFQConfig
from test_robot_experiment import TINY as TINY_ROBOT

TINY_RECIPE = Recipe(episodes=2, relabel_targets=1, nfq=NFQConfig(hidden=(6, 5), epochs=10))


def test_reproduce_writes_every_part_and_a_claims_table(tmp_path):
    motor = MotorExperimentConfig(recipe=TINY_RECIPE, eval_tasks=2, curve_seeds=0)
    robot = dataclasses.replace(TINY_ROBOT, pid_budget=4)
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
    table = (tmp_path / "results.md").read_text()
    assert "| experiment | controller | optimality ratio | settled |" in table
    assert f"{motor_metrics['transitions']} transitions" in table
    readme = tmp_path / "README.md"
    readme.write_text("front\n<!-- results:begin -->\nold\n<!-- results:end -->\nback\n")
    update_readme(readme, table)
    text = readme.read_text()
    assert "old" not in text and table in text and text.endswith("back\n")
