"""The realtime loop, one for ``realtime = True`` (a thread) and ``"process"``.

Both modes tick a ``Rate`` flow on absolute deadlines of the run's clock, check the
gap watchdog before every step and stop at ``until`` or when asked; they differ only
in what a tick does (the thread steps the shared engine; the process steps its copy
and sends the record to the parent) and in the spin before each deadline (a spinning
thread would hold the GIL). The OS set-up of a realtime thread is ``_rtsched``'s.
"""

from __future__ import annotations

from collections.abc import Callable

from ._clocks import Rate
from ._records import MICRO_BITS
from ._rtsched import DEFAULT_MAX_MISSED
from ._safety import GapWatchdog, SafetySupervisor
from ._time import Clock

__all__ = ["DEFAULT_SPIN_US", "RealtimeLoop"]

#: Busy-wait this long before each deadline in process mode (``spin_us`` on a flow).
DEFAULT_SPIN_US = 300


class RealtimeLoop:
    """Ticks ``clock_rate`` (a flow's ``Rate``) on absolute deadlines of ``clock``.

    ``origin_ns`` is the run's start on ``clock``; tick ``k`` is due at
    ``origin_ns + t_k``. Before each step the gap watchdog sees the tick's lateness
    and faults through ``supervisor`` after ``max_missed`` consecutive missed periods.
    ``spin_ns`` (process mode only) busy-waits the last part of each sleep.
    """

    def __init__(
        self,
        name: str,
        rate: Rate,
        *,
        clock: Clock,
        supervisor: SafetySupervisor,
        until_ns: int,
        max_missed: int = DEFAULT_MAX_MISSED,
        spin_ns: int = 0,
    ) -> None:
        self.name, self.rate, self.clock = name, rate, clock
        self.until_ns, self.spin_ns = until_ns, spin_ns
        self.watchdog = GapWatchdog(supervisor, name, round(rate.period * 1e9), max_missed)
        self.wall_start = 0

    def run(
        self,
        origin_ns: int,
        step: Callable[[int, int], None],
        stop: Callable[[], bool],
    ) -> None:
        """Call ``step(key, t_ns)`` at every tick until ``until`` or ``stop()``.

        Between the wake-up and the step only the clocks are read and the watchdog
        checked (its method is called only when a tick is late or was): that path is
        the step's start lateness. :attr:`wall_start` is the tick's wall clock, read
        first thing after the wake-up (the step's record takes it)."""
        clock, rate, watchdog = self.clock, self.rate, self.watchdog
        sleep, now_ns, wall_ns = clock.sleep_until_ns, clock.now_ns, clock.wall_ns
        spin, until_ns, period_ns = self.spin_ns, self.until_ns, watchdog.period_ns
        k = 0
        while not stop():
            t = rate.tick_ns(k)
            if t >= until_ns:
                return
            if spin:
                sleep(origin_ns + t, spin)  # type: ignore[call-arg]
            else:
                sleep(origin_ns + t)
            self.wall_start = w0 = wall_ns()
            late_ns = now_ns() - origin_ns - t
            if late_ns > period_ns or watchdog.missed:
                watchdog.tick(late_ns, (t, 0), w0)
            step(t << MICRO_BITS, t)  # the tick's tag key: (t, 0)
            k += 1
