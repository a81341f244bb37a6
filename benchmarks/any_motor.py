"""Benchmark: the same recipe on every motor preset and load, over seeds: the motor x load table.

Run: ``.venv/bin/python -m benchmarks.any_motor [--seeds 0:10] [--workers 2] [--out runs/any-motor]
[--every-load] [--rerun-stale] [--set FIELD=VALUE ...] [--write]``

Four ``nfqdrive sweep`` runs of the motor experiment with the recipe's defaults (6 000
transitions, the identification included; pooled: 1.5x that, two networks fitted afresh):

1. every preset but the Tribot's, learned and evaluated on its ``nominal`` load
   (``--every-load``: learned on each of its loads and evaluated on all);
2. the Tribot's drive learned on each of ``air``, ``floor``, ``heavy``, evaluated on all three
   (the off-diagonal cells: a controller used on a load it never saw);
3. the Tribot's drive learned on the three loads pooled, evaluated on each and on the held-out
   load between floor and heavy;
4. the Tribot's drive on its free wheel with half the budget (30 episodes: 3 000 transitions).

Each sweep resumes from its folder under ``--out``, so a rerun only runs missing trials (and,
with ``--rerun-stale``, those an older version of the code measured). Prints
one Markdown table (per motor, load learned on and load evaluated on: the median and worst
optimality ratio over the seeds, seeds settling every task, transitions); ``--write`` also puts
it into docs/motors.md, and the rows of each controller on the loads it learned on into
README.md, between their ``any-motor:begin``/``end`` markers. ``--set`` passes a recipe or
experiment field to every trial (``nfqdrive sweep``'s ``--set``), to measure the whole table
under another setting (e.g. ``--set iterations_per_fit=4 --out runs/any-motor-iterations4``);
such a table is printed, never written (the front page shows the defaults).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from nfqdrive.cli.sweep import experiment_defaults
from nfqdrive.experiments.reproduce import update_readme
from nfqdrive.plants.motors import preset_names
from nfqdrive.trials import read_results, seed_figures

NFQDRIVE = [sys.executable, "-m", "nfqdrive.cli"]
TRIBOT = "tribot-re35"
#: Episodes of the half-budget row (the recipe's 60 make 6 000 transitions).
HALF_BUDGET = 30


def sweeps(every_load: bool) -> dict[str, list[str]]:
    """Folder name -> the sweep's settings arguments."""
    others = ",".join(name for name in preset_names() if name != TRIBOT)
    presets = (["--grid", f"motor={others}", "--grid", "loads=free,nominal,heavy"]
               if every_load else
               ["--grid", f"motor={others}", "--set", "loads=nominal",
                "--set", 'eval_loads=["nominal"]'])
    return {"presets-every-load" if every_load else "presets-nominal": presets,
            "tribot": ["--set", f"motor={TRIBOT}", "--grid", "loads=air,floor,heavy"],
            "tribot-pooled": ["--set", f"motor={TRIBOT}", "--set", "loads=air+floor+heavy"],
            "tribot-half-budget": ["--set", f"motor={TRIBOT}", "--set", "loads=air", "--set",
                                   'eval_loads=["air"]', "--set", f"episodes={HALF_BUDGET}"]}


def run_sweep(out: Path, settings: list[str], seeds: str, workers: int,
              rerun_stale: bool = False, extra: tuple[str, ...] = ()) -> None:
    command = [*NFQDRIVE, "sweep", "--experiment", "motor", "--seeds", seeds, *settings,
               *(arg for field in extra for arg in ("--set", field)),
               "--workers", str(workers), "--out", str(out),
               *(["--rerun-stale"] if rerun_stale else [])]
    print("$ nfqdrive " + " ".join(command[3:]), flush=True)
    subprocess.run(command, check=True)


def table(rows: list[dict]) -> list[str]:
    """Per (motor, loads learned on, budget, load evaluated on) over the finished seeds."""
    groups: dict[tuple[str, str, int], list[dict]] = {}
    for row in rows:
        if row.get("status") != "ok":
            continue
        motor = json.loads(row.get("set.motor", json.dumps(TRIBOT)))
        learned = json.loads(row["set.loads"])
        learned = "+".join(learned) if isinstance(learned, list) else learned
        episodes = int(json.loads(row.get("set.episodes", "0")))  # 0: the recipe's
        groups.setdefault((motor, learned, episodes), []).append(row)
    lines = ["| motor | learned on | evaluated on | seeds | median ratio | worst ratio | "
             "seeds settling every task | transitions |", "|---|---|---|---|---|---|---|---|"]
    def order(item: tuple) -> tuple:
        (motor, learned, episodes), _ = item
        return motor != TRIBOT, motor, "+" in learned, episodes != 0, learned, -episodes

    for (motor, learned, _), group in sorted(groups.items(), key=order):
        loads = [k.split(".", 1)[1] for k in group[0] if k.startswith("optimality_ratio.")]
        for load in sorted(loads, key=lambda name: (name != learned, name)):
            median, worst, settled = seed_figures(group, load)
            transitions = sorted({int(r["transitions"]) for r in group})
            span = "-".join(str(t) for t in dict.fromkeys((transitions[0], transitions[-1])))
            lines.append(f"| {motor} | {learned} | {load} | {len(group)} | {median:.2f} | "
                         f"{worst:.2f} | {settled} of {len(group)} | {span} |")
    return lines


def front_page(lines: list[str]) -> list[str]:
    """The README's share of the table: each controller on the load(s) it learned on (the
    pooled one on every load); the loads it never saw stay in docs/motors.md."""
    def kept(line: str) -> bool:
        cells = [c.strip() for c in line.strip("|").split("|")]
        return cells[1] == cells[2] or "+" in cells[1]
    return lines[:2] + [line for line in lines[2:] if kept(line)]


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0:10")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/any-motor"))
    parser.add_argument("--every-load", action="store_true")
    parser.add_argument("--rerun-stale", action="store_true",
                        help="measure again the trials other code measured (nfqdrive sweep's)")
    parser.add_argument("--set", dest="extra", action="append", default=[],
                        metavar="FIELD=VALUE",
                        help="a field for every trial (nfqdrive sweep's --set); repeatable")
    parser.add_argument("--write", action="store_true",
                        help="write the table into README.md and docs/motors.md")
    args = parser.parse_args(argv)
    if args.write and args.extra:
        parser.error("--write puts the defaults' table on the front page: leave out --set")
    rows: list[dict] = []
    current = experiment_defaults("motor")  # rows made under older defaults stay out
    for name, settings in sweeps(args.every_load).items():
        run_sweep(args.out / name, settings, args.seeds, args.workers, args.rerun_stale,
                  tuple(args.extra))
        rows += [row for row in read_results(args.out / name) if row.get("defaults") == current]
    lines = table(rows)
    print("\n".join(lines))
    if args.write:
        update_readme(Path("docs/motors.md"), "\n".join(lines) + "\n", "any-motor")
        update_readme(Path("README.md"), "\n".join(front_page(lines)) + "\n", "any-motor")


if __name__ == "__main__":
    main(sys.argv[1:])
