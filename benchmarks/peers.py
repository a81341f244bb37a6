"""Peers as a benchmark: Stable-Baselines3 DQN online on ``nfqdrive/SpeedControl-v0`` and d3rlpy
DQN offline on the project's own learning log, scored by the project's evaluation.

Run (the optional ``peers`` extra; d3rlpy in a directory of its own, see docs/baselines.md):
``PYTHONPATH=src:$D3RLPY .venv/bin/python -m benchmarks.peers [--out DIR] [--steps 6000,60000]
[--loads air,floor,heavy] [--offline-steps 20000] [--seeds 0,1] [--quick] [--table]``

Per load, on ``nfqdrive motor``'s evaluation bench of the load (``Bench.score``: 20 tasks,
the bound as reference):

- NFQ: ``nfqdrive.learning.learn`` with the recipe's defaults (6 000 transitions, 198 s),
  its transitions written to a Parquet log as ``nfqdrive learn`` writes it;
- SB3 DQN online on ``SpeedControlEnv(load, observation="nominal", inband_cost=0.95)`` (the
  evaluation's targets and starts, NFQ's input scaling and cost shaping) for each ``--steps``;
  rewards x 100 (a cost of 1 per cycle outside the band), discount 0.95 (the recipe's at
  33 ms), Adam at 1e-3, replay of every step (buffer = steps), batches of 128, two gradient
  steps per environment step below 20 000 steps (data efficiency) and one above, target
  network synchronised every 500 steps, epsilon 1 -> 0.05 over the first 30 % of steps, a
  64-64 ReLU network (SB3's default);
- d3rlpy DQN offline on the same log's transitions plus the relabelled copies NFQ fits
  (``learning.patterns.relabel``: recorded + 9 copies with other targets), each transition
  a two-step episode (exact s'), observations scaled as above, rewards -100 x the recipe's
  cost, discount 0.95, Adam at 3e-4, batches of 256, target update every 1 000 steps,
  ``--offline-steps`` gradient steps; and NFQ offline on the same log
  (``learning.offline.train``, ``nfqdrive train``), to separate algorithm from data.

Every learner runs once per seed of ``--seeds`` (its network, exploration and, for NFQ's log,
the data). Writes ``DIR/peers.json`` (default ``runs/baselines``; a run already recorded
there is reused, so an interrupted run resumes and ``--seeds 0,1,2`` adds one seed) and
prints a table per load, joined with ``DIR/data_efficiency.json``
(``benchmarks.data_efficiency``) when that exists.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from nfqdrive.control.base import as_motor_vector, check_call
from nfqdrive.control.gym_env import SpeedControlEnv
from nfqdrive.control.nfq_controller import NOMINAL_INPUT_SCALE
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.data import read_log
from nfqdrive.experiments.motor import MotorExperimentConfig, bench, setup
from nfqdrive.learning import Recipe, Streams, learn, log_task, train
from nfqdrive.learning.patterns import relabel
from nfqdrive.plants.dc_motor import DCMotor, MotorParams
from nfqdrive.plants.protocol import Reading

REWARD_SCALE = 100.0
DISCOUNT = 0.95


class PolicyController:
    """A discrete-action policy over the scaled state (I, U, E, w) / NOMINAL_INPUT_SCALE as an
    integrating speed controller for ``n`` motors (what ``Bench.score`` runs).

    Args:
        act: Maps scaled states (n, 4) to action indices (n,).
        task: The speed task (action set dU, U limits).
    """

    def __init__(self, act, task: SpeedTaskConfig) -> None:
        self.act = act
        self.task = SpeedTask(task)
        self.u = np.zeros(0)
        self.last_actions = np.zeros(0, dtype=np.int64)

    def reset(self, u0: np.ndarray) -> None:
        u0 = np.atleast_1d(np.asarray(u0, dtype=float))
        self.u = np.clip(as_motor_vector(u0, u0.size, "u0"), self.task.config.u_min,
                         self.task.config.u_max)

    def __call__(self, reading: Reading, target: np.ndarray) -> np.ndarray:
        target = check_call(reading, target, self.u.size)
        states = self.task.state(reading, self.u, target) / NOMINAL_INPUT_SCALE[:4]
        self.last_actions = np.asarray(self.act(states.astype(np.float32)), dtype=np.int64)
        self.u = self.task.integrate(self.u, self.last_actions)
        return self.u.copy()


def score_of(b, controller) -> dict:
    score = b.score(controller)[0]
    return {"optimality_ratio": score["optimality_ratio"],
            "settled_fraction": score["settled_fraction"],
            "steps_outside_band": score["steps_outside_band"]}


def sb3_dqn(load: str, steps: int, b, task: SpeedTaskConfig, params: MotorParams,
            seed: int) -> dict:
    """SB3 DQN trained online for ``steps`` environment steps, then scored."""
    from gymnasium.wrappers import TimeLimit, TransformReward
    from stable_baselines3 import DQN

    env = TimeLimit(TransformReward(
        SpeedControlEnv(task, params, load=load, observation="nominal", inband_cost=0.95),
        lambda r: REWARD_SCALE * r), max_episode_steps=100)
    model = DQN("MlpPolicy", env, learning_rate=1e-3, buffer_size=steps,
                learning_starts=min(1000, steps // 10), batch_size=128, gamma=DISCOUNT,
                train_freq=1, gradient_steps=2 if steps < 20_000 else 1,
                target_update_interval=500, exploration_fraction=0.3,
                exploration_initial_eps=1.0, exploration_final_eps=0.05, seed=seed, device="cpu",
                verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    controller = PolicyController(lambda s: model.predict(s, deterministic=True)[0], task)
    return {"steps": steps, "interaction_seconds": steps * params.cycle_time,
            "wall_seconds": wall, **score_of(b, controller)}


def nfq_with_log(load: str, path: Path, b, task: SpeedTaskConfig, params: MotorParams,
                 seed: int):
    """NFQ's growing batch on ``load``, its transitions logged to ``path``."""
    recipe = Recipe()
    plant = DCMotor(params, load=load)
    start = time.perf_counter()
    result = learn(plant, task, recipe, seed=seed, log_path=path,
                   log_metadata={"plant": {"class": "DCMotor", "load": load},
                                 "recipe": recipe.to_dict()})
    return {"transitions": len(result.transitions),
            "interaction_seconds": result.interaction_seconds,
            "wall_seconds": time.perf_counter() - start, **score_of(b, result.controller)}


def offline_patterns(path: Path, task: SpeedTaskConfig, seed: int):
    """The log's transitions, their relabelled copies as NFQ fits them, and what its header
    says training needs (:func:`nfqdrive.learning.log_task`: band, target range, input
    magnitudes, as ``nfqdrive train`` reads them)."""
    loaded = read_log(path)
    recipe = Recipe()
    transitions = loaded.to_transitions()
    header = log_task(loaded.metadata, transitions)
    learning_task = SpeedTask(recipe.learning_task(task))
    patterns = relabel(transitions, learning_task, recipe.relabel_targets,
                       Streams.from_seed(seed).patterns,
                       near_fraction=recipe.relabel_near_fraction, limit=header.target_limit)
    return transitions, patterns, header


def d3rlpy_dqn(patterns, b, task: SpeedTaskConfig, steps: int, seed: int) -> dict:
    """d3rlpy DQN trained offline on ``patterns`` (each a two-step episode), then scored."""
    import d3rlpy

    n = len(patterns)
    scale = NOMINAL_INPUT_SCALE[:4]
    observations = np.empty((2 * n, 4), dtype=np.float32)
    observations[0::2] = patterns.states / scale
    observations[1::2] = patterns.next_states / scale
    actions = np.zeros(2 * n, dtype=np.int64)
    actions[0::2] = patterns.actions
    rewards = np.zeros((2 * n, 1), dtype=np.float32)
    rewards[0::2, 0] = -REWARD_SCALE * patterns.costs
    timeouts = np.zeros(2 * n, dtype=np.float32)
    timeouts[1::2] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(
        observations, actions, rewards, np.zeros(2 * n, dtype=np.float32), timeouts,
        action_space=d3rlpy.constants.ActionSpace.DISCRETE,
        action_size=len(task.action_values))
    dqn = d3rlpy.algos.DQNConfig(learning_rate=3e-4, batch_size=256, gamma=DISCOUNT,
                                 target_update_interval=1000).create(device="cpu:0")
    d3rlpy.seed(seed)
    start = time.perf_counter()
    dqn.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
            save_interval=10**9, experiment_name="peers", with_timestamp=False,
            logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    wall = time.perf_counter() - start
    controller = PolicyController(dqn.predict, task)
    return {"gradient_steps": steps, "patterns": n, "wall_seconds": wall,
            **score_of(b, controller)}


def nfq_offline(transitions, b, header, seed: int) -> dict:
    """``nfqdrive train`` on the log: the recipe, the header's task and scaling."""
    start = time.perf_counter()
    result = train(transitions, header.task, Recipe(), cycle_time=header.cycle_time,
                   target_limit=header.target_limit, seed=seed,
                   input_magnitudes=header.input_magnitudes,
                   time_constant=header.time_constant)
    return {"patterns": result.patterns,
            "wall_seconds": time.perf_counter() - start, **score_of(b, result.controller)}


def fmt(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def over_seeds(runs: dict) -> str:
    """'median ratio (per seed) | median settled' of runs keyed by seed."""
    ratios = [r["optimality_ratio"] for r in runs.values()]
    finite = [np.inf if r is None else r for r in ratios]
    settled = [r["settled_fraction"] for r in runs.values()]
    each = ", ".join(fmt(r) for r in ratios)
    return f"{np.median(finite):.2f} ({each}) | {np.median(settled):.2f}"


def joined_table(peers: dict, efficiency: dict | None) -> list[str]:
    lines = []
    for load, p in peers.items():
        seeds = len(p["nfq"])
        lines += ["", f"### load `{load}`", "",
                  "| controller | data | optimality ratio: median (per seed) | settled |",
                  "|---|---|---|---|"]
        nfq = next(iter(p["nfq"].values()))
        lines.append(f"| NFQ, growing batch ({seeds} seeds) | {nfq['transitions']} transitions, "
                     f"{nfq['interaction_seconds']:.0f} s | {over_seeds(p['nfq'])} |")
        e = (efficiency or {}).get(load)
        if e:
            ident = e["identified"]
            for key, label in (("model_tuned", "tuned on the model"), ("simc", "SIMC rule"),
                               ("model_tuned_integrating", "tuned on the model, dU actions"),
                               ("simc_integrating", "SIMC rule, dU actions")):
                for k, seconds in enumerate(ident["seconds"] if key in ident else []):
                    each = ", ".join(f"{v:.2f}" for v in ident[key][k])
                    lines.append(f"| identified PI, {label} (3 experiments) | {seconds:g} s | "
                                 f"{np.median(ident[key][k]):.2f} ({each}) | "
                                 f"{np.median(ident[f'{key}_settled'][k]):.2f} |")
            lines.append(f"| relay auto-tune, ZN PI | {e['relay']['seconds']:.0f} s | "
                         f"{e['relay']['ratio']:.2f} | {e['relay']['settled_fraction']:.2f} |")
            lines.append(f"| PID tuned on the simulator (`pid_per_load`) | the simulator, "
                         f"no data cost | {e['simulator_pid']['ratio']:.2f} | "
                         f"{e['simulator_pid']['settled_fraction']:.2f} |")
        for key in sorted((k for k in p if k.startswith("sb3_dqn_")),
                          key=lambda k: int(k.rsplit("_", 1)[1])):
            run = next(iter(p[key].values()))
            lines.append(f"| SB3 DQN online | {run['steps']} steps, "
                         f"{run['interaction_seconds']:.0f} s | {over_seeds(p[key])} |")
        for key in (k for k in p if k.startswith("d3rlpy_dqn_")):
            lines.append(f"| d3rlpy DQN offline on NFQ's log (+ relabelled), "
                         f"{key.rsplit('_', 1)[1]} gradient steps | the same 6 000 transitions "
                         f"| {over_seeds(p[key])} |")
        if "nfq_offline" in p:
            lines.append(f"| NFQ offline on the same log (`nfqdrive train`) | the same 6 000 "
                         f"transitions | {over_seeds(p['nfq_offline'])} |")
    return lines


def cell(runs: dict | None) -> str:
    """'median ratio / median settled' over the seeds of ``runs`` ('-' when not run)."""
    if not runs:
        return "-"
    ratios = [np.inf if r["optimality_ratio"] is None else r["optimality_ratio"]
              for r in runs.values()]
    return (f"{np.median(ratios):.2f} / "
            f"{np.median([r['settled_fraction'] for r in runs.values()]):.2f}")


def readme_table(peers: dict, efficiency: dict | None) -> list[str]:
    """One row per controller, one column per load: the README's comparison at equal data."""
    loads = list(peers)
    e = efficiency or {}

    def from_efficiency(get) -> list[str]:
        cells = []
        for load in loads:
            try:
                ratio, settled = get(e[load])
                cells.append(f"{ratio:.2f} / {settled:.2f}")
            except (KeyError, IndexError, ValueError):
                cells.append("-")
        return cells

    def identified(seconds: float):
        def get(entry: dict):
            ident = entry["identified"]
            k = ident["seconds"].index(seconds)
            return (float(np.median(ident["model_tuned"][k])),
                    float(np.median(ident["model_tuned_settled"][k])))
        return get

    nfq = next(iter(next(iter(peers.values()))["nfq"].values()))
    seeds = len(next(iter(peers.values()))["nfq"])
    rows = [(f"NFQ, growing batch ({seeds} seeds)",
             f"{nfq['transitions']} transitions, {nfq['interaction_seconds']:.0f} s",
             [cell(peers[ld].get("nfq")) for ld in loads]),
            ("NFQ offline on the same log (`nfqdrive train`)", "the same transitions",
             [cell(peers[ld].get("nfq_offline")) for ld in loads])]
    for seconds in (3.0, 10.0):
        rows.append(("PI tuned on a model identified from a step test (3 experiments)",
                     f"{seconds:g} s", from_efficiency(identified(seconds))))
    relay_seconds = e.get(loads[0], {}).get("relay", {}).get("seconds")
    rows.append(("PI from a relay experiment (Z-N)",
                 "-" if relay_seconds is None else f"{relay_seconds:.0f} s", from_efficiency(
        lambda entry: (entry["relay"]["ratio"], entry["relay"]["settled_fraction"]))))
    rows.append(("PID tuned on the simulator, gains per load", "the simulator, no data cost",
                 from_efficiency(lambda entry: (entry["simulator_pid"]["ratio"],
                                                entry["simulator_pid"]["settled_fraction"]))))
    for key in sorted((k for k in peers[loads[0]] if k.startswith("sb3_dqn_")),
                      key=lambda k: int(k.rsplit("_", 1)[1])):
        run = next(iter(peers[loads[0]][key].values()))
        rows.append(("Stable-Baselines3 DQN, online",
                     f"{run['steps']} steps, {run['interaction_seconds']:.0f} s",
                     [cell(peers[ld].get(key)) for ld in loads]))
    for key in (k for k in peers[loads[0]] if k.startswith("d3rlpy_dqn_")):
        rows.append((f"d3rlpy DQN, offline on NFQ's log ({key.rsplit('_', 1)[1]} gradient "
                     "steps)", "the same transitions",
                     [cell(peers[ld].get(key)) for ld in loads]))
    lines = ["| controller | data | " + " | ".join(f"`{ld}`" for ld in loads) + " |",
             "|---|---|" + "---|" * len(loads)]
    lines += [f"| {name} | {data} | " + " | ".join(cells) + " |" for name, data, cells in rows]
    return lines


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/baselines"))
    parser.add_argument("--steps", default="6000,60000", help="SB3 DQN environment steps")
    parser.add_argument("--loads", default="air,floor,heavy")
    parser.add_argument("--offline-steps", type=int, default=20_000)
    parser.add_argument("--seeds", default="0,1", help="seeds of every learner")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run: 2 000 SB3 steps, 500 offline steps, one load")
    parser.add_argument("--table", action="store_true",
                        help="only print the table of DIR/peers.json (and data_efficiency.json)")
    parser.add_argument("--write", action="store_true",
                        help="also write the one-table comparison into README.md")
    args = parser.parse_args(argv)
    if args.table:
        return print_table(args.out, json.loads((args.out / "peers.json").read_text()),
                           args.write)
    import torch

    # one thread: the small networks gain nothing from two, and lose much on a shared machine
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    steps = [2000] if args.quick else [int(v) for v in args.steps.split(",")]
    offline_steps = 500 if args.quick else args.offline_steps
    loads = ["floor"] if args.quick else args.loads.split(",")
    seeds = [0] if args.quick else [int(v) for v in args.seeds.split(",")]
    params, task, config = MotorParams(), SpeedTaskConfig(), MotorExperimentConfig()
    try:
        import d3rlpy  # noqa: F401
        has_d3rlpy = True
    except ImportError:
        has_d3rlpy = False
        print("d3rlpy not importable: its offline DQN is skipped (see docs/baselines.md)")
    path = args.out / "peers.json"
    # an interrupted or extended run (more seeds) reuses every run already recorded
    results: dict = json.loads(path.read_text()) if path.exists() and not args.quick else {}

    def run_once(load: str, key: str, seed: int, make, *args) -> dict:
        runs = results.setdefault(load, {}).setdefault(key, {})
        if str(seed) not in runs:
            runs[str(seed)] = make(*args)
            print(f"{load} seed {seed}: {key} {runs[str(seed)]}", flush=True)
            path.write_text(json.dumps(results, indent=2))
        return runs[str(seed)]

    drive = setup(config)
    for load in loads:
        b = bench(drive.params.load(load), config, drive)
        for seed in seeds:
            log = args.out / f"nfq_{load}_seed{seed}.parquet"
            if not log.exists():
                results.get(load, {}).get("nfq", {}).pop(str(seed), None)
            run_once(load, "nfq", seed, nfq_with_log, load, log, b, task, params, seed)
            transitions, patterns, header = offline_patterns(log, task, seed)
            if has_d3rlpy:
                run_once(load, f"d3rlpy_dqn_{offline_steps}", seed, d3rlpy_dqn, patterns, b,
                         task, offline_steps, seed)
            if not args.quick:
                run_once(load, "nfq_offline", seed, nfq_offline, transitions, b, header, seed)
            for n in steps:
                run_once(load, f"sb3_dqn_{n}", seed, sb3_dqn, load, n, b, task, params, seed)
    return print_table(args.out, results, args.write)


def print_table(out: Path, results: dict, write: bool = False) -> dict:
    efficiency_path = out / "data_efficiency.json"
    efficiency = json.loads(efficiency_path.read_text()) if efficiency_path.exists() else None
    print("\n".join(joined_table(results, efficiency)))
    if write:
        from nfqdrive.experiments.reproduce import update_readme

        update_readme(Path("README.md"), "\n".join(readme_table(results, efficiency)) + "\n",
                      "peers")
    return results


if __name__ == "__main__":
    main()
