"""The whole paper on the simulators into one run folder, with claims beside measured figures."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from nfqdrive.experiments.curve import compute_curve, write_curve
from nfqdrive.experiments.motor import MotorExperimentConfig, run_motor_experiment
from nfqdrive.experiments.pid import run_pid_experiment
from nfqdrive.experiments.reporting import fmt
from nfqdrive.experiments.robot import CONTROLLER_NAMES, run_robot_experiment


def run_reproduce(out_dir: Path, *, motor: MotorExperimentConfig | None = None,
                  robot=None, pid_budget: int = 1200, pid_tasks: int = 20,
                  progress: Callable[[str], None] | None = None) -> dict:
    """Fig. 4, section III, fig. 9 and section IV into ``out_dir``; returns the summary.

    Sub-folders: ``fig4/``, ``motor/``, ``pid/``, ``robot/``; ``report.md`` and
    ``summary.json`` at the top put each claim of the paper beside the measured figure.
    """
    say = progress or (lambda message: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    start = time.perf_counter()

    say("fig. 4: steady-state curves")
    t0 = time.perf_counter()
    curve = compute_curve()
    write_curve(curve, out_dir / "fig4")
    timings["fig4"] = time.perf_counter() - t0

    say("section III: learning on the simulated motor")
    t0 = time.perf_counter()
    motor_metrics = run_motor_experiment(out_dir / "motor", motor, progress=say)
    timings["motor"] = time.perf_counter() - t0
    controller_path = out_dir / "motor" / "controller.npz"

    say("fig. 9: PID baselines")
    t0 = time.perf_counter()
    pid_metrics = run_pid_experiment(out_dir / "pid", nfq=controller_path,
                                     tuning_budget=pid_budget, tasks_per_load=pid_tasks,
                                     progress=say)
    timings["pid"] = time.perf_counter() - t0

    say("section IV: learning on the robot")
    t0 = time.perf_counter()
    robot_metrics = run_robot_experiment(out_dir / "robot", robot,
                                         free_controller=controller_path, progress=say)
    timings["robot"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - start

    summary = {"timings_s": timings, "claims": claims(curve, motor_metrics, pid_metrics,
                                                      robot_metrics)}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    (out_dir / "report.md").write_text(render(summary))
    (out_dir / "results.md").write_text(results_table(motor_metrics, pid_metrics, robot_metrics,
                                                      timings))
    return summary


def results_table(motor: dict, pid: dict, robot: dict, timings: dict) -> str:
    """The front page's results table (Markdown), every figure from this run's metrics."""
    nfq = motor["controllers"]["nfq"]
    own = nfq[motor["trained_on"]]
    rows = [f"| §III, {motor['trained_on']} (trained load), seed {motor['seed']} | NFQ, growing "
            f"batch ({motor['transitions']} transitions, {motor['interaction_seconds']:.0f} s) | "
            f"{fmt(own['optimality_ratio'])} | {fmt(own['settled_fraction'])} |"]
    if "learning_curve" in motor:
        lc = motor["learning_curve"]
        finals = [r[-1] for r in lc["optimality_ratio"]]
        rows.append(f"| §III, {motor['trained_on']}, seeds 0-{len(finals) - 1} | NFQ, final "
                    f"ratio per seed: {', '.join(fmt(f) for f in finals)} | median "
                    f"{fmt(lc['final_median_ratio'])} | {sum(lc['final_settled_all'])} of "
                    f"{len(finals)} seeds settle every task |")
    for load, m in nfq.items():
        if load != motor["trained_on"]:
            rows.append(f"| §III controller under load `{load}` (never trained there) | NFQ | "
                        f"{fmt(m['optimality_ratio'])} | {fmt(m['settled_fraction'])} |")
    for name, label in (("pid_joint", "PID, one gain set for all loads"),
                        ("pid_per_load", "PID, gains per load"),
                        ("pid_identified", "PI tuned on a model identified per load"),
                        ("pid_relay", "PI from a relay experiment per load"),
                        ("nfq", "NFQ (§III seed 0)")):
        if name not in pid["controllers"]:
            continue
        m = pid["controllers"][name]
        seconds = [m[ld].get("identification_seconds") for ld in pid["setup"]["loads"]]
        if all(isinstance(v, int | float) for v in seconds):
            label += f" ({' / '.join(f'{v:.0f}' for v in seconds)} s of data)"
        per = " / ".join(fmt(m[ld]["optimality_ratio"]) for ld in pid["setup"]["loads"])
        rows.append(f"| Fig. 9 task sets, {' / '.join(pid['setup']['loads'])} | {label} | {per} "
                    f"| {fmt(m['all']['settled_fraction'])} |")
    for name, label in (("nfq_robot", "NFQ learned on the robot "
                                      f"({robot['transitions']} random transitions)"),
                        ("nfq_free_motor", "NFQ learned on the free motor (§III)"),
                        ("pid_joint", "PID, one gain set"),
                        ("model_reference", "DP policy on the noise-free robot")):
        m = robot["controllers"][name]
        rows.append(f"| §IV robot, fig. 10 + 4 command chains | {label} | "
                    f"{fmt(m['optimality_ratio'])} | {fmt(m['settled_fraction'])} |")
    return "\n".join([
        "| experiment | controller | optimality ratio | settled |", "|---|---|---|---|", *rows,
        "", f"Optimality ratio: steps outside the ±5 rad/s band over the bound's (§III, fig. 9: "
        f"dynamic programming on the noise-free drive; §IV: a search on the noise-free robot, "
        f"an upper limit of its optimum). `make demo` wall time {timings['total']:.0f} s.", ""])


def update_readme(readme: Path, table: str, block: str = "results") -> None:
    """Replace the block between ``readme``'s ``<!-- BLOCK:begin/end -->`` markers."""
    text = readme.read_text()
    begin, end = f"<!-- {block}:begin -->", f"<!-- {block}:end -->"
    if begin not in text or end not in text:
        raise ValueError(f"{readme} has no {begin} ... {end} block")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    readme.write_text(f"{head}{begin}\n{table}{end}{tail}")


def claims(curve, motor: dict, pid: dict, robot: dict) -> list[dict]:
    """(claim, paper, nfqdrive) rows."""
    rows = []
    rows.append({
        "claim": "Fig. 4: the steady-state curve is nonlinear and changes drastically under load",
        "paper": "qualitative (three curves)",
        "nfqdrive": "nonlinearity (max deviation from a line / max speed): " + ", ".join(
            f"{k} {curve.nonlinearity(k):.2f}" for k in curve.speeds) + "; max speed " +
            ", ".join(f"{k} {abs(v).max():.0f} rad/s" for k, v in curve.speeds.items()),
    })
    own = motor["controllers"]["nfq"][motor["trained_on"]]
    rows.append({
        "claim": "Sec. III: a well-performing controller from 60 episodes = 6000 transitions "
                 "= 198 s",
        "paper": "6000 transitions, 198 s; 'fast and accurate'",
        "nfqdrive": f"{motor['transitions']} transitions, {motor['interaction_seconds']:.0f} s; "
                    f"optimality ratio {fmt(own['optimality_ratio'])}, settled "
                    f"{fmt(own['settled_fraction'])} on load {motor['trained_on']}",
    })
    if "learning_curve" in motor:
        lc = motor["learning_curve"]
        rows.append({
            "claim": "Sec. III: learning works from scratch (over seeds)",
            "paper": "one run shown",
            "nfqdrive": f"median final optimality ratio {fmt(lc['final_median_ratio'])} over "
                        f"{len(lc['final_settled_all'])} seeds; all tasks settled in "
                        f"{sum(lc['final_settled_all'])} seeds",
        })
    shortfall = motor.get("section_iv_shortfall", {})
    rows.append({
        "claim": "Sec. IV: the free-motor controller settles below the target under load",
        "paper": "'much below the desired target speed'",
        "nfqdrive": "mean shortfall in the last 20 cycles: " + ", ".join(
            f"{k} {v:.1f} rad/s" for k, v in shortfall.items()),
    })
    fig9 = pid.get("fig9", {}).get("controllers", {})
    if fig9:
        rows.append({
            "claim": "Fig. 9: a linear PID overshoots at -28 rad/s and is slow to -82 rad/s; "
                     "the RL controller is fast on both",
            "paper": "qualitative",
            "nfqdrive": "see pid/report.md; steps outside band on air: " + ", ".join(
                f"{name} {fmt(v.get('air', {}).get('steps_outside_band'))}"
                for name, v in fig9.items() if isinstance(v, dict)),
        })
    ctrl = robot["controllers"]
    rows.append({
        "claim": "Sec. IV: 22 500 random transitions (250 s) and 30 NFQ iterations give a "
                 "controller that regulates every wheel fast and accurately",
        "paper": "22 500 transitions, 250 s, 30 iterations",
        "nfqdrive": f"{robot['transitions']} transitions, "
                    f"{fmt(robot['interaction_seconds'], 0)} s; " + ", ".join(
                        f"{name}: ratio {fmt(ctrl[name]['optimality_ratio'])}, settled "
                        f"{fmt(ctrl[name]['settled_fraction'])}" for name in CONTROLLER_NAMES)
                    + f" (against the {ctrl['bound']['method']})",
    })
    return rows


def render(summary: dict) -> str:
    """Markdown report of a reproduce run."""
    lines = ["# nfqdrive reproduce: the paper on the simulators", "",
             "| claim | paper | nfqdrive |", "|---|---|---|"]
    for row in summary["claims"]:
        lines.append(f"| {row['claim']} | {row['paper']} | {row['nfqdrive']} |")
    lines += ["", "Details: `fig4/curve.png`, `motor/report.md`, `pid/report.md`, "
              "`robot/report.md`.", "", "Wall time (s): " + ", ".join(
                  f"{k} {v:.0f}" for k, v in summary["timings_s"].items()), ""]
    return "\n".join(lines)
