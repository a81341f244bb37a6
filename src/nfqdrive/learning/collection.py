"""Collecting transitions on any plant: seeded streams, episode targets, the log, the collector.

In-process collection (the growing batch, ``nfqdrive collect --plant sim --fast``) and paced
collection over a serial link (``nfqdrive collect``, the runtime's collector) draw their
targets and exploration from the same seeded streams and make their transitions with the same
maker (:func:`nfqdrive.episodes.transitions`), so the same seed and controller give the same
transitions on every path.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nfqdrive import episodes
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.data import TransitionLog
from nfqdrive.episodes import Start, Trajectory
from nfqdrive.nfq import Transitions
from nfqdrive.plants.protocol import Plant

#: Receives transitions as they are made: ``sink(made, first_cycle)``, ``first_cycle`` being
#: the index of the made trajectory's first decision within the run.
Sink = Callable[[episodes.MadeTransitions, int], None]

#: Runs a controller over a target schedule and returns what happened:
#: ``collector(plant, controller, targets (T, n), task, start=, seed=, sink=, until=)``; it
#: feeds ``sink`` (if given) with the run's transitions, as it goes or at the end, and ends the
#: run early once ``until()`` is true.
Collector = Callable[..., Trajectory]

#: Share of the target range that "low" episode targets are drawn from.
LOW_TARGET_RANGE = 0.2

#: What the cost column of every log nfqdrive writes holds.
COST_CONVENTION = "task.cost(next state): eq. (2) of the state the action led to"


def in_process(plant: Plant, controller: Any, targets: np.ndarray, task: SpeedTask, *,
               start: Start | None = None, seed: int | None = None,
               sink: Sink | None = None, until: Callable[[], bool] | None = None
               ) -> Trajectory:
    """The default collector: :func:`nfqdrive.episodes.run`, as fast as the plant goes."""
    trajectory = episodes.run(plant, controller, targets, start=start, seed=seed, until=until)
    if sink is not None:
        sink(episodes.transitions(trajectory, task), 0)
    return trajectory


@dataclass(frozen=True)
class Streams:
    """The independent random streams of one learning or collection run, from one seed.

    Attributes:
        plant_seed: Seeds the plant's reset (its sensor noise).
        targets: Draws the episode targets.
        exploration: Draws the epsilon-greedy decisions.
        patterns: Draws relabelled targets.
        network_seed: Seeds the network's initial weights.
    """

    plant_seed: int
    targets: np.random.Generator
    exploration: np.random.Generator
    patterns: np.random.Generator
    network_seed: int

    @classmethod
    def from_seed(cls, seed: int) -> Streams:
        """Independent streams spawned from ``seed`` (an int >= 0)."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        plant, targets, exploration, patterns = np.random.SeedSequence(int(seed)).spawn(4)
        return cls(int(plant.generate_state(1)[0]), np.random.default_rng(targets),
                   np.random.default_rng(exploration), np.random.default_rng(patterns),
                   int(seed))


def episode_targets(rng: np.random.Generator, episodes: int, n_motors: int,
                    limit: float | np.ndarray, low_share: float = 0.0) -> np.ndarray:
    """One random target per episode and motor, rad/s, (episodes, n_motors): uniform within
    +- ``limit`` (one for all motors, or one per motor), a share ``low_share`` of them within
    +- 20 % of it instead. Drawn episode by episode, so the first episodes' targets do not
    depend on how many follow."""
    limit = np.asarray(limit, dtype=float)
    if limit.shape not in ((), (n_motors,)) or not (np.isfinite(limit).all()
                                                    and (limit > 0).all()):
        raise ValueError(f"the target range must be a finite speed > 0 rad/s (one, or one per "
                         f"motor), got {limit.tolist()}")
    targets = np.empty((episodes, n_motors))
    for e in range(episodes):
        targets[e] = rng.uniform(-limit, limit, n_motors)
        targets[e, rng.random(n_motors) < low_share] *= LOW_TARGET_RANGE
    return targets


def schedule(targets: np.ndarray, cycles: int | Sequence[int]) -> np.ndarray:
    """Each episode's targets (episodes, n) held for ``cycles`` cycles (one count for every
    episode, or one per episode): (total cycles, n)."""
    return np.repeat(np.asarray(targets, dtype=float), cycles, axis=0)


def episode_lengths(total: int, cycles: int, first: int) -> list[int]:
    """The episodes' cycle counts after an identification of ``first`` cycles, in a run of
    ``total`` cycles in all: the identification counts in the budget, its last episode is
    completed by a shorter one and a remainder makes a shorter last episode, so every run holds
    exactly ``total`` cycles (at least one whole episode follows the identification, even when
    the identification alone used the budget)."""
    if total < 1 or cycles < 1 or first < 0:
        raise ValueError(f"need a budget of total >= 1 cycles, cycles >= 1 and first >= 0, "
                         f"got {total}, {cycles}, {first}")
    opened = math.ceil(first / cycles)
    short = opened * cycles - first
    left = total - opened * cycles
    if left < cycles:
        return [short] * (short > 0) + [cycles]
    return [short] * (short > 0) + [cycles] * (left // cycles) + [left % cycles] * (
        left % cycles > 0)


def open_log(path: str | os.PathLike[str], task: SpeedTaskConfig, *, cycle_time: float,
             target_limit: float, episode_cycles: int, plant: dict[str, Any],
             mode: str = "x", **extra: Any) -> TransitionLog:
    """A transition log whose header says what ``train`` needs: the task (action set, band,
    cost), the cycle time, the training target range and the cost convention."""
    return TransitionLog(path, task.state_names, task.action_values, mode=mode, metadata={
        "plant": plant, "task": task.to_dict(), "cycle_time_s": float(cycle_time),
        "target_limit_rad_s": float(target_limit), "episode_cycles": int(episode_cycles),
        "cost": COST_CONVENTION,
        "units": dict(zip(task.state_names, task.state_units, strict=True)),
        "ids": "episode, step = cycle in the episode, motor = motor index",
        **extra,
    })


def log_sink(log: TransitionLog, *, first_cycle: int, episode_cycles: int,
             run: int = 0) -> Sink:
    """A sink writing made transitions to ``log`` with their ids: episode and step from the
    cycle count (the run's cycles numbered from ``first_cycle``), motor index."""

    def write(made: episodes.MadeTransitions, offset: int) -> None:
        if made.transitions is None:
            return
        t = made.transitions
        cycle = first_cycle + offset + made.step
        log.append(t.states, t.actions, t.costs, t.next_states, t.terminal, run=run,
                   episode=cycle // episode_cycles, step=cycle % episode_cycles,
                   motor=made.motor)

    return write


def collect(plant: Plant, controller: Any, targets: np.ndarray, task: SpeedTask, *,
            collector: Collector = in_process, start: Start | None = None,
            seed: int | None = None, sink: Sink | None = None,
            ) -> tuple[Trajectory, episodes.MadeTransitions]:
    """Run ``controller`` over ``targets`` with ``collector`` (feeding ``sink``, e.g. a
    :func:`log_sink`) and make the run's transitions."""
    trajectory = collector(plant, controller, targets, task, start=start, seed=seed, sink=sink)
    return trajectory, episodes.transitions(trajectory, task)


def collect_episodes(plant: Plant, controller: Any, task: SpeedTask, targets: np.ndarray,
                     cycles: int | Sequence[int], *, seed: int | None, restart: bool = False,
                     start: Start | None = None, collector: Collector = in_process,
                     sink_for: Callable | None = None,
                     progress: Callable[[int, int], None] | None = None,
                     ) -> tuple[list[Trajectory], episodes.MadeTransitions]:
    """Drive ``controller`` through one episode per row of ``targets`` (episodes, n), rad/s,
    each ``cycles`` long (one count, or one per episode: :func:`episode_lengths`).

    ``restart``: every episode starts the plant afresh (``reset`` with its own seed drawn from
    ``seed``), else the episodes run on end to end from one reset with ``seed`` (or from
    ``start``, a plant already running).
    ``sink_for(first_cycle)`` gives the sink for the episodes starting at that cycle (e.g.
    :func:`log_sink` of a log). Returns the trajectories (one, or one per episode) and all
    transitions made.
    """
    rows = np.asarray(targets, dtype=float)
    lengths = np.broadcast_to(np.asarray(cycles, dtype=np.int64), (len(rows),))
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    schedules = [schedule(row[None, :], int(n)) for row, n in zip(rows, lengths, strict=True)]
    if not restart:
        schedules = [np.vstack(schedules)]
        seeds = [seed]
    else:
        seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(len(schedules))]
    pieces, made = [], []
    for k, (plan, plant_seed) in enumerate(zip(schedules, seeds, strict=True)):
        first = int(starts[k]) if restart else 0
        sink = sink_for(first) if sink_for is not None else None
        trajectory, part = collect(plant, controller, plan, task, collector=collector,
                                   seed=plant_seed, sink=sink,
                                   start=None if restart else start)
        pieces.append(trajectory)
        made.append(part)
        if progress is not None:
            progress(k + 1 if restart else len(targets), len(targets))
    return pieces, _joined(made, [p.decisions for p in pieces])


def _joined(parts: list[episodes.MadeTransitions], lengths: list[int]) -> episodes.MadeTransitions:
    """Made transitions of consecutive pieces as one (steps counted through)."""
    offsets = np.cumsum([0, *lengths[:-1]])
    present = [p for p in parts if p.transitions is not None]
    transitions = (None if not present else
                   Transitions.concatenate([p.transitions for p in present]))
    return episodes.MadeTransitions(
        transitions,
        np.concatenate([p.step + o for p, o in zip(parts, offsets, strict=True)]),
        np.concatenate([p.motor for p in parts]), sum(p.dropped for p in parts))
