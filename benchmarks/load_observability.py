"""Benchmark: can one network tell the Tribot's loads apart from the paper's state (I, U, E, w)?

Run: ``.venv/bin/python -m benchmarks.load_observability [--episodes 40] [--seed 0]``

The three loads (air, floor, heavy) run side by side, one motor each, under the same random
exploring driver (the one ``nfqdrive collect`` uses) for ``--episodes`` episodes of 100 cycles
with random targets. For every second decision, the load it came from is guessed by the majority of
its 15 nearest neighbours among the other decisions (features standardised), from:

- (U, w): where the drive is -- the loads visit different states (the free wheel holds speeds at
  small U that a loaded wheel does not);
- (I, U, w): the paper's state without the target. The armature equation
  ``L dI/dt = u V - R I - k w`` holds no load: the current follows from U and w on every load,
  so it can add nothing;
- (U, w) and (I, U, w), each with the speed change over the last cycle (dw, rad/s): the load
  is in ``J dw/dt = k I - load torque``, which needs two readings of the speed.

Prints one Markdown table (the share of decisions whose load is named right; chance 1/3).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from nfqdrive.control.drivers import RandomIntegratingController
from nfqdrive.control.task import SpeedTask
from nfqdrive.learning.collection import collect_episodes, episode_targets
from nfqdrive.plants.dc_motor import DCMotor

LOADS = ("air", "floor", "heavy")
NEIGHBOURS = 15


def decisions(episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Per load: rows (I [A], U, w [rad/s], dw [rad/s] of the cycle before), skipping each
    run's first decision (no cycle before it)."""
    plant = DCMotor(n_motors=len(LOADS), load=list(LOADS))
    task = SpeedTask()
    driver = RandomIntegratingController(task, rng=np.random.default_rng(seed + 1))
    targets = episode_targets(np.random.default_rng(seed + 2), episodes, len(LOADS), 95.0)
    runs, _ = collect_episodes(plant, driver, task, targets, 100, seed=seed)
    out: dict[str, list[np.ndarray]] = {name: [] for name in LOADS}
    for run in runs:
        u_held = np.vstack([run.u_before, run.u])  # the input held during the cycle before
        for m, name in enumerate(LOADS):
            speed, current = run.speed[:-1, m], run.current[:-1, m]
            rows = np.column_stack([current[1:], u_held[1:-1, m], speed[1:], np.diff(speed)])
            out[name].append(rows[np.all(np.isfinite(rows), axis=1)])
    return {name: np.vstack(parts) for name, parts in out.items()}


def nearest_neighbour_accuracy(data: dict[str, np.ndarray], columns: list[int]) -> float:
    """Share of the held half's decisions whose load the majority of their nearest
    neighbours in the other half names (chance: 1 / len(LOADS))."""
    reference = np.vstack([rows[::2][:, columns] for rows in data.values()])
    labels = np.concatenate([np.full(len(rows[::2]), k) for k, rows in enumerate(data.values())])
    scale = reference.std(axis=0)
    reference = reference / scale
    right = total = 0
    for k, rows in enumerate(data.values()):
        queries = rows[1::2][:, columns] / scale
        for chunk in np.array_split(queries, max(1, len(queries) // 500)):
            distance = ((chunk[:, None, :] - reference[None, :, :]) ** 2).sum(axis=2)
            nearest = np.argpartition(distance, NEIGHBOURS, axis=1)[:, :NEIGHBOURS]
            votes = np.apply_along_axis(np.bincount, 1, labels[nearest], minlength=len(LOADS))
            right += int(np.sum(votes.argmax(axis=1) == k))
            total += len(chunk)
    return right / total


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    data = decisions(args.episodes, args.seed)
    print("| features | loads told apart (nearest neighbours; chance 0.33) |")
    print("|---|---|")
    for label, columns in (("U, w", [1, 2]), ("I, U, w (the paper's state)", [0, 1, 2]),
                           ("U, w and dw of the last cycle", [1, 2, 3]),
                           ("I, U, w and dw of the last cycle", [0, 1, 2, 3])):
        print(f"| {label} | {nearest_neighbour_accuracy(data, columns):.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
