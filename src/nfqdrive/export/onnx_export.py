"""ONNX export: the greedy policy as one graph, states (N, 4) in, Q-values, action and dU out.

The graph is stateless: the caller forms the state, including its first column by the
controller's load signal (named in the model's metadata), and integrates U.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from nfqdrive.control.nfq_controller import CONTROLLER_KIND, CONTROLLER_VERSION, NFQController
from nfqdrive.export.network import FoldedPolicy, fingerprint, fold

#: Opset 17 / IR 8 (ONNX 1.12, 2022): every op used here exists there unchanged, and runtimes
#: from onnxruntime 1.13 on (and most embedded runtimes) load it.
OPSET = 17
IR_VERSION = 8

INPUT = "state"
OUTPUT_Q = "q_values"
OUTPUT_ACTION = "action"
OUTPUT_DU = "du"


def _require_onnx() -> Any:
    try:
        import onnx
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise ImportError(
            "the ONNX export needs the 'onnx' package: pip install 'nfqdrive[export]'"
        ) from exc
    return onnx


# How the caller forms state[0] beyond LOAD_SIGNALS' one-line meaning: the speed change needs
# the caller to remember the speed of its previous decision, which the graph cannot, and the
# task's band ("{band}": filled in per controller, also in the metadata "task").
_FORMED_BY = {
    "current": "",
    "speed_change": (" with band = {band} rad/s (the task's band) and w_(t-1) the speed at "
                     "the caller's previous decision, which the caller keeps; 0 at the first "
                     "decision after a reset"),
    "load_estimate": (" with load_prior = {prior} A per rad/s per cycle and band = {band} rad/s "
                      "(the metadata task's): the caller runs the estimate over its readings "
                      "(nfqdrive.control.load_estimate.LoadEstimator, or the C and NumPy "
                      "exports' step) and keeps it; 0 at the first decision after a reset"),
}


def formed_by(policy: FoldedPolicy) -> str:
    """How the caller forms state[0], after LOAD_SIGNALS' meaning (the graph's doc string)."""
    return _FORMED_BY[policy.load_signal].format(band=repr(policy.task_config.band),
                                                 prior=repr(policy.task_config.prior))


def state_layout(policy: FoldedPolicy) -> str:
    """The input's columns as "name [unit], ...", e.g. "speed_change [rad/s per cycle], u
    [normalised], error [rad/s], speed [rad/s]" (the model's ``state_layout`` metadata)."""
    return ", ".join(f"{nm} [{un}]" for nm, un in zip(policy.state_names, policy.state_units,
                                                     strict=True))


def build_model(policy: FoldedPolicy, *, producer_version: str = "") -> Any:
    """The ``onnx.ModelProto`` of a folded policy (see :func:`export_onnx` for its I/O)."""
    onnx = _require_onnx()
    from onnx import TensorProto, helper, numpy_helper

    inits: list[Any] = []
    nodes: list[Any] = []

    def const(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def node(op: str, inputs: list[str], output: str, **attrs: Any) -> str:
        nodes.append(helper.make_node(op, inputs, [output], name=output, **attrs))
        return output

    f32 = np.float32
    # First layer: the state part once per state, then one bias row per action broadcast
    # over (N, 1, h1) + (n_actions, h1) -> (N, n_actions, h1).
    h = node("MatMul", [INPUT, const("w_state", policy.w_state.T.astype(f32))], "state_part")
    h = node("Unsqueeze", [h, const("axis1", np.array([1], dtype=np.int64))], "state_part_3d")
    h = node("Add", [h, const("bias_per_action", policy.bias_per_action.astype(f32))], "pre0")
    for i, (w, b) in enumerate(policy.rest, start=1):
        h = node("Tanh", [h], f"h{i - 1}")
        h = node("MatMul", [h, const(f"w{i}", w.T.astype(f32))], f"mm{i}")
        h = node("Add", [h, const(f"b{i}", b.astype(f32))], f"pre{i}")
    z = node("Squeeze", [h, const("axis2", np.array([2], dtype=np.int64))], "z")
    # argmin on z, not on Q: the output unit is increasing, and a float32 sigmoid would round
    # distinct far-from-zero z to the same Q and create ties the controller does not have.
    node("ArgMin", [z], OUTPUT_ACTION, axis=1, keepdims=0, select_last_index=0)
    q = node("Sigmoid", [z], "q_net") if policy.output == "sigmoid" else z
    node("Div", [q, const("target_scale", np.array(policy.target_scale, dtype=f32))], OUTPUT_Q)
    node("Gather", [const("action_values", policy.action_values.astype(f32)), OUTPUT_ACTION],
         OUTPUT_DU, axis=0)

    n = policy.n_actions
    layout = state_layout(policy)
    graph = helper.make_graph(
        nodes, "nfq_greedy_policy",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["N", 4])],
        [helper.make_tensor_value_info(OUTPUT_Q, TensorProto.FLOAT, ["N", n]),
         helper.make_tensor_value_info(OUTPUT_ACTION, TensorProto.INT64, ["N"]),
         helper.make_tensor_value_info(OUTPUT_DU, TensorProto.FLOAT, ["N"])],
        initializer=inits,
        doc_string=(
            f"Greedy NFQ speed policy. Input {INPUT} (N, 4) float32: {layout}; "
            f"{policy.state_names[0]} = {policy.load_meaning}{formed_by(policy)}; "
            f"E = target - speed. Outputs {OUTPUT_Q} (N, {n}) Q in cost units (lower is better), "
            f"{OUTPUT_ACTION} (N,) int64 argmin (ties: lowest index), {OUTPUT_DU} (N,) dU. "
            f"The caller integrates U <- clip(U + dU, {policy.u_min}, {policy.u_max})."),
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="nfqdrive",
        producer_version=producer_version, ir_version=IR_VERSION,
        doc_string="nfqdrive NFQ integrating speed controller (greedy policy)")
    meta = {
        "nfqdrive.kind": CONTROLLER_KIND,
        "nfqdrive.version": str(CONTROLLER_VERSION),
        "state_layout": layout,
        "load_signal": policy.load_signal,
        "action_values": json.dumps(policy.action_values.tolist()),
        "u_min": repr(policy.u_min),
        "u_max": repr(policy.u_max),
        "task": json.dumps(policy.task),
        "weights_fingerprint": fingerprint(policy),
    }
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    return model


def export_onnx(controller: NFQController, out_dir: Path, name: str = "nfq_policy") -> list[Path]:
    """Write ``OUT_DIR/NAME.onnx``: the controller's greedy policy as one ONNX graph.

    Input ``state``: float32 (N, 4) = (load signal, U [normalised], E = target - speed
    [rad/s], speed [rad/s]). The caller forms state[0] by the controller's layout
    (``task.load_signal``, also in the metadata ``load_signal`` and ``state_layout``): the
    measured current in A for "current"; for "speed_change" the speed change since the
    caller's previous decision compressed beyond one band, ``band * asinh((speed -
    previous_speed) / band)`` in rad/s per cycle with the task's band in rad/s (the metadata
    ``task``'s "band", also stated in the graph's doc string), 0 at the first decision after
    a reset; for "load_estimate" the load estimate less the task's "load_prior"
    (:class:`~nfqdrive.control.load_estimate.LoadEstimator`, A per rad/s per cycle). The
    graph is stateless, so that memory stays with the caller, like U.

    Outputs ``q_values`` float32 (N, n_actions) in cost units, ``action`` int64 (N,) =
    argmin (ties: lowest index) and ``du`` float32 (N,) = dU of that action. The integrator
    U <- clip(U + du, u_min, u_max) stays with the caller (u_min, u_max and the task are in
    the model's metadata). Returns the paths written.
    """
    from nfqdrive import __version__

    model = build_model(fold(controller), producer_version=__version__)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.onnx"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(model.SerializeToString())
    tmp.replace(path)
    return [path]
