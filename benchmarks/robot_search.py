"""How the robot's bound moves when the rollout search looks harder (the README's section IV).

Run: ``.venv/bin/python -m benchmarks.robot_search [HORIZON,CANDIDATES ...]``
(default: ``1,1 10,3 20,3 10,4 30,3``; ``1,1`` is the base DP policy alone).

Drives the evaluation commands of ``nfqdrive robot`` (fig. 10 and the seeded chains, default
:class:`~nfqdrive.experiments.robot.RobotExperimentConfig`) on the noise-free robot with the
rollout search at each (look-ahead horizon in cycles, best actions per wheel) and prints the
steps outside the band per chain, their total and the wall time. A total that stops falling
as the search grows says the bound is near the robot's optimum; every total is achieved, so
the optimum is at most the smallest.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from nfqdrive.control.task import SpeedTaskConfig
from nfqdrive.evaluation.metrics import task_metrics
from nfqdrive.experiments.robot import RobotExperimentConfig, evaluation_chains, search_run
from nfqdrive.experiments.robot_search import RolloutSearchConfig
from nfqdrive.plants.omni_robot import RobotParams, reachable_speed


def main(argv: list[str]) -> dict[str, int]:
    settings = [tuple(int(v) for v in arg.split(",")) for arg in argv] or [
        (1, 1), (10, 3), (20, 3), (10, 4), (30, 3)]
    config = RobotExperimentConfig()
    params = RobotParams()
    limit = config.wheel_fraction * float(reachable_speed(params).min())
    chains = evaluation_chains(config, limit, params)
    task = SpeedTaskConfig()
    totals = {}
    for horizon, count in settings:
        search = RolloutSearchConfig(horizon=horizon, candidates_per_wheel=count)
        start = time.perf_counter()
        steps = [int(task_metrics(search_run(c, task, search, params).segments(),
                                  task.band).steps_outside_band.sum()) for c in chains]
        seconds = time.perf_counter() - start
        totals[f"{horizon},{count}"] = int(np.sum(steps))
        print(f"horizon {horizon:3d}, {count} per wheel ({count ** 3:3d} joint candidates): "
              f"steps outside the band {steps} total {int(np.sum(steps))} ({seconds:.0f} s)",
              flush=True)
    return totals


if __name__ == "__main__":
    main(sys.argv[1:])
