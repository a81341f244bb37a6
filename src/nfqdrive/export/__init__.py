"""Deploy a learned speed controller: a NumPy module, an ONNX graph, or plain C for firmware.

Each export reproduces :class:`~nfqdrive.control.nfq_controller.NFQController`'s greedy
decisions for the same controller file: state (load signal -- the current I [A], or the speed
change since the last cycle [rad/s], compressed beyond one band, for a controller learned
over several loads -- U, E = target - speed [rad/s], speed [rad/s]), action argmin_a Q
(ties: lowest index), output U <- clip(U + dU[a]).
See docs/export.md for how to call each one and what agreement is guaranteed.
"""

from __future__ import annotations

import keyword
import os
from pathlib import Path

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.export.c_export import build_host_test, export_c, generate_c
from nfqdrive.export.network import FoldedPolicy, fold
from nfqdrive.export.numpy_export import export_numpy
from nfqdrive.export.onnx_export import build_model, export_onnx

FORMATS = ("numpy", "onnx", "c")

__all__ = [
    "FORMATS", "FoldedPolicy", "build_host_test", "build_model", "export", "export_c",
    "export_numpy", "export_onnx", "fold", "generate_c", "load_controller",
]


def load_controller(path: str | os.PathLike[str]) -> NFQController:
    """Read a controller file; any problem (missing, corrupt, truncated, another format or
    version, a Q-function without a controller) raises ``ValueError`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"controller file {path} does not exist or is not a file")
    try:
        return NFQController.load(path)
    except OSError as exc:
        raise ValueError(f"cannot read controller file {path}: {exc}") from exc


def check_name(name: str) -> str:
    """``name`` if it can be a C identifier and a Python module name, else ``ValueError``."""
    if not (name.isascii() and name.isidentifier()) or keyword.iskeyword(name):
        raise ValueError(
            f"name {name!r} must be an ASCII identifier (letters, digits, '_'; not starting "
            "with a digit, not a Python keyword): it names the C symbols and the Python module"
        )
    return name


def export(controller: NFQController | str | os.PathLike[str], fmt: str,
           out_dir: str | os.PathLike[str], name: str = "nfq_policy") -> list[Path]:
    """Export ``controller`` (an NFQController or a controller file) as ``fmt`` into
    ``out_dir``; returns the paths written. ``fmt`` is one of :data:`FORMATS`."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; choose from {', '.join(FORMATS)}")
    check_name(name)
    if not isinstance(controller, NFQController):
        controller = load_controller(controller)
    writer = {"numpy": export_numpy, "onnx": export_onnx, "c": export_c}[fmt]
    return writer(controller, Path(out_dir), name)
