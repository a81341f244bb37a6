"""QFunction: the documented formula, greedy ties, files, and evaluation without PyTorch."""

import json
import subprocess
import sys
import textwrap
import time
import zipfile

import numpy as np
import pytest

from nfqdrive.nfq import NFQConfig, QFunction
from nfqdrive.nfq.qfunction import FORMAT_VERSION

ACTIONS = np.linspace(-0.3, 0.3, 7)


def random_q(hidden=(10, 10), acts=("sigmoid", "sigmoid", "sigmoid"), state_dim=4,
             action_values=ACTIONS, seed=0, target_scale=2.0):
    rng = np.random.default_rng(seed)
    av = np.asarray(action_values, dtype=float)
    k = 1 if av.ndim == 1 else av.shape[1]
    sizes = [state_dim + k, *hidden, 1]
    layers = [(rng.normal(size=(o, i)), rng.normal(size=o))
              for i, o in zip(sizes, sizes[1:], strict=False)]
    return QFunction(layers, list(acts), av, input_offset=rng.normal(size=sizes[0]),
                     input_scale=rng.uniform(0.5, 2, size=sizes[0]), target_scale=target_scale,
                     config=NFQConfig(hidden=hidden), metadata={"note": "test"})


def by_the_docstring(q, states):
    """Q_cost = act_L(... act_1(W_1 ((x - offset) * scale) + b_1) ...) / target_scale,
    x = concat(state, action value), evaluated one (state, action) pair at a time."""
    f = {"sigmoid": lambda z: 1 / (1 + np.exp(-z)), "tanh": np.tanh, "linear": lambda z: z}
    out = np.zeros((len(states), q.n_actions))
    for n, s in enumerate(states):
        for a, value in enumerate(q.action_values):
            h = (np.concatenate([s, value]) - q.input_offset) * q.input_scale
            for (w, b), name in zip(q.layers, q.activations, strict=True):
                h = f[name](w @ h + b)
            out[n, a] = h[0] / q.target_scale
    return out


@pytest.mark.parametrize(
    ("hidden", "acts", "action_values"),
    [
        ((10, 10), ("sigmoid", "sigmoid", "sigmoid"), np.linspace(-0.3, 0.3, 7)),
        ((6,), ("tanh", "linear"), np.array([[0.0, 1.0], [1.0, 0.0], [1.0, 1.0]])),
        ((), ("sigmoid",), np.array([-1.0, 1.0])),
        ((3, 4, 5), ("tanh", "sigmoid", "tanh", "sigmoid"), np.array([0.0, 0.5, 1.0])),
    ],
)
def test_values_follow_the_documented_formula(hidden, acts, action_values):
    q = random_q(hidden, acts, action_values=action_values)
    states = np.random.default_rng(1).normal(size=(9, 4))
    expected = by_the_docstring(q, states)
    np.testing.assert_allclose(q(states), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(q(states[0]), expected[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(q.greedy(states), expected.argmin(axis=1))
    assert q.greedy(states[0]) == expected[0].argmin()
    assert np.ndim(q.greedy(states[0])) == 0


def test_greedy_ties_go_to_the_lowest_index():
    q = random_q()
    *first, (w_last, b_last) = q.layers
    # A zero output layer gives every action exactly the same value (the bias).
    tied = QFunction([*first, (np.zeros_like(w_last), b_last)], q.activations, q.action_values,
                     input_offset=q.input_offset, input_scale=q.input_scale)
    states = np.random.default_rng(2).normal(size=(5, 4))
    assert np.ptp(tied(states), axis=1).max() == 0.0
    np.testing.assert_array_equal(tied.greedy(states), np.zeros(5, dtype=int))


def test_extreme_inputs_do_not_overflow():
    q = random_q()
    values = q(np.full((2, 4), 1e6) * [[1], [-1]])
    assert np.isfinite(values).all() and (values >= 0).all()


def test_bad_states_and_bad_construction_raise():
    q = random_q()
    with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
        q(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="NaN"):
        q.greedy(np.array([0.0, np.nan, 0.0, 0.0]))
    (w0, b0), *rest = q.layers
    with pytest.raises(ValueError, match="inconsistent shapes"):
        QFunction([(w0, b0[:3]), *rest], q.activations, q.action_values)
    with pytest.raises(ValueError, match="one activation per layer"):
        QFunction(q.layers, q.activations[:2], q.action_values)
    with pytest.raises(ValueError, match="output activation"):
        QFunction(q.layers, ["sigmoid", "sigmoid", "tanh"], q.action_values)


def test_arrays_are_read_only():
    q = random_q()
    with pytest.raises(ValueError):
        q.layers[0][0][0, 0] = 1.0
    with pytest.raises(ValueError):
        q.input_scale[0] = 1.0


def test_save_load_round_trip_in_one_file(tmp_path):
    q = random_q(hidden=(6,), acts=("tanh", "linear"),
                 action_values=np.array([[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]]))
    q.metadata["trained_on"] = {"transitions": 123, "plant": "sim"}
    path = tmp_path / "q.npz"
    q.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["q.npz"]  # no temp file left
    back = QFunction.load(path)
    states = np.random.default_rng(3).normal(size=(20, 4))
    np.testing.assert_array_equal(back(states), q(states))
    np.testing.assert_array_equal(back.action_values, q.action_values)
    assert back.activations == q.activations and back.target_scale == q.target_scale
    assert back.config == q.config
    assert back.metadata == q.metadata
    for (wa, ba), (wb, bb) in zip(back.layers, q.layers, strict=True):
        np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(ba, bb)
    q.metadata["bad"] = object()
    with pytest.raises(ValueError, match="JSON"):
        q.save(tmp_path / "bad.npz")


def test_corrupt_truncated_foreign_and_other_version_files_raise(tmp_path):
    q = random_q()
    good = tmp_path / "q.npz"
    q.save(good)
    raw = good.read_bytes()

    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a readable nfqdrive QFunction file"):
        QFunction.load(tmp_path / "trunc.npz")

    flipped = bytearray(raw)
    start = raw.find(b"W0.npy") + 200  # inside the first weight array's data
    flipped[start : start + 16] = bytes(16)
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="corrupt"):
        QFunction.load(tmp_path / "flip.npz")

    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ValueError, match="not a readable"):
        QFunction.load(tmp_path / "text.npz")

    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="no header"):
        QFunction.load(tmp_path / "foreign.npz")

    with zipfile.ZipFile(good) as z:
        members = {name: z.read(name) for name in z.namelist()}
    with np.load(good) as z:
        header = json.loads(str(z["header"][()]))
        arrays = {k: z[k] for k in z.files}
    for change, match in (({"version": FORMAT_VERSION + 1}, "format version 2"),
                          ({"format": "something.else"}, "format 'something.else'")):
        arrays["header"] = np.array(json.dumps({**header, **change}))
        np.savez(tmp_path / "other.npz", **arrays)
        with pytest.raises(ValueError, match=match):
            QFunction.load(tmp_path / "other.npz")
    assert members  # the good file really is a zip of .npy members


NO_TORCH = textwrap.dedent(
    """
    import sys
    sys.modules["torch"] = None  # any import of torch now raises ImportError
    import numpy as np
    from nfqdrive.nfq.qfunction import QFunction
    from nfqdrive.nfq import QFunction as Q2, Transitions, NFQConfig
    import nfqdrive.data
    assert Q2 is QFunction
    q = QFunction.load(sys.argv[1])
    states = np.load(sys.argv[2])
    print(",".join(str(int(a)) for a in q.greedy(states)))
    print(repr(float(q(states).sum())))
    loaded = [m for m in sys.modules if m == "torch" or m.startswith("torch.")]
    assert sys.modules["torch"] is None and loaded == ["torch"], loaded
    """
)


def test_evaluation_and_data_work_without_pytorch(tmp_path):
    q = random_q()
    q.save(tmp_path / "q.npz")
    states = np.random.default_rng(4).normal(size=(30, 4))
    np.save(tmp_path / "s.npy", states)
    out = subprocess.run([sys.executable, "-c", NO_TORCH, str(tmp_path / "q.npz"),
                          str(tmp_path / "s.npy")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    greedy_line, total_line = out.stdout.strip().splitlines()
    assert [int(a) for a in greedy_line.split(",")] == q.greedy(states).tolist()
    assert float(total_line) == pytest.approx(float(q(states).sum()), rel=1e-12)


def test_single_state_greedy_is_fast_enough_for_a_33ms_loop():
    """Generous bound (the benchmark reports the real figure, ~10 us): catches a per-action
    Python loop or a per-call re-fold of the weights, not a slow machine."""
    q = random_q()
    s = np.array([0.1, 0.2, -0.3, 0.4])
    for _ in range(50):
        q.greedy(s)
    times = []
    for _ in range(300):
        t0 = time.perf_counter()
        q.greedy(s)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 1e-3


def _members(acts, hidden, count):
    base = random_q(hidden, acts)
    out = [base]
    for seed in range(1, count):
        other = random_q(hidden, acts, seed=seed)
        out.append(QFunction(other.layers, acts, base.action_values,
                             input_offset=base.input_offset, input_scale=base.input_scale,
                             target_scale=base.target_scale))
    return out


@pytest.mark.parametrize(("acts", "hidden"), [
    (("sigmoid", "sigmoid", "sigmoid"), (10, 10)), (("tanh", "linear"), (6,)),
    (("sigmoid",), ()),
])
def test_average_is_one_network_with_the_members_mean_q(acts, hidden, tmp_path):
    members = _members(acts, hidden, 3)
    mean = QFunction.average(members)
    states = np.random.default_rng(2).normal(size=(50, 4))
    expected = np.mean([q(states) for q in members], axis=0)
    np.testing.assert_allclose(mean(states), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(by_the_docstring(mean, states), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(mean.greedy(states), expected.argmin(axis=1))
    mean.save(tmp_path / "mean.npz")
    np.testing.assert_allclose(QFunction.load(tmp_path / "mean.npz")(states), expected,
                               rtol=1e-12, atol=1e-12)
    assert QFunction.average(members[:1]) is members[0]


def test_average_refuses_mismatched_members():
    members = _members(("sigmoid", "sigmoid", "sigmoid"), (10, 10), 2)
    with pytest.raises(ValueError, match="at least one"):
        QFunction.average([])
    with pytest.raises(ValueError, match="member 1"):
        QFunction.average([members[0], random_q((10, 10), seed=5)])  # other input scaling
    with pytest.raises(ValueError, match="member 1"):
        QFunction.average([members[0], random_q((8, 10))])
