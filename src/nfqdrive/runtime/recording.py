"""Recording a run: transitions to a log as the loop goes, and a run's cycle records to disk."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from nfqdrive.control.task import SpeedTask
from nfqdrive.plants.protocol import Reading
from nfqdrive.runtime.loop import OVERRUN, WATCHDOG, ZEROED, LoopResult

#: Cycles whose decision did not come from the controller, or that got no valid reading:
#: their (s, a, s') is unknown, so they are not logged.
UNLOGGED = OVERRUN | WATCHDOG | ZEROED


class TransitionRecorder:
    """A loop observer that appends one transition per motor per cycle to a transition log.

    The controller must expose what it decided this cycle, as the integrating controllers of
    :mod:`nfqdrive.control.nfq_controller` do: ``last_states`` (n, 4) and ``last_actions``
    (n,), and its integrated output ``u``. Per motor and cycle k the row is
    (s_k, a_k, c(s_k) by eq. 2, s_{k+1}) with s_{k+1} = (I, U, E, w) after the step, E taken
    against the same target (so an episode's last transition is complete too). Episodes are
    consecutive blocks of ``episode_cycles`` cycles. Cycles flagged overrun, watchdog or
    zeroed are skipped (counted in :attr:`skipped`).

    Args:
        log: An open :class:`~nfqdrive.data.TransitionLog` (``append`` only buffers; its
            background thread writes, so the loop never waits for the disk).
        controller: The controller the loop runs.
        task: The speed task whose state and cost define the transitions.
        episode_cycles: Cycles per episode (for the episode and step ids).
        run: Run id written with every row.
    """

    def __init__(self, log: Any, controller: Any, task: SpeedTask, episode_cycles: int,
                 run: int = 0) -> None:
        for attr in ("last_states", "last_actions", "u"):
            if not hasattr(controller, attr):
                raise TypeError(
                    f"{type(controller).__name__} has no {attr!r}: transitions need a "
                    "controller that reports its states and actions (NFQController, "
                    "RandomIntegratingController)"
                )
        if episode_cycles < 1:
            raise ValueError(f"episode_cycles must be >= 1, got {episode_cycles}")
        self.log = log
        self.controller = controller
        self.task = task
        self.episode_cycles = int(episode_cycles)
        self.run = int(run)
        self.transitions = 0
        """Rows appended so far."""
        self.skipped = 0
        """Cycles not logged (overrun, watchdog, zeroed)."""
        self._motors: np.ndarray | None = None

    def __call__(self, k: int, seen: Reading, target: np.ndarray, u: np.ndarray,
                 new: Reading | None, flags: int) -> None:
        if new is None or flags & UNLOGGED:
            self.skipped += 1
            return
        ctl = self.controller
        states = ctl.last_states
        if self._motors is None:
            self._motors = np.arange(states.shape[0])
        next_states = self.task.state(new, ctl.u, target)
        self.log.append(states, ctl.last_actions, self.task.cost(states), next_states, False,
                        run=self.run, episode=k // self.episode_cycles,
                        step=k % self.episode_cycles, motor=self._motors)
        self.transitions += states.shape[0]


def save_result(result: LoopResult, path: str | os.PathLike[str],
                metadata: dict[str, Any] | None = None) -> Path:
    """Write a run's cycle records (times, readings, targets, outputs, flags) and its timing
    report to one ``.npz`` file, atomically (temporary name, then rename)."""
    path = Path(path)
    header = {
        "stop_reason": result.stop_reason,
        "error": None if result.error is None else repr(result.error),
        "stop_sent": result.stop_sent,
        "period_s": result.period,
        "timing": {k: v for k, v in result.timing().__dict__.items()},
        "units": {"time": "s", "speed": "rad/s", "current": "A", "u": "normalised"},
        "metadata": metadata or {},
    }
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(
            f, header=np.array(json.dumps(header, default=float)), deadline=result.deadline,
            start=result.start, decided=result.decided, stepped=result.stepped,
            done=result.done, speed=result.speed, current=result.current,
            target=result.target, u=result.u, flags=result.flags,
        )
    os.replace(tmp, path)
    return path
