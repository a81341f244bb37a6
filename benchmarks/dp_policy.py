"""The bound's DP policy on its own drive: how close a controller gets to the bound.

Run: ``.venv/bin/python -m benchmarks.dp_policy``

For each load, ``DPPolicyController`` drives the 20-task set ``make_task_set(load, 20,
seed=1000)`` on the noise-free drive it plans with, and on the noisy drive (noise seed 1);
printed beside the bound's steps outside the band.
"""

from __future__ import annotations

import time

from nfqdrive.control.task import SpeedTask
from nfqdrive.evaluation.bound import bound_for_tasks
from nfqdrive.evaluation.dp_policy import DPPolicyController
from nfqdrive.evaluation.metrics import task_metrics
from nfqdrive.evaluation.rollout import rollout
from nfqdrive.evaluation.tasks import make_task_set
from nfqdrive.plants.dc_motor import MotorParams


def main() -> None:
    actions = SpeedTask().action_values
    ideal = MotorParams().noise_free().replace(latency_cycles=0)
    print("load    bound  dp-policy (noise-free)  dp-policy (noisy)  settled (noisy)  seconds")
    for load in ("air", "floor", "heavy"):
        tasks = make_task_set(load, 20, seed=1000)
        bound = int(bound_for_tasks(tasks, actions, 5.0).sum())
        start = time.perf_counter()
        clean = task_metrics(rollout(DPPolicyController(actions, 5.0, load), tasks,
                                     params=ideal), 5.0)
        noisy = task_metrics(rollout(DPPolicyController(actions, 5.0, load), tasks, seed=1),
                             5.0)
        print(f"{load:6s} {bound:6d} {int(clean.steps_outside_band.sum()):23d} "
              f"{int(noisy.steps_outside_band.sum()):18d} {noisy.settled.mean():16.2f} "
              f"{time.perf_counter() - start:8.1f}")


if __name__ == "__main__":
    main()
