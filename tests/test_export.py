"""Tests for the exports (NumPy loader, ONNX graph, C source): NFQController's decisions and Q.

Agreement rule (docs/export.md): on states over the operating range every export picks the
controller's action, except at documented ties, where the float64 pre-activations z of the
two picks differ by at most TIE_RTOL times the state's rounding scale (the size of the terms
summed into z); ties may be at most MAX_TIE_FRACTION of the states. Q-values agree to
Q_RTOL of the same scale (divided by target_scale, which converts z to cost units).
"""

from __future__ import annotations

import importlib.util
import io
import json
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from nfqdrive.cli.export import register
from nfqdrive.control.load_estimate import (
    CHANGE_BANDS,
    FORGETTING,
    HELD_SMOOTHING,
    LoadEstimator,
)
from nfqdrive.control.nfq_controller import (
    CONTROLLER_KIND,
    CONTROLLER_VERSION,
    NFQController,
    untrained_q,
)
from nfqdrive.control.task import (
    LOAD_SIGNALS,
    STATE_NAMES,
    STATE_UNITS,
    SpeedTask,
    SpeedTaskConfig,
    compress_speed_change,
)
from nfqdrive.export import (
    build_host_test,
    export,
    export_c,
    export_numpy,
    export_onnx,
    fold,
    load_controller,
)
from nfqdrive.export.c_export import MCU_CFLAGS, STRICT_CFLAGS, diagonal_blocks, generate_c
from nfqdrive.export.network import fingerprint
from nfqdrive.nfq.qfunction import FORMAT_NAME, FORMAT_VERSION, QFunction
from nfqdrive.plants import Reading

N_STATES = 10_000
LOW = np.array([-10.0, -1.0, -250.0, -130.0])  # I [A], U, E [rad/s], speed [rad/s]
HIGH = -LOW
TIE_RTOL = 1e-6  # float32 evaluation errors are ~1e-7 of the rounding scale
MAX_TIE_FRACTION = 5e-3  # saturated states where every action gives the same z
Q_RTOL = 1e-6

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")


# --------------------------------------------------------------------------- fixtures
def _random_q(task: SpeedTask, rng: np.random.Generator, hidden: tuple[int, ...],
              hidden_act: str, out_act: str, **kwargs) -> QFunction:
    sizes = [5, *hidden, 1]
    layers = [(rng.normal(0, 1.0, (o, i)), rng.normal(0, 0.5, o))
              for i, o in zip(sizes[:-1], sizes[1:], strict=True)]
    return QFunction(layers, [hidden_act] * len(hidden) + [out_act], task.action_values, **kwargs)


def _trained(task: SpeedTask) -> NFQController:
    import torch

    from nfqdrive.nfq import NFQConfig, Transitions, fit

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    n = 3000
    s = rng.uniform(LOW, HIGH, (n, 4))
    a = rng.integers(task.n_actions, size=n)
    u = task.integrate(s[:, 1], a)
    speed = s[:, 3] + 0.3 * (110.0 * u - s[:, 3])
    s2 = np.column_stack([2.0 * u - 0.01 * speed, u, s[:, 2] + s[:, 3] - speed, speed])
    q = fit(Transitions(s, a, task.cost(s2), s2, np.zeros(n, bool)), task.action_values,
            NFQConfig(epochs=100, seed=0), 3)
    return NFQController(q, task)


def _make(kind: str) -> NFQController:
    task = SpeedTask()
    rng = np.random.default_rng(7)
    if kind == "untrained":
        return NFQController(untrained_q(task, seed=0), task)
    if kind == "trained":
        return _trained(task)
    if kind == "tanh-linear":
        # Another action set and U limits, an input offset and a target scale: every folded
        # constant differs from the default controller's.
        task = SpeedTask(SpeedTaskConfig(action_values=(-0.2, -0.05, 0.0, 0.05, 0.2),
                                         u_min=-0.8, u_max=0.9))
        q = _random_q(task, rng, (16, 8), "tanh", "linear",
                      input_offset=rng.normal(0, 1, 5),
                      input_scale=1.0 / np.array([5.0, 0.5, 80.0, 60.0, 0.1]), target_scale=4.0)
        return NFQController(q, task)
    if kind == "one-hidden":
        q = _random_q(task, rng, (6,), "sigmoid", "sigmoid",
                      input_scale=1.0 / np.array([5.0, 0.5, 50.0, 50.0, 0.15]), target_scale=2.0)
        return NFQController(q, task)
    if kind == "no-hidden":
        q = _random_q(task, rng, (), "sigmoid", "linear",
                      input_scale=1.0 / np.array([5.0, 0.5, 50.0, 50.0, 0.15]))
        return NFQController(q, task)
    if kind == "averaged":
        # QFunction.average's layout: stacked hidden layers, the members' sigmoid outputs as
        # a hidden layer, one linear unit averaging them
        scale = 1.0 / np.array([5.0, 0.5, 50.0, 50.0, 0.15])
        members = [_random_q(task, rng, (8, 6), "sigmoid", "sigmoid", input_scale=scale)
                   for _ in range(3)]
        return NFQController(QFunction.average(members), task)
    raise ValueError(kind)


KINDS = ["untrained", "trained", "tanh-linear", "one-hidden", "no-hidden", "averaged"]


@pytest.fixture(scope="module", params=KINDS)
def controller(request) -> NFQController:
    return _make(request.param)


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    # Rounded to float32 so every export and the float64 controller see the same numbers.
    rng = np.random.default_rng(20240611)
    return rng.uniform(LOW, HIGH, (N_STATES, 4)).astype(np.float32).astype(np.float64)


def _agreement(ctl: NFQController, states: np.ndarray, actions: np.ndarray,
               q: np.ndarray | None) -> int:
    """Assert the agreement rule of the module docstring; return the number of ties used."""
    ref_a = ctl.q.greedy(states)
    f = fold(ctl)
    z = f.preactivation(states)
    scale = f.rounding_scale(states)
    rows = np.arange(len(states))
    differ = np.flatnonzero(actions != ref_a)
    gap = np.abs(z[rows, actions] - z[rows, ref_a])
    bad = differ[gap[differ] > TIE_RTOL * scale[differ]]
    assert bad.size == 0, (
        f"{bad.size} decisions differ beyond a tie, e.g. state {states[bad[0]]}: export "
        f"{actions[bad[0]]}, controller {ref_a[bad[0]]}, z gap {gap[bad[0]]:.3g} "
        f"(scale {scale[bad[0]]:.3g})")
    assert differ.size <= MAX_TIE_FRACTION * len(states), f"{differ.size} ties"
    if q is not None:
        ref_q = ctl.q(states)
        tol = Q_RTOL * (scale[:, None] / ctl.q.target_scale + np.abs(ref_q))
        err = np.abs(q - ref_q)
        worst = np.unravel_index(np.argmax(err / tol), err.shape)
        assert (err <= tol).all(), (
            f"Q differs by {err[worst]:.3g} (tolerance {tol[worst]:.3g}) at state "
            f"{states[worst[0]]}, action {worst[1]}")
    return int(differ.size)


def _record(ctl: NFQController, cycles: int = 400, seed: int = 3,
            resets: dict[int, float] | None = None):
    """Readings, targets, actions and outputs of a closed-loop run on a first-order motor
    model with noise, all readings rounded to float32 (what a firmware would get).
    ``resets``: {cycle: u0}, ``ctl.reset(u0)`` just before that cycle's decision, while the
    motor keeps turning (so a speed-change input must forget the speed before the reset)."""
    rng = np.random.default_rng(seed)
    ctl.reset(np.zeros(1))
    speed, u = 0.0, 0.0
    levels = rng.uniform(-100, 100, cycles // 50 + 1)
    readings, targets, actions, outputs = [], [], [], []
    for t in range(cycles):
        if resets and t in resets:
            ctl.reset(np.array([resets[t]]))
            u = float(ctl.u[0])
        speed += 0.25 * (115.0 * u - speed)
        current = np.float32(2.0 * u - 0.015 * speed + rng.normal(0, 0.05))
        measured = np.float32(speed + rng.normal(0, 0.5))
        target = np.float32(levels[t // 50])
        readings.append((float(current), float(measured)))
        targets.append(float(target))
        u = float(ctl(Reading(np.array([current], float), np.array([measured], float)),
                      np.array([target], float))[0])
        actions.append(int(ctl.last_actions[0]))
        outputs.append(u)
    return np.array(readings), np.array(targets), np.array(actions), np.array(outputs)


def _assert_sequence(actions, outputs, ref_actions, ref_outputs) -> None:
    mismatch = np.flatnonzero(np.asarray(actions) != ref_actions)
    assert mismatch.size == 0, f"first different action at cycle {mismatch[0]}"
    # float32 U accumulates at most one rounding (2^-23 at |U| <= 1) per cycle.
    np.testing.assert_allclose(outputs, ref_outputs, rtol=0, atol=len(outputs) * 2.0**-23)


def _replay(policy, readings, targets) -> tuple[list[int], list[float]]:
    """The NumPy loader's actions and outputs over a recording of :func:`_record`, from a
    reset at U = 0."""
    policy.reset(0.0)
    actions, outputs = [], []
    for (current, speed), target in zip(readings, targets, strict=True):
        outputs.append(policy.step(float(current), float(speed), float(target)))
        actions.append(policy.last_action)
    return actions, outputs


def _rewrite(src: Path, dst: Path, header_changes=None, drop=()) -> Path:
    """Copy a controller file with header fields changed or array entries dropped
    (``{"task": dict}`` replaces the controller's task configuration)."""
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    header = json.loads(str(arrays["header"][()]))
    for key, value in (header_changes or {}).items():
        if key == "controller_version":
            header["metadata"]["controller"]["version"] = value
        elif key == "task":
            header["metadata"]["controller"]["task"] = value
        elif key == "no_controller":
            header["metadata"].pop("controller")
        else:
            header[key] = value
    arrays["header"] = np.array(json.dumps(header))
    with open(dst, "wb") as f:
        np.savez(f, **arrays)
    return dst


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> dict[str, tuple[Path, str]]:
    """Broken controller files and a word the error message must contain."""
    d = tmp_path_factory.mktemp("bad")
    good = _make("untrained").save(d / "good.npz")
    raw = good.read_bytes()
    (d / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    corrupt = bytearray(raw)
    # Flip bytes inside the first stored member: the zip CRC check must catch it.
    for i in range(60, 90):
        corrupt[i] ^= 0xFF
    (d / "corrupt.npz").write_bytes(bytes(corrupt))
    (d / "text.npz").write_text("not a controller")
    return {
        "truncated": (d / "truncated.npz", "truncated"),
        "corrupt": (d / "corrupt.npz", "corrupt"),
        "text": (d / "text.npz", "not"),
        "version": (_rewrite(good, d / "v2.npz", {"version": FORMAT_VERSION + 1}), "version"),
        "format": (_rewrite(good, d / "fmt.npz", {"format": "other.thing"}), "format"),
        "controller-version": (_rewrite(good, d / "cv.npz",
                                        {"controller_version": CONTROLLER_VERSION + 1}),
                               "controller version"),
        "no-controller": (_rewrite(good, d / "nc.npz", {"no_controller": True}),
                          "no NFQ speed controller"),
        "missing-array": (_rewrite(good, d / "ma.npz", drop=("W1",)), "inconsistent"),
        "missing-file": (d / "does-not-exist.npz", "does not exist"),
    }


# --------------------------------------------------------------------------- the reference
def test_fold_reproduces_qfunction(controller, states):
    f = fold(controller)
    np.testing.assert_allclose(f.q_values(states), controller.q(states), rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_array_equal(f.greedy(states), controller.q.greedy(states))


def test_agreement_check_can_fail(states):
    """A controller whose weights moved by 1e-3 of their size is caught by the rule."""
    ctl = _make("untrained")
    layers = [(w * (1.0 + 1e-3 * np.sign(w)), b) for w, b in ctl.q.layers]
    q2 = QFunction(layers, ctl.q.activations, ctl.q.action_values,
                   input_scale=ctl.q.input_scale)
    other = NFQController(q2, ctl.task)
    with pytest.raises(AssertionError):
        _agreement(ctl, states, other.q.greedy(states), other.q(states))


# --------------------------------------------------------------------------- NumPy loader
def _import_loader(path: Path):
    spec = importlib.util.spec_from_file_location(f"_loader_{abs(hash(path))}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_numpy_loader_constants_match_nfqdrive(tmp_path):
    mod = _import_loader(export_numpy(_make("untrained"), tmp_path)[0])
    assert (mod.FORMAT_NAME, mod.FORMAT_VERSION) == (FORMAT_NAME, FORMAT_VERSION)
    assert (mod.CONTROLLER_KIND, mod.CONTROLLER_VERSION) == (CONTROLLER_KIND, CONTROLLER_VERSION)
    assert (mod.STATE_NAMES, mod.STATE_UNITS) == (STATE_NAMES, STATE_UNITS)
    assert mod.LOAD_SIGNALS == LOAD_SIGNALS
    assert mod.DEFAULT_LOAD_SIGNAL == SpeedTaskConfig().load_signal


def test_numpy_parity(controller, states, tmp_path):
    py, npz = export_numpy(controller, tmp_path)
    policy = _import_loader(py).load(npz)
    _agreement(controller, states, policy.greedy(states), policy.q_values(states))
    # One state at a time through step(): the controller's decision and integration.
    cfg = controller.task.config
    for s in states[:200]:
        policy.reset(s[1])
        u0, target = policy.u, s[2] + s[3]
        u = policy.step(s[0], s[3], target)
        a = controller.q.greedy(np.array([s[0], u0, target - s[3], s[3]]))
        assert policy.last_action == a
        assert u == np.clip(u0 + controller.task.action_values[a], cfg.u_min, cfg.u_max)


def test_an_averaged_controller_is_exported_as_its_members_blocks(tmp_path):
    """An averaged controller's later layers are block-diagonal; the C source and the NumPy
    loader keep each member's block, not the zeros between (the parity tests above check
    that the decisions stay the same)."""
    averaged, dense = _make("averaged"), _make("trained")
    source = generate_c(fold(averaged))["nfq_policy.c"]
    assert "static const float w1[3][6][8]" in source  # three members of 8-6 units
    assert "static const float w2[3][1][6]" in source  # each member's output unit
    assert re.search(r"static const float w1\[\d+\]\[\d+\] ", generate_c(fold(dense))[
        "nfq_policy.c"])  # one network: its dense matrix
    loader = _import_loader(export_numpy(averaged, tmp_path)[0]).load(tmp_path / "nfq_policy.npz")
    assert [w.shape for w, _ in loader._rest[:2]] == [(3, 8, 6), (3, 6, 1)]
    w = np.kron(np.eye(3), np.ones((2, 4)))  # three blocks of 2 x 4
    assert diagonal_blocks(w) == 3
    w[0, -1] = 1e-30  # one weight off the diagonal blocks: dense
    assert diagonal_blocks(w) == 1 and diagonal_blocks(np.ones((4, 6))) == 1


def test_numpy_sequence_without_nfqdrive(controller, tmp_path):
    readings, targets, ref_a, ref_u = _record(controller)
    export_numpy(controller, tmp_path)
    np.savetxt(tmp_path / "readings.txt", np.column_stack([readings, targets]))
    # The loader must run where nfqdrive and torch cannot be imported at all.
    script = textwrap.dedent("""
        import sys
        sys.modules["nfqdrive"] = None
        sys.modules["torch"] = None
        import numpy as np
        import nfq_policy
        p = nfq_policy.load()
        p.reset(0.0)
        for current, speed, target in np.loadtxt("readings.txt", ndmin=2):
            u = p.step(float(current), float(speed), float(target))
            print(p.last_action, repr(u))
    """)
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                         text=True, check=True).stdout.split()
    _assert_sequence([int(a) for a in out[0::2]], [float(u) for u in out[1::2]], ref_a, ref_u)


@pytest.mark.parametrize("case", ["truncated", "corrupt", "text", "version", "format",
                                  "controller-version", "no-controller", "missing-array",
                                  "missing-file"])
def test_numpy_loader_refuses_bad_files(bad_files, case, tmp_path):
    mod = _import_loader(export_numpy(_make("untrained"), tmp_path)[0])
    path, word = bad_files[case]
    with pytest.raises(mod.PolicyFileError, match=re.escape(word)):
        mod.load(path)


def test_numpy_step_refuses_nonfinite(tmp_path):
    mod = _import_loader(export_numpy(_make("untrained"), tmp_path)[0])
    p = mod.load()
    with pytest.raises(ValueError, match="non-finite"):
        p.step(0.0, float("nan"), 10.0)


# --------------------------------------------------------------------------- ONNX
def test_onnx_parity(controller, states, tmp_path):
    import onnx
    import onnxruntime as ort

    (path,) = export_onnx(controller, tmp_path)
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert [i.name for i in model.graph.input] == ["state"]
    assert [o.name for o in model.graph.output] == ["q_values", "action", "du"]
    meta = {p.key: p.value for p in model.metadata_props}
    assert json.loads(meta["action_values"]) == pytest.approx(list(controller.task.action_values))
    assert float(meta["u_min"]) == controller.task.config.u_min
    assert meta["weights_fingerprint"] == fingerprint(fold(controller))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    q, a, du = sess.run(None, {"state": states.astype(np.float32)})
    assert q.shape == (N_STATES, controller.task.n_actions) and a.dtype == np.int64
    _agreement(controller, states, a, q)
    np.testing.assert_array_equal(du, controller.task.action_values[a].astype(np.float32))
    q1, a1, _ = sess.run(None, {"state": states[:1].astype(np.float32)})
    assert a1.shape == (1,) and a1[0] == a[0]
    np.testing.assert_allclose(q1[0], q[0], rtol=1e-6)


# --------------------------------------------------------------------------- C
@pytest.fixture(scope="module")
def c_build(controller, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("c")
    export_c(controller, d)
    return build_host_test(d)


def _floats(rows: np.ndarray) -> str:
    return "".join(" ".join(np.format_float_scientific(np.float32(v), unique=True) for v in r)
                   + "\n" for r in rows)


@needs_gcc
def test_c_sources_are_self_contained(tmp_path):
    paths = export_c(_make("untrained"), tmp_path, "left_wheel")
    header, source = (p.read_text() for p in paths[:2])
    includes = re.findall(r"#include\s*(\S+)", header + source)
    assert sorted(includes) == ['"left_wheel.h"', "<math.h>"]
    for word in ("malloc", "calloc", "realloc", "free(", "double"):
        assert word not in source, word
    # No mutable arrays at file scope: all that changes lives in the caller's struct.
    assert not re.search(r"^(static\s+)?float\s+\w+\s*\[", source, re.M)
    assert "static const float w_state" in source and "left_wheel_step" in header
    assert fingerprint(fold(_make("untrained"))) in header
    for unit in ("A", "rad/s", "normalised"):
        assert unit in header
    # The firmware part stays clean under the stricter MCU warnings too.
    subprocess.run(["gcc", *STRICT_CFLAGS, *MCU_CFLAGS, "-c", "left_wheel.c"], cwd=tmp_path,
                   check=True, capture_output=True)
    build_host_test(tmp_path, "left_wheel")


@needs_gcc
def test_c_parity(controller, states, c_build):
    out = subprocess.run([str(c_build), "q"], input=_floats(states), capture_output=True,
                         text=True, check=True).stdout
    arr = np.loadtxt(io.StringIO(out), ndmin=2)
    assert arr.shape == (N_STATES, 1 + controller.task.n_actions)
    _agreement(controller, states, arr[:, 0].astype(np.int64), arr[:, 1:])


@needs_gcc
def test_c_step_sequence(controller, c_build):
    readings, targets, ref_a, ref_u = _record(controller)
    out = subprocess.run([str(c_build), "step", "0"],
                         input=_floats(np.column_stack([readings, targets])),
                         capture_output=True, text=True, check=True).stdout
    arr = np.loadtxt(io.StringIO(out), ndmin=2)
    _assert_sequence(arr[:, 0].astype(int), arr[:, 1], ref_a, ref_u)


@needs_gcc
def test_c_nonfinite_input_holds_u(c_build):
    out = subprocess.run([str(c_build), "step", "0.25"],
                         input="1 10 20\nnan 10 20\n1 inf 20\n1 10 20\n",
                         capture_output=True, text=True, check=True).stdout
    arr = np.loadtxt(io.StringIO(out), ndmin=2)
    assert arr[0, 0] >= 0 and arr[3, 0] >= 0
    assert list(arr[1:3, 0]) == [-1, -1]
    assert arr[1, 1] == arr[0, 1] == arr[2, 1]
    out = subprocess.run([str(c_build), "q"], input="0 0 nan 0\n", capture_output=True,
                         text=True, check=True).stdout
    assert out.split()[0] == "-1"


# --------------------------------------------------------------------------- speed change
# Controllers whose state[0] is the speed change since the last decision (rad/s per cycle),
# not the current. The networks are random ones whose decisions depend on that input (on the
# recorded run, over half of them change if state[0] were the current or 0; checked by
# test_speed_change_run_exercises_state0), so a layout bug in an export changes actions.
SPEED_CHANGE_KINDS = ["tanh-linear", "sigmoid"]
# Resets in the middle of the run, during speed transients (targets change every 50 cycles,
# and the reset's U0 moves the motor): the first decision after each must see speed change 0,
# not the change since the decision before the reset, which would pick another action there
# (checked by test_speed_change_run_exercises_state0).
RESETS = {52: 0.3, 202: -0.5}


def _random_controller(task: SpeedTask, kind: str, seeds: dict[str, int],
                       scale: np.ndarray) -> NFQController:
    """A random network of ``kind`` (SPEED_CHANGE_KINDS) as a controller of ``task``."""
    hidden, hidden_act, out_act = {"tanh-linear": ((16, 8), "tanh", "linear"),
                                   "sigmoid": ((8,), "sigmoid", "sigmoid")}[kind]
    q = _random_q(task, np.random.default_rng(seeds[kind]), hidden, hidden_act, out_act,
                  input_scale=scale)
    return NFQController(q, task)


def _make_speed_change(kind: str) -> NFQController:
    task = SpeedTask(SpeedTaskConfig(load_signal="speed_change"))
    # input scale 1/2 (rad/s per cycle)^-1 on state[0]: speed changes are a few rad/s per cycle
    return _random_controller(task, kind, {"tanh-linear": 5, "sigmoid": 1},
                              1.0 / np.array([2.0, 0.5, 50.0, 50.0, 0.15]))


@pytest.fixture(scope="module", params=SPEED_CHANGE_KINDS)
def speed_change_ctl(request) -> NFQController:
    return _make_speed_change(request.param)


@pytest.fixture(scope="module")
def speed_change_run(speed_change_ctl):
    """The controller's closed-loop run with RESETS: readings, targets, actions, outputs."""
    return _record(speed_change_ctl, resets=RESETS)


def _step_lines(readings: np.ndarray, targets: np.ndarray, resets: dict[int, float]) -> str:
    """The C host test's ``step`` input: "current speed target" lines, "reset U0" lines."""
    rows = _floats(np.column_stack([readings, targets])).splitlines(keepends=True)
    for t in sorted(resets, reverse=True):
        rows.insert(t, f"reset {resets[t]!r}\n")
    return "".join(rows)


def test_speed_change_run_exercises_state0(speed_change_ctl, speed_change_run):
    """The recorded run catches a wrong state[0]: the current, a speed change not cleared by
    reset, or none, would each change actions the exports are compared on."""
    readings, targets, ref_a, _ = speed_change_run
    ctl = speed_change_ctl
    band = ctl.task.config.band
    ctl.reset(np.zeros(1))
    with_current = with_zero = 0
    for t, ((current, speed), target) in enumerate(zip(readings, targets, strict=True)):
        if t in RESETS:
            # the speed change the first decision after a reset would see without the reset
            stale = compress_speed_change(speed - readings[t - 1, 1], band)
            ctl.reset(np.array([RESETS[t]]))
            s = np.array([[stale, ctl.u[0], target - speed, speed]])
            assert ctl.q.greedy(s)[0] != ref_a[t], f"reset at cycle {t} not exercised"
        ctl(Reading(np.array([current]), np.array([speed])), np.array([target]))
        s = ctl.last_states.copy()
        assert ctl.last_actions[0] == ref_a[t]
        assert s[0, 0] == (0.0 if t == 0 or t in RESETS
                           else compress_speed_change(speed - readings[t - 1, 1], band))
        s[0, 0] = current
        with_current += int(ctl.q.greedy(s)[0] != ref_a[t])
        s[0, 0] = 0.0
        with_zero += int(ctl.q.greedy(s)[0] != ref_a[t])
    assert with_current > 20 and with_zero > 20, (with_current, with_zero)
    assert len(np.unique(ref_a)) >= 4  # not a saturated network that always picks one action


def test_numpy_speed_change_sequence(speed_change_ctl, speed_change_run, tmp_path):
    readings, targets, ref_a, ref_u = speed_change_run
    py, npz = export_numpy(speed_change_ctl, tmp_path)
    policy = _import_loader(py).load(npz)
    assert policy.load_signal == "speed_change"
    assert policy.state_names == speed_change_ctl.task.config.state_names
    assert policy.state_units == speed_change_ctl.task.config.state_units
    policy.reset(0.0)
    actions, outputs = [], []
    for t, ((current, speed), target) in enumerate(zip(readings, targets, strict=True)):
        if t in RESETS:
            policy.reset(RESETS[t])
            assert policy.previous_speed is None
        outputs.append(policy.step(float(current), float(speed), float(target)))
        actions.append(policy.last_action)
    _assert_sequence(actions, outputs, ref_a, ref_u)


def test_numpy_speed_change_ignores_current(speed_change_ctl, speed_change_run, tmp_path):
    """Any finite current gives the same decisions: it is not an input of this layout."""
    readings, targets, ref_a, ref_u = speed_change_run
    policy = _import_loader(export_numpy(speed_change_ctl, tmp_path)[0]).load()
    policy.reset(0.0)
    actions, outputs = [], []
    for t, ((_, speed), target) in enumerate(zip(readings, targets, strict=True)):
        if t in RESETS:
            policy.reset(RESETS[t])
        outputs.append(policy.step(1e3 * (-1) ** t, float(speed), float(target)))
        actions.append(policy.last_action)
    _assert_sequence(actions, outputs, ref_a, ref_u)
    with pytest.raises(ValueError, match="non-finite"):  # the documented simple rule
        policy.step(float("nan"), 0.0, 0.0)


def test_numpy_old_task_without_load_signal_is_current(tmp_path):
    """Files written before "load_signal" existed lack the key: the paper's layout."""
    ctl = _make("tanh-linear")
    task = ctl.task.config.to_dict()
    del task["load_signal"]
    old = _rewrite(ctl.save(tmp_path / "new.npz"), tmp_path / "old.npz", {"task": task})
    mod = _import_loader(export_numpy(ctl, tmp_path / "out")[0])
    policy = mod.load(old)
    assert policy.load_signal == "current"
    assert policy.state_names == STATE_NAMES and policy.state_units == STATE_UNITS
    readings, targets, ref_a, ref_u = _record(NFQController.load(old))
    _assert_sequence(*_replay(policy, readings, targets), ref_a, ref_u)


def test_numpy_refuses_unknown_load_signal(tmp_path):
    ctl = _make_speed_change("sigmoid")
    task = {**ctl.task.config.to_dict(), "load_signal": "torque"}
    bad = _rewrite(ctl.save(tmp_path / "ctl.npz"), tmp_path / "bad.npz", {"task": task})
    mod = _import_loader(export_numpy(ctl, tmp_path / "out")[0])
    with pytest.raises(mod.PolicyFileError, match="unknown load_signal 'torque'"):
        mod.load(bad)


def test_numpy_loader_controller_version_1(tmp_path):
    """As NFQController.load: a version-1 file on the current reads the same, one learned on
    the raw speed change (version 1 did not compress it) is refused."""
    ctl = _make("tanh-linear")
    v1 = _rewrite(ctl.save(tmp_path / "cur.npz"), tmp_path / "cur_v1.npz",
                  {"controller_version": 1})
    mod = _import_loader(export_numpy(ctl, tmp_path / "out")[0])
    policy = mod.load(v1)
    readings, targets, ref_a, ref_u = _record(ctl)
    _assert_sequence(*_replay(policy, readings, targets), ref_a, ref_u)
    raw = _rewrite(_make_speed_change("sigmoid").save(tmp_path / "sc.npz"),
                   tmp_path / "sc_v1.npz", {"controller_version": 1})
    with pytest.raises(mod.PolicyFileError, match="raw speed change"):
        mod.load(raw)


def test_onnx_speed_change_metadata_and_caller_state(speed_change_ctl, speed_change_run,
                                                      tmp_path):
    """The model names the layout, and the state formed as export_onnx documents (speed
    change kept by the caller, cleared at reset) gives the controller's decisions."""
    import onnx
    import onnxruntime as ort

    (path,) = export_onnx(speed_change_ctl, tmp_path)
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["load_signal"] == "speed_change"
    assert meta["state_layout"] == ("speed_change [rad/s per cycle], u [normalised], "
                                    "error [rad/s], speed [rad/s]")
    assert json.loads(meta["task"])["load_signal"] == "speed_change"
    assert "speed_change [rad/s per cycle]" in model.graph.doc_string
    assert "current" not in meta["state_layout"] + model.graph.doc_string
    # the compression and the band it needs, as a caller reads them
    assert "band * asinh((w_t - w_(t-1)) / band) with band = 5.0 rad/s" in (
        model.graph.doc_string)
    band = json.loads(meta["task"])["band"]
    assert band == speed_change_ctl.task.config.band == 5.0
    readings, targets, ref_a, ref_u = speed_change_run
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    cfg = speed_change_ctl.task.config
    u, previous, actions, outputs = 0.0, None, [], []
    for t, ((_, speed), target) in enumerate(zip(readings, targets, strict=True)):
        if t in RESETS:
            u, previous = RESETS[t], None
        change = 0.0 if previous is None else band * np.arcsinh((speed - previous) / band)
        previous = speed
        state = np.array([[change, u, target - speed, speed]], dtype=np.float32)
        _, a, du = sess.run(None, {"state": state})
        u = min(max(u + float(du[0]), cfg.u_min), cfg.u_max)
        actions.append(int(a[0]))
        outputs.append(u)
    _assert_sequence(actions, outputs, ref_a, ref_u)


def test_onnx_current_metadata(tmp_path):
    import onnx

    (path,) = export_onnx(_make("untrained"), tmp_path)
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["load_signal"] == "current"
    assert meta["state_layout"].startswith("current [A], u [normalised]")


# --------------------------------------------------------------------------- load estimate
# Controllers whose state[0] is the load estimate less its prior (load_estimate.py): the
# exports keep the estimator's memory themselves, across the run and cleared at reset.
LOAD_PRIOR = 0.05  # A per rad/s per cycle, near what the recorded run's motor model reads


def _make_load_estimate(kind: str) -> NFQController:
    task = SpeedTask(SpeedTaskConfig(load_signal="load_estimate", load_prior=LOAD_PRIOR))
    # input scale 1/0.003 on state[0]: the recorded run moves the estimate by ~0.01
    return _random_controller(task, kind, {"tanh-linear": 7, "sigmoid": 4},
                              1.0 / np.array([0.003, 0.5, 50.0, 50.0, 0.15]))


@pytest.fixture(scope="module", params=SPEED_CHANGE_KINDS)
def load_estimate_ctl(request) -> NFQController:
    return _make_load_estimate(request.param)


@pytest.fixture(scope="module")
def load_estimate_run(load_estimate_ctl):
    return _record(load_estimate_ctl, resets=RESETS)


def test_load_estimate_run_exercises_state0(load_estimate_ctl, load_estimate_run):
    """The recorded run catches a wrong state[0]: the current, 0, or an estimate not
    cleared by reset would each change actions the exports are compared on."""
    readings, targets, ref_a, _ = load_estimate_run
    ctl = load_estimate_ctl
    ctl.reset(np.zeros(1))
    kept_over_resets = LoadEstimator(LOAD_PRIOR, ctl.task.config.band)
    kept_over_resets.reset(1)
    with_current = with_zero = with_stale = 0
    for t, ((current, speed), target) in enumerate(zip(readings, targets, strict=True)):
        if t in RESETS:
            ctl.reset(np.array([RESETS[t]]))
        ctl(Reading(np.array([current]), np.array([speed])), np.array([target]))
        stale = kept_over_resets(np.array([current]), np.array([speed]))[0] - LOAD_PRIOR
        s = ctl.last_states.copy()
        assert ctl.last_actions[0] == ref_a[t]
        if t in RESETS:
            assert s[0, 0] == 0.0

        def differs(value: float, state: np.ndarray = s, t: int = t) -> int:
            state[0, 0] = value
            return int(ctl.q.greedy(state)[0] != ref_a[t])

        with_current += differs(current)
        with_zero += differs(0.0)
        with_stale += differs(stale)
    assert with_current > 20 and with_zero > 20 and with_stale > 0, (
        with_current, with_zero, with_stale)
    assert len(np.unique(ref_a)) >= 4


def test_numpy_load_estimate_sequence(load_estimate_ctl, load_estimate_run, tmp_path):
    readings, targets, ref_a, ref_u = load_estimate_run
    py, npz = export_numpy(load_estimate_ctl, tmp_path)
    loader = _import_loader(py)
    assert (loader.CHANGE_BANDS, loader.FORGETTING, loader.HELD_SMOOTHING) == (
        CHANGE_BANDS, FORGETTING, HELD_SMOOTHING)
    policy = loader.load(npz)
    assert policy.load_signal == "load_estimate"
    assert policy.state_units == load_estimate_ctl.task.config.state_units
    policy.reset(0.0)
    actions, outputs = [], []
    for t, ((current, speed), target) in enumerate(zip(readings, targets, strict=True)):
        if t in RESETS:
            policy.reset(RESETS[t])
        outputs.append(policy.step(float(current), float(speed), float(target)))
        actions.append(policy.last_action)
    _assert_sequence(actions, outputs, ref_a, ref_u)


def test_onnx_load_estimate_metadata_and_caller_state(load_estimate_ctl, load_estimate_run,
                                                       tmp_path):
    """The model names the layout and the prior; the caller's own estimator forms state[0]."""
    import onnx
    import onnxruntime as ort

    (path,) = export_onnx(load_estimate_ctl, tmp_path)
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["load_signal"] == "load_estimate"
    assert json.loads(meta["task"])["load_prior"] == LOAD_PRIOR
    assert f"load_prior = {LOAD_PRIOR!r} A per rad/s per cycle" in model.graph.doc_string
    readings, targets, ref_a, ref_u = load_estimate_run
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    cfg = load_estimate_ctl.task.config
    estimator = LoadEstimator(LOAD_PRIOR, cfg.band)
    estimator.reset(1)
    u, actions, outputs = 0.0, [], []
    for t, ((current, speed), target) in enumerate(zip(readings, targets, strict=True)):
        if t in RESETS:
            u = RESETS[t]
            estimator.reset(1)
        load = estimator(np.array([current]), np.array([speed]))[0] - LOAD_PRIOR
        state = np.array([[load, u, target - speed, speed]], dtype=np.float32)
        _, a, du = sess.run(None, {"state": state})
        u = min(max(u + float(du[0]), cfg.u_min), cfg.u_max)
        actions.append(int(a[0]))
        outputs.append(u)
    _assert_sequence(actions, outputs, ref_a, ref_u)


@needs_gcc
def test_c_load_estimate_step_sequence_under_strict_flags(load_estimate_ctl, load_estimate_run,
                                                          tmp_path):
    sources = generate_c(fold(load_estimate_ctl), "wheel")
    assert '#define WHEEL_LOAD_SIGNAL "load_estimate"' in sources["wheel.h"]
    assert "#define WHEEL_LOAD_ESTIMATE_INPUT 1" in sources["wheel.h"]
    for file, text in sources.items():
        (tmp_path / file).write_text(text)
    subprocess.run(["gcc", *STRICT_CFLAGS, *MCU_CFLAGS, "-c", "wheel.c"], cwd=tmp_path,
                   check=True, capture_output=True)
    export_c(load_estimate_ctl, tmp_path / "build")
    binary = build_host_test(tmp_path / "build")
    readings, targets, ref_a, ref_u = load_estimate_run
    out = subprocess.run([str(binary), "step", "0"],
                         input=_step_lines(readings, targets, RESETS),
                         capture_output=True, text=True, check=True).stdout
    arr = np.loadtxt(io.StringIO(out), ndmin=2)
    _assert_sequence(arr[:, 0].astype(int), arr[:, 1], ref_a, ref_u)


@pytest.fixture(scope="module")
def speed_change_c_build(speed_change_ctl, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("c_speed_change")
    export_c(speed_change_ctl, d)
    return build_host_test(d)


def test_c_header_names_load_signal(tmp_path):
    sc = generate_c(fold(_make_speed_change("sigmoid")), "wheel")["wheel.h"]
    assert '#define WHEEL_LOAD_SIGNAL "speed_change"' in sc
    assert "#define WHEEL_SPEED_CHANGE_INPUT 1" in sc
    assert " *   [0] speed_change [rad/s per cycle]: speed change since the last decision" in sc
    assert "band * asinhf((speed_rad_s - previous_speed) / band)" in sc
    assert "#define WHEEL_BAND_RAD_S (5.e+00f)" in sc
    assert "(expf, asinhf, isfinite)" in sc
    assert "[0] current" not in sc
    cur = generate_c(fold(_make("untrained")), "wheel")["wheel.h"]
    assert '#define WHEEL_LOAD_SIGNAL "current"' in cur
    assert "#define WHEEL_SPEED_CHANGE_INPUT 0" in cur
    assert " *   [0] current [A]: measured armature current I" in cur
    assert "speed_change [" not in cur
    assert "asinhf" not in cur


@needs_gcc
def test_c_speed_change_strict_flags(tmp_path):
    """The speed-change step (the struct's previous speed) stays clean under MCU warnings."""
    export_c(_make_speed_change("sigmoid"), tmp_path, "left_wheel")
    source = (tmp_path / "left_wheel.c").read_text()
    assert re.search(r"state\[0\] = ctl->has_previous\s*\?\s*LEFT_WHEEL_BAND_RAD_S\s*\*\s*"
                     r"asinhf\(\(speed_rad_s - ctl->previous_speed\) / LEFT_WHEEL_BAND_RAD_S\)"
                     r"\s*:\s*0\.0f;", source)
    subprocess.run(["gcc", *STRICT_CFLAGS, *MCU_CFLAGS, "-c", "left_wheel.c"], cwd=tmp_path,
                   check=True, capture_output=True)


@needs_gcc
def test_c_speed_change_step_sequence(speed_change_ctl, speed_change_run,
                                      speed_change_c_build):
    readings, targets, ref_a, ref_u = speed_change_run
    out = subprocess.run([str(speed_change_c_build), "step", "0"],
                         input=_step_lines(readings, targets, RESETS),
                         capture_output=True, text=True, check=True).stdout
    arr = np.loadtxt(io.StringIO(out), ndmin=2)
    _assert_sequence(arr[:, 0].astype(int), arr[:, 1], ref_a, ref_u)


@needs_gcc
def test_c_speed_change_held_cycle_keeps_previous_speed(speed_change_ctl, speed_change_run,
                                                        speed_change_c_build):
    """A non-finite input (here the current, which this layout does not use: one rule for
    all) holds U and is no decision: the next speed change is from the last decision, not
    from the held line's speed (50 rad/s off, which would change the decisions)."""
    readings, targets, _, _ = speed_change_run
    n = 120
    lines = _step_lines(readings[:n], targets[:n], {}).splitlines(keepends=True)
    held = [f"nan {float(readings[t, 1]) + 50.0!r} {float(targets[t])!r}\n" for t in range(n)]
    lines = [x for pair in zip(lines, held, strict=True) for x in pair]  # a NaN after each
    out = subprocess.run([str(speed_change_c_build), "step", "0"], input="".join(lines),
                         capture_output=True, text=True, check=True).stdout
    arr = np.loadtxt(io.StringIO(out), ndmin=2)
    assert (arr[1::2, 0] == -1).all() and (arr[1::2, 1] == arr[0::2, 1]).all()
    # The controller on the same readings without the held lines (open loop).
    ctl = speed_change_ctl
    ctl.reset(np.zeros(1))
    ref_a, ref_u = [], []
    for (current, speed), target in zip(readings[:n], targets[:n], strict=True):
        ref_u.append(float(ctl(Reading(np.array([current]), np.array([speed])),
                               np.array([target]))[0]))
        ref_a.append(int(ctl.last_actions[0]))
    _assert_sequence(arr[0::2, 0].astype(int), arr[0::2, 1], np.array(ref_a), np.array(ref_u))


# Jumps of 20 bands in one cycle (a free wheel at a step in U): the speed-change input is
# then compressed far from the raw change (band * asinh(20) = 3.7 bands), and on many of
# these readings the raw change would pick another action.
JUMP_BANDS = 20.0


def _jump_cases(ctl: NFQController) -> list[tuple[float, float, float, float]]:
    """(u0, first speed, second speed, target) after a reset, the speeds 20 bands apart."""
    jump = JUMP_BANDS * ctl.task.config.band
    return [(u0, w0, w0 + sign * jump, target)
            for u0 in (-0.625, -0.25, 0.25, 0.625) for w0 in (-60.0, -20.0, 20.0)
            for sign in (1.0, -1.0) for target in (-80.0, -30.0, 0.0, 30.0, 80.0)]


def _jump_reference(ctl: NFQController):
    """The controller on the jump cases: actions and outputs of both steps of each, the
    compressed state[0] of each second step, and how many second steps the raw change would
    decide differently."""
    band = ctl.task.config.band
    actions, outputs, compressed, raw_differs = [], [], [], 0
    for u0, w0, w1, target in _jump_cases(ctl):
        ctl.reset(np.array([u0]))
        for w in (w0, w1):
            outputs.append(float(ctl(Reading(np.zeros(1), np.array([w])),
                                     np.array([target]))[0]))
            actions.append(int(ctl.last_actions[0]))
        s = ctl.last_states.copy()
        assert s[0, 0] == compress_speed_change(w1 - w0, band)
        assert abs(s[0, 0]) == pytest.approx(band * np.arcsinh(JUMP_BANDS))
        compressed.append(s[0, 0])
        s[0, 0] = w1 - w0
        raw_differs += int(ctl.q.greedy(s)[0] != actions[-1])
    return np.array(actions), np.array(outputs), np.array(compressed), raw_differs


def test_numpy_speed_change_large_jump_is_compressed(speed_change_ctl, tmp_path):
    """A 20-band speed change in one cycle enters the state compressed, as in the controller:
    state[0] = band * asinh(change / band), not the raw change."""
    ref_a, ref_u, ref_s0, raw_differs = _jump_reference(speed_change_ctl)
    assert raw_differs >= 20, raw_differs  # the raw change would fail the comparison
    policy = _import_loader(export_numpy(speed_change_ctl, tmp_path)[0]).load()
    actions, outputs, state0 = [], [], []
    for u0, w0, w1, target in _jump_cases(speed_change_ctl):
        policy.reset(u0)
        for w in (w0, w1):
            outputs.append(policy.step(0.0, w, target))
            actions.append(policy.last_action)
        state0.append(policy._state[0])  # the state the last step decided on
    np.testing.assert_array_equal(state0, ref_s0)
    _assert_sequence(actions, outputs, ref_a, ref_u)


@needs_gcc
def test_c_speed_change_large_jump_is_compressed(speed_change_ctl, speed_change_c_build):
    """The C step compresses a 20-band speed change as the controller does (the decisions
    after each jump, many of which the raw change would change)."""
    ref_a, ref_u, _, raw_differs = _jump_reference(speed_change_ctl)
    assert raw_differs >= 20, raw_differs
    lines = "".join(f"reset {u0!r}\n0 {w0!r} {target!r}\n0 {w1!r} {target!r}\n"
                    for u0, w0, w1, target in _jump_cases(speed_change_ctl))
    out = subprocess.run([str(speed_change_c_build), "step", "0"], input=lines,
                         capture_output=True, text=True, check=True).stdout
    arr = np.loadtxt(io.StringIO(out), ndmin=2)
    # U restarts at each reset, so only a case's two steps accumulate rounding
    np.testing.assert_array_equal(arr[:, 0].astype(int), ref_a)
    np.testing.assert_allclose(arr[:, 1], ref_u, rtol=0, atol=2 * 2.0**-23)


# --------------------------------------------------------------------------- command
@pytest.fixture()
def app() -> typer.Typer:
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    register(app)

    @app.callback()
    def _root() -> None:
        """Test application."""

    return app


@pytest.mark.parametrize("fmt,files", [
    ("numpy", ["nfq_policy.py", "nfq_policy.npz"]),
    ("onnx", ["nfq_policy.onnx"]),
    ("c", ["nfq_policy.h", "nfq_policy.c", "nfq_policy_host_test.c"]),
])
def test_command_writes_each_format(app, tmp_path, fmt, files):
    ctl = _make("untrained")
    ctl.save(tmp_path / "ctl.npz")
    result = CliRunner().invoke(app, ["export", str(tmp_path / "ctl.npz"), "--format", fmt,
                                      "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(files)


def test_command_all_formats_and_name(app, tmp_path):
    _make("untrained").save(tmp_path / "ctl.npz")
    result = CliRunner().invoke(app, ["export", str(tmp_path / "ctl.npz"), "-f", "all",
                                      "--out", str(tmp_path / "o"), "--name", "wheel0"])
    assert result.exit_code == 0, result.output
    assert {p.name for p in (tmp_path / "o").iterdir()} == {
        "wheel0.py", "wheel0.npz", "wheel0.onnx", "wheel0.h", "wheel0.c",
        "wheel0_host_test.c"}


@pytest.mark.parametrize("case", ["truncated", "corrupt", "text", "version", "format",
                                  "controller-version", "no-controller", "missing-array",
                                  "missing-file"])
def test_command_refuses_bad_controller(app, bad_files, case, tmp_path):
    path, word = bad_files[case]
    result = CliRunner().invoke(app, ["export", str(path), "--format", "c", "--out",
                                      str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "error:" in result.output and word in result.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args", [["--format", "rust"], ["--format", "c", "--name", "1abc"],
                                  ["--format", "c", "--name", "class"]])
def test_command_refuses_bad_options(app, tmp_path, args):
    _make("untrained").save(tmp_path / "ctl.npz")
    result = CliRunner().invoke(app, ["export", str(tmp_path / "ctl.npz"), *args])
    assert result.exit_code == 2


def test_api_refuses_bad_input(bad_files, tmp_path):
    with pytest.raises(ValueError, match="unknown export format"):
        export(_make("untrained"), "tflite", tmp_path)
    with pytest.raises(ValueError, match="version"):
        load_controller(bad_files["version"][0])
