"""K NFQ networks in one batched pass (``fit_many``) against one separate ``fit``, side by side.

Run: ``PYTHONPATH=src .venv/bin/python -m benchmarks.bench_batched`` (``--reps N`` repetitions,
best and median reported; ``--sizes 60000 30000`` pattern counts; ``--members 5``;
``--explore`` adds the alternatives below). Run it on a quiet machine and read the ratios:
every variant is timed in the same process, repetitions interleaved, so a load spike hits
every variant alike.

The workload is the motor learning's NFQ call (section III, ``nfqdrive motor``): the recipe's
sigmoid network (5-20-20-1: 4 state variables + the action dU), 7 actions, 300 Rprop epochs per
iteration, 2 iterations per call, each member warm-started from its own Q-function and
trained on its own pattern set of the same size (the learning curve's seeds each collect
their own data): about 6 000 transitions x 10 (the recorded ones plus 9 relabelled copies) =
60 000 patterns at the end of learning, 30 000 half way. Timed per variant: one whole call
(pattern sets, targets from every member's Q_k, training). Before timing, the batched
members are checked to be bitwise their separate fits.

Variants: one separate ``fit`` with 1 thread (its default; the learning curve today runs its
seeds one after another like this) and with 2; ``fit_many`` over K members with 1 and 2
threads. The goal is K = 5 batched in <= 2x the wall time of one member.

``--explore`` also times, for K members: torch's own OpenMP threads instead of the trainer's
pattern split (``RpropTrainer._SPLIT_PATTERNS = False``); the whole chunk range as one block
(no scratch reuse: every member's activations kept for every pattern, as a plain batched
trainer would); and every weight gradient in the dW orientation (none transposed).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
from collections.abc import Callable, Iterator

import numpy as np

from nfqdrive.learning import Recipe
from nfqdrive.nfq import NFQConfig, QFunction, RpropTrainer, Transitions, fit, fit_many

ACTIONS = np.array([-0.3, -0.1, -0.01, 0.0, 0.01, 0.1, 0.3])
HIDDEN = Recipe().nfq.hidden  # nfqdrive motor's network
CONFIG = NFQConfig(hidden=HIDDEN)  # epochs 300 (the default)
ITERATIONS = 2  # Recipe.iterations_per_fit: iterations per NFQ call


def pattern_set(n: int, seed: int) -> Transitions:
    """Motor-like transitions: (current A, u, error rad/s, speed rad/s), costs of eq. (2) with
    the step cost 0.01 outside a band and a small in-band shaping."""
    rng = np.random.default_rng(seed)
    s = np.column_stack([rng.normal(0, 0.5, n), rng.uniform(-1, 1, n), rng.normal(0, 30, n),
                         rng.uniform(-100, 100, n)])
    a = rng.integers(len(ACTIONS), size=n)
    nxt = s + np.column_stack([rng.normal(0, 0.05, n), ACTIONS[a], rng.normal(0, 3, n),
                               rng.normal(0, 3, n)])
    nxt[:, 1] = np.clip(nxt[:, 1], -1, 1)
    error = np.abs(nxt[:, 2])
    costs = np.where(error < 5.0, 0.01 * 0.95 * (error / 5.0) ** 2, 0.01)
    return Transitions(s, a, costs, nxt, np.zeros(n, bool))


def warm_start(t: Transitions, seed: int) -> QFunction:
    """A start Q-function like the previous NFQ call's (a few epochs, so the call's targets
    bootstrap from a trained-looking net)."""
    return fit(t, ACTIONS, NFQConfig(hidden=HIDDEN, epochs=20, seed=seed), 1)


@contextlib.contextmanager
def patched(obj: object, **attrs: object) -> Iterator[None]:
    old = {name: getattr(obj, name) for name in attrs}
    for name, value in attrs.items():
        setattr(obj, name, value)
    try:
        yield
    finally:
        for name, value in old.items():
            setattr(obj, name, value)


def variants(n: int, members: int, explore: bool) -> dict[str, Callable[[], object]]:
    sets = [pattern_set(n, seed) for seed in range(members)]
    starts = [warm_start(t, seed) for seed, t in enumerate(sets)]
    configs = [NFQConfig(hidden=HIDDEN, seed=seed) for seed in range(members)]

    def separate(threads: int) -> Callable[[], object]:
        return lambda: fit(sets[0], ACTIONS, configs[0], ITERATIONS, q=starts[0],
                           threads=threads)

    def batched(threads: int, **trainer: object) -> Callable[[], object]:
        def run() -> object:
            with patched(RpropTrainer, **trainer):
                return fit_many(sets, ACTIONS, configs, ITERATIONS, q=starts, threads=threads)

        return run

    runs = {
        "one separate fit, 1 thread (fit's default)": separate(1),
        "one separate fit, 2 threads": separate(2),
        f"fit_many, K = {members}, 1 thread": batched(1),
        f"fit_many, K = {members}, 2 threads": batched(2),
    }
    if explore:
        runs[f"fit_many, K = {members}, 2 OpenMP threads (no pattern split)"] = batched(
            2, _SPLIT_PATTERNS=False)
        runs[f"fit_many, K = {members}, 2 threads, one block (no scratch reuse)"] = batched(
            2, _BLOCK_BYTES=2**62)
        runs[f"fit_many, K = {members}, 2 threads, no transposed gradients"] = batched(
            2, _TRANSPOSE_GRADIENTS=False)
    return runs


def check_bitwise(n: int, members: int) -> bool:
    """The batched members equal their separate fits (a shortened call: 10 epochs)."""
    sets = [pattern_set(n, seed) for seed in range(members)]
    configs = [NFQConfig(hidden=(20, 20), epochs=10, seed=seed) for seed in range(members)]
    many = fit_many(sets, ACTIONS, configs, ITERATIONS, threads=2)
    for t, cfg, q in zip(sets, configs, many, strict=True):
        alone = fit(t, ACTIONS, cfg, ITERATIONS)
        for (wa, ba), (wb, bb) in zip(q.layers, alone.layers, strict=True):
            if not (np.array_equal(wa, wb) and np.array_equal(ba, bb)):
                return False
    return True


def timed(runs: dict[str, Callable[[], object]], reps: int) -> dict[str, list[float]]:
    """Interleave repetitions so a load spike hits every variant alike."""
    times: dict[str, list[float]] = {name: [] for name in runs}
    for run in runs.values():  # warm-up (thread pools, first-touch allocation)
        run()
    for _ in range(reps):
        for name, run in runs.items():
            t0 = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - t0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--members", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[60_000, 30_000],
                        help="patterns per member and NFQ call")
    parser.add_argument("--explore", action="store_true", help="also time the alternatives")
    args = parser.parse_args()
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 120))
    console.print(f"batched members bitwise equal to their separate fits: "
                  f"{'yes' if check_bitwise(9000, 3) else 'NO'}")
    for n in args.sizes:
        times = timed(variants(n, args.members, args.explore), args.reps)
        one = min(next(iter(times.values())))
        table = Table(title=f"one NFQ call: {ITERATIONS} iterations x {CONFIG.epochs} epochs x "
                            f"{n} patterns, 5-20-20-1 sigmoid (best and median of {args.reps})")
        for col in ("variant", "best s", "median s", "vs one fit (1 thread)", "per member"):
            table.add_column(col, justify="left" if col == "variant" else "right")
        for name, ts in times.items():
            k = args.members if name.startswith("fit_many") else 1
            table.add_row(name, f"{min(ts):.2f}", f"{statistics.median(ts):.2f}",
                          f"{min(ts) / one:.2f}x", f"{min(ts) / k:.2f} s")
        console.print(table)
    console.print(f"load average after the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} "
                  "cores")


if __name__ == "__main__":
    main()
