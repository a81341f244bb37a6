"""Run every benchmark one after the other (``make bench``); never in parallel: 2 cores.

The runtime benchmark runs its full 10 000-cycle (5.5 min) measurement; pass
``--quick`` for 1 500 cycles. The learning experiments that take longer (``own_motor``,
``any_motor``, ``peers``, ``data_efficiency``) run on their own (docs/benchmarks.md).
"""

from __future__ import annotations

import subprocess
import sys

BENCHMARKS = ["bench_plant", "bench_robot", "bench_nfq", "bench_batched", "bench_export",
              "bench_drivers", "bench_runtime", "bench_sweep"]


def main() -> int:
    quick = "--quick" in sys.argv[1:]
    failed = []
    for name in BENCHMARKS:
        print(f"\n=== benchmarks.{name}", flush=True)
        args = [sys.executable, "-m", f"benchmarks.{name}"]
        if name == "bench_runtime" and quick:
            args += ["--cycles", "1500"]
        if subprocess.call(args) != 0:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
