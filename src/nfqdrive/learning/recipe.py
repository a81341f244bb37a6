"""The learning recipe: how nfqdrive learns a speed controller, one frozen object for every path.

``nfqdrive motor``, ``nfqdrive robot``, ``nfqdrive learn``/``train`` and the Python API all take
a :class:`Recipe`; its defaults are the measured settings (``docs/measured-settings.md``) and
it is saved as JSON beside every result. A JSON file given with ``--config`` overrides any part
of it (:meth:`Recipe.with_overrides`).

Horizons are stated in seconds, so they stay right when a plant runs at another cycle time:
an episode lasts ``episode_seconds`` and future costs are discounted with the time constant
``discount_horizon`` (per cycle: gamma = exp(-cycle_time / discount_horizon), 0.95 at the paper's
33 ms). The action set dU stays per cycle: it is the actuator the paper learns with.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nfqdrive.control.task import SpeedTaskConfig
from nfqdrive.nfq import NFQConfig

#: The paper's cycle time, s: the reference the recipe's defaults were measured at.
PAPER_CYCLE_TIME = 0.033


@dataclass(frozen=True)
class Recipe:
    """How a speed controller is learned (defaults: the paper's method plus the measured
    deviations). Times are in s, targets in rad/s at the wheel."""

    episodes: int = 60
    """The interaction budget, in episodes of :attr:`episode_seconds` (the paper: 60 x 100
    cycles = 6 000 transitions per motor = 198 s), the identification included; a slow drive's
    longer episodes are fewer, so its budget in transitions is the same."""
    episode_seconds: float = 3.3
    """Length of an episode, s (the paper: 100 cycles of 33 ms); each holds one random target
    per motor. A slow drive gets longer episodes (:attr:`episode_time_constants`)."""
    episode_time_constants: float = 5.0
    """An episode lasts at least this many of the drive's identified time constants, so a slow
    drive can reach each episode's target (the Tribot's: 0.03-0.8 s, below 3.3 s / 5)."""
    epsilon: float = 0.2
    """Probability of a random action per decision and motor while collecting (the paper)."""
    episodes_per_fit: int = 2
    """The growing batch runs NFQ on all data so far after every this many episodes (paper)."""
    iterations_per_fit: int = 2
    """NFQ iterations per NFQ call, warm-started from the last Q-function (the 30 calls of a
    60-episode run add up to 60 iterations). Offline training runs its iterations in calls of
    this many too, so averaging works the same way."""
    offline_iterations: int = 60
    """NFQ iterations when training from a fixed log (from a silent network, as the growing
    batch starts): as many as the growing batch runs on the paper's budget, 30 calls of 2 (the
    paper's section IV ran 30; docs/measured-settings.md)."""
    target_fraction: float = 0.82
    """Training targets are drawn within +- this fraction of the reachable speed (evaluation
    spans 0.9)."""
    low_target_share: float = 0.2
    """Share of episode targets drawn within +-20 % of the training range instead of over all
    of it: more data at low speed, where a free wheel's diodes cannot brake."""
    relabel_targets: int = 9
    """Extra copies of every recorded transition with other targets (E = target - w recomputed,
    cost recomputed): the target does not change the motor's dynamics. 0 = the paper."""
    relabel_near_fraction: float = 0.5
    """Share of the relabelled targets drawn near the recorded speed (normal, std three bands)
    rather than uniform over the training range."""
    inband_cost: float = 0.95
    """Cost shaping inside the band while learning (:attr:`SpeedTaskConfig.inband_cost`): a cycle
    with error E inside the band costs c * this * (E / band)^2; 0 = eq. (2) exactly."""
    average_last: int = 5
    """The controller averages the Q-functions of the last this many NFQ calls
    (:meth:`~nfqdrive.nfq.QFunction.average`: one network, this many times as wide);
    collection acts on the newest. 1 = the newest alone (the paper)."""
    final_networks: int = 0
    """Networks trained afresh on all of a run's data once its last episode is over, each
    from its own silent random network for :attr:`offline_iterations` (as ``nfqdrive train``
    trains one), with its own relabelled targets; the controller averages them with the
    growing batch's last calls. They cost training time, no interaction. Offline training
    (:func:`~nfqdrive.learning.train`) likewise averages 1 + this many networks. The
    controller is one network (1 + this) times as wide as :attr:`average_last` makes it, and
    its evaluation per cycle costs as much more. 0 = the growing batch's alone."""
    discount_horizon: float = PAPER_CYCLE_TIME / -math.log(0.95)
    """Time constant of the discount, s: gamma per cycle = exp(-cycle_time / this), which is
    the paper's 0.95 at 33 ms (0.643 s); a slow drive's is longer
    (:attr:`discount_time_constants`)."""
    discount_time_constants: float = 2.35
    """The discount's time constant is at least this many of the drive's identified time
    constants (up to :attr:`discount_horizon_max`), so a slow drive's large reversals stay
    within the horizon the costs are summed over (the Tribot's free wheel, 0.03 s, keeps the
    paper's 0.95; its floor load, 0.55 s, gets 1.3 s)."""
    discount_horizon_max: float = 1.3
    """The longest horizon, s, the time-constant rule sets: longer ones leave more of the NFQ
    iterations' cost propagation unfinished (gamma^60 is 0.22 at 1.3 s, 0.35 at 1.9 s), and
    measured worse on the slowest drives (docs/measured-settings.md). An explicit
    :attr:`discount_horizon` above it still applies."""
    nfq: NFQConfig = field(default_factory=lambda: NFQConfig(hidden=(20, 20), delta_max=1.0))
    """Network and Rprop settings: hidden layers of 20 instead of the paper's 10, and Rprop's
    largest step 1 instead of 50, because over 30 warm-started NFQ calls the larger steps let
    weights grow to 1e4-1e5 and late calls unlearn a good controller
    (docs/measured-settings.md). Its ``discount``, ``advantage_learning`` and ``seed`` are set
    per run (:meth:`nfq_config`)."""

    def __post_init__(self) -> None:
        for name in ("episodes", "episodes_per_fit", "iterations_per_fit",
                     "offline_iterations", "average_last"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"Recipe.{name} must be an int >= 1, got {value!r}")
        for name in ("relabel_targets", "final_networks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"Recipe.{name} must be an int >= 0, got {value!r}")
        for name, low, high in (("epsilon", 0.0, 1.0), ("low_target_share", 0.0, 1.0),
                                ("relabel_near_fraction", 0.0, 1.0)):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and low <= value <= high):
                raise ValueError(f"Recipe.{name} must be in [{low}, {high}], got {value!r}")
        if not (isinstance(self.target_fraction, int | float)
                and 0.0 < self.target_fraction <= 1.0):
            raise ValueError(f"Recipe.target_fraction must be in (0, 1], got "
                             f"{self.target_fraction!r}")
        if not (isinstance(self.inband_cost, int | float) and 0.0 <= self.inband_cost < 1.0):
            raise ValueError(f"Recipe.inband_cost must be in [0, 1), got {self.inband_cost!r}")
        for name in ("episode_seconds", "discount_horizon", "episode_time_constants",
                     "discount_time_constants", "discount_horizon_max"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"Recipe.{name} must be a finite number of s > 0, got "
                                 f"{value!r}")
        if not isinstance(self.nfq, NFQConfig):
            raise ValueError(f"Recipe.nfq must be an NFQConfig, got {self.nfq!r}")

    # ------------------------------------------------------------------ per plant
    def episode_cycles(self, cycle_time: float, time_constant: float = 0.0) -> int:
        """Cycles per episode at ``cycle_time`` s for a drive of ``time_constant`` s (at least
        2)."""
        seconds = max(self.episode_seconds, self.episode_time_constants * time_constant)
        return max(2, round(seconds / _cycle(cycle_time)))

    def horizon(self, time_constant: float = 0.0) -> float:
        """The discount's time constant, s, for a drive of ``time_constant`` s: the recipe's
        :attr:`discount_horizon`, or :attr:`discount_time_constants` of the drive's time
        constant where that is longer, up to :attr:`discount_horizon_max`."""
        by_drive = min(self.discount_time_constants * float(time_constant),
                       self.discount_horizon_max)
        return max(self.discount_horizon, by_drive)

    def discount(self, cycle_time: float, time_constant: float = 0.0) -> float:
        """The discount gamma per cycle at ``cycle_time`` s for a drive of ``time_constant``
        s."""
        return math.exp(-_cycle(cycle_time) / self.horizon(time_constant))

    def advantage_learning(self, time_constant: float = 0.0) -> float:
        """Advantage learning's alpha for a drive of ``time_constant`` s: 1 - (the recipe's
        :attr:`discount_horizon`) / (the drive's :meth:`horizon`), 0 where the time-constant
        rule leaves the horizon as it is (the paper's targets).

        A horizon k times the recipe's lets a slow drive's values span k times the range
        (c / (1 - gamma)), as its long reversals sum k times as many costs, while starting such
        a reversal one cycle late still costs at most c more: against a fit error that grows
        with the range fitted, the actions' gaps shrink about k-fold, and the wrong action
        wins by approximation error. Advantage learning multiplies every gap by
        1 / (1 - alpha) = k and keeps the optimal action's value and the greedy policy
        (:attr:`NFQConfig.advantage_learning`); drives at the recipe's horizon keep the
        paper's targets.
        """
        return max(0.0, 1.0 - self.discount_horizon / self.horizon(time_constant))

    def nfq_config(self, cycle_time: float, seed: int, time_constant: float = 0.0) -> NFQConfig:
        """:attr:`nfq` with the discount and advantage learning of ``cycle_time`` and
        ``time_constant`` (s) and the run's seed."""
        return dataclasses.replace(self.nfq, discount=self.discount(cycle_time, time_constant),
                                   advantage_learning=self.advantage_learning(time_constant),
                                   seed=int(seed))

    def learning_task(self, task: SpeedTaskConfig) -> SpeedTaskConfig:
        """``task`` with the recipe's cost shaping: the task learning optimises."""
        return dataclasses.replace(task, inband_cost=float(self.inband_cost))

    def describe(self, cycle_time: float, time_constant: float = 0.0) -> str:
        """One line on what the recipe does at ``cycle_time`` s for a drive of
        ``time_constant`` s (for reports and ``train``)."""
        cycles = self.episode_cycles(cycle_time, time_constant)
        alpha = self.advantage_learning(time_constant)
        return (f"{cycles} cycles per {cycles * cycle_time:g} s episode, discount "
                f"{self.discount(cycle_time, time_constant):.4f} per {1e3 * cycle_time:g} ms "
                f"cycle ({self.horizon(time_constant):.3f} s horizon)"
                + (f", advantage learning alpha {alpha:.2f}" if alpha > 0 else ""))

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (the NFQ settings nested)."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["nfq"] = self.nfq.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Recipe:
        """Inverse of :meth:`to_dict`; missing fields take their defaults, unknown ones raise."""
        return cls().with_overrides(data)

    def pooled(self, n_loads: int, budget: float, final_networks: int) -> Recipe:
        """This recipe for learning one network over ``n_loads`` loads side by side (one motor
        per load): ``budget`` times its transitions spread over the loads (at least one NFQ
        call's episodes), and at least ``final_networks`` networks fitted afresh at the end."""
        episodes = max(self.episodes_per_fit, round(self.episodes * budget / n_loads))
        return dataclasses.replace(self, episodes=episodes,
                                   final_networks=max(self.final_networks, final_networks))

    def with_overrides(self, overrides: dict[str, Any]) -> Recipe:
        """This recipe with the fields in ``overrides`` replaced (``nfq`` may be a partial
        dict of NFQConfig fields). Unknown fields raise a ValueError naming them."""
        if not isinstance(overrides, dict):
            raise ValueError(f"a recipe override must be a JSON object, got "
                             f"{type(overrides).__name__}")
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown recipe field(s) {unknown}; known: {sorted(known)}")
        changes = dict(overrides)
        if "nfq" in changes:
            nfq = changes["nfq"]
            if isinstance(nfq, dict):
                nfq = NFQConfig.from_dict({**self.nfq.to_dict(), **nfq})
            changes["nfq"] = nfq
        return dataclasses.replace(self, **changes)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the recipe as JSON."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], base: Recipe | None = None) -> Recipe:
        """A JSON file of (some) recipe fields over ``base`` (default: the defaults)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"recipe file {path} does not exist") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"recipe file {path} is not readable JSON: {exc}") from None
        try:
            return (base if base is not None else cls()).with_overrides(data)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"recipe file {path}: {exc}") from None


def _cycle(cycle_time: float) -> float:
    if not (isinstance(cycle_time, int | float) and math.isfinite(cycle_time) and cycle_time > 0):
        raise ValueError(f"cycle time must be a finite number of s > 0, got {cycle_time!r}")
    return float(cycle_time)
