"""Realtime scheduling of the calling thread and the gap watchdog's tolerance: shared
by every backend that runs realtime flows (the trio backend's realtime thread and
process, a dora node that hosts one)."""

from __future__ import annotations

import ctypes
import logging
import os

__all__ = ["DEFAULT_MAX_MISSED", "elevate", "max_missed_of"]

log = logging.getLogger("retriever.realtime")

#: prctl(2) option: the thread's timer slack, in ns (1 ns: wake at the deadline).
PR_SET_TIMERSLACK = 29
#: SCHED_FIFO priority of realtime flows, above the minimum (leaves room below for
#: the user's own helpers and above for the kernel's threaded IRQs).
RT_PRIORITY_ABOVE_MIN = 10
#: Consecutive missed periods the gap watchdog tolerates (``max_missed`` on a flow).
DEFAULT_MAX_MISSED = 3


def elevate(name: str) -> list[str]:
    """Give the calling thread realtime scheduling: 1 ns timer slack and
    ``SCHED_FIFO``. What is not permitted is logged as a warning (and returned), never
    raised: the watchdog still reports a starved flow."""
    problems = []
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
            problems.append(f"could not set timer slack (errno {ctypes.get_errno()})")
    except (OSError, AttributeError) as e:
        problems.append(f"could not set timer slack ({e})")
    try:
        prio = os.sched_get_priority_min(os.SCHED_FIFO) + RT_PRIORITY_ABOVE_MIN
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError as e:
        problems.append(f"SCHED_FIFO not permitted ({e}); running at normal priority")
    for p in problems:
        log.warning("realtime flow %s: %s", name, p)
    return problems


def max_missed_of(flow: object) -> int:
    return int(getattr(flow, "max_missed", DEFAULT_MAX_MISSED))
