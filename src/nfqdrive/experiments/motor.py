"""The paper's section III on the simulated motor: learn, evaluate against the bound, figs. 5-8."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import SpeedTaskConfig
from nfqdrive.evaluation import figures
from nfqdrive.evaluation.bound import bang_bang_steps, bound_for_tasks
from nfqdrive.evaluation.metrics import optimality_ratio, task_metrics
from nfqdrive.evaluation.rollout import rollout
from nfqdrive.evaluation.tasks import SteadyStateMap, TaskSet, make_task_set, sequence_task
from nfqdrive.experiments.learning import LearningConfig, learn_growing_batch
from nfqdrive.experiments.reporting import fmt, json_default
from nfqdrive.nfq import NFQConfig
from nfqdrive.plants.dc_motor import LOADS, MotorParams


def default_learning() -> LearningConfig:
    """The learning run ``nfqdrive motor`` uses: the paper's section III settings plus 9
    relabelled copies of each transition, half of their targets near the recorded speed,
    hidden layers of 20 units instead of the paper's 10, training targets within +-82 % of
    the load's reachable speed (+-99 rad/s on the free wheel; evaluation still spans +-90 %),
    a fifth of the episodes with a low target (within +-20 % of that range), a cost that
    rises inside the band towards its edge (``inband_cost`` 0.95: c * 0.95 * (E / band)^2 in
    the band, c outside), and a controller averaging the last five NFQ calls' Q-functions
    (``average_last``); each measured: README."""
    return LearningConfig(relabel_targets=9, relabel_near_fraction=0.5, low_target_share=0.2,
                          average_last=5, nfq=NFQConfig(hidden=(20, 20)),
                          task=SpeedTaskConfig(target_fraction=0.82, inband_cost=0.95))


@dataclass(frozen=True)
class MotorExperimentConfig:
    """What ``nfqdrive motor`` runs (defaults: the paper's section III plus evaluation)."""

    learning: LearningConfig = field(default_factory=default_learning)
    """The growing-batch learning run (load, episodes, NFQ settings, seed); default:
    :func:`default_learning`."""
    eval_tasks: int = 20
    """Evaluation tasks per load condition (a chain of set-point changes)."""
    eval_seed: int = 1000
    """Seed of the evaluation task sets and their sensor noise (never used for learning)."""
    eval_loads: tuple[str, ...] = ("air", "floor", "heavy")
    """Load conditions the learned controller is evaluated on."""
    curve_seeds: int = 5
    """Learning runs (seeds 0 .. curve_seeds-1) for the learning curve; 0 skips it."""

    def to_dict(self) -> dict:
        """JSON-able dict."""
        return {"learning": self.learning.to_dict(), "eval_tasks": self.eval_tasks,
                "eval_seed": self.eval_seed, "eval_loads": list(self.eval_loads),
                "curve_seeds": self.curve_seeds}


def evaluation_tasks(load: str, config: MotorExperimentConfig, params: MotorParams) -> TaskSet:
    """The seeded evaluation task set of one load condition."""
    return make_task_set(load, config.eval_tasks, seed=config.eval_seed + list(LOADS).index(load),
                         cycles=config.learning.task.episode_cycles,
                         band=config.learning.task.band, params=params)


def evaluate_controller(controller: NFQController, tasks: TaskSet, bound: np.ndarray,
                        band: float, seed: int) -> tuple[dict, object]:
    """Metrics of ``controller`` on ``tasks`` against the bound (JSON-able) and the rollout."""
    run = rollout(controller, tasks, seed=seed)
    metrics = task_metrics(run, band)
    summary = metrics.summary()
    summary["optimality_ratio"] = optimality_ratio(metrics.steps_outside_band, bound)
    summary["bound_steps_outside_band"] = int(bound.sum())
    final_speed = run.speed[:, -20:].mean(axis=1)
    target = run.target[:, -1]
    # positive: the wheel settles short of its target (the paper's section IV observation)
    summary["mean_shortfall"] = float(np.mean(np.sign(target) * (target - final_speed)))
    return summary, run


def run_motor_experiment(
    out_dir: Path,
    config: MotorExperimentConfig | None = None,
    params: MotorParams | None = None,
    *,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run section III end to end and write the report, figures, metrics, controller and log."""
    config = config if config is not None else MotorExperimentConfig()
    params = params if params is not None else MotorParams()
    say = progress or (lambda message: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    task_cfg = config.learning.task
    steady = SteadyStateMap(config.learning.load, params)
    learning = dataclasses.replace(config.learning, task=dataclasses.replace(
        task_cfg, reachable_speed=steady.reachable_speed))
    band = task_cfg.band

    say(f"learning on load {learning.load!r}: {learning.episodes} episodes")
    start = time.perf_counter()
    result = learn_growing_batch(learning, params, log_path=out_dir / "transitions.parquet",
                                 progress=lambda e, n: say(f"episode {e}/{n}") if e % 10 == 0
                                 else None)
    wall = time.perf_counter() - start
    controller = result.controller
    controller.save(out_dir / "controller.npz")

    say("evaluating against the bound")
    metrics: dict = {
        "transitions": len(result.transitions),
        "interaction_seconds": result.interaction_seconds,
        "training_seconds": result.training_seconds,
        "learning_wall_seconds": wall,
        "trained_on": learning.load,
        "controllers": {"nfq": {}, "bound": {}},
        "bang_bang_steps_outside_band": {},
    }
    runs = {}
    for load in config.eval_loads:
        tasks = evaluation_tasks(load, config, params)
        bound = bound_for_tasks(tasks, task_cfg.action_values, band, params)
        summary, run = evaluate_controller(controller, tasks, bound, band, config.eval_seed)
        runs[load] = run
        metrics["controllers"]["nfq"][load] = summary
        metrics["controllers"]["bound"][load] = {
            "steps_outside_band": int(bound.sum()), "optimality_ratio": 1.0,
            "settled_fraction": 1.0}
        bang = bang_bang_steps(tasks, band, params)
        # full duty can chatter around a low target forever: count those tasks apart
        metrics["bang_bang_steps_outside_band"][load] = float(np.sum(bang[np.isfinite(bang)]))
        metrics.setdefault("bang_bang_never_entered", {})[load] = int(np.sum(~np.isfinite(bang)))

    say("figures")
    paths = {}
    paths["fig5"] = figures.plot_early_learning(out_dir / "fig5_early_learning.png",
                                                result.early_trace, params.cycle_time, band)
    paths["fig6"] = figures.plot_tasks(
        out_dir / "fig6_wide_range.png", runs[learning.load], band,
        f"Learned controller on {learning.load!r}, a wide range of targets (paper fig. 6)")
    reach = steady.reachable_speed
    seq = sequence_task(learning.load, [0.25 * reach, 0.7 * reach], 60, params=params)
    seq_run = rollout(controller, seq, seed=config.eval_seed)
    paths["fig7_8"] = figures.plot_setpoints(
        out_dir / "fig7_8_setpoints.png", {"NFQ": seq_run}, band,
        "Two set points (paper figs. 7-8): speed, and U with the dU spikes")
    loaded = {}
    for load in config.eval_loads:
        s = sequence_task(load, [0.5 * reach], 100, params=params)
        loaded[f"{load}"] = rollout(controller, s, seed=config.eval_seed)
    paths["loaded"] = figures.plot_setpoints(
        out_dir / "free_controller_under_load.png", loaded, band,
        f"Controller learned on {learning.load!r} run under each load (paper section IV)")
    metrics["section_iv_shortfall"] = {
        load: metrics["controllers"]["nfq"][load]["mean_shortfall"] for load in config.eval_loads}

    if config.curve_seeds:
        say(f"learning curve over {config.curve_seeds} seeds")
        curve = learning_curve(learning, config, params, say)
        metrics["learning_curve"] = curve
        paths["curve"] = figures.plot_learning_curve(
            out_dir / "learning_curve.png", np.array(curve["transitions"]),
            np.array(curve["optimality_ratio"]),
            f"Learning curve on {learning.load!r} ({config.curve_seeds} seeds)")

    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=json_default))
    (out_dir / "report.md").write_text(render_report(metrics, config, paths, out_dir))
    return metrics


def learning_curve(learning: LearningConfig, config: MotorExperimentConfig,
                   params: MotorParams, say: Callable[[str], None]) -> dict:
    """Optimality ratio on the trained load's evaluation set after every NFQ call, per seed."""
    tasks = evaluation_tasks(learning.load, config, params)
    bound = bound_for_tasks(tasks, learning.task.action_values, learning.task.band, params)
    ratios, settled, transitions = [], [], None
    for seed in range(config.curve_seeds):
        say(f"  seed {seed}")
        result = learn_growing_batch(dataclasses.replace(learning, seed=seed), params)
        row_ratio, row_settled = [], []
        for _, q in result.snapshots:
            summary, _ = evaluate_controller(NFQController(q, learning.task), tasks, bound,
                                             learning.task.band, config.eval_seed)
            row_ratio.append(summary["optimality_ratio"])
            row_settled.append(summary["settled_fraction"])
        transitions = [n for n, _ in result.snapshots]
        ratios.append(row_ratio)
        settled.append(row_settled)
    final = [r[-1] for r in ratios]
    return {"transitions": transitions, "optimality_ratio": ratios, "settled_fraction": settled,
            "final_median_ratio": float(np.median(final)),
            "final_settled_all": [s[-1] == 1.0 for s in settled]}


def render_report(metrics: dict, config: MotorExperimentConfig, paths: dict,
                  out_dir: Path) -> str:
    """Markdown report of a section III run."""
    lc = config.learning
    lines = [
        "# Section III: NFQ speed control of the simulated DC motor",
        "",
        f"Learned from scratch on load `{metrics['trained_on']}` by the growing-batch scheme of "
        f"the paper: {lc.episodes} episodes of {lc.task.episode_cycles} cycles, "
        f"epsilon = {lc.epsilon}, NFQ ({lc.iterations_per_fit} iterations of "
        f"{lc.nfq.epochs} Rprop epochs) after every {lc.episodes_per_fit} episodes; "
        f"relabelled targets per transition: {lc.relabel_targets} "
        f"({lc.relabel_near_fraction:.0%} near the recorded speed); seed {lc.seed}.",
        "",
        "- network: " + "-".join(str(n) for n in (5, *lc.nfq.hidden, 1)) + " sigmoid"
        + (f", the controller averaging the last {lc.average_last} NFQ calls' Q-functions"
           if lc.average_last > 1 else ""),
        f"- training targets within +-{lc.task.target_fraction:.0%} of the reachable speed"
        f" ({lc.low_target_share:.0%} of the episodes within +-20 % of that); cost "
        + (f"c = {lc.task.step_cost:g} outside the band, c * {lc.task.inband_cost:g} * "
           "(E / band)^2 inside" if lc.task.inband_cost > 0 else
           f"eq. (2), c = {lc.task.step_cost:g}")
        + f" (charged on the {'next' if lc.task.cost_on == 'next' else 'current'} state)",
        f"- transitions: {metrics['transitions']} "
        f"({metrics['interaction_seconds']:.0f} s of interaction)",
        f"- NFQ training time: {metrics['training_seconds']:.1f} s",
        "",
        "## Against the bound",
        "",
        "Steps outside the band (|E| >= "
        f"{lc.task.band:g} rad/s) summed over {config.eval_tasks} seeded tasks per load; the "
        "bound is the fewest any controller with the same integrating actions can achieve on "
        "a noise-free copy of the plant (dynamic programming); bang-bang is |u| = 1 at once.",
        "",
        "| load | NFQ steps | bound | optimality ratio | settled | max overshoot (rad/s) "
        "| mean shortfall (rad/s) | bang-bang |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for load, m in metrics["controllers"]["nfq"].items():
        lines.append(
            f"| {load} | {m['steps_outside_band']} | {m['bound_steps_outside_band']} | "
            f"{fmt(m['optimality_ratio'])} | {fmt(m['settled_fraction'])} | "
            f"{fmt(m['max_overshoot'], 1)} | {fmt(m['mean_shortfall'], 1)} | "
            f"{fmt(metrics['bang_bang_steps_outside_band'][load], 0)} |")
    lines += ["", "Mean shortfall > 0: the wheel settles below its target (in magnitude) - "
              "the paper's section IV observation for a controller learned on the free wheel "
              "and run under load.", ""]
    if "learning_curve" in metrics:
        lc_m = metrics["learning_curve"]
        lines += ["## Learning curve", "",
                  f"Median final optimality ratio over {config.curve_seeds} seeds: "
                  f"{fmt(lc_m['final_median_ratio'])}; all tasks settled in "
                  f"{sum(lc_m['final_settled_all'])} of {config.curve_seeds} seeds.", ""]
    lines += ["## Figures", ""]
    for name, path in paths.items():
        lines.append(f"![{name}]({Path(path).relative_to(out_dir)})")
    lines.append("")
    return "\n".join(lines)
