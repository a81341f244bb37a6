"""Optional real-time scheduling for the control loop: SCHED_FIFO and locked memory, if allowed."""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
from dataclasses import dataclass, field

# mlockall flags (Linux <sys/mman.h>). MCL_ONFAULT locks pages only once they are touched:
# without it MCL_CURRENT would fault in every mapped library (PyTorch alone maps ~1 GB).
_MCL_CURRENT = 1
_MCL_FUTURE = 2
_MCL_ONFAULT = 4


@dataclass
class RealtimeState:
    """What :func:`enter_realtime` changed, so :func:`leave_realtime` can undo exactly that.

    Attributes:
        scheduler: True if the calling thread now runs SCHED_FIFO.
        memory_locked: True if mlockall succeeded (pages cannot be swapped out mid-cycle).
        previous_policy: Scheduling policy before the change (to restore), or None.
        previous_priority: Scheduling priority before the change, or None.
        messages: One human-readable line per attempt: what was done, or why not.
    """

    scheduler: bool = False
    memory_locked: bool = False
    previous_policy: int | None = None
    previous_priority: int | None = None
    messages: list[str] = field(default_factory=list)

    @property
    def summary(self) -> str:
        """All messages on one line."""
        return "; ".join(self.messages) if self.messages else "real-time scheduling not requested"


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


def enter_realtime(priority: int = 50, lock_memory: bool = True) -> RealtimeState:
    """Switch the calling process to SCHED_FIFO at ``priority`` and lock its memory, as far as
    the platform and the process's permissions allow. Never raises: every refusal becomes a
    message in the returned state (CI runners and unprivileged users get a clear note, not a
    failure)."""
    state = RealtimeState()
    if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO"):
        try:
            state.previous_policy = os.sched_getscheduler(0)
            state.previous_priority = os.sched_getparam(0).sched_priority
            lo = os.sched_get_priority_min(os.SCHED_FIFO)
            hi = os.sched_get_priority_max(os.SCHED_FIFO)
            prio = min(max(int(priority), lo), hi)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            state.scheduler = True
            state.messages.append(f"SCHED_FIFO priority {prio}")
        except PermissionError:
            state.messages.append(
                "SCHED_FIFO not permitted (run as root, or grant CAP_SYS_NICE / an rtprio "
                "limit in /etc/security/limits.conf); running with normal scheduling"
            )
        except OSError as exc:
            state.messages.append(f"SCHED_FIFO unavailable ({exc}); running with normal "
                                  "scheduling")
    else:
        state.messages.append("SCHED_FIFO not supported on this platform")
    if lock_memory:
        libc = _libc()
        if libc is None or not hasattr(libc, "mlockall"):
            state.messages.append("mlockall not available")
        else:
            rc = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT)
            err = ctypes.get_errno()
            if rc == 0:
                state.memory_locked = True
                state.messages.append("memory locked (mlockall)")
            elif err in (errno.EPERM, errno.ENOMEM):
                state.messages.append(
                    f"mlockall refused ({os.strerror(err)}; raise RLIMIT_MEMLOCK or run as "
                    "root); memory may be paged"
                )
            else:
                state.messages.append(f"mlockall failed ({os.strerror(err)})")
    return state


def leave_realtime(state: RealtimeState) -> None:
    """Undo :func:`enter_realtime` (restore the scheduling policy, unlock memory); never
    raises."""
    if state.scheduler and state.previous_policy is not None:
        try:
            os.sched_setscheduler(0, state.previous_policy,
                                  os.sched_param(state.previous_priority or 0))
        except OSError:
            pass
        state.scheduler = False
    if state.memory_locked:
        libc = _libc()
        if libc is not None:
            libc.munlockall()
        state.memory_locked = False
