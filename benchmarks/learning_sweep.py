"""Section III learning settings compared over seeds (the README's "measured remedies").

Run: ``.venv/bin/python -m benchmarks.learning_sweep '{"relabel_targets": 9}' '{}' 4``

Arguments: a JSON dict of ``LearningConfig`` fields, a JSON dict of ``NFQConfig`` fields, the
number of seeds, and optionally the seed of the evaluation set (default 100; ``nfqdrive
motor`` evaluates the free wheel on seed 1000). For each seed it runs the growing-batch
learning on the free wheel and prints the optimality ratio and settled fraction of the last
three NFQ calls' controllers on the fixed evaluation set (20 tasks,
``make_task_set("air", 20, seed=...)``, noise seed 1), then the median of the final ratios.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.evaluation.bound import bound_for_tasks
from nfqdrive.evaluation.metrics import optimality_ratio, task_metrics
from nfqdrive.evaluation.rollout import rollout
from nfqdrive.evaluation.tasks import make_task_set
from nfqdrive.experiments.learning import LearningConfig, learn_growing_batch
from nfqdrive.nfq import NFQConfig


def main(argv: list[str]) -> float:
    learning_kwargs = json.loads(argv[0]) if argv else {}
    nfq_kwargs = json.loads(argv[1]) if len(argv) > 1 else {}
    seeds = int(argv[2]) if len(argv) > 2 else 4
    eval_seed = int(argv[3]) if len(argv) > 3 else 100
    load = learning_kwargs.get("load", "air")
    tasks = make_task_set(load, 20, seed=eval_seed)
    bound = None
    finals = []
    start = time.perf_counter()
    for seed in range(seeds):
        result = learn_growing_batch(LearningConfig(nfq=NFQConfig(**nfq_kwargs), seed=seed,
                                                    **learning_kwargs))
        if bound is None:
            bound = bound_for_tasks(tasks, result.controller.task.action_values, 5.0)
        row = []
        for _, q in result.snapshots[-3:]:
            metrics = task_metrics(rollout(NFQController(q), tasks, seed=1), 5.0)
            row.append((round(optimality_ratio(metrics.steps_outside_band, bound), 2),
                        float(metrics.settled.mean())))
        finals.append(row[-1][0])
        print(f"seed {seed}: (ratio, settled) of the last three NFQ calls {row}", flush=True)
    median = float(np.median(finals))
    print(f"median final optimality ratio {median:.2f} over {seeds} seeds {finals} "
          f"({time.perf_counter() - start:.0f} s)")
    return median


if __name__ == "__main__":
    main(sys.argv[1:])
