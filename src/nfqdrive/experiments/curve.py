"""The paper's fig. 4: steady-state wheel speed against amplifier input under three loads."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfqdrive.plants.dc_motor import LOADS, LoadCondition, MotorParams, steady_state_speeds


@dataclass(frozen=True)
class CurveResult:
    """Steady-state curves.

    Attributes:
        u: Amplifier inputs, normalised, shape (K,).
        speeds: Load name -> steady-state wheel speed per u, rad/s.
        linear_speeds: Load name -> the ideal linear motor's speed under the same load's
            inertia and viscous part (Coulomb load removed), rad/s.
    """

    u: np.ndarray
    speeds: dict[str, np.ndarray]
    linear_speeds: dict[str, np.ndarray]

    def nonlinearity(self, load: str) -> float:
        """Largest deviation of the curve from its best straight line through the origin,
        as a fraction of the curve's largest |speed| (0 for a linear motor)."""
        speed = self.speeds[load]
        slope = float(np.dot(self.u, speed) / np.dot(self.u, self.u))
        return float(np.max(np.abs(speed - slope * self.u)) / np.max(np.abs(speed)))


def compute_curve(
    u_step: float = 0.05, params: MotorParams | None = None, loads: list[str] | None = None
) -> CurveResult:
    """Steady-state speeds for u from -1 to 1 in steps of ``u_step`` for each load."""
    if not 0.0 < u_step <= 1.0:
        raise ValueError(f"u_step must be in (0, 1], got {u_step}")
    params = params if params is not None else MotorParams()
    n = int(round(2.0 / u_step))
    u = np.linspace(-1.0, 1.0, n + 1)
    names = loads if loads is not None else list(LOADS)
    speeds, linear = {}, {}
    for name in names:
        load = LOADS[name]
        speeds[name] = steady_state_speeds(u, load, params)
        linear_load = LoadCondition(
            f"linear-{name}", f"ideal motor, {load.description}",
            extra_inertia=load.extra_inertia, viscous_torque=load.viscous_torque,
        )
        linear[name] = steady_state_speeds(u, linear_load, params.linear())
    return CurveResult(u=u, speeds=speeds, linear_speeds=linear)


def write_curve(result: CurveResult, out_dir: Path) -> dict[str, Path]:
    """Write ``curve.csv`` (columns load,u,speed), ``curve.png`` and ``curve.json``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "curve.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["load", "u", "speed"])
        for name, speed in result.speeds.items():
            for u, w in zip(result.u, speed, strict=True):
                writer.writerow([name, f"{u:.4f}", f"{w:.4f}"])
        for name, speed in result.linear_speeds.items():
            for u, w in zip(result.u, speed, strict=True):
                writer.writerow([f"linear-{name}", f"{u:.4f}", f"{w:.4f}"])

    fig, ax = plt.subplots(figsize=(7, 5))
    colors = {"air": "black", "floor": "tab:red", "heavy": "tab:blue"}
    for name, speed in result.speeds.items():
        color = colors.get(name)
        ax.plot(result.u, speed, color=color, lw=2, label=LOADS[name].description)
        ax.plot(result.u, result.linear_speeds[name], color=color, lw=1, ls="--",
                label=f"ideal linear motor, {name}")
    ax.set_xlabel("amplifier input u (normalised PWM duty)")
    ax.set_ylabel("steady-state wheel speed (rad/s)")
    ax.set_title("Steady-state speed vs amplifier input (paper fig. 4)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    png_path = out_dir / "curve.png"
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)

    json_path = out_dir / "curve.json"
    json_path.write_text(json.dumps({
        "nonlinearity": {name: result.nonlinearity(name) for name in result.speeds},
        "max_speed": {name: float(np.max(np.abs(s))) for name, s in result.speeds.items()},
        "nonlinearity_measure": "max |speed - best line through origin| / max |speed|",
    }, indent=2))
    return {"csv": csv_path, "png": png_path, "json": json_path}
