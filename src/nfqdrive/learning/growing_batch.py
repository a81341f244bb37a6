"""Growing-batch NFQ on any plant (paper section III-A): act, record, refit every 2 episodes.

Read top to bottom: a short identification experiment measures the drive (reachable speed,
current range, time constant: the target range, input scaling and episode length follow, and
its cycles count in the budget and join the data, the first episode completing the
identification's); start from a random network; every episode
holds a new random target per motor for ``episode_seconds`` and acts epsilon-greedily; the
plant runs on between episodes as a real one would; after every ``episodes_per_fit`` episodes
NFQ runs on all patterns so far (each recorded transition plus its relabelled copies, fixed
once made) for ``iterations_per_fit`` iterations, warm-started from the last Q-function. The
controller is the average of the last ``average_last`` calls' Q-functions, and of the
``final_networks`` networks trained afresh on all the run's data after its last episode
(:func:`~nfqdrive.learning.offline.fit_networks`: an average over fits whose errors are their
own, where the calls of one run share theirs).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nfqdrive import episodes as episodes_lib
from nfqdrive.control.nfq_controller import NFQController
from nfqdrive.control.task import SpeedTask, SpeedTaskConfig
from nfqdrive.episodes import Start, Trajectory
from nfqdrive.learning import collection
from nfqdrive.learning.identify import Identification, identify
from nfqdrive.learning.offline import fit_networks, member_seeds
from nfqdrive.learning.patterns import relabel, silent_copy, start_network
from nfqdrive.learning.recipe import Recipe
from nfqdrive.nfq import QFunction, Transitions
from nfqdrive.plants.protocol import Plant


@dataclass
class LearningResult:
    """What a learning run produced."""

    controller: NFQController
    """The learned controller (averaged over the last calls, no exploration)."""
    transitions: Transitions
    """Every recorded transition (no relabelled copies), in the order collected."""
    interaction_seconds: float
    """Plant time of all episodes, s."""
    training_seconds: float
    """Wall time spent in NFQ, s."""
    snapshots: list[tuple[int, QFunction]]
    """(transitions so far, Q-function averaged as the controller) after every NFQ call, for
    learning curves."""
    trajectory: Trajectory
    """Everything the plant did, decision by decision (the identification, then all episodes;
    over a paced link each round is its own run, so readings jump where the plant was
    stopped for training)."""
    dropped: int
    """Motor-cycles that gave no transition (the runtime's invalid cycles over a real link)."""
    identification: Identification
    """What the identification experiment measured."""
    episode_cycles: int
    """Cycles per episode (the recipe's length, longer for a slow drive)."""


class GrowingBatch:
    """One growing-batch run, round by round (:func:`learn` drives one, :func:`learn_many`
    several in lockstep so their NFQ calls can share one batched pass).

    Constructing it runs the identification experiment and opens the log; then, until
    ``done``: :meth:`collect_round` drives the next ``episodes_per_fit`` episodes with the
    current controller and returns the pattern set NFQ fits next and the network it continues
    from; :meth:`refit` takes the Q-function NFQ returned. :meth:`result` gives the
    :class:`LearningResult`; :meth:`close` closes the log (on every exit path).
    """

    def __init__(self, plant: Plant, task: SpeedTaskConfig | None, recipe: Recipe, *,
                 seed: int = 0, target_limit: float | None = None,
                 log_path: str | os.PathLike[str] | None = None,
                 log_metadata: dict[str, Any] | None = None,
                 collector: collection.Collector = collection.in_process,
                 load_signal: str = "current") -> None:
        self.plant, self.recipe, self.collector, self.seed = plant, recipe, collector, seed
        self.streams = streams = collection.Streams.from_seed(seed)
        self.cycle_time = cycle_time = float(plant.cycle_time)
        probe = SpeedTask(recipe.learning_task(
            task if task is not None else SpeedTaskConfig(load_signal=load_signal)))
        try:
            ident = identify(plant, probe, collector, seed=streams.plant_seed)
        except Exception as exc:  # keep what the plant did before the run broke off
            cut_short = getattr(exc, "trajectory", None)
            if log_path is not None and isinstance(cut_short, Trajectory):
                with collection.open_log(
                        log_path, probe.config, cycle_time=cycle_time, target_limit=0.0,
                        episode_cycles=recipe.episode_cycles(cycle_time),
                        plant=(log_metadata or {}).get("plant", {}), mode="w", seed=seed,
                        identification_cut_short=True) as log:
                    collection.log_sink(log, first_cycle=0,
                                        episode_cycles=cut_short.decisions or 1)(
                        episodes_lib.transitions(cut_short, probe), 0)
            raise
        self.identification = ident
        task = task if task is not None else SpeedTaskConfig(band=ident.band(),
                                                             load_signal=load_signal)
        if task.load_signal == "load_estimate" and task.load_prior is None:
            task = dataclasses.replace(task, load_prior=ident.load_prior())
        self.task = SpeedTask(recipe.learning_task(task))
        self.cycles = recipe.episode_cycles(cycle_time, ident.time_constant)
        self.first = ident.trajectory.decisions  # the identification opens the budget
        # the budget is the paper's episodes of episode_seconds; a slow drive's longer
        # episodes are fewer, so the transitions stay within it
        self.lengths = collection.episode_lengths(
            recipe.episodes * recipe.episode_cycles(cycle_time), self.cycles, self.first)
        self.nfq_config = recipe.nfq_config(cycle_time, seed, ident.time_constant)
        self.limits = ident.target_limits(recipe.target_fraction, plant.n_motors, target_limit)
        """Training targets of each motor lie within +- this, rad/s (n_motors,)."""
        self.targets = collection.episode_targets(streams.targets, len(self.lengths),
                                                  plant.n_motors, self.limits,
                                                  recipe.low_target_share)
        self.q0 = start_network(self.task, recipe, streams.network_seed,
                                ident.input_magnitudes(self.task))
        self.controller = NFQController(self.q0, self.task, epsilon=recipe.epsilon,
                                        rng=streams.exploration)
        measured = episodes_lib.transitions(ident.trajectory, self.task)
        self.log = None if log_path is None else collection.open_log(
            log_path, self.task.config, cycle_time=cycle_time,
            target_limit=float(self.limits.min()), target_limits_rad_s=self.limits.tolist(),
            episode_cycles=self.cycles, plant=(log_metadata or {}).get("plant", {}), mode="w",
            identification=ident.to_dict(), identification_cycles=self.first, seed=seed,
            band_rad_s=self.task.config.band,
            **{k: v for k, v in (log_metadata or {}).items() if k != "plant"})
        if self.log is not None:
            collection.log_sink(self.log, first_cycle=0, episode_cycles=self.cycles)(measured, 0)
        self.start: Start | None = ident.trajectory.end
        self.recorded: list[Transitions] = []
        self.row_limits: list[np.ndarray] = []  # each recorded row's target range, rad/s
        self.patterns: list[Transitions] = []  # recorded plus relabelled copies, fixed once made
        self.pieces: list[Trajectory] = [ident.trajectory]
        self.snapshots: list[tuple[int, QFunction]] = []
        self.newest: list[QFunction] = []
        self.trained: QFunction | None = None
        self.training_seconds = 0.0
        self.dropped = measured.dropped
        self.episodes_done = 0
        self._record(measured)

    @property
    def episodes(self) -> int:
        """Episodes after the identification (the first may be shorter: it completes the
        identification's)."""
        return len(self.lengths)

    @property
    def done(self) -> bool:
        """True once every episode of the budget has run."""
        return self.episodes_done >= self.episodes

    def _record(self, made: episodes_lib.MadeTransitions) -> None:
        if made.transitions is not None:
            self.recorded.append(made.transitions)
            self.row_limits.append(self.limits[made.motor])
            self.patterns.append(relabel(made.transitions, self.task,
                                         self.recipe.relabel_targets, self.streams.patterns,
                                         near_fraction=self.recipe.relabel_near_fraction,
                                         limit=self.limits[made.motor]))

    def collect_round(self) -> tuple[Transitions, QFunction] | None:
        """Drive the next round of episodes; the patterns NFQ fits now (everything so far) and
        the network it continues from, or None when nothing valid has been recorded yet."""
        done, count = self.episodes_done, min(self.recipe.episodes_per_fit,
                                              self.episodes - self.episodes_done)
        offset = self.first + sum(self.lengths[:done])
        sink = None if self.log is None else collection.log_sink(
            self.log, first_cycle=offset, episode_cycles=self.cycles)
        plan = collection.schedule(self.targets[done:done + count],
                                   self.lengths[done:done + count])
        trajectory, made = collection.collect(self.plant, self.controller, plan, self.task,
                                              collector=self.collector, start=self.start,
                                              sink=sink)
        self.pieces.append(trajectory)
        self.start = trajectory.end
        self.dropped += made.dropped
        self.episodes_done += count
        self._record(made)
        if not self.patterns:
            return None
        warm = self.trained or silent_copy(self.q0, self.nfq_config.target_scale)
        return Transitions.concatenate(self.patterns), warm

    def refit(self, q: QFunction, seconds: float) -> None:
        """Take NFQ's new Q-function (``seconds`` of training wall time): the next round acts
        on it, and the controller averages it with the previous calls' (after the run's last
        call with the final networks' too: :attr:`Recipe.final_networks`)."""
        self.trained = q
        self.training_seconds += seconds
        self.newest = [*self.newest, q][-self.recipe.average_last:]
        self.snapshots.append((sum(len(r) for r in self.recorded),
                               QFunction.average(self.newest)))
        self.controller = NFQController(q, self.task, epsilon=self.recipe.epsilon,
                                        rng=self.streams.exploration)
        if self.done and self.recipe.final_networks:
            self._fit_final_networks()

    def _fit_final_networks(self) -> None:
        """After the last call: fit ``final_networks`` more networks to all the run's data and
        make the last snapshot (the controller returned) their mean with the last calls'."""
        fitted = fit_networks(
            Transitions.concatenate(self.recorded), self.task, self.recipe,
            member_seeds(self.seed, 1 + self.recipe.final_networks)[1:],
            cycle_time=self.cycle_time, target_limit=np.concatenate(self.row_limits),
            input_magnitudes=self.identification.input_magnitudes(self.task),
            time_constant=self.identification.time_constant,
            iterations=self.recipe.offline_iterations)
        self.training_seconds += fitted.seconds
        self.snapshots[-1] = (self.snapshots[-1][0],
                              QFunction.average([*self.newest, *fitted.newest]))

    def close(self) -> None:
        """Close the transition log (everything recorded is on disk)."""
        if self.log is not None:
            self.log.close()
            self.log = None

    def result(self) -> LearningResult:
        """What the run produced."""
        if not self.recorded:
            raise RuntimeError("learning recorded no valid transition: every cycle was lost "
                               "(see the plant's fault counters)")
        final = self.snapshots[-1][1] if self.snapshots else self.q0
        trajectory = Trajectory.concatenate(self.pieces)
        return LearningResult(
            controller=NFQController(final, self.task),
            transitions=Transitions.concatenate(self.recorded),
            interaction_seconds=trajectory.decisions * self.cycle_time,
            training_seconds=self.training_seconds,
            snapshots=self.snapshots,
            trajectory=trajectory,
            dropped=self.dropped,
            identification=self.identification,
            episode_cycles=self.cycles,
        )


def learn(
    plant: Plant,
    task: SpeedTaskConfig | None,
    recipe: Recipe,
    *,
    seed: int = 0,
    target_limit: float | None = None,
    log_path: str | os.PathLike[str] | None = None,
    log_metadata: dict[str, Any] | None = None,
    collector: collection.Collector = collection.in_process,
    progress: Callable[[int, int], None] | None = None,
    load_signal: str = "current",
) -> LearningResult:
    """Learn a speed controller from scratch on ``plant`` by the growing batch.

    Args:
        plant: Any :class:`~nfqdrive.plants.Plant` (all its motors learn one network).
        task: The control task (actions dU, band, cost); the recipe adds its cost shaping.
            None: the paper's actions and cost, the band the identification suggests
            (:meth:`Identification.band`: 5 rad/s on the Tribot's free wheel).
        recipe: How to learn (episodes, exploration, patterns, network). The identification
            counts in its budget of ``episodes`` episodes of ``episode_seconds``: a run
            holds that many cycles in all, whatever the episodes' length for a slow drive.
        seed: Seeds every stream of the run (:class:`~nfqdrive.learning.collection.Streams`).
        target_limit: Training targets are drawn within +- this, rad/s; default:
            ``recipe.target_fraction`` of the identified reachable speed.
        log_path: Write every recorded transition to a transition log here as it is made
            (replaced if it exists); its header names the task the costs were charged under,
            the cycle time, the target range, the identification and ``log_metadata``.
        log_metadata: More JSON-able facts for the log's header (the plant, the recipe).
        collector: Runs each round of episodes (default in-process; the runtime's paced
            collector for a real plant).
        progress: Called as ``progress(episodes_done, episodes)``.
        load_signal: The state's first input when ``task`` is None
            (:attr:`SpeedTaskConfig.load_signal`: ``"current"``, ``"load_estimate"`` or
            ``"speed_change"``).
    """
    from nfqdrive.nfq import fit  # PyTorch only when training: the CLI works without it

    run = GrowingBatch(plant, task, recipe, seed=seed, target_limit=target_limit,
                       log_path=log_path, log_metadata=log_metadata, collector=collector,
                       load_signal=load_signal)
    try:
        while not run.done:
            request = run.collect_round()
            if request is not None:
                patterns, warm = request
                clock = time.perf_counter()
                q = fit(patterns, run.task.action_values, run.nfq_config,
                        recipe.iterations_per_fit, q=warm)
                run.refit(q, time.perf_counter() - clock)
            if progress is not None:
                progress(run.episodes_done, run.episodes)
    finally:
        run.close()
    return run.result()


def learn_many(
    plants: Sequence[Plant],
    task: SpeedTaskConfig | None,
    recipe: Recipe,
    seeds: Sequence[int],
) -> list[LearningResult]:
    """:func:`learn` for several runs (one plant and seed each, in-process), in lockstep:
    every round, each run collects with its own controller, then the runs' NFQ calls go to
    :func:`nfqdrive.nfq.fit_many` together (runs whose pattern sets have the same size share
    one batched pass). Each result equals ``learn(plants[k], task, recipe, seed=seeds[k])``;
    a run's training time is its share of the batched passes' wall time."""
    from nfqdrive.nfq import fit_many

    if len(plants) != len(seeds) or not plants:
        raise ValueError(f"need one plant per seed, got {len(plants)} plants and "
                         f"{len(seeds)} seeds")
    runs = [GrowingBatch(plant, task, recipe, seed=int(seed))
            for plant, seed in zip(plants, seeds, strict=True)]
    while not all(run.done for run in runs):
        requests = {k: run.collect_round() for k, run in enumerate(runs) if not run.done}
        sizes: dict[int, list[int]] = {}
        for k, request in requests.items():
            if request is not None:
                sizes.setdefault(len(request[0]), []).append(k)
        for members in sizes.values():
            clock = time.perf_counter()
            qs = fit_many([requests[k][0] for k in members], runs[members[0]].task.action_values,
                          [runs[k].nfq_config for k in members], recipe.iterations_per_fit,
                          q=[requests[k][1] for k in members])
            share = (time.perf_counter() - clock) / len(members)
            for k, q in zip(members, qs, strict=True):
                runs[k].refit(q, share)
    return [run.result() for run in runs]
