"""The fixed-rate runtime: run any controller against any plant, record it, stop it safely."""

from nfqdrive.runtime.loop import (
    LIMIT,
    OVERRUN,
    REALIGNED,
    WATCHDOG,
    ZEROED,
    LoopConfig,
    LoopResult,
    TimingReport,
    run_loop,
    schedule,
)
from nfqdrive.runtime.realtime import RealtimeState, enter_realtime, leave_realtime
from nfqdrive.runtime.recording import TransitionRecorder, save_result

__all__ = [
    "LIMIT",
    "OVERRUN",
    "REALIGNED",
    "WATCHDOG",
    "ZEROED",
    "LoopConfig",
    "LoopResult",
    "RealtimeState",
    "TimingReport",
    "TransitionRecorder",
    "enter_realtime",
    "leave_realtime",
    "run_loop",
    "save_result",
    "schedule",
]
