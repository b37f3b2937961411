"""The one module that reads the operating system's clocks.

Everything else gets time from the runtime (virtual in sim and replay, real in live
backends). Wall-clock readings end up only in informational record fields
(``wall_start``/``wall_end``, publish times), never in anything that decides a trace.
"""

from __future__ import annotations

import time

__all__ = ["monotonic_ns", "sleep_until_ns", "wall_ns"]


#: Wall-clock time, ns since the Unix epoch (for logs only). Bound directly: it is
#: read once per sim step.
wall_ns = time.time_ns


def monotonic_ns() -> int:
    """Monotonic time, ns (live scheduling and I/O pacing)."""
    return time.monotonic_ns()


def sleep_until_ns(deadline_ns: int, spin_ns: int = 0) -> None:
    """Sleep (this thread) until ``monotonic_ns() >= deadline_ns`` — an absolute
    deadline, so periodic loops never drift.

    ``spin_ns > 0`` sleeps only until ``spin_ns`` before the deadline and busy-waits the
    rest: the kernel's wake-up latency (tens of µs on a VM) is paid before the deadline
    instead of after it. For a process of its own only — a spinning thread holds the GIL.
    """
    mono = time.monotonic_ns
    while True:
        left = deadline_ns - mono() - spin_ns
        if left <= 0:
            break
        time.sleep(left / 1e9)
    while mono() < deadline_ns:
        pass
