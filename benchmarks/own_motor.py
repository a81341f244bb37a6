"""The own-motor recipe of the README, run as written, in-process and over the simulated board.

Run: ``.venv/bin/python -m benchmarks.own_motor [--skip-serial] [--skip-recipe] [--seeds 0:10]
[--workers 2] [--skip-offline] [--protocols nfq1,roboclaw,dynamixel]``

1. ``learn`` then ``run`` on the in-process simulator (3 motors, floor load) and over the
   serial simulated board (``sim-board --motors 3 --load floor --protocol P``, the paced loop
   at 33 ms) for each of ``--protocols``: nfqdrive's own NFQ1 board, and the RoboClaw and
   Dynamixel emulators driven through their vendors' libraries (``--plant roboclaw:PATH:128,129``
   and ``dynamixel:PATH:1,2,3``, the drivers extra): the optimality ratio as ``run`` prints it.
2. ``collect --plant sim --fast`` then ``train`` on the budget of ``nfqdrive motor`` (one motor,
   free wheel, 60 episodes of 100 cycles = 6 000 transitions, the identification included),
   scored on the motor experiment's evaluation bench beside ``learn``'s controller of the same
   seed, for each of ``--seeds`` (``--workers`` at once).

Prints one line per path; every number comes from the commands themselves.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

NFQDRIVE = [sys.executable, "-m", "nfqdrive.cli"]
RUN_ARGS = ["--targets", "50,-30,80,0", "--hold", "100", "--quiet"]


def command(*args: str) -> str:
    """Run one nfqdrive command; its output (exit codes 0 and 3 are runs that completed)."""
    done = subprocess.run([*NFQDRIVE, *args], capture_output=True, text=True)
    if done.returncode not in (0, 3):
        raise RuntimeError(f"nfqdrive {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}")
    return done.stdout


def ratio(output: str) -> str:
    """The line of ``run``'s output that names the optimality ratio (or says why there is
    none)."""
    found = re.search(r".*optimality ratio.*", output)
    return found.group(0) if found else "no optimality ratio printed"


def recipe_on(plant: list[str], out: Path) -> str:
    start = time.perf_counter()
    command("learn", "--plant", *plant, "--out", str(out), "--quiet")
    line = ratio(command("run", str(out / "controller.npz"), "--plant", *plant, *RUN_ARGS))
    return f"{line} ({time.perf_counter() - start:.0f} s)"


#: How each protocol's board is named to --plant (3 motors: two RoboClaw addresses).
PLANT_SPECS = {"nfq1": ["serial:{path}"], "roboclaw": ["roboclaw:{path}:128,129", "--motors", "3"],
               "dynamixel": ["dynamixel:{path}:1,2,3"]}


def bounded_by(line: str, bound: int | None) -> str:
    """A vendor plant has no model (a real RoboClaw or Dynamixel has none), so ``run`` prints
    only its steps outside the band; the emulators simulate the same drive, load and targets as
    the NFQ1 board, so the NFQ1 run's bound is theirs too."""
    found = re.search(r"steps outside band (\d+)", line)
    if bound is None or not found:
        return ""
    return (f"; optimality ratio {int(found.group(1)) / bound:.2f} against the NFQ1 run's "
            f"bound {bound}")


def serial_recipe(out: Path, protocol: str = "nfq1") -> str:
    board = subprocess.Popen([*NFQDRIVE, "sim-board", "--motors", "3", "--load", "floor",
                              "--protocol", protocol], stdout=subprocess.PIPE, text=True)
    try:
        path = board.stdout.readline().strip()
        return recipe_on([arg.format(path=path) for arg in PLANT_SPECS[protocol]], out)
    finally:
        board.terminate()
        board.wait(timeout=10)


def collect_train_against_motor(out: Path, seed: int) -> dict:
    """The log path and the growing batch on nfqdrive motor's budget at ``seed``, scored on the
    motor experiment's bench of the free wheel."""
    from nfqdrive.control.nfq_controller import NFQController
    from nfqdrive.experiments.motor import MotorExperimentConfig, bench, setup

    out.mkdir(parents=True, exist_ok=True)
    command("collect", "--plant", "sim", "--fast", "--episodes", "60", "--cycles", "100",
            "--seed", str(seed), "--out", str(out / "log.parquet"), "--quiet")
    command("train", str(out / "log.parquet"), "--out", str(out / "trained.npz"), "--quiet")
    command("learn", "--plant", "sim", "--seed", str(seed), "--out", str(out / "grown"),
            "--quiet")
    config = MotorExperimentConfig()
    s = setup(config)
    air = bench(s.loads[0], config, s)
    return {path: air.score(NFQController.load(file))[0] for path, file in (
        ("collect -> train", out / "trained.npz"),
        ("learn", out / "grown" / "controller.npz"))}


def offline_table(out: Path, seeds: range, workers: int) -> list[str]:
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers) as pool:
        runs = list(pool.map(collect_train_against_motor, [out / str(s) for s in seeds], seeds))
    lines = ["| seed | collect -> train | learn (growing batch) |", "|---|---|---|"]
    finals: dict[str, list[float]] = {"collect -> train": [], "learn": []}
    settled = {name: 0 for name in finals}
    for seed, scores in zip(seeds, runs, strict=True):
        cells = []
        for name, score in scores.items():
            ratio = score["optimality_ratio"]
            finals[name].append(float("inf") if ratio is None else ratio)
            settled[name] += score["settled_fraction"] == 1.0
            cells.append(f"{ratio:.2f} / {score['settled_fraction']:.2f}")
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    import numpy as np

    lines.append("| median; seeds settling every task | " + " | ".join(
        f"{np.median(finals[n]):.2f}; {settled[n]} of {len(seeds)}" for n in finals) + " |")
    return lines


def main(argv: list[str]) -> None:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-serial", action="store_true")
    parser.add_argument("--skip-recipe", action="store_true")
    parser.add_argument("--skip-offline", action="store_true")
    parser.add_argument("--seeds", default="0:1", help="A:B for the offline comparison")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--protocols", default="nfq1",
                        help="comma-separated sim-board protocols for the serial recipe")
    args = parser.parse_args(argv)
    low, high = (int(v) for v in args.seeds.split(":"))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        if not args.skip_recipe:
            print("in-process, 3 motors, floor:", recipe_on(["sim", "--motors", "3", "--load",
                                                              "floor"], out / "sim"), flush=True)
        if not (args.skip_serial or args.skip_recipe):
            bound = None
            for protocol in args.protocols.split(","):
                if protocol not in PLANT_SPECS:
                    parser.error(f"--protocols: unknown protocol {protocol!r}; choose from "
                                 + ", ".join(PLANT_SPECS))
                line = serial_recipe(out / protocol, protocol)
                found = re.search(r"bound (\d+)", line)
                if found:
                    bound = int(found.group(1))
                else:
                    line += bounded_by(line, bound)
                print(f"sim-board --protocol {protocol}, 3 motors, floor:", line, flush=True)
        if not args.skip_offline:
            print("6 000 transitions on the free wheel (optimality ratio / settled fraction):")
            print("\n".join(offline_table(out / "budget", range(low, high), args.workers)),
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
