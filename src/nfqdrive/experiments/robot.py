"""The paper's section IV on the simulated Tribot: NFQ from 4 minutes of random driving, fig. 10.

Collection: 50 episodes x 150 cycles of uniformly random dU through the integrating output on
all three wheels at once (22 500 motor transitions, 250 s), each episode from rest; one network
for the three motors, 30 NFQ iterations with the learning recipe (robot overrides below).
Evaluation drives the robot with body commands (fig. 10 and seeded chains,
:mod:`nfqdrive.evaluation.robot_chains`).

The bound is a search (:mod:`nfqdrive.evaluation.search`): the same integrating actions tried
on the noise-free robot, per chain the fewer of the search's and the DP policy's counts. Both
were achieved on that robot, so the bound is an upper limit of its optimum (no exact programme
exists for the coupled wheels). Beside it, the decoupled single-drive DP (each wheel's command
as a single drive under the ``floor`` or ``heavy`` load) -- neither a bound of the coupled
robot: a translation loads a wheel about twice as much as the floor load, a rotation less.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nfqdrive.control.drivers import RandomIntegratingController
from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.evaluation.bound import bound_for_tasks
from nfqdrive.evaluation.dp_policy import DPPolicyController
from nfqdrive.evaluation.evaluate import motor_bench
from nfqdrive.evaluation.figures import pyplot, save
from nfqdrive.evaluation.metrics import optimality_ratio
from nfqdrive.evaluation.pid_tuning import TuningConfig, TuningProblem, cached_tuning, tune_gains
from nfqdrive.evaluation.robot_chains import (
    CommandChain,
    DriveRun,
    drive,
    evaluation_chains,
    score_drives,
    steps_per_task,
)
from nfqdrive.evaluation.search import RolloutSearch, SearchConfig
from nfqdrive.evaluation.tasks import TaskSet
from nfqdrive.experiments.reporting import fmt, json_default, write_results
from nfqdrive.learning import Recipe, learn, open_log, train
from nfqdrive.learning.collection import Streams, collect_episodes, episode_targets, log_sink
from nfqdrive.plants.dc_motor import DCMotor
from nfqdrive.plants.omni_robot import OmniRobot, RobotParams, reachable_speed
from nfqdrive.trials import FILES, controller_files

#: The bound and references' cache in the output directory (reused while the set-up holds).
REFERENCES_FILE = "references.json"
#: Controllers of the comparison, in table order.
CONTROLLER_NAMES = ("nfq_robot", "nfq_free_motor", "pid_joint")
#: The recipe on the robot: the defaults, except where the robot measured otherwise
#: (docs/measured-settings.md): 4 relabelled copies, none near, the paper's 10-10 network and
#: 30 iterations, eq. (2) without in-band shaping, the newest Q-function alone.
ROBOT_RECIPE = {"relabel_targets": 4, "relabel_near_fraction": 0.0, "inband_cost": 0.0,
                "average_last": 1, "offline_iterations": 30, "nfq": {"hidden": [10, 10]}}


@dataclass(frozen=True)
class RobotExperimentConfig:
    """What ``nfqdrive robot`` runs (defaults: the paper's section IV plus evaluation)."""

    recipe: Recipe = field(default_factory=lambda: Recipe().with_overrides(ROBOT_RECIPE))
    """How the controller learns from the random driving (offline: ``offline_iterations``)."""
    task: SpeedTaskConfig = field(default_factory=SpeedTaskConfig)
    """Actions dU, band (rad/s), cost c."""
    episodes: int = 50
    """Episodes of random driving (the paper: 50), each from rest with a random target per
    wheel (targets only set the E column)."""
    episode_cycles: int = 150
    """Cycles per episode (the paper: 150 x 33 ms = 5 s)."""
    eval_chains: int = 4
    """Seeded chains of evaluation commands, each starting from rest."""
    eval_commands: int = 5
    """Commands per chain; each starts where the previous one left the robot."""
    eval_cycles: int = 100
    """Cycles each evaluation command is held (100 x 33 ms = 3.3 s)."""
    fig10_cycles: int = 90
    """Cycles each of fig. 10's two commands is held (~3 s, as in the paper)."""
    max_speed: float = 3.0
    """Largest translational command |(vx, vy)|, m/s."""
    max_rotation: float = 3.0
    """Largest rotational command |w|, rad/s."""
    wheel_fraction: float = 0.9
    """Commands are scaled down until every wheel target is within this fraction of the
    robot's reachable wheel speed."""
    search: SearchConfig | None = field(default_factory=SearchConfig)
    """The robot's bound: the rollout search on the noise-free robot (per chain the fewer of
    its and the model reference's counts). None: the decoupled DP under ``model_load`` stands
    in (an approximation, not a bound of the coupled robot)."""
    model_load: str = "floor"
    """Load of the single-drive model behind the DP policy (the model reference and the
    search's base policy)."""
    reference_loads: tuple[str, ...] = ("floor", "heavy")
    """Single-drive loads whose decoupled DP counts are reported beside the bound."""
    pid_budget: int = 1200
    """Candidate gain sets of the joint PID tuning (differential evolution)."""
    pid_tasks_per_load: int = 20
    """Single-motor tasks per load (air, floor, heavy) the joint PID is tuned on."""
    free_motor_episodes: int = 60
    """Episodes of the section III controller learned on the free motor when none is given."""
    seed: int = 0
    """Seeds collection, relabelling, the network and the free-motor learning."""
    eval_seed: int = 1000
    """Seeds the evaluation commands and the robot's noise in evaluation (never learning)."""

    def __post_init__(self) -> None:
        for name in ("episodes", "episode_cycles", "eval_chains", "eval_commands", "eval_cycles",
                     "fig10_cycles", "pid_budget", "pid_tasks_per_load", "free_motor_episodes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RobotExperimentConfig.{name} must be an int >= 1, "
                                 f"got {value!r}")
        if not (self.max_speed > 0.0 and self.max_rotation > 0.0):
            raise ValueError("max_speed (m/s) and max_rotation (rad/s) must be > 0")
        if not 0.0 < self.wheel_fraction <= 1.0:
            raise ValueError(f"wheel_fraction must be in (0, 1], got {self.wheel_fraction}")
        for load in (self.model_load, *self.reference_loads):
            if load not in ("air", "floor", "heavy"):
                raise ValueError(f"model loads must be air, floor or heavy, got {load!r}")

    def to_dict(self) -> dict:
        """JSON-able dict (nested configs included)."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data.update(recipe=self.recipe.to_dict(), task=self.task.to_dict(),
                    reference_loads=list(self.reference_loads),
                    search=None if self.search is None else self.search.to_dict())
        return data


def collect_and_train(config: RobotExperimentConfig, params: RobotParams, limit: float,
                      log_path: Path | None, say: Callable[[str], None]) -> dict:
    """Random driving of all three wheels at once (logged as it goes), then offline NFQ."""
    streams = Streams.from_seed(config.seed)
    task = SpeedTask(config.recipe.learning_task(config.task))
    robot = OmniRobot(params)
    targets = episode_targets(streams.targets, config.episodes, 3, limit)
    driver = RandomIntegratingController(task, rng=streams.exploration)
    start = time.perf_counter()
    log = None if log_path is None else open_log(
        log_path, config.task, cycle_time=robot.cycle_time, target_limit=limit,
        episode_cycles=config.episode_cycles, plant={"class": "OmniRobot"}, mode="w",
        recipe=config.recipe.to_dict(), seed=config.seed)
    try:
        _, made = collect_episodes(
            robot, driver, task, targets, config.episode_cycles, seed=streams.plant_seed,
            restart=True, sink_for=None if log is None else (lambda first: log_sink(
                log, first_cycle=first, episode_cycles=config.episode_cycles)),
            progress=lambda e, n: say(f"episode {e}/{n}") if e % 10 == 0 else None)
    finally:
        if log is not None:
            log.close()
    collection_seconds = time.perf_counter() - start
    trained = train(made.transitions, config.task, config.recipe, cycle_time=robot.cycle_time,
                    target_limit=limit, seed=config.seed)
    return {"controller": trained.controller, "transitions": len(made.transitions),
            "collection_seconds": collection_seconds,
            "training_seconds": trained.training_seconds}


def free_motor_controller(config: RobotExperimentConfig, params: RobotParams,
                          say: Callable[[str], None]) -> tuple[NFQController, dict]:
    """The section III controller, learned here on the free motor with the recipe."""
    recipe = Recipe(episodes=config.free_motor_episodes)
    say(f"learning the free-motor controller ({recipe.episodes} episodes on 'air')")
    start = time.perf_counter()
    result = learn(DCMotor(params.motor, load="air"), config.task, recipe, seed=config.seed)
    return result.controller, {"source": "learned here (growing batch, section III recipe)",
                               "wall_seconds": time.perf_counter() - start}


def joint_pid(config: RobotExperimentConfig, params: RobotParams, out_dir: Path,
              say: Callable[[str], None]):
    """The PID with one gain set for every load, tuned on single-motor tasks of the three
    loads (cached in ``out_dir/pid_gains.json``)."""
    from nfqdrive.evaluation.pid_tuning import make_pid

    motor = params.motor
    loads = ("air", "floor", "heavy")
    benches = [motor_bench(load, motor, n_tasks=config.pid_tasks_per_load, seed=config.seed,
                           action_values=config.task.action_values, band=config.task.band)
               for load in loads]
    per_task = [load for load in loads for _ in range(config.pid_tasks_per_load)]
    tasks = TaskSet.concatenate([b.tasks for b in benches], "joint")
    tuning = TuningConfig(budget=config.pid_budget, seed=config.seed)
    problem = TuningProblem(tasks, lambda copies: DCMotor(
        motor, n_motors=copies * len(per_task), load=per_task * copies,
        noise_period=config.pid_tasks_per_load), config.task, motor.cycle_time, seed=config.seed)
    key = {"tuning": tuning.to_dict(), "tasks": tasks.targets[:, 0].round(6).tolist(),
           "band": config.task.band, "actions": list(config.task.action_values)}
    start = time.perf_counter()
    tuned = cached_tuning(out_dir / "pid_gains.json", key, ["pid_joint"],
                          lambda name: {"joint": tune_gains(problem, tuning)}, say)
    gains = tuned["pid_joint"]["joint"].gains
    controller = make_pid(gains, config.task, motor.cycle_time, integrating=False,
                          anti_windup=tuning.anti_windup)
    return controller, {"source": "pid_joint tuned by differential evolution on "
                                  f"{config.pid_tasks_per_load} single-motor tasks per load "
                                  f"({', '.join(loads)})", "gains": gains.to_dict(),
                        "wall_seconds": time.perf_counter() - start}


def decoupled_dp(chain: CommandChain, task: SpeedTaskConfig, load: str,
                 params: RobotParams) -> np.ndarray:
    """Per (command, wheel) task the single-drive DP count under ``load``, each wheel's
    command starting at the previous command's target (rest for the first)."""
    targets = chain.wheel_targets(params)[::chain.cycles].reshape(-1)
    starts = np.concatenate([np.zeros(3), targets[:-3]])
    tasks = TaskSet(f"{chain.name}-{load}", starts, np.repeat(targets[:, None], chain.cycles, 1))
    model = DCMotor(params.motor, load=load).drive_models()[0]
    return bound_for_tasks(tasks, model, task.action_values, task.band)


@dataclass(frozen=True)
class References:
    """What every controller on the robot is scored against (seed-independent, so computed
    once: :func:`cached_references`)."""

    chains: list[CommandChain]
    bounds: list[np.ndarray]
    kind: str
    bound_info: dict
    model_reference: dict
    decoupled: dict[str, list[np.ndarray]]
    reach: float
    limit: float

    def to_dict(self) -> dict:
        """JSON-able (the chains by their commands)."""
        return {"chains": [{"name": c.name, "twists": c.twists.tolist(), "cycles": c.cycles,
                            "seed": c.seed} for c in self.chains],
                "bounds": [b.tolist() for b in self.bounds], "kind": self.kind,
                "bound_info": self.bound_info, "model_reference": self.model_reference,
                "decoupled": {k: [b.tolist() for b in v] for k, v in self.decoupled.items()},
                "reach": self.reach, "limit": self.limit}

    @classmethod
    def from_dict(cls, data: dict) -> References:
        """Inverse of :meth:`to_dict`."""
        chains = [CommandChain(c["name"], np.array(c["twists"]), c["cycles"], c["seed"])
                  for c in data["chains"]]
        return cls(chains, [np.array(b, dtype=int) for b in data["bounds"]], data["kind"],
                   data["bound_info"], data["model_reference"],
                   {k: [np.array(b, dtype=int) for b in v] for k, v in data["decoupled"].items()},
                   data["reach"], data["limit"])


def cached_references(config: RobotExperimentConfig, params: RobotParams, path: Path | None,
                      say: Callable[[str], None]) -> References:
    """:func:`references`, read from ``path`` where it holds this very evaluation set-up,
    else computed (the search takes minutes) and written there."""
    key = json.loads(json.dumps({k: v for k, v in config.to_dict().items() if k in (
        "task", "eval_chains", "eval_commands", "eval_cycles", "fig10_cycles", "max_speed",
        "max_rotation", "wheel_fraction", "search", "model_load", "reference_loads",
        "eval_seed")}, default=str))
    if path is not None and path.exists():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError:
            data = {}
        if data.get("key") == key:
            say(f"the bound and references read from {path}")
            return References.from_dict(data["references"])
    refs = references(config, params, say)
    if path is not None:
        path.write_text(json.dumps({"key": key, "references": refs.to_dict()},
                                   default=json_default))
    return refs


def references(config: RobotExperimentConfig, params: RobotParams,
               say: Callable[[str], None]) -> References:
    """The evaluation chains, the bound (the search, or the decoupled DP), the model reference
    and the decoupled single-drive DP counts."""
    band, actions = config.task.band, config.task.action_values
    reach = float(reachable_speed(params).min())
    limit = config.wheel_fraction * reach
    chains = evaluation_chains(seed=config.eval_seed, chains=config.eval_chains,
                               commands=config.eval_commands, cycles=config.eval_cycles,
                               fig10_cycles=config.fig10_cycles, max_speed=config.max_speed,
                               max_rotation=config.max_rotation, limit=limit, band=band,
                               params=params)
    ideal = params.ideal()
    model = DCMotor(params.motor, load=config.model_load).drive_models()[0]
    say(f"model reference (the {config.model_load} drive's DP policy on the ideal robot)")
    reference_runs = [drive(DPPolicyController(model, actions, band), c, OmniRobot(ideal),
                            params) for c in chains]
    reference_steps = steps_per_task(reference_runs, band)

    def model_reference(bounds: list[np.ndarray], kind: str) -> dict:
        return score_drives(reference_runs, bounds, band, reference_kind=kind)

    decoupled = {load: [decoupled_dp(c, config.task, load, params) for c in chains]
                 for load in config.reference_loads}
    if config.search is None:
        bounds = [np.asarray(b) for b in decoupled.get(config.model_load) or [
            decoupled_dp(c, config.task, config.model_load, params) for c in chains]]
        info = {"method": f"decoupled single-drive DP ({config.model_load} load), an "
                          "approximation", "kind": "bound"}
        return References(chains, bounds, "bound", info, model_reference(bounds, "bound"),
                          decoupled, reach, limit)
    say("the bound: rollout search on the ideal robot")
    searched = []
    for c in chains:
        robot = OmniRobot(ideal)
        search = RolloutSearch(robot, lambda: OmniRobot(ideal), c.wheel_targets(params), model,
                               actions, band, config.search)
        searched.append(drive(search, c, robot, params))
    search_steps = steps_per_task(searched, band)
    pairs = list(zip(search_steps, reference_steps, strict=True))
    bounds = [sr if sr.sum() <= rr.sum() else rr for sr, rr in pairs]
    info = {"method": "rollout search over joint actions on the noise-free robot (achieved: "
                      "an upper limit of the optimum)", "kind": "search",
            "search_steps_outside_band": int(sum(sr.sum() for sr in search_steps)),
            "chain_source": ["search" if sr.sum() <= rr.sum() else "model_reference"
                             for sr, rr in pairs], "search": config.search.to_dict()}
    return References(chains, bounds, "search", info, model_reference(bounds, "search"),
                      decoupled, reach, limit)


def run_robot_experiment(
    out_dir: Path,
    config: RobotExperimentConfig | None = None,
    free_controller: NFQController | str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run section IV end to end; write report, fig. 10, controller, log, config and metrics.

    ``free_controller``: the section III controller to compare (a controller or its file);
    None learns one on the free motor.
    """
    config = config if config is not None else RobotExperimentConfig()
    say = progress or (lambda message: None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
    if free_controller is not None and not isinstance(free_controller, NFQController):
        free_controller = NFQController.load(free_controller)  # fail before minutes of work
    params = RobotParams()
    band = config.task.band
    start = time.perf_counter()
    refs = cached_references(config, params, out_dir / REFERENCES_FILE, say)
    chains, bounds, kind, reach = refs.chains, refs.bounds, refs.kind, refs.reach
    limit, bound_info, decoupled = refs.limit, refs.bound_info, refs.decoupled
    bound_seconds = time.perf_counter() - start

    section_start = time.perf_counter()
    say(f"random driving: {config.episodes} episodes x {config.episode_cycles} cycles x 3 wheels")
    learned = collect_and_train(config, params, 0.9 * reach, out_dir / "transitions.parquet",
                                say)
    controller = learned["controller"]
    controller.save(out_dir / "controller.npz")
    say(f"NFQ: {config.recipe.offline_iterations} iterations took "
        f"{learned['training_seconds']:.1f} s")
    runs = {"nfq_robot": [drive(controller, c, OmniRobot(params)) for c in chains]}
    section_seconds = time.perf_counter() - section_start

    if isinstance(free_controller, NFQController):
        free, free_info = free_controller, {"source": "given controller"}
    else:
        free, free_info = free_motor_controller(config, params, say)
    pid, pid_info = joint_pid(config, params, out_dir, say)
    for name, ctrl in (("nfq_free_motor", free), ("pid_joint", pid)):
        say(f"evaluating {name}")
        runs[name] = [drive(ctrl, c, OmniRobot(params)) for c in chains]
    scores = {name: score_drives(r, bounds, band, reference_kind=kind) for name, r in runs.items()}
    reference = refs.model_reference
    decoupled_steps = {load: int(sum(b.sum() for b in v)) for load, v in decoupled.items()}
    for name in CONTROLLER_NAMES:
        scores[name]["ratio_to_model_reference"] = optimality_ratio(
            scores[name]["steps_outside_band"], reference["steps_outside_band"])
        scores[name]["ratio_against_decoupled_dp"] = {
            load: optimality_ratio(scores[name]["steps_outside_band"], steps)
            for load, steps in decoupled_steps.items()}
    scores["bound"] = {"steps_outside_band": int(sum(b.sum() for b in bounds)), **bound_info,
                       "decoupled_dp": decoupled_steps}
    scores["model_reference"] = {**reference, "model_load": config.model_load}
    metrics = {
        "transitions": learned["transitions"],
        "interaction_seconds": config.episodes * config.episode_cycles * params.motor.cycle_time,
        "training_seconds": learned["training_seconds"],
        "collection_wall_seconds": learned["collection_seconds"],
        "section_iv_wall_seconds": section_seconds, "bound_wall_seconds": bound_seconds,
        "reachable_wheel_speed": reach, "wheel_target_limit": limit,
        "commands": {c.name: {"twists": c.twists.tolist(), "cycles": c.cycles, "seed": c.seed}
                     for c in chains},
        "controllers": scores,
        "fig10": {name: score_drives(r[:1], bounds[:1], band, reference_kind=kind)
                  for name, r in runs.items()},
        "baselines": {"nfq_free_motor": free_info, "pid_joint": pid_info},
    }
    say("figures")
    plot_fig10(out_dir / "fig10.png", runs, band)
    write_results(out_dir, metrics, render_report(metrics, config))
    return metrics


_STYLE = {"nfq_robot": ("NFQ learned on the robot", "tab:blue", "-"),
          "nfq_free_motor": ("NFQ learned on the free motor", "tab:orange", "--"),
          "pid_joint": ("PID, joint gains (tuned)", "tab:red", ":")}


def plot_fig10(path: Path, runs: dict[str, list[DriveRun]], band: float) -> Path:
    """Paper fig. 10: each wheel's target, band and speed; the body's commanded and true twist."""
    plt = pyplot()
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    first = runs["nfq_robot"][0]
    traj = first.trajectory
    t = np.arange(traj.decisions) * traj.cycle_time
    for w in range(3):
        ax = axes[w]
        ax.fill_between(t, traj.target[:, w] - band, traj.target[:, w] + band, color="0.85",
                        step="post", label=f"target +- {band:g} rad/s")
        for name, chain_runs in runs.items():
            label, color, style = _STYLE[name]
            ax.plot(t, chain_runs[0].trajectory.speed[:-1, w], color=color, ls=style, lw=1,
                    label=label)
        ax.set_ylabel(f"wheel {w + 1} (rad/s)")
    axes[0].set_title("Paper fig. 10: forward 0.5 m/s, then rotate 2 rad/s (measured speeds)")
    axes[0].legend(fontsize=7, loc="upper right")
    for ax, comps, unit in ((axes[3], ((0, "vx"), (1, "vy")), "m/s"),
                            (axes[4], ((2, "omega"),), "rad/s")):
        for c, label in comps:
            ax.step(t, first.command[:, c], where="post", color="0.3", ls="--", lw=0.8)
            ax.plot(t, first.twist[:, c], lw=1, label=f"{label} true (NFQ robot)")
        ax.set_ylabel(f"body ({unit})")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s); dashed grey: command")
    return save(plt, fig, path)


def _rmse(value: dict | None) -> str:
    return "-" if value is None else (f"{value['vx']:.3f} / {value['vy']:.3f} / "
                                      f"{value['omega']:.3f}")


def render_report(metrics: dict, config: RobotExperimentConfig) -> str:
    """Markdown report of a section IV run."""
    c = metrics["controllers"]
    bound = c["bound"]
    lines = [
        "# Section IV: NFQ on the simulated Tribot from random driving", "",
        f"Random dU on all three wheels at once: {config.episodes} episodes x "
        f"{config.episode_cycles} cycles = {metrics['transitions']} motor transitions "
        f"({metrics['interaction_seconds']:.0f} s); one network for the three wheels, "
        f"{config.recipe.offline_iterations} NFQ iterations; seed {config.seed}. NFQ training "
        f"{metrics['training_seconds']:.1f} s; section IV end to end "
        f"{metrics['section_iv_wall_seconds']:.1f} s; the bound {metrics['bound_wall_seconds']:.1f}"
        " s.", "",
        f"Evaluation: fig. 10 plus {config.eval_chains} seeded chains of {config.eval_commands} "
        f"commands ({config.eval_cycles} cycles each) from rest, every wheel target within "
        f"{metrics['wheel_target_limit']:.1f} rad/s; each wheel in each command is one task.", "",
        "| controller | steps outside band | optimality ratio | settled | max overshoot (rad/s) "
        "| body RMSE vx / vy (m/s) / omega (rad/s) |", "|---|---|---|---|---|---|",
    ]
    for name in (*CONTROLLER_NAMES, "model_reference"):
        m = c[name]
        lines.append(f"| {name} | {m['steps_outside_band']} | {fmt(m['optimality_ratio'])} | "
                     f"{fmt(m['settled_fraction'])} | {fmt(m['max_overshoot'], 1)} | "
                     f"{_rmse(m['body_speed_rmse'])} |")
    lines.append(f"| bound ({bound['method']}) | {bound['steps_outside_band']} | 1.00 | - | - "
                 "| - |")
    decoupled = "; ".join(f"`{load}` {steps}" for load, steps in bound["decoupled_dp"].items())
    lines += ["", "Every count the bound reports was achieved on the noise-free robot, so the "
              "robot's optimum is at most the bound: a controller's true optimality ratio is at "
              "least the one shown. The model reference is the "
              f"`{config.model_load}` drive's DP policy driving the noise-free robot. Decoupled "
              f"single-drive DP counts (no bound of the coupled robot): {decoupled}.", "",
              f"Free-motor controller: {metrics['baselines']['nfq_free_motor']['source']}. PID: "
              f"{metrics['baselines']['pid_joint']['source']}.", "",
              "## Fig. 10 (forward 0.5 m/s, then rotate 2 rad/s)", "",
              "| controller | steps outside band | settled | body RMSE vx / vy / omega |",
              "|---|---|---|---|"]
    for name in CONTROLLER_NAMES:
        m = metrics["fig10"][name]
        lines.append(f"| {name} | {m['steps_outside_band']} | {fmt(m['settled_fraction'])} | "
                     f"{_rmse(m['body_speed_rmse'])} |")
    lines += ["", "![fig10](fig10.png)", ""]
    return "\n".join(lines)


_REFERENCES: dict[str, References] = {}


def trial(settings: dict, seed: int) -> dict:
    """One trial of ``nfqdrive sweep --experiment robot``: random driving and offline NFQ with
    ``settings`` (recipe fields over the robot's, ``nfq`` nested, plus this experiment's
    fields) at ``seed``, scored on the evaluation chains against the robot's bound (computed
    once per process: it does not depend on the seed); the controller under ``files``."""
    own = {f.name for f in dataclasses.fields(RobotExperimentConfig)} - {"recipe", "seed"}
    experiment = {k: (tuple(v) if isinstance(v, list) else v)
                  for k, v in settings.items() if k in own}
    recipe = RobotExperimentConfig().recipe.with_overrides(
        {k: v for k, v in settings.items() if k not in own})
    config = RobotExperimentConfig(recipe=recipe, seed=seed, **experiment)
    params = RobotParams()
    key = json.dumps({k: v for k, v in config.to_dict().items()
                      if k not in ("recipe", "seed", "pid_budget", "free_motor_episodes")},
                     sort_keys=True, default=str)
    refs = _REFERENCES.get(key)
    if refs is None:
        refs = _REFERENCES[key] = references(config, params, lambda message: None)
    learned = collect_and_train(config, params, 0.9 * refs.reach, None, lambda message: None)
    runs = [drive(learned["controller"], c, OmniRobot(params)) for c in refs.chains]
    score = score_drives(runs, refs.bounds, config.task.band, reference_kind=refs.kind)
    return {"optimality_ratio.robot": score["optimality_ratio"],
            "settled_fraction.robot": score["settled_fraction"],
            "ratio_to_model_reference": optimality_ratio(
                score["steps_outside_band"], refs.model_reference["steps_outside_band"]),
            "transitions": learned["transitions"], "training_seconds": learned["training_seconds"],
            FILES: controller_files(learned["controller"])}
