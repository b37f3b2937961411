"""Drivers in a graph: a state source and the actuator side (docs/design.md §5, §6).

- :class:`StateSource` reads a driver at its clock's rate (``blocking = True``: bus
  I/O runs in a worker thread in the live backend, never on the trio thread). Its
  ``"out"`` stream is :class:`~retriever.drivers.State`; ``"stats"`` carries
  ``driver.statistics()`` every ``stats_period`` seconds, so the log holds them.
- :class:`CommandSink` is the core :class:`~retriever.ActuatorFlow` for a driver:
  ``realtime = True`` by default (the live backend's dedicated thread), it turns its
  input — an ``ActionWindow`` from an ``ActionChunking`` edge, a position vector or a
  :class:`~retriever.drivers.Command` — into a write and outputs what was sent.
  Override :meth:`CommandSink.command` to put a control law there.

Faults: a failed read or write (timeout, lost link, corrupt reply), a hardware error
reported in a ``State`` and a refused command each become ``self.fault(...)`` —
once per episode, not once per tick — so the safety supervisor latches and runs every
actuator's safe action (both flows register the driver's ``safe_stop``; the driver
performs it once). Kinds: ``"driver"`` for the device and link, ``"command"`` for a
refused command.

The driver is opened and closed by its owner (``with driver:`` around ``pipe.run``),
not by the flows: an invalid graph never touches hardware, and a run never leaves a
port open. Replay re-executes flows without hardware: re-execute the others
(:func:`replay_flows`) and these flows' outputs come from the log.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from retriever import (
    ActionWindow,
    ActuatorFlow,
    DriverError,
    Flow,
    Pipeline,
    Rate,
    SafetyFault,
    Source,
)

from ._base import Command, Driver, State

__all__ = ["CommandSink", "StateSource", "replay_flows"]


def _check_open(flow: Flow, driver: Driver) -> None:
    if not driver.is_open:
        raise DriverError(
            f"flow {flow.name}: driver {driver.name!r} is not open; open it before the run, "
            f"e.g. `with driver: pipe.run(...)`"
        )


class StateSource(Source):
    """Reads ``driver`` each tick; outputs ``State`` on ``"out"`` (nothing on a failed
    read) and statistics on ``"stats"``.

    ``tolerate``: consecutive failed reads accepted before the fault (each is still
    counted in the driver's statistics); 0 faults on the first. The flow's
    ``max_rate_hz`` is the driver's estimate, so a clock faster than the link allows
    is a graph validation error.
    """

    outputs = ("out", "stats")
    output_types = {"out": State}
    blocking = True
    replays = False  # replay takes its outputs from the log: it reads hardware

    def __init__(
        self, driver: Driver, *, tolerate: int = 0, stats_period: float | None = 1.0
    ) -> None:
        if not isinstance(driver, Driver):
            raise TypeError(f"StateSource: expected a Driver, got {driver!r}")
        if tolerate < 0:
            raise ValueError(f"StateSource: tolerate must be >= 0, got {tolerate}")
        if stats_period is not None and not stats_period > 0:
            raise ValueError(f"StateSource: stats_period must be > 0 s, got {stats_period}")
        self.driver = driver
        self.tolerate = tolerate
        self.stats_period = stats_period
        rate = driver.max_rate_hz()
        if rate is not None:
            vars(self)["max_rate_hz"] = float(rate)

    def reset(self) -> None:
        _check_open(self, self.driver)
        self.failures = 0
        self.reported_errors: dict[str, str] = {}
        self.next_stats = 0.0

    def safe_stop(self) -> None:
        self.driver.safe_stop()

    def step(self, inp: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.stats_period is not None and self.now >= self.next_stats:
            out["stats"] = _plain(self.driver.statistics())
            self.next_stats = self.now + self.stats_period
        try:
            state = self.driver.read()
        except DriverError as e:
            self.failures += 1
            if self.failures == self.tolerate + 1:
                self.fault("driver", str(e))
            return out
        self.failures = 0
        errors = state.faults()
        if errors and errors != self.reported_errors:
            detail = "; ".join(f"joint {j}: {e}" for j, e in errors.items())
            self.fault("driver", f"{self.driver.name}: hardware error: {detail}")
        self.reported_errors = errors
        out["out"] = state
        return out


def _plain(stats: dict[str, Any]) -> dict[str, Any]:
    """Statistics as loggable plain data (None stays None; numbers and text kept)."""
    return {k: v for k, v in stats.items() if v is None or isinstance(v, (bool, int, float, str))}


class CommandSink(ActuatorFlow):
    """Writes commands through ``driver``; outputs the ``Command`` actually sent.

    The input (first port) may be an ``ActionWindow`` (from ``ActionChunking``: the
    action at this tick's time is sent; an underrun or no chunk yet sends nothing, so
    the device holds its last goal), a position vector, a ``Command`` or None. Limits
    are applied once, by the driver's guard (the same ``CommandGuard`` the core
    ``ActuatorFlow`` uses), so clamps are counted in ``driver.statistics()``. With a
    ``Rate`` clock the driver's velocity limit becomes a per-tick step bound.
    ``max_missed``: consecutive missed periods the live backend's gap watchdog
    tolerates before it faults (default: the backend's).
    """

    realtime = True
    replays = False  # replay takes its outputs from the log: it writes to hardware

    def __init__(
        self, driver: Driver, *, realtime: bool = True, max_missed: int | None = None
    ) -> None:
        if not isinstance(driver, Driver):
            raise TypeError(f"CommandSink: expected a Driver, got {driver!r}")
        if max_missed is not None and max_missed < 1:
            raise ValueError(f"CommandSink: max_missed must be >= 1, got {max_missed}")
        super().__init__(driver, driver.limits, on_violation=driver.on_violation)
        self.driver = driver
        vars(self)["realtime"] = realtime
        if max_missed is not None:  # read by the live backend's gap watchdog
            self.max_missed = max_missed
        rate = driver.max_rate_hz()
        if rate is not None:
            vars(self)["max_rate_hz"] = float(rate)

    def reset(self) -> None:
        super().reset()
        _check_open(self, self.driver)
        if isinstance(self.clock, Rate) and self.driver.period is None:
            self.driver.set_period(self.clock.period)
        self.failing = False

    def command(self, inp: Any) -> Command | np.ndarray | None:
        """This tick's command from the inputs (override for a control law)."""
        x = inp[0] if len(inp) else None
        if isinstance(x, ActionWindow):
            if x.underrun:
                return None
            return x.at(self.now)
        return x

    def step(self, inp: Any) -> Any:
        cmd = self.command(inp)
        if cmd is None:
            return None
        if not isinstance(cmd, Command):
            cmd = Command(position=cmd)
        try:
            sent: Command = self.driver.write(cmd)
        except SafetyFault as e:
            if not self.failing:
                self.fault("command", str(e))
            self.failing = True
            return None
        except DriverError as e:
            if not self.failing:
                self.fault("driver", str(e))
            self.failing = True
            return None
        self.failing = False
        if sent.position is not None:
            self.last = np.array(sent.position)
        return sent


def replay_flows(pipe: Pipeline) -> list[str]:
    """Names of the flows replay can re-execute without hardware: every flow except
    sources and the driver flows (``replays = False``: replay takes their outputs from
    the log). This is replay's default selection."""
    return [f.name for f in pipe.flows if not f.is_source and f.replays]
