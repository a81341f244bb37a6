"""Section III learning settings compared over seeds (the README's "measured settings").

Run: ``.venv/bin/python -m benchmarks.learning_sweep '{"relabel_targets": 9}' '{}' 5``

Arguments: a JSON dict of ``LearningConfig`` fields (a ``"task"`` entry holds
``SpeedTaskConfig`` fields to change), a JSON dict of ``NFQConfig`` fields, and the seeds
(``5``: seeds 0-4; ``5:10``: seeds 5-9). Learning and evaluation follow ``nfqdrive motor``
exactly (its learning curve): the training targets span the load's reachable speed
(``task.target_fraction`` of it), and each seed's controllers are scored on the experiment's
evaluation set of the trained load (``make_task_set(load, 20, seed=1000)`` for ``air``,
sensor-noise seed 1000). Printed per seed: the optimality ratio and settled fraction of the
last three NFQ calls' controllers; then the median of the final ratios. With the same
settings as ``nfqdrive motor`` the final ratios are its learning curve's.

``--old-protocol [EVAL_SEED]`` as fourth (and fifth) argument reproduces the protocol the
README's settings tables were first measured with: training targets within +-0.9 x 110 rad/s
whatever the load, evaluation set ``make_task_set(load, 20, seed=EVAL_SEED)`` (default 100),
sensor-noise seed 1.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import SpeedTaskConfig
from nfqdrive.evaluation.bound import bound_for_tasks
from nfqdrive.evaluation.tasks import SteadyStateMap, make_task_set
from nfqdrive.experiments.learning import LearningConfig, learn_growing_batch
from nfqdrive.experiments.motor import (
    MotorExperimentConfig,
    evaluate_controller,
    evaluation_tasks,
)
from nfqdrive.nfq import NFQConfig
from nfqdrive.plants.dc_motor import MotorParams


def main(argv: list[str]) -> float:
    learning_kwargs = json.loads(argv[0]) if argv else {}
    nfq_kwargs = json.loads(argv[1]) if len(argv) > 1 else {}
    seeds = _seeds(argv[2]) if len(argv) > 2 else range(5)
    old_protocol = len(argv) > 3 and argv[3] == "--old-protocol"
    task = dataclasses.replace(SpeedTaskConfig(), **learning_kwargs.pop("task", {}))
    params = MotorParams()
    load = learning_kwargs.get("load", "air")
    experiment = MotorExperimentConfig()
    if old_protocol:
        eval_seed = int(argv[4]) if len(argv) > 4 else 100
        tasks, noise_seed = make_task_set(load, 20, seed=eval_seed), 1
    else:
        task = dataclasses.replace(task,
                                   reachable_speed=SteadyStateMap(load, params).reachable_speed)
        tasks, noise_seed = evaluation_tasks(load, experiment, params), experiment.eval_seed
    bound = bound_for_tasks(tasks, task.action_values, task.band, params)
    finals = []
    start = time.perf_counter()
    for seed in seeds:
        config = LearningConfig(nfq=NFQConfig(**nfq_kwargs), seed=seed, task=task,
                                **learning_kwargs)
        result = learn_growing_batch(config, params)
        row = []
        for _, q in result.snapshots[-3:]:
            summary, _ = evaluate_controller(NFQController(q, task), tasks, bound, task.band,
                                             noise_seed)
            row.append((round(summary["optimality_ratio"], 2), summary["settled_fraction"]))
        finals.append(row[-1][0])
        print(f"seed {seed}: (ratio, settled) of the last three NFQ calls {row}", flush=True)
    median = float(np.median(finals))
    print(f"median final optimality ratio {median:.2f} over {len(seeds)} seeds {finals} "
          f"({time.perf_counter() - start:.0f} s)")
    return median


def _seeds(arg: str) -> range:
    """``"5"``: seeds 0-4; ``"5:10"``: seeds 5-9."""
    first, _, last = arg.partition(":")
    return range(int(first), int(last)) if last else range(int(first))


if __name__ == "__main__":
    main(sys.argv[1:])
