"""Benchmark: time per decision of each deployment path of a learned speed controller.

Run: ``.venv/bin/python -m benchmarks.bench_export [--controller FILE] [--emlearn]``

Paths, each one decision for one motor (state -> action -> integrated u):

- ``NFQController`` (nfqdrive, float64), called as the runtime calls it (Reading in, u out);
- the NumPy standalone loader's ``step`` (``nfqdrive export --format numpy``);
- onnxruntime on the ONNX export, one state per ``run`` (integration left out: it is two
  Python operations);
- the C export compiled with ``gcc -O2``, timed by a loop inside its host test program.

Also reports the code size of the C object (``size``: text + data, bytes, for -O2 and -Os on
this machine's x86-64; a Cortex-M build is smaller per instruction) and, for each path, the
agreement with the Python controller on 10 000 states over the operating range (documented
ties, largest Q difference). ``--emlearn`` also builds the same network with emlearn's
generic C network code (if the ``emlearn`` package is importable; not a dependency) for the
template-versus-emlearn comparison in docs/export.md.

The network is the default 5-10-10-1 over 7 actions (an untrained one unless
``--controller``: the decision costs the same). Goals: C <= 2 us, NumPy <= 50 us per decision.
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import re
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from nfqdrive.control.nfq_controller import NFQController, untrained_q
from nfqdrive.control.task import SpeedTask
from nfqdrive.export import build_host_test, export_c, export_numpy, export_onnx, fold
from nfqdrive.export.c_export import STRICT_CFLAGS, c_float
from nfqdrive.plants import Reading

LOW = np.array([-10.0, -1.0, -250.0, -130.0])
GOAL_US = {"C (gcc -O2)": 2.0, "NumPy loader": 50.0}


def _readings(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-130, 130, n),
                            rng.uniform(-110, 110, n)])


def _best_of(fn, repeats: int) -> float:
    """Seconds per call: the best of ``repeats`` rounds (the least disturbed by the OS)."""
    return min(fn() for _ in range(repeats))


def time_controller(ctl: NFQController, n: int, repeats: int) -> float:
    r = _readings(n)
    readings = [Reading(np.array([c]), np.array([s])) for c, s, _ in r]
    targets = [np.array([t]) for t in r[:, 2]]

    def run() -> float:
        ctl.reset(np.zeros(1))
        t0 = time.perf_counter()
        for reading, target in zip(readings, targets, strict=True):
            ctl(reading, target)
        return (time.perf_counter() - t0) / n

    return _best_of(run, repeats)


def time_numpy(policy, n: int, repeats: int) -> float:
    r = _readings(n).tolist()

    def run() -> float:
        policy.reset(0.0)
        step = policy.step
        t0 = time.perf_counter()
        for c, s, t in r:
            step(c, s, t)
        return (time.perf_counter() - t0) / n

    return _best_of(run, repeats)


def time_onnx(sess, n: int, repeats: int) -> float:
    r = _readings(n)
    states = [np.array([[c, 0.0, t - s, s]], dtype=np.float32) for c, s, t in r]

    def run() -> float:
        t0 = time.perf_counter()
        for x in states:
            sess.run(None, {"state": x})
        return (time.perf_counter() - t0) / n

    return _best_of(run, repeats)


def time_c(exe: Path, n: int, repeats: int) -> float:
    def run() -> float:
        out = subprocess.run([str(exe), "bench", str(n)], capture_output=True, text=True,
                             check=True).stdout
        return float(re.search(r"ns_per_decision\s+(\S+)", out).group(1)) * 1e-9

    return _best_of(run, repeats)


def object_size(src_dir: Path, name: str, opt: str) -> int:
    """text + data of ``name.c`` compiled with ``opt``, bytes."""
    obj = f"{name}{opt}.o"
    subprocess.run(["gcc", *[f for f in STRICT_CFLAGS if not f.startswith("-O")], opt, "-c",
                    f"{name}.c", "-o", obj], cwd=src_dir, check=True)
    out = subprocess.run(["size", obj], cwd=src_dir, capture_output=True, text=True,
                         check=True).stdout.splitlines()[1].split()
    return int(out[0]) + int(out[1])


def agreement(ctl: NFQController, actions: np.ndarray, q: np.ndarray,
              states: np.ndarray) -> tuple[int, float]:
    """(decisions that differ from the controller, largest |Q - Q_controller|)."""
    return int((actions != ctl.q.greedy(states)).sum()), float(np.abs(q - ctl.q(states)).max())


# --------------------------------------------------------------------------- emlearn
_EMLEARN_MAIN = """
#include <stdio.h>
#include <time.h>
static const float action_values[NA] = {%(actions)s};
static float cur[4096], spd[4096], tgt[4096];
int main(int argc, char **argv) {
    unsigned long x = 2463534242UL; long i, n = argc > 1 ? atol(argv[1]) : 1000000;
    float u = 0.0f; volatile float sink = 0.0f; clock_t t0;
    for (i = 0; i < 4096; ++i) {
        x ^= (x << 13) & 0xffffffffUL; x ^= x >> 17; x ^= (x << 5) & 0xffffffffUL;
        cur[i] = -10.0f + 20.0f * (float)(x & 0xffffff) / 16777216.0f;
        spd[i] = -130.0f + 260.0f * (float)((x >> 3) & 0xffffff) / 16777216.0f;
        tgt[i] = -110.0f + 220.0f * (float)((x >> 5) & 0xffffff) / 16777216.0f;
    }
    t0 = clock();
    for (i = 0; i < n; ++i) {
        int r = (int)(i & 4095), a, best = 0; float zb = 0.0f;
        float f[5];
        f[0] = cur[r]; f[1] = u; f[2] = tgt[r] - spd[r]; f[3] = spd[r];
        for (a = 0; a < NA; ++a) {
            float z;
            f[4] = action_values[a];
            z = eml_regress1(f, 5);
            if (a == 0 || z < zb) { zb = z; best = a; }
        }
        u += action_values[best]; u = u < -1.0f ? -1.0f : (u > 1.0f ? 1.0f : u);
        sink += u;
    }
    printf("ns_per_decision %%.2f\\n", 1e9 * (double)(clock() - t0) / CLOCKS_PER_SEC / n);
    return 0;
}
"""


def emlearn_row(ctl: NFQController, work: Path, n: int, repeats: int) -> dict | None:
    """Time and size of emlearn's generic network code for the same Q-function, or None."""
    try:
        import emlearn
        from emlearn.net import c_generate_net_loadable
    except ImportError:
        print("emlearn is not importable: skipping the emlearn comparison")
        return None
    q = ctl.q
    # emlearn has no input scaling: fold it into the first layer; weights are (in, out).
    w0, b0 = q.layers[0]
    w0s = w0 * q.input_scale[None, :]
    b0s = b0 - w0s @ q.input_offset
    weights = [w0s.T] + [w.T for w, _ in q.layers[1:]]
    biases = [b0s] + [b for _, b in q.layers[1:]]
    names = {"sigmoid": "logistic", "tanh": "tanh", "linear": "identity"}
    acts = [names[a] for a in q.activations]
    code = c_generate_net_loadable(acts, weights, biases, prefix="eml")
    (work / "eml_model.c").write_text(
        "#include <stdlib.h>\n" + code + f"\n#define NA {q.n_actions}\n" + _EMLEARN_MAIN % {
            "actions": ", ".join(c_float(v) for v in q.action_values[:, 0])})
    inc = os.path.dirname(emlearn.__file__)
    strict = subprocess.run(["gcc", *STRICT_CFLAGS, "-I", inc, "-c", "eml_model.c", "-o",
                             "strict.o"], cwd=work, capture_output=True, text=True)
    subprocess.run(["gcc", "-O2", "-I", inc, "eml_model.c", "-lm", "-o", "eml_bench"],
                   cwd=work, check=True, capture_output=True)
    # Size of the network alone (no benchmark main), as for nfq_policy.o.
    (work / "eml_net_only.c").write_text("#include <stdlib.h>\n" + code)
    subprocess.run(["gcc", "-O2", "-I", inc, "-c", "eml_net_only.c", "-o", "eml.o"],
                   cwd=work, check=True, capture_output=True)
    size = subprocess.run(["size", "eml.o"], cwd=work, capture_output=True, text=True,
                          check=True).stdout.splitlines()[1].split()

    def run() -> float:
        out = subprocess.run([str(work / "eml_bench"), str(n)], capture_output=True,
                             text=True, check=True).stdout
        return float(re.search(r"ns_per_decision\s+(\S+)", out).group(1)) * 1e-9

    return {"seconds": _best_of(run, repeats), "size": int(size[0]) + int(size[1]),
            "strict_ok": strict.returncode == 0,
            "strict_msg": next((ln.strip() for ln in strict.stderr.splitlines()
                                if "error" in ln), "")}


# --------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", type=Path, help="controller file (default: untrained)")
    ap.add_argument("--decisions", type=int, default=20_000, help="Python-side decisions")
    ap.add_argument("--c-decisions", type=int, default=2_000_000, help="C-side decisions")
    ap.add_argument("--repeats", type=int, default=5, help="rounds; the best is reported")
    ap.add_argument("--emlearn", action="store_true", help="also time emlearn's C network")
    args = ap.parse_args(argv)

    import onnxruntime as ort

    task = SpeedTask()
    ctl = (NFQController.load(args.controller) if args.controller
           else NFQController(untrained_q(task, seed=0), task))
    f = fold(ctl)
    print(f"network 4-{'-'.join(map(str, f.layer_sizes))}, {f.n_actions} actions; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    states = np.random.default_rng(1).uniform(LOW, -LOW, (10_000, 4)).astype(np.float32)
    s64 = states.astype(np.float64)
    rows: list[tuple[str, float, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        rows.append(("NFQController (Python)", time_controller(ctl, args.decisions,
                                                               args.repeats), "-"))

        py, npz = export_numpy(ctl, work / "numpy")
        import importlib.util

        spec = importlib.util.spec_from_file_location("bench_nfq_policy", py)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        policy = mod.load(npz)
        d, e = agreement(ctl, policy.greedy(s64), policy.q_values(s64), s64)
        rows.append(("NumPy loader", time_numpy(policy, args.decisions, args.repeats),
                     f"{d} differ, max dQ {e:.1e}"))

        (onnx_path,) = export_onnx(ctl, work / "onnx")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1  # one small state: threads only add hand-over cost
        sess = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
        q, a, _ = sess.run(None, {"state": states})
        d, e = agreement(ctl, a, q, s64)
        rows.append(("onnxruntime (1 state)", time_onnx(sess, args.decisions, args.repeats),
                     f"{d} differ, max dQ {e:.1e}"))

        cdir = work / "c"
        export_c(ctl, cdir)
        exe = build_host_test(cdir)
        lines = "".join(" ".join(np.format_float_scientific(v, unique=True) for v in r) + "\n"
                        for r in states)
        out = subprocess.run([str(exe), "q"], input=lines, capture_output=True, text=True,
                             check=True).stdout
        arr = np.loadtxt(io.StringIO(out), ndmin=2)
        d, e = agreement(ctl, arr[:, 0].astype(np.int64), arr[:, 1:], s64)
        rows.append(("C (gcc -O2)", time_c(exe, args.c_decisions, args.repeats),
                     f"{d} differ, max dQ {e:.1e}"))
        sizes = {opt: object_size(cdir, "nfq_policy", opt) for opt in ("-O2", "-Os")}
        eml = emlearn_row(ctl, work, args.c_decisions, args.repeats) if args.emlearn else None

    print(f"\n{'path':<24} {'us/decision':>12} {'decisions/s':>13} {'goal':>8}  agreement "
          "(10 000 states)")
    for name, sec, agree in rows:
        goal = f"<= {GOAL_US[name]:g}" if name in GOAL_US else ""
        print(f"{name:<24} {sec * 1e6:>12.3f} {1 / sec:>13,.0f} {goal:>8}  {agree}")
    if eml is not None:
        print(f"{'emlearn (gcc -O2)':<24} {eml['seconds'] * 1e6:>12.3f} "
              f"{1 / eml['seconds']:>13,.0f} {'':>8}  (timing only)")
    print(f"\nC object nfq_policy.o (text + data): {sizes['-O2']} B at -O2, {sizes['-Os']} B "
          "at -Os")
    if eml is not None:
        print(f"emlearn object (text + data, -O2): {eml['size']} B; compiles with "
              f"{' '.join(STRICT_CFLAGS)}: {'yes' if eml['strict_ok'] else 'no'} "
              f"{eml['strict_msg']}")
    missed = [n for n, s, _ in rows if n in GOAL_US and s * 1e6 > GOAL_US[n]]
    print("goals met" if not missed else f"goal missed: {', '.join(missed)}")


if __name__ == "__main__":
    main()
