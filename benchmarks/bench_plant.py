"""Benchmark: DC-motor simulator throughput (plant cycles per second).

Run: ``.venv/bin/python -m benchmarks.bench_plant``

Measures motor-cycles per second for 1 motor and for 1 000 motors stepped at once, and the wall
time of simulating the paper's robot data collection volume (22 500 motor transitions =
7 500 cycles of 3 motors) with 3 independent motors.

Design notes:
- The kernel is one numba-compiled scalar loop over motors and sub-steps. A NumPy-vectorised
  sub-step loop would need ~35 array operations per 1 ms sub-step (1 000+ per cycle), so its
  per-call overhead alone (~1 us each) would cap one motor near 1 000 cycles/s.
- numba ``parallel=True`` with ``prange`` over motors was measured slower at 1 000 motors
  (293 000 vs 340 000 motor-cycles/s in one run; thread start-up every cycle) and was removed.
"""

from __future__ import annotations

import time

import numpy as np

from nfqdrive.plants.dc_motor import DCMotor


def motor_cycles_per_second(n_motors: int, cycles: int, repeats: int = 3) -> float:
    """Best-of-``repeats`` throughput in motor-cycles per second."""
    motor = DCMotor(n_motors=n_motors, load="floor")
    motor.reset(seed=0)
    rng = np.random.default_rng(0)
    inputs = rng.uniform(-1.0, 1.0, size=(cycles, n_motors))
    motor.step(inputs[0])  # compile / warm caches outside the timing
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for u in inputs:
            motor.step(u)
        best = min(best, time.perf_counter() - start)
    return n_motors * cycles / best


def collection_seconds() -> float:
    """Wall time to simulate 7 500 cycles of 3 motors (the paper's 22 500 transitions)."""
    motor = DCMotor(n_motors=3, load="floor")
    motor.reset(seed=0)
    u = np.zeros(3)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(7500):
        u = np.clip(u + rng.choice([-0.3, -0.1, -0.01, 0.0, 0.01, 0.1, 0.3], size=3), -1, 1)
        motor.step(u)
    return time.perf_counter() - start


def main() -> dict[str, float]:
    results = {
        "motor_cycles_per_s_1": motor_cycles_per_second(1, 5000),
        "motor_cycles_per_s_1000": motor_cycles_per_second(1000, 300),
        "collection_22500_transitions_s": collection_seconds(),
    }
    print("DC-motor simulator (33 ms cycle, 33 sub-steps of 1 ms)")
    print(f"  1 motor      : {results['motor_cycles_per_s_1']:12,.0f} motor-cycles/s")
    print(f"  1 000 motors : {results['motor_cycles_per_s_1000']:12,.0f} motor-cycles/s "
          "(goal >= 300 000)")
    print(f"  22 500 transitions (7 500 cycles x 3 motors): "
          f"{results['collection_22500_transitions_s']:.2f} s")
    return results


if __name__ == "__main__":
    main()
