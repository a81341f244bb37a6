"""The paper's section III on the simulated motor: learn, evaluate against the bound, figs. 5-8."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import POOLED_LOAD_SIGNAL, SpeedTaskConfig
from nfqdrive.evaluation import figures
from nfqdrive.evaluation.bound import bang_bang_steps
from nfqdrive.evaluation.evaluate import Bench, drive_band, motor_bench
from nfqdrive.evaluation.metrics import combine
from nfqdrive.evaluation.rollout import rollout
from nfqdrive.evaluation.tasks import sequence_task
from nfqdrive.experiments.reporting import fmt, write_results
from nfqdrive.learning import LearningResult, Recipe, learn, learn_many
from nfqdrive.plants.dc_motor import DCMotor, LoadCondition, MotorParams, resolve_load
from nfqdrive.plants.motors import load_motor
from nfqdrive.trials import FILES, controller_files

#: Motors simulated side by side when evaluating (one per task of a set).
EVAL_TASKS = 20


@dataclass(frozen=True)
class MotorExperimentConfig:
    """What ``nfqdrive motor`` runs (defaults: the paper's section III plus evaluation)."""

    recipe: Recipe = field(default_factory=Recipe)
    """How the controller is learned (the measured defaults)."""
    motor: str = "tribot-re35"
    """The drive: a motor preset (``nfqdrive.plants.motors.preset_names``) or a motor file."""
    band: float | None = None
    """The task's band, rad/s; None: ``learning.identify.default_band`` of the drive's free
    reachable speed and its speed noise (the paper's 5 rad/s on the Tribot)."""
    loads: tuple[str, ...] = ("air",)
    """Load conditions learned on (the paper: the free motor). Several: one motor per load
    learns one network from episodes on all of them (pooled)."""
    pooled_budget: float = 1.5
    """Pooled learning uses this share of the single-load budget (transitions), spread over
    the loads."""
    pooled_final_networks: int = 2
    """Pooled learning fits at least this many networks afresh on all of the run's data once
    it is over (:attr:`Recipe.final_networks <nfqdrive.learning.Recipe.final_networks>`, the
    larger of the two; the controller averages them in): training time, no interaction.
    Single-load learning keeps the recipe's."""
    seed: int = 0
    """Seeds the learning run (plant noise, targets, exploration, network)."""
    eval_tasks: int = EVAL_TASKS
    """Evaluation tasks per load condition (a chain of set-point changes)."""
    eval_seed: int = 1000
    """Seed of the evaluation task sets and their sensor noise (never used for learning)."""
    eval_loads: tuple[str, ...] | None = None
    """Load conditions the learned controller is evaluated on (default: all of the drive's);
    pooled learning is also scored on a held-out load between its two heaviest."""
    curve_seeds: int = 5
    """Learning runs (seeds 0 .. curve_seeds-1) for the learning curve; 0 skips it."""

    def __post_init__(self) -> None:
        if not self.loads:
            raise ValueError("learn on at least one load")
        if self.eval_tasks < 1 or self.curve_seeds < 0 or self.seed < 0:
            raise ValueError("need eval_tasks >= 1, curve_seeds >= 0 and seed >= 0")
        if self.band is not None and not self.band > 0:
            raise ValueError(f"band must be > 0 rad/s, got {self.band}")
        finals = self.pooled_final_networks
        if not self.pooled_budget > 0 or type(finals) is not int or finals < 0:
            raise ValueError(f"need pooled_budget > 0, pooled_final_networks >= 0: "
                             f"{self.pooled_budget}, {finals!r}")

    def to_dict(self) -> dict:
        """JSON-able dict."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {**fields, "recipe": self.recipe.to_dict(), "loads": list(self.loads),
                "eval_loads": None if self.eval_loads is None else list(self.eval_loads)}


@dataclass(frozen=True)
class Setup:
    """The drive and task an experiment runs on, resolved from its config."""

    params: MotorParams
    task: SpeedTaskConfig
    loads: tuple[LoadCondition, ...]
    eval_loads: tuple[LoadCondition, ...]
    recipe: Recipe


def setup(config: MotorExperimentConfig) -> Setup:
    """The drive (params and loads), the task (band) and the recipe of ``config``."""
    params = load_motor(config.motor).params
    for name in (*config.loads, *(config.eval_loads or ())):
        resolve_load(name, params)  # an unknown load fails here, naming the drive's loads
    loads = tuple(params.load(name) for name in config.loads)
    band = drive_band(params) if config.band is None else config.band
    names = config.eval_loads if config.eval_loads is not None else params.load_names
    evaluated = tuple(params.load(name) for name in names)
    recipe, signal = config.recipe, "current"
    if len(loads) > 1:  # the current alone cannot tell loads apart (task.py)
        evaluated, signal = (*evaluated, held_out_load(loads)), POOLED_LOAD_SIGNAL
        recipe = recipe.pooled(len(loads), config.pooled_budget, config.pooled_final_networks)
    return Setup(params, SpeedTaskConfig(band=band, load_signal=signal), loads, evaluated, recipe)


def held_out_load(loads: tuple[LoadCondition, ...]) -> LoadCondition:
    """A load between the two heaviest of ``loads`` (each field their mean): learned on
    neither."""
    a, b = sorted(loads, key=lambda ld: (ld.extra_inertia, ld.coulomb_torque))[-2:]
    return LoadCondition(f"{a.name}-{b.name}", f"held out: between {a.name} and {b.name}",
                         extra_inertia=(a.extra_inertia + b.extra_inertia) / 2,
                         coulomb_torque=(a.coulomb_torque + b.coulomb_torque) / 2,
                         viscous_torque=(a.viscous_torque + b.viscous_torque) / 2)


def bench(load: LoadCondition, config: MotorExperimentConfig, s: Setup) -> Bench:
    """The evaluation bench of one load (its task seed: eval_seed + the load's index)."""
    names = [*s.params.load_names, *(ld.name for ld in s.eval_loads)]
    return motor_bench(load, s.params, n_tasks=config.eval_tasks, seed=config.eval_seed,
                       task_seed=config.eval_seed + names.index(load.name),
                       action_values=s.task.action_values, band=s.task.band)


def run_motor_experiment(
    out_dir: Path,
    config: MotorExperimentConfig | None = None,
    *,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run section III end to end and write the report, figures, metrics, controller and log."""
    config = config if config is not None else MotorExperimentConfig()
    say = progress or (lambda message: None)
    s = setup(config)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    benches = {ld.name: bench(ld, config, s) for ld in s.eval_loads}
    trained = [benches.get(ld.name) or bench(ld, config, s) for ld in s.loads]
    band = s.task.band
    plant = DCMotor(s.params, n_motors=len(s.loads), load=list(s.loads))
    names = [ld.name for ld in s.loads]

    others, seeds = None, [seed for seed in range(config.curve_seeds) if seed != config.seed]
    if seeds:  # the curve's other seeds learn in a second process meanwhile, as on their own
        pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        others = pool.submit(curve_scores, config, seeds)
        pool.shutdown(wait=False)
    say(f"learning on {config.motor}, load {'+'.join(names)}: {s.recipe.episodes} episodes")
    start = time.perf_counter()
    result = learn(plant, s.task, s.recipe, seed=config.seed,
                   log_path=out_dir / "transitions.parquet",
                   log_metadata={"plant": {"class": "DCMotor", "motor": config.motor,
                                           "load": names}, "recipe": s.recipe.to_dict()},
                   progress=lambda e, n: say(f"episode {e}/{n}") if e % 10 == 0 else None)
    wall = time.perf_counter() - start
    controller = result.controller
    controller.save(out_dir / "controller.npz")

    say("evaluating against the bound")
    metrics: dict = {
        "motor": config.motor, "band_rad_s": band,
        "transitions": len(result.transitions), "interaction_seconds": result.interaction_seconds,
        "training_seconds": result.training_seconds, "learning_wall_seconds": wall,
        "trained_on": "+".join(names), "seed": config.seed, "controllers": {"nfq": {}},
        "identification": result.identification.to_dict(),
        "bang_bang_steps_outside_band": {}, "bang_bang_never_entered": {}}
    runs = {}
    for name, b in benches.items():
        metrics["controllers"]["nfq"][name], runs[name] = b.score(controller)
        bang = bang_bang_steps(b.tasks, b.plant.drive_models()[0], band)
        # full duty can chatter around a low target forever: count those tasks apart
        metrics["bang_bang_steps_outside_band"][name] = float(np.sum(bang[np.isfinite(bang)]))
        metrics["bang_bang_never_entered"][name] = int(np.sum(~np.isfinite(bang)))
    metrics["controllers"]["nfq_trained_loads"] = combine(
        [metrics["controllers"]["nfq"][n] for n in names])

    say("figures")
    trace = _early_trace(result)
    paths = {"fig5": figures.plot_early_learning(out_dir / "fig5_early_learning.png", trace,
                                                 plant.cycle_time, band)}
    paths["fig6"] = figures.plot_tasks(
        out_dir / "fig6_wide_range.png", runs[names[0]], band,
        f"Learned controller on {names[0]!r}, a wide range of targets (paper fig. 6)")
    reach = trained[0].reachable_speed
    seq = sequence_task([0.25 * reach, 0.7 * reach], 60)
    paths["fig7_8"] = figures.plot_setpoints(
        out_dir / "fig7_8_setpoints.png",
        {"NFQ": rollout(controller, DCMotor(s.params, load=s.loads[0]), seq,
                        seed=config.eval_seed)},
        band, "Two set points (paper figs. 7-8): speed, and U with the dU spikes")
    loaded = {ld.name: rollout(controller, DCMotor(s.params, load=ld),
                               sequence_task([0.5 * reach], benches[ld.name].tasks.cycles),
                               seed=config.eval_seed) for ld in s.eval_loads}
    paths["loaded"] = figures.plot_setpoints(
        out_dir / "free_controller_under_load.png", loaded, band,
        f"Controller learned on {'+'.join(names)!r} run under each load (paper section IV)")
    metrics["section_iv_shortfall"] = {
        name: metrics["controllers"]["nfq"][name]["mean_shortfall"] for name in benches}

    if config.curve_seeds:
        say(f"learning curve over {config.curve_seeds} seeds")
        per_seed = others.result() if others is not None else {}
        if config.seed < config.curve_seeds:
            per_seed.update(curve_scores(config, [config.seed], {config.seed: result}, trained))
        metrics["learning_curve"] = curve = learning_curve(config, per_seed)
        paths["curve"] = figures.plot_learning_curve(
            out_dir / "learning_curve.png", np.array(curve["transitions"]),
            np.array(curve["optimality_ratio"], dtype=float),
            f"Learning curve on {'+'.join(names)!r} ({config.curve_seeds} seeds)")
    write_results(out_dir, metrics, render_report(metrics, config, s, paths, out_dir))
    return metrics


def _early_trace(result) -> dict[str, np.ndarray]:
    """The first two episodes' speed, target, U and chosen dU of motor 0 (paper fig. 5), after
    the identification experiment."""
    first = result.identification.trajectory.decisions
    traj = result.trajectory.segment(first, min(first + 2 * result.episode_cycles,
                                                result.trajectory.decisions))
    values = result.controller.task.action_values
    return {"speed": traj.speed[1:, 0], "target": traj.target[:, 0], "u": traj.u[:, 0],
            "delta_u": values[traj.actions[:, 0]]}


def curve_scores(config: MotorExperimentConfig, seeds: list[int], results: dict[int,
                 LearningResult] | None = None, trained: list[Bench] | None = None) -> dict:
    """Per seed: the optimality ratio and settled fraction on the trained loads' evaluation
    sets after every NFQ call, and the transitions at each call. Seeds without a result in
    ``results`` learn here, together, their NFQ calls batched
    (:func:`~nfqdrive.learning.learn_many`); ``trained``: the loads' benches, if built. Picklable
    arguments, so it can run in another process."""
    s = setup(config)
    trained = trained or [bench(ld, config, s) for ld in s.loads]
    results = dict(results or {})
    todo = [seed for seed in seeds if seed not in results]
    plants = [DCMotor(s.params, n_motors=len(s.loads), load=list(s.loads)) for _ in todo]
    if todo:
        results.update(zip(todo, learn_many(plants, s.task, s.recipe, todo), strict=True))
    out = {}
    for seed in seeds:
        result = results[seed]
        scores = [combine([b.score(NFQController(q, result.controller.task))[0]
                           for b in trained]) for _, q in result.snapshots]
        out[seed] = {"optimality_ratio": [sc["optimality_ratio"] for sc in scores],
                     "settled_fraction": [sc["settled_fraction"] for sc in scores],
                     "transitions": [n for n, _ in result.snapshots]}
    return out


def learning_curve(config: MotorExperimentConfig, per_seed: dict[int, dict]) -> dict:
    """The learning curve over seeds 0 .. curve_seeds-1 from :func:`curve_scores`' figures."""
    ratios, settled = ([per_seed[seed][key] for seed in range(config.curve_seeds)]
                       for key in ("optimality_ratio", "settled_fraction"))
    final = [r[-1] if r[-1] is not None else np.inf for r in ratios]
    return {"transitions": per_seed[0]["transitions"], "optimality_ratio": ratios,
            "settled_fraction": settled, "final_median_ratio": float(np.median(final)),
            "final_settled_all": [sc[-1] == 1.0 for sc in settled]}


def render_report(metrics: dict, config: MotorExperimentConfig, s: Setup, paths: dict,
                  out_dir: Path) -> str:
    """Markdown report of a section III run."""
    r = s.recipe
    ident = metrics["identification"]
    cost = (f"c = {s.task.step_cost:g} outside the band, c * {r.inband_cost:g} * "
            "(E / band)^2 inside" if r.inband_cost > 0 else
            f"eq. (2), c = {s.task.step_cost:g}")
    alpha = r.advantage_learning(ident["time_constant_s"])
    lines = [
        "# Section III: NFQ speed control of the simulated DC motor", "",
        f"Drive `{config.motor}`; identified in {ident['seconds']:.1f} s: reachable speed "
        f"{ident['reachable_speed_rad_s']:.1f} rad/s, current range "
        f"{ident['current_range_a']:.1f} A, time constant {ident['time_constant_s']:.3f} s; "
        f"band {s.task.band:g} rad/s.", "",
        f"Learned from scratch on load `{metrics['trained_on']}` (seed {config.seed}) by the "
        f"growing batch: {r.episodes} episodes of {r.episode_seconds:g} s, epsilon = "
        f"{r.epsilon}, NFQ ({r.iterations_per_fit} iterations of {r.nfq.epochs} Rprop epochs) "
        f"after every {r.episodes_per_fit} episodes; {r.relabel_targets} relabelled targets per "
        f"transition ({r.relabel_near_fraction:.0%} near the recorded speed).", "",
        "- network: " + "-".join(str(n) for n in (5, *r.nfq.hidden, 1)) + " sigmoid over ("
        + ", ".join((*s.task.state_names, "dU)")) + (f", the controller averaging the last "
        f"{r.average_last} NFQ calls' Q-functions" if r.average_last > 1 else "")
        + f" and {r.final_networks} networks fitted afresh to all data" * (r.final_networks > 0),
        f"- training targets within +-{r.target_fraction:.0%} of the reachable speed "
        f"({r.low_target_share:.0%} of the episodes within +-20 % of that); cost {cost}, "
        "charged on the state each action leads to"
        + (f"; advantage learning (alpha {alpha:.2f}: every action's gap to the best widened "
           "by 1 / (1 - alpha))" if alpha > 0 else ""),
        f"- transitions: {metrics['transitions']} ({metrics['interaction_seconds']:.0f} s of "
        f"interaction); NFQ training time {metrics['training_seconds']:.1f} s", "",
        "## Against the bound", "",
        f"Steps outside the band (|E| >= {s.task.band:g} rad/s) summed over "
        f"{config.eval_tasks} seeded tasks per load (each motor driven to its first task's "
        "start before scoring); the bound is the fewest any controller with the same "
        "integrating actions can achieve on a noise-free copy of the plant (dynamic "
        "programming); bang-bang is |u| = 1 at once.", "",
        "| load | NFQ steps | bound | optimality ratio | settled | max overshoot (rad/s) "
        "| mean shortfall (rad/s) | bang-bang |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for load, m in metrics["controllers"]["nfq"].items():
        lines.append(
            f"| {load} | {m['steps_outside_band']} | {m['reference_steps_outside_band']} | "
            f"{fmt(m['optimality_ratio'])} | {fmt(m['settled_fraction'])} | "
            f"{fmt(m['max_overshoot'], 1)} | {fmt(m['mean_shortfall'], 1)} | "
            f"{fmt(metrics['bang_bang_steps_outside_band'][load], 0)} |")
    lines += ["", "Mean shortfall > 0: the wheel settles below its target (in magnitude) - the "
              "paper's section IV observation for a controller learned on the free wheel and "
              "run under load.", ""]
    if "learning_curve" in metrics:
        lc = metrics["learning_curve"]
        lines += ["## Learning curve", "",
                  f"Median final optimality ratio over {config.curve_seeds} seeds: "
                  f"{fmt(lc['final_median_ratio'])}; all tasks settled in "
                  f"{sum(lc['final_settled_all'])} of {config.curve_seeds} seeds.", ""]
    lines += ["## Figures", ""]
    lines += [f"![{name}]({Path(path).relative_to(out_dir)})" for name, path in paths.items()]
    return "\n".join(lines) + "\n"


def trial(settings: dict, seed: int) -> dict:
    """One trial of ``nfqdrive sweep --experiment motor``: learn with ``settings`` (recipe
    fields, ``nfq`` nested, and ``motor``, ``loads``, ``band``, ``eval_loads``) at ``seed``; the
    optimality ratio and settled fraction on every evaluation load (``optimality_ratio.<load>``),
    the run's data and time, and the controller under ``files``."""
    own = set(MotorExperimentConfig.__dataclass_fields__) - {"recipe", "seed", "curve_seeds"}
    experiment = {k: tuple(v) if type(v) is list else v for k, v in settings.items() if k in own}
    if isinstance(experiment.get("loads"), str):
        experiment["loads"] = tuple(experiment["loads"].split("+"))
    recipe = Recipe().with_overrides({k: v for k, v in settings.items() if k not in own})
    config = MotorExperimentConfig(recipe=recipe, seed=seed, curve_seeds=0, **experiment)
    s = setup(config)
    result = learn(DCMotor(s.params, n_motors=len(s.loads), load=list(s.loads)), s.task,
                   s.recipe, seed=seed)
    out = {"transitions": len(result.transitions), "band_rad_s": s.task.band,
           "interaction_seconds": result.interaction_seconds,
           "training_seconds": result.training_seconds, FILES: controller_files(result.controller)}
    for load in s.eval_loads:
        score, _ = bench(load, config, s).score(result.controller)
        out[f"optimality_ratio.{load.name}"] = score["optimality_ratio"]
        out[f"settled_fraction.{load.name}"] = score["settled_fraction"]
    return out
