"""Data efficiency per load: the identified PI's optimality ratio against identification time
beside NFQ's learning curve against interaction time, in one figure (docs/baselines.md).

Run: ``PYTHONPATH=src .venv/bin/python -m benchmarks.data_efficiency [--out DIR]
[--seeds 2] [--budgets 1,3,10,30] [--loads air,floor,heavy] [--no-nfq]``

Every controller is scored on ``nfqdrive motor``'s evaluation bench of the load (20 tasks over
+-90 % of its reachable speed, task seed 1000 + the load's index, the bound as reference).
Per load:

- identified PI: for every budget, identification experiments with three seeds (random duty
  levels; the plant's noise), the SIMC rule and the PI tuned on the identified model
  (``evaluation.identification``), applying u directly and restricted to NFQ's integrating
  actions dU (the bound's actuator; tuned on the model as such); the median ratio over the
  seeds is drawn, min-max shaded;
- relay: the Ziegler-Nichols PI of a relay auto-tune at half the reachable speed (8 s);
- NFQ: ``nfqdrive.learning.learn`` with the recipe's defaults on that load (``--seeds`` seeds),
  every NFQ call's controller scored; interaction seconds = transitions x 33 ms;
- the per-load PID tuned by differential evolution on the simulator itself (``nfqdrive pid``'s
  ``pid_per_load``, budget 1200 on this very bench: its best case, no data cost) as a line.

Writes ``DIR/data_efficiency.json`` and ``DIR/data_efficiency.png`` (default
``runs/baselines``) and prints the table (``--table``: only redraw and print from the JSON;
``--no-nfq`` keeps the NFQ curves an earlier run left in the JSON).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import SpeedTaskConfig
from nfqdrive.evaluation.figures import pyplot, save
from nfqdrive.evaluation.identification import ExperimentConfig, identified_pi
from nfqdrive.evaluation.pid_tuning import TuningConfig, make_pid
from nfqdrive.evaluation.relay import RelayConfig, relay_tune
from nfqdrive.experiments.motor import MotorExperimentConfig, bench, setup
from nfqdrive.experiments.pid import VARIANTS, tune_variant
from nfqdrive.learning import Recipe, learn
from nfqdrive.plants.dc_motor import DCMotor, MotorParams

IDENTIFICATION_SEEDS = (0, 1, 2)


def ratio(score: dict) -> float:
    """The optimality ratio, inf where unbounded."""
    value = score["optimality_ratio"]
    return float("inf") if value is None else float(value)


def pi(gains, task: SpeedTaskConfig, cycle_time: float, integrating: bool = False):
    return make_pid(gains, task, cycle_time, integrating=integrating)


#: Identified PIs scored: key -> (model-tuned or the rule, restricted to the integrating actions)
IDENTIFIED = {"simc": (False, False), "model_tuned": (True, False),
              "simc_integrating": (False, True), "model_tuned_integrating": (True, True)}


def identified(load: str, b, budgets: list[float], task: SpeedTaskConfig,
               params: MotorParams) -> dict:
    """Ratio and settled fraction per budget and seed of the SIMC and model-tuned PIs, applying
    u directly and restricted to NFQ's integrating actions (tuned on the model as such)."""
    out = {"seconds": budgets, "models": [],
           **{k: [] for key in IDENTIFIED for k in (key, f"{key}_settled")}}
    for seconds in budgets:
        rows = {k: [] for key in IDENTIFIED for k in (key, f"{key}_settled")}
        for seed in IDENTIFICATION_SEEDS:
            experiment = ExperimentConfig(seconds=seconds, seed=seed)
            found = {integrating: identified_pi(DCMotor(params, load=load), b.tasks, task,
                                                experiment=experiment, integrating=integrating)
                     for integrating in (False, True)}
            out["models"].append({"seconds": seconds, "seed": seed,
                                  **found[False].model.to_dict()})
            for key, (tuned, integrating) in IDENTIFIED.items():
                result = found[integrating]
                gains = result.gains if tuned else result.rule_gains
                score = b.score(pi(gains, task, params.cycle_time, integrating))[0]
                rows[key].append(ratio(score))
                rows[f"{key}_settled"].append(score["settled_fraction"])
        for key, values in rows.items():
            out[key].append(values)
    return out


def relay(load: str, b, task: SpeedTaskConfig, params: MotorParams) -> dict:
    config = RelayConfig(set_point=0.5 * b.reachable_speed)
    result = relay_tune(DCMotor(params, load=load), config)
    score = b.score(pi(result.gains("ziegler-nichols"), task, params.cycle_time))[0]
    return {"seconds": result.identification_seconds, "ratio": ratio(score),
            "settled_fraction": score["settled_fraction"], **result.to_dict()}


def simulator_pid(load: str, b, task: SpeedTaskConfig, params: MotorParams) -> dict:
    variant = next(v for v in VARIANTS if v.name == "pid_per_load")
    tuned = tune_variant(variant, {load: b}, TuningConfig(budget=1200, seed=0), params, task, 0)
    score = b.score(make_pid(tuned[load].gains, task, params.cycle_time, integrating=False))[0]
    return {"ratio": ratio(score), "settled_fraction": score["settled_fraction"],
            "gains": tuned[load].gains.to_dict()}


def nfq(load: str, b, seeds: int, task: SpeedTaskConfig, params: MotorParams) -> dict:
    curves, settled, seconds = [], [], []
    for seed in range(seeds):
        start = time.perf_counter()
        result = learn(DCMotor(params, load=load), task, Recipe(), seed=seed)
        scores = [b.score(NFQController(q, result.controller.task))[0]
                  for _, q in result.snapshots]
        curves.append([ratio(s) for s in scores])
        settled.append([s["settled_fraction"] for s in scores])
        seconds = [n * params.cycle_time for n, _ in result.snapshots]
        print(f"  NFQ {load} seed {seed}: final {curves[-1][-1]:.2f} / {settled[-1][-1]:.2f} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
    return {"seconds": seconds, "ratio": curves, "settled_fraction": settled}


def at_most(curve: dict, seconds: float) -> tuple[float, float]:
    """NFQ's median ratio and settled fraction after at most ``seconds`` of interaction."""
    times = np.asarray(curve["seconds"])
    if not times.size or times[0] > seconds:
        return float("nan"), float("nan")
    k = int(np.flatnonzero(times <= seconds)[-1])
    return (float(np.median([r[k] for r in curve["ratio"]])),
            float(np.median([s[k] for s in curve["settled_fraction"]])))


LABELS = {"simc": "identified PI, SIMC",
          "model_tuned": "identified PI, tuned on the model",
          "simc_integrating": "identified PI, SIMC, integrating actions",
          "model_tuned_integrating": "identified PI, tuned on the model, integrating actions"}


def table(results: dict) -> list[str]:
    lines = ["| load | controller | data (s) | optimality ratio | settled |",
             "|---|---|---|---|---|"]
    for load, r in results.items():
        ident = r["identified"]
        for k, seconds in enumerate(ident["seconds"]):
            for key, label in LABELS.items():
                if key not in ident:
                    continue
                lines.append(f"| {load} | {label} | {seconds:g} | "
                             f"{np.median(ident[key][k]):.2f} | "
                             f"{np.median(ident[f'{key}_settled'][k]):.2f} |")
        rl = r["relay"]
        lines.append(f"| {load} | relay auto-tune, Ziegler-Nichols PI | {rl['seconds']:.0f} | "
                     f"{rl['ratio']:.2f} | {rl['settled_fraction']:.2f} |")
        if "nfq" in r:
            for seconds in (*ident["seconds"], 99.0, 198.0):
                value, settled = at_most(r["nfq"], seconds)
                if np.isnan(value):  # NFQ's first controller comes after the first NFQ call
                    continue
                lines.append(f"| {load} | NFQ (median of {len(r['nfq']['ratio'])} seeds) | "
                             f"{seconds:g} | {value:.2f} | {settled:.2f} |")
        sim = r["simulator_pid"]
        lines.append(f"| {load} | PID tuned on the simulator (pid_per_load) | - | "
                     f"{sim['ratio']:.2f} | {sim['settled_fraction']:.2f} |")
    return lines


def plot(path: Path, results: dict) -> Path:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(results), figsize=(5.2 * len(results), 4.4), squeeze=False)
    for ax, (load, r) in zip(axes[0], results.items(), strict=True):
        ident = r["identified"]
        x = np.asarray(ident["seconds"])
        for key, label, colour, style in (
                ("simc", "identified PI, SIMC", "tab:orange", "-"),
                ("model_tuned", "identified PI, tuned on model", "tab:red", "-"),
                ("model_tuned_integrating", "identified PI, tuned on model, dU actions",
                 "tab:green", ":")):
            if key not in ident:
                continue
            values = np.minimum(np.asarray(ident[key]), 50.0)
            ax.fill_between(x, values.min(axis=1), values.max(axis=1), color=colour, alpha=0.2)
            ax.plot(x, np.median(values, axis=1), marker="o", color=colour, ls=style,
                    label=label)
        ax.plot([r["relay"]["seconds"]], [min(r["relay"]["ratio"], 50.0)], marker="s", ls="",
                color="tab:purple", label="relay auto-tune (ZN PI)")
        if "nfq" in r:
            t = np.asarray(r["nfq"]["seconds"])
            curves = np.minimum(np.asarray(r["nfq"]["ratio"]), 50.0)
            ax.fill_between(t, curves.min(axis=0), curves.max(axis=0), color="tab:blue",
                            alpha=0.2)
            ax.plot(t, np.median(curves, axis=0), color="tab:blue",
                    label=f"NFQ learning curve ({curves.shape[0]} seeds)")
        ax.axhline(r["simulator_pid"]["ratio"], color="black", ls="--", lw=1,
                   label="PID tuned on the simulator (no data cost)")
        ax.axhline(1.0, color="0.5", lw=0.6)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("plant time of data (s)")
        ax.set_ylabel("optimality ratio (steps outside band / bound)")
        ax.set_title(f"load {load}")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Data efficiency: identified PI vs NFQ on the evaluation bench")
    return save(plt, fig, path)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/baselines"))
    parser.add_argument("--seeds", type=int, default=2, help="NFQ learning runs per load")
    parser.add_argument("--budgets", default="1,3,10,30", help="identification seconds")
    parser.add_argument("--loads", default="air,floor,heavy")
    parser.add_argument("--no-nfq", action="store_true", help="skip NFQ's learning curves")
    parser.add_argument("--table", action="store_true",
                        help="only redraw the figure and print the table of DIR's JSON")
    args = parser.parse_args(argv)
    if args.table:
        results = json.loads((args.out / "data_efficiency.json").read_text())
        plot(args.out / "data_efficiency.png", results)
        print("\n".join(table(results)))
        return results
    args.out.mkdir(parents=True, exist_ok=True)
    params, task = MotorParams(), SpeedTaskConfig()
    config = MotorExperimentConfig()
    budgets = [float(v) for v in args.budgets.split(",")]
    path = args.out / "data_efficiency.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    results = {}
    drive = setup(config)
    for load in args.loads.split(","):
        b = bench(drive.params.load(load), config, drive)
        start = time.perf_counter()
        results[load] = {"identified": identified(load, b, budgets, task, params),
                         "relay": relay(load, b, task, params),
                         "simulator_pid": simulator_pid(load, b, task, params),
                         "bound_steps": int(np.sum(b.reference.steps))}
        print(f"{load}: PI baselines in {time.perf_counter() - start:.0f} s", flush=True)
        if not args.no_nfq:
            results[load]["nfq"] = nfq(load, b, args.seeds, task, params)
        elif "nfq" in previous.get(load, {}):  # keep the curves of an earlier full run
            results[load]["nfq"] = previous[load]["nfq"]
    (args.out / "data_efficiency.json").write_text(json.dumps(results, indent=2))
    plot(args.out / "data_efficiency.png", results)
    print("\n".join(table(results)))
    print(f"wrote {args.out / 'data_efficiency.json'} and data_efficiency.png")
    return results


if __name__ == "__main__":
    main()
