"""Benchmark: omnidirectional robot simulator throughput (robot cycles per second).

Run: ``.venv/bin/python -m benchmarks.bench_robot``

Measures robot cycles per second (3 coupled motors, 33 sub-steps of 1 ms, contact solve per
sub-step) under two input streams: a new uniform random input every cycle (hard reversals,
the current limit, occasional slip) and a random walk of the paper's action set. Also the wall
time of the paper's robot data collection (50 episodes of 150 cycles = 7 500 cycles), goal
well under one second (>= 20 000 cycles/s).

Times are CPU time of this process (``time.process_time``), best of three: the machines are
shared, and wall time then measures the neighbours.
"""

from __future__ import annotations

import time

import numpy as np

from nfqdrive.plants.omni_robot import OmniRobot

_ACTIONS = np.array([-0.1, -0.01, 0.0, 0.01, 0.1])


def _inputs(kind: str, cycles: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "uniform":
        return rng.uniform(-1.0, 1.0, size=(cycles, 3))
    u = np.zeros(3)
    rows = np.empty((cycles, 3))
    for k in range(cycles):
        u = np.clip(u + rng.choice(_ACTIONS, size=3), -1.0, 1.0)
        rows[k] = u
    return rows


def robot_cycles_per_second(kind: str, cycles: int = 7500, repeats: int = 3) -> tuple[float,
                                                                                      float]:
    """Best-of-``repeats`` robot cycles per CPU second, and mean solver sweeps per sub-step."""
    robot = OmniRobot()
    inputs = _inputs(kind, cycles, np.random.default_rng(0))
    robot.reset(seed=0)
    robot.step(inputs[0])  # compile / warm caches outside the timing
    best = float("inf")
    sweeps = 0.0
    for _ in range(repeats):
        robot.reset(seed=0)
        start = time.process_time()
        for u in inputs:
            robot.step(u)
        best = min(best, time.process_time() - start)
    robot.reset(seed=0)
    for u in inputs[:500]:
        robot.step(u)
        sweeps += robot.solver_sweeps
    return cycles / best, sweeps / 500


def main() -> dict[str, float]:
    results: dict[str, float] = {}
    for kind in ("uniform", "walk"):
        rate, sweeps = robot_cycles_per_second(kind)
        results[f"robot_cycles_per_s_{kind}"] = rate
        results[f"solver_sweeps_{kind}"] = sweeps
    print("Omnidirectional robot simulator (3 motors, 33 ms cycle, 33 sub-steps of 1 ms)")
    for kind in ("uniform", "walk"):
        rate = results[f"robot_cycles_per_s_{kind}"]
        print(f"  {kind:8s}: {rate:10,.0f} robot-cycles/s (goal >= 20 000); 7 500 cycles "
              f"in {7500 / rate:.2f} s; {results[f'solver_sweeps_{kind}']:.1f} solver "
              "sweeps per sub-step")
    return results


if __name__ == "__main__":
    main()
