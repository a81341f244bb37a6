"""The paper's figures as PNG: learning phases, target ranges, set-point sequences, curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nfqdrive.evaluation.rollout import Rollout


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(plt, fig, path: Path) -> Path:
    """Lay out, write ``fig`` to ``path`` as PNG and close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _band(ax, t: np.ndarray, target: np.ndarray, band: float, label: str | None = None):
    ax.fill_between(t, target - band, target + band, color="0.85", step="post", label=label)
    ax.step(t, target, where="post", color="0.4", lw=0.8, ls="--")


def plot_early_learning(path: Path, trace: dict[str, np.ndarray], cycle_time: float,
                        band: float) -> Path:
    """Paper fig. 5: speed, U and the chosen dU in the first episodes of learning."""
    plt = pyplot()
    t = np.arange(trace["speed"].size) * cycle_time
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    _band(ax1, t, trace["target"], band, f"target +- {band:g} rad/s")
    ax1.plot(t, trace["speed"], color="tab:blue", label="wheel speed")
    ax1.set_ylabel("speed (rad/s)")
    ax1.legend(fontsize=8)
    ax1.set_title("Early learning (paper fig. 5): the untrained controller explores")
    ax2.step(t, trace["u"], where="post", color="black", label="U (integrated output)")
    ax2.vlines(t, 0, trace["delta_u"], color="tab:green", lw=1, label="dU chosen")
    ax2.set_ylabel("u (normalised)")
    ax2.set_xlabel("time (s)")
    ax2.legend(fontsize=8)
    return save(plt, fig, path)


def plot_tasks(path: Path, run: Rollout, band: float, title: str, max_tasks: int = 12) -> Path:
    """Paper fig. 6: a wide range of targets, tasks laid end to end, band shaded."""
    plt = pyplot()
    n = min(max_tasks, run.speed.shape[0])
    cycles = run.speed.shape[1]
    t = np.arange(n * cycles) * run.cycle_time
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True,
                                   gridspec_kw={"height_ratios": [3, 1]})
    target = run.target[:n].ravel()
    _band(ax1, t, target, band, f"target +- {band:g} rad/s")
    ax1.plot(t, run.speed[:n].ravel(), color="tab:blue", lw=1, label="wheel speed")
    ax1.set_ylabel("speed (rad/s)")
    ax1.set_title(title)
    ax1.legend(fontsize=8, loc="upper right")
    ax2.step(t, run.u[:n].ravel(), where="post", color="black", lw=1)
    ax2.set_ylabel("u")
    ax2.set_xlabel("time (s); each task starts at the previous target")
    return save(plt, fig, path)


def plot_setpoints(path: Path, runs: dict[str, Rollout], band: float, title: str) -> Path:
    """Paper figs. 7-8 (and 9): speed against a set-point sequence; U with the dU spikes."""
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    # runs may differ in length (a heavier load's tasks last longer): each keeps its own axis
    longest = max(runs.values(), key=lambda run: run.speed.shape[1])
    t = np.arange(longest.speed.shape[1]) * longest.cycle_time
    _band(ax1, t, longest.target[0], band, f"target +- {band:g} rad/s")
    colors = ["tab:blue", "tab:red", "tab:orange", "tab:purple"]
    for color, (name, run) in zip(colors, runs.items(), strict=False):
        t = np.arange(run.speed.shape[1]) * run.cycle_time
        ax1.plot(t, run.speed[0], color=color, label=name)
        ax2.step(t, run.u[0], where="post", color=color, label=f"U, {name}")
        ax2.vlines(t, 0, run.delta_u[0], color=color, alpha=0.5, lw=1)
    ax1.set_ylabel("speed (rad/s)")
    ax1.set_title(title)
    ax1.legend(fontsize=8)
    ax2.set_ylabel("u (normalised); spikes: dU")
    ax2.set_xlabel("time (s)")
    ax2.legend(fontsize=8)
    return save(plt, fig, path)


def plot_learning_curve(path: Path, transitions: np.ndarray, ratios: np.ndarray,
                        title: str) -> Path:
    """Optimality ratio against transitions, median and spread over seeds (rows)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    capped = np.minimum(ratios, 50.0)
    median = np.median(capped, axis=0)
    ax.fill_between(transitions, capped.min(axis=0), capped.max(axis=0), alpha=0.25,
                    label=f"min-max over {ratios.shape[0]} seeds")
    ax.plot(transitions, median, marker="o", ms=3, label="median")
    ax.axhline(1.0, color="black", lw=0.8)
    ax.axhline(1.3, color="tab:green", lw=0.8, ls="--", label="goal 1.3")
    ax.set_yscale("log")
    ax.set_xlabel("transitions of interaction (x 33 ms)")
    ax.set_ylabel("optimality ratio (steps outside band / bound)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return save(plt, fig, path)
