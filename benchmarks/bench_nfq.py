"""Speed of one NFQ iteration (300 full-batch Rprop epochs, 22 500 patterns, 5-10-10-1 sigmoid).

Run: ``PYTHONPATH=src .venv/bin/python -m benchmarks.bench_nfq`` (``--explore`` adds the
alternatives below, ``--reps N`` repetitions, best and median reported). Run it on a quiet
machine: on a busy one every multi-threaded torch op waits for a descheduled OpenMP thread and
the reference's figures blow up (the trainer's own threads suffer less, see
``benchmarks/bench_batched.py``, which also times K networks trained in one batch).

In one process, on the same patterns and the same initial weights:

1. reference: ``nn.Sequential`` eager + ``torch.optim.Rprop(lr=0.1, etas=(0.5, 1.2),
   step_sizes=(1e-6, 50))`` (iRprop-), full batch, MSE, float32, with torch's default
   threads (2 here) and with 1; the speed-up is against the faster of the two;
2. nfqdrive: ``RpropTrainer.train`` (iRprop-, float32), the path ``fit`` uses, with 1 and
   2 threads (the trainer's own: Python threads sharing the pattern blocks).

Both must end at the same training error (within 1 %). Also reported: peak memory (fresh
process each), the target computation (min over 7 actions for 22 500 next states: fit's torch
forward pass and the NumPy QFunction) and the single-state greedy decision latency of the
NumPy QFunction (the 33 ms control loop's call).

What was tried for the training path (``--explore``; best of 3, seconds per iteration on this
2-core Xeon, load average 3.7; the ratios are what to read):

    reference, torch eager + optim.Rprop, 2 threads (default)          2.53
    reference, 1 thread                                                0.99   (best reference)
    nfqdrive RpropTrainer, 1 thread (fit's default)                    0.22   4.6x
    nfqdrive RpropTrainer, 2 threads (its own: pattern blocks)         0.24
    nfqdrive, float64, 1 thread                                        0.52
    nfqdrive, torch OpenMP threads instead, 2 threads                  0.93   (median 8.2)
    nfqdrive, one block (every pattern's activations kept), 1 thread   0.26
    nfqdrive, every gradient as one delta @ a^T, 1 thread              0.25
    nfqdrive, one unchunked gradient matmul, 1 thread                  0.23
    hand-written NumPy (feature-major, float32)                        4.62
    reference under torch.compile, 2 threads                           2.18

- kept: no autograd (hand-written backward with torch's fused ``tanh_backward`` /
  ``sigmoid_backward``), hidden units in tanh form, biases folded into the matmuls through a
  row of ones, the output unit's weights folded into tiny matrices, one flat parameter array
  with a NumPy Rprop update; patterns in 16 chunks (lengths whole SIMD steps), buffers
  chunk-major so one batched matmul per layer covers every chunk (and every member of a
  batch); epochs run block by block (~1 MB of scratch) with one reused scratch area for the
  hidden activations and deltas; each weight gradient in the orientation (or two pieces) MKL
  runs fastest for its shape; every block's ops built once as a flat list of calls;
- threads: torch's OpenMP threads meet in every op, so on a busy machine every op waits for a
  descheduled thread (2 threads: 7-56x slower than 1 at load 3.5-8); the trainer's own threads
  share the blocks and meet once per epoch, and give the same bits as 1 thread;
- lost: float64 (twice the bytes per elementwise pass), plain NumPy (unfused temporaries,
  exp overflows), torch.compile of the reference (long compiles for no gain at this size),
  keeping every pattern's activations (one block: the cache misses them), every gradient as
  one ``delta @ a^T``; kept although slower here by 5 %: 16 chunks (one unchunked matmul,
  or 4-8 chunks, suit a single 10-unit net, but 5 batched 20-unit members run 5-8 % faster
  in 16, and the chunking must not depend on K); also measured and dropped while batching
  (``benchmarks/bench_batched.py``): blocks of one chunk and part of the members (fit the L2
  cache, but many more ops: slower with threads), NumPy's tanh (no faster than torch's), tanh
  as 2 sigmoid(2 s z) - 1 (1.6x faster on AMD CPUs, where torch's tanh runs MKL's generic
  path, but a worse fit: docs/benchmarks.md),
  TorchScript blocks (no gain, and deprecated).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable

import numpy as np
import torch

from nfqdrive.nfq import NFQConfig, QFunction, RpropTrainer
from nfqdrive.nfq.core import init_layers

N_PATTERNS = 22_500
EPOCHS = 300
SIZES = [5, 10, 10, 1]
ACTIONS = np.array([-0.3, -0.1, -0.01, 0.0, 0.01, 0.1, 0.3])


def workload(seed: int = 0) -> tuple[np.ndarray, np.ndarray, list]:
    """Standardised (state, action value) inputs, targets in the paper's range, init weights."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(N_PATTERNS, SIZES[0]))
    # Targets like the paper's: step cost 0.01 plus a discounted remainder, clipped.
    t = np.clip(0.01 + 0.95 * rng.uniform(0, 0.2, N_PATTERNS) * (x[:, 2] ** 2 > 0.1), 0.005,
                0.995)
    return x, t, init_layers(SIZES, 0.5, rng)


def reference(x: np.ndarray, t: np.ndarray, layers: list) -> Callable[[], float]:
    xt = torch.from_numpy(x.astype(np.float32))
    tt = torch.from_numpy(t.astype(np.float32))[:, None]

    def run() -> float:
        net = torch.nn.Sequential(
            torch.nn.Linear(5, 10), torch.nn.Sigmoid(), torch.nn.Linear(10, 10),
            torch.nn.Sigmoid(), torch.nn.Linear(10, 1), torch.nn.Sigmoid(),
        )
        with torch.no_grad():
            for lin, (w, b) in zip(net[::2], layers, strict=True):
                lin.weight.copy_(torch.from_numpy(w))
                lin.bias.copy_(torch.from_numpy(b))
        opt = torch.optim.Rprop(net.parameters(), lr=0.1, etas=(0.5, 1.2),
                                step_sizes=(1e-6, 50))
        loss_fn = torch.nn.MSELoss()
        for _ in range(EPOCHS):
            opt.zero_grad()
            loss = loss_fn(net(xt), tt)
            loss.backward()
            opt.step()
        with torch.no_grad():
            return float(loss_fn(net(xt), tt))

    return run


def nfqdrive_path(x: np.ndarray, t: np.ndarray, layers: list, *, threads: int | None = None,
                  dtype: str = "float32", **trainer: object) -> Callable[[], float]:
    """fit's training path; ``trainer``: RpropTrainer class settings to build it with (the
    alternatives of ``--explore``)."""
    old = {name: getattr(RpropTrainer, name) for name in trainer}
    for name, value in trainer.items():
        setattr(RpropTrainer, name, value)
    try:
        built = RpropTrainer(x, SIZES, ["sigmoid"] * 3, NFQConfig(dtype=dtype), threads=threads)
    finally:
        for name, value in old.items():
            setattr(RpropTrainer, name, value)

    def run() -> float:
        return built.train(layers, t, EPOCHS)[1]

    return run


def numpy_path(x: np.ndarray, t: np.ndarray, layers: list) -> Callable[[], float]:
    """A plain hand-written NumPy trainer (feature-major, float32, iRprop-) for comparison."""
    xa = np.vstack([x.T, np.ones((1, len(x)))]).astype(np.float32)
    tt = t.astype(np.float32)

    def run() -> float:
        with np.errstate(over="ignore"):  # exp(-z) overflows to inf for saturated units: fine
            return train()

    def train() -> float:
        ws = [np.hstack([w, b[:, None]]).astype(np.float32) for w, b in layers]
        steps = [np.full_like(w, 0.1) for w in ws]
        prev = [np.zeros_like(w) for w in ws]
        for _ in range(EPOCHS + 1):
            h1 = 1 / (1 + np.exp(-(ws[0] @ xa)))
            h1a = np.vstack([h1, np.ones((1, h1.shape[1]), np.float32)])
            h2 = 1 / (1 + np.exp(-(ws[1] @ h1a)))
            h2a = np.vstack([h2, np.ones((1, h2.shape[1]), np.float32)])
            y = 1 / (1 + np.exp(-(ws[2] @ h2a)))
            e = y[0] - tt
            if _ == EPOCHS:
                return float(e @ e / len(e))
            d3 = (e * y[0] * (1 - y[0]))[None, :]
            d2 = (ws[2][:, :-1].T @ d3) * h2 * (1 - h2)
            d1 = (ws[1][:, :-1].T @ d2) * h1 * (1 - h1)
            grads = [d1 @ xa.T, d2 @ h1a.T, d3 @ h2a.T]
            for w, g, s, p in zip(ws, grads, steps, prev, strict=True):
                prod = g * p
                s[prod > 0] *= 1.2
                s[prod < 0] *= 0.5
                np.clip(s, 1e-6, 50, out=s)
                g[prod < 0] = 0
                w -= np.sign(g) * s
                p[...] = g
        raise AssertionError

    return run


def compiled_reference(x: np.ndarray, t: np.ndarray, layers: list) -> Callable[[], float]:
    """The reference with its model and step under torch.compile (compile time excluded)."""
    xt = torch.from_numpy(x.astype(np.float32))
    tt = torch.from_numpy(t.astype(np.float32))[:, None]
    net = torch.nn.Sequential(
        torch.nn.Linear(5, 10), torch.nn.Sigmoid(), torch.nn.Linear(10, 10),
        torch.nn.Sigmoid(), torch.nn.Linear(10, 1), torch.nn.Sigmoid(),
    )
    opt = torch.optim.Rprop(net.parameters(), lr=0.1, etas=(0.5, 1.2), step_sizes=(1e-6, 50))
    loss_fn = torch.nn.MSELoss()

    @torch.compile
    def step() -> torch.Tensor:
        opt.zero_grad()
        loss = loss_fn(net(xt), tt)
        loss.backward()
        opt.step()
        return loss

    def reset() -> None:
        with torch.no_grad():
            for lin, (w, b) in zip(net[::2], layers, strict=True):
                lin.weight.copy_(torch.from_numpy(w))
                lin.bias.copy_(torch.from_numpy(b))
        opt.state.clear()

    reset()
    t0 = time.perf_counter()
    step()
    step()
    print(f"  (torch.compile warm-up {time.perf_counter() - t0:.1f} s)")

    def run() -> float:
        reset()
        for _ in range(EPOCHS):
            step()
        with torch.no_grad():
            return float(loss_fn(net(xt), tt))

    return run


def timed(runs: dict[str, Callable[[], float]], reps: int) -> dict[str, tuple[list, float]]:
    """Interleave repetitions so a load spike hits every variant alike."""
    out: dict[str, tuple[list, float]] = {k: ([], 0.0) for k in runs}
    for run in runs.values():  # warm-up (thread pools, first-touch allocation)
        run()
    for _ in range(reps):
        for name, run in runs.items():
            t0 = time.perf_counter()
            err = run()
            out[name][0].append(time.perf_counter() - t0)
            out[name] = (out[name][0], err)
    return out


def with_threads(n: int, run: Callable[[], float]) -> Callable[[], float]:
    def wrapped() -> float:
        old = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            return run()
        finally:
            torch.set_num_threads(old)

    return wrapped


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def peak_memory_child(which: str) -> None:
    """Build and run one path once in this (fresh) process; print its peak RSS above the
    RSS before it started (MB; Linux: the peak is reset through /proc/self/clear_refs) and
    its peak traced Python allocations (MB)."""
    x, t, layers = workload()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the peak-RSS mark to the current RSS
    base = _rss_kb("VmRSS")
    tracemalloc.start()
    if which == "reference":
        reference(x, t, layers)()
    else:
        nfqdrive_path(x, t, layers, threads=1)()
    _, py_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"{(_rss_kb('VmHWM') - base) / 1024:.1f} {py_peak / 2**20:.1f}")


def peak_memory(which: str) -> tuple[float, float]:
    """(peak RSS growth, tracemalloc peak) in MB of one run of a path, in a fresh process."""
    out = subprocess.run([sys.executable, "-m", "benchmarks.bench_nfq", "--memory-of", which],
                         capture_output=True, text=True, check=True)
    rss, py = out.stdout.split()
    return float(rss), float(py)


def target_time(layers: list, reps: int = 20) -> tuple[float, float]:
    """Seconds for min_b Q(s', b) over 22 500 next states: (fit's torch path, NumPy QFunction)."""
    q = QFunction(layers, ["sigmoid"] * 3, ACTIONS)
    s = np.random.default_rng(1).normal(size=(N_PATTERNS, 4))
    x = np.hstack([np.repeat(s, len(ACTIONS), axis=0), np.tile(ACTIONS[:, None], (len(s), 1))])
    ev = RpropTrainer(x, SIZES, ["sigmoid"] * 3, NFQConfig(), train=False)

    def best(f: Callable[[], object]) -> float:
        f()
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            f()
            times.append(time.perf_counter() - t0)
        return min(times)

    return (best(lambda: ev.outputs(layers).reshape(-1, len(ACTIONS)).min(axis=1)),
            best(lambda: q(s).min(axis=1)))


def greedy_latency(layers: list, calls: int = 20_000) -> tuple[float, float]:
    q = QFunction(layers, ["sigmoid"] * 3, ACTIONS)
    s = np.array([0.5, 0.1, -2.0, 30.0])
    for _ in range(1000):
        q.greedy(s)
    times = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        q.greedy(s)
        times[i] = time.perf_counter() - t0
    return float(np.median(times)), float(np.percentile(times, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--explore", action="store_true", help="also time the alternatives")
    parser.add_argument("--memory-of", choices=["reference", "nfqdrive"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_of:
        peak_memory_child(args.memory_of)
        return
    x, t, layers = workload()
    cores = torch.get_num_threads()
    runs: dict[str, Callable[[], float]] = {
        f"reference: torch eager + optim.Rprop, {cores} threads (torch default)":
            with_threads(cores, reference(x, t, layers)),
        "reference: torch eager + optim.Rprop, 1 thread": with_threads(1, reference(x, t, layers)),
        "nfqdrive RpropTrainer, 1 thread (fit's default)": nfqdrive_path(x, t, layers, threads=1),
        f"nfqdrive RpropTrainer, {cores} threads": nfqdrive_path(x, t, layers, threads=cores),
    }
    if args.explore:
        runs["nfqdrive float64, 1 thread"] = nfqdrive_path(x, t, layers, threads=1,
                                                           dtype="float64")
        runs[f"nfqdrive, torch OpenMP threads instead of the pattern split, {cores} threads"] = (
            nfqdrive_path(x, t, layers, threads=cores, _SPLIT_PATTERNS=False))
        runs["nfqdrive, one block (no scratch reuse), 1 thread"] = nfqdrive_path(
            x, t, layers, threads=1, _BLOCK_BYTES=2**62)
        runs["nfqdrive, every gradient as one delta @ a^T, 1 thread"] = nfqdrive_path(
            x, t, layers, threads=1, _TRANSPOSE_GRADIENTS=False)
        runs["nfqdrive unchunked gradients, 1 thread"] = nfqdrive_path(
            x, t, layers, threads=1, _MIN_CHUNK=10**9)
        runs["hand-written NumPy (1 thread)"] = numpy_path(x, t, layers)
        runs[f"reference under torch.compile, {cores} threads"] = with_threads(
            cores, compiled_reference(x, t, layers))
    results = timed(runs, args.reps)

    names = list(runs)
    ref_best = min(min(results[names[0]][0]), min(results[names[1]][0]))
    ref_err = results[names[0]][1]
    ours = names[2]
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"one NFQ iteration: {EPOCHS} full-batch epochs x {N_PATTERNS} patterns, "
                        f"5-10-10-1 sigmoid (best and median of {args.reps})")
    for col in ("path", "best s", "median s", "vs best reference", "final MSE", "MSE vs ref"):
        table.add_column(col, justify="left" if col == "path" else "right")
    for name, (times, err) in results.items():
        table.add_row(name, f"{min(times):.3f}", f"{statistics.median(times):.3f}",
                      f"{ref_best / min(times):.2f}x", f"{err:.6f}",
                      f"{100 * (err - ref_err) / ref_err:+.2f} %")
    console = Console(width=max(Console().width, 120))
    console.print(table)
    load = os.getloadavg()[0]
    console.print(f"load average during the run: {load:.1f} on {os.cpu_count()} cores")

    rss_ours, py_ours = peak_memory("nfqdrive")
    rss_ref, py_ref = peak_memory("reference")
    console.print(f"peak memory of one iteration in a fresh process (RSS above the start / "
                  f"tracemalloc peak): nfqdrive {rss_ours:.1f} / {py_ours:.1f} MB, reference "
                  f"{rss_ref:.1f} / {py_ref:.1f} MB")
    torch_s, numpy_s = target_time(layers)
    console.print(f"targets, min over 7 actions for {N_PATTERNS} next states: {1e3 * torch_s:.1f} "
                  f"ms (fit's torch forward pass), {1e3 * numpy_s:.1f} ms (NumPy QFunction)")
    median, p99 = greedy_latency(layers)
    console.print(f"single-state greedy decision (NumPy QFunction): median {1e6 * median:.1f} us, "
                  f"99th percentile {1e6 * p99:.1f} us")
    ok = abs(results[ours][1] - ref_err) <= 0.01 * ref_err
    console.print(f"training errors agree within 1 %: {'yes' if ok else 'NO'}")


if __name__ == "__main__":
    main()
