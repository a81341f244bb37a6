"""NumPy export: the controller file plus a standalone loader module that needs NumPy alone."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from nfqdrive.control.nfq_controller import NFQController

LOADER_TEMPLATE = "nfq_policy.py"


def loader_source() -> str:
    """Source text of the standalone loader (``templates/nfq_policy.py``)."""
    return resources.files("nfqdrive.export").joinpath("templates", LOADER_TEMPLATE).read_text(
        encoding="utf-8")


def export_numpy(controller: NFQController, out_dir: Path, name: str = "nfq_policy") -> list[Path]:
    """Write ``OUT_DIR/NAME.py`` (the loader) and ``OUT_DIR/NAME.npz`` (the controller file).

    The loader reads the controller file format itself (checking its format name and
    version), so ``import NAME; NAME.load().step(current_A, speed_rad_s, target_rad_s)`` runs
    on any host with NumPy, without nfqdrive or PyTorch. The loader forms the state's first
    column by the file's task "load_signal" (the current in A, or for "speed_change" the
    speed minus the previous step's, remembered by the loader, compressed beyond the task's
    band: ``band * asinh(change / band)`` in rad/s per cycle; for "load_estimate" the load
    estimate, its memory kept by the loader, less the task's prior), so ``step`` takes the same
    readings for every controller. Returns the paths written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    npz = out_dir / f"{name}.npz"
    py = out_dir / f"{name}.py"
    controller.save(npz)
    # Write under a temporary name and rename, as the controller file is: a crash never leaves
    # a half-written module that would import.
    tmp = py.with_name(f".{py.name}.tmp")
    tmp.write_text(loader_source(), encoding="utf-8")
    tmp.replace(py)
    return [py, npz]
