"""The ``sim`` backend: a virtual-time, discrete-event scheduler over the step engine.

A heap of tags drives everything: one entry per distinct ``Rate`` clock (its next tick)
and one per pending event occurrence. At each tag all due steps run in flow-name order;
they are independent because each consumes only messages with tag <= its own and
produces outputs at a later tag. When the Rate schedule is small it is precomputed as a
repeating calendar (one hyperperiod). The steps themselves are the engine's
(:mod:`._engine`); this module only decides when they happen.
"""

from __future__ import annotations

import heapq
import math
from fractions import Fraction
from operator import attrgetter
from typing import Any

from ._clocks import Rate
from ._engine import Engine, FlowRT, FrozenGc, builtin_event, open_log, validate_events
from ._errors import ConfigError
from ._ir import GraphIR
from ._pipeline import Pipeline
from ._records import MICRO_BITS, tag_key
from ._result import KEEP_DEFAULT, RunResult
from ._time import Clock

__all__ = ["SimRunner", "run_sim"]


class SimRunner:
    """One run of a compiled pipeline in virtual time."""

    CALENDAR_MAX = 50_000  # Rate ticks per hyperperiod worth precomputing

    def __init__(
        self,
        pipe: Pipeline,
        ir: GraphIR,
        *,
        until: float,
        seed: int = 0,
        events: list[tuple[float, str]] | None = None,
        semantics: str = "snapshot",
        on_error: str = "raise",
        writer: Any = None,
        keep: str = KEEP_DEFAULT,
    ) -> None:
        self.engine = eng = Engine(
            pipe,
            ir,
            until=until,
            seed=seed,
            semantics=semantics,
            on_error=on_error,
            writer=writer,
            on_event=self._push_event,
            keep=keep,
        )
        self.ir = ir
        self.until_ns = eng.until_ns
        self.arrival = eng.arrival
        self.supervisor = eng.supervisor
        self.subs = eng.subs
        self.raw = eng.raw
        # (tag key, prio, insertion order, payload): an event name (prio 0) or a Rate
        # group (prio 1).
        self._heap: list[tuple[int, int, int, Any]] = []
        self._order = 0
        self._pending_events: set[tuple[int, str]] = set()
        groups: dict[tuple[Any, ...], list[FlowRT]] = {}
        for rt in eng.rt_list:
            clk = rt.flow.clock
            if isinstance(clk, Rate):
                groups.setdefault((clk.hz_exact, clk.phase_ns), []).append(rt)
        # One heap entry per distinct clock (not per flow).
        self.groups: list[list[Any]] = []
        for (hz, phase), rts in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            # [k, phase_ns, NS*den, num, flows]: tick k at phase + k*NS*den // num
            g = [0, phase, 1_000_000_000 * hz.denominator, hz.numerator, rts]
            self.groups.append(g)
            self._push_rate(g)
        for t_ns, name in validate_events(ir, events or []):
            self._push_event(tag_key(t_ns, 0), name)

    def _push_rate(self, g: list[Any]) -> None:
        t = g[1] + g[0] * g[2] // g[3]
        if t < self.until_ns:
            self._order += 1
            heapq.heappush(self._heap, (t << MICRO_BITS, 1, self._order, g))

    def _push_event(self, key: int, name: str) -> None:
        if (key, name) in self._pending_events:
            return
        self._pending_events.add((key, name))
        self._order += 1
        heapq.heappush(self._heap, (key, 0, self._order, name))

    def run(self) -> RunResult:
        self.engine.start()
        for rt in self.engine.rt_list:
            rt.fast = self.engine.step_fn(rt)
        heap = self._heap
        until = self.until_ns
        pop, push = heapq.heappop, heapq.heappush
        if self.arrival:
            self._run_collecting()
            return self.engine.result()
        # Snapshot semantics: steps at one tag are independent (each sees only tags
        # <= its own; its outputs and faults take effect after it), so every due
        # entry runs as it is popped; records are put in (tag, flow) order when read.
        # Entries are (key, prio, order, payload): events (prio 0) before the Rate
        # groups (prio 1) of the same tag, so an e-stop stops that tag's steps.
        until_key = until << MICRO_BITS
        subs = self.subs
        cal = self._calendar()
        if cal is not None:
            frozen = FrozenGc()
            frozen.start()
            try:
                self._run_calendar(frozen, *cal)
            finally:
                frozen.stop()
            return self.engine.result()
        eng, raw = self.engine, self.raw
        while heap:
            entry = pop(heap)
            key = entry[0]
            if key >= until_key:
                break
            payload = entry[3]
            t_ns = key >> MICRO_BITS
            if entry[1]:  # a Rate group: [k, phase, NS*den, num, flows]
                if len(raw) >= eng.compact_at:  # run(keep="none"/"last:N")
                    eng.compact(wait_writer=True)
                k = payload[0] = payload[0] + 1
                t = payload[1] + k * payload[2] // payload[3]
                if t < until:
                    push(heap, (t << MICRO_BITS, 1, entry[2], payload))
                for rt in payload[4]:
                    rt.fast(key, t_ns)
            else:
                self._event(key, payload)
                for rt in subs.get(payload, ()):
                    rt.fast(key, t_ns)
        return self.engine.result()

    def _calendar(self) -> tuple[int, list[Any], list[Any], int] | None:
        """The Rate schedule as a repeating calendar, when it is small.

        Rates are exact fractions, so the union of all Rate clocks repeats with the
        hyperperiod H (the least common multiple of the periods, in whole ns): tick
        ``k + H*hz`` is tick ``k`` plus H, exactly. Returns (H, the ticks in [0, H), the
        ticks in [S, S + H) as offsets from S, S) where S is the first multiple of H at
        or after every clock's phase (from S on, every window of length H is the same;
        before it, clocks with phases start one by one) — or None when the calendar
        would be large (then the heap runs every tick). A tick is (offset, the step
        functions of the flows due then, in flow order)."""
        if not self.groups:
            return None
        hyper = Fraction(0)
        count = 0
        for g in self.groups:
            period = Fraction(g[2], g[3])
            if hyper == 0:
                hyper = period
            else:
                hyper = Fraction(
                    math.lcm(hyper.numerator, period.numerator),
                    math.gcd(hyper.denominator, period.denominator),
                )
        h = hyper.numerator  # a whole number of ns that is a multiple of every period
        start = -(-max(g[1] for g in self.groups) // h) * h  # S
        for g in self.groups:
            count += (start + h) * g[3] // g[2] + 2
            if count > self.CALENDAR_MAX:
                return None
        windows: list[dict[int, list[Any]]] = [{}, {}]  # offset -> step functions due
        for g in self.groups:
            _, phase, ns_den, num, rts = g
            steps = [rt.fast for rt in rts]
            k = 0
            while True:
                t = phase + k * ns_den // num
                if t >= start + h:
                    break
                if t >= start:
                    windows[1].setdefault(t - start, []).extend(steps)
                else:
                    windows[0].setdefault(t, []).extend(steps)
                k += 1
        w0 = [(t, tuple(windows[0][t])) for t in sorted(windows[0])]
        w1 = [(t, tuple(windows[1][t])) for t in sorted(windows[1])]
        assert w1, "every Rate clock ticks in a hyperperiod"
        self._heap = [e for e in self._heap if not e[1]]  # events only from here on
        heapq.heapify(self._heap)
        return h, w0, w1, start

    def _run_calendar(
        self, frozen: FrozenGc, h: int, w0: list[Any], w1: list[Any], start: int
    ) -> None:
        heap, until = self._heap, self.until_ns
        base, entries = 0, w0
        refreeze = frozen.EVERY
        mb = MICRO_BITS
        while True:
            for off, steps in entries:
                t = base + off
                if t >= until:
                    self._events_before(until << MICRO_BITS)
                    return
                key = t << mb
                if heap and heap[0][0] <= key:  # events first, the same tag included
                    self._events_before(key + 1)
                for step in steps:
                    step(key, t)
            base = start if entries is w0 else base + h
            entries = w1
            if len(self.raw) >= self.engine.compact_at:  # run(keep="none"/"last:N")
                self.engine.compact(wait_writer=True)
            if len(self.raw) >= refreeze:  # the trace only grows (FrozenGc)
                frozen.refreeze()
                refreeze = len(self.raw) + frozen.EVERY

    def _event(self, key: int, name: str) -> None:
        """An event occurrence leaves the queue; the built-in ones act on safety."""
        self._pending_events.discard((key, name))
        builtin_event(self.supervisor, key, name)

    def _events_before(self, limit: int) -> None:
        """Handle every queued event occurrence with tag key < ``limit`` (and the
        trigger ticks it causes, which may queue more)."""
        heap, subs = self._heap, self.subs
        while heap and heap[0][0] < limit:
            key, _, _, name = heapq.heappop(heap)
            self._event(key, name)
            t = key >> MICRO_BITS
            for rt in subs.get(name, ()):
                rt.fast(key, t)

    def _run_collecting(self) -> None:
        """The ``semantics="arrival"`` loop: everything due at a tag is collected and
        run in flow-name order, because there a step can see same-tag outputs."""
        heap, until = self._heap, self.until_ns
        while heap and heap[0][0] >> MICRO_BITS < until:
            key = heap[0][0]
            due: list[FlowRT] = []
            while heap and heap[0][0] == key:
                _, prio, _, payload = heapq.heappop(heap)
                if prio:
                    due.extend(payload[4])
                    payload[0] += 1
                    self._push_rate(payload)
                else:
                    self._event(key, payload)
                    due.extend(rt for rt in self.subs.get(payload, ()) if rt not in due)
            due.sort(key=attrgetter("index"))
            for rt in due:
                rt.fast(key, key >> MICRO_BITS)
            if len(self.raw) >= self.engine.compact_at:  # run(keep="none"/"last:N")
                self.engine.compact(wait_writer=True)


def run_sim(
    pipe: Pipeline,
    ir: GraphIR,
    *,
    until: float,
    log: str | None,
    seed: int,
    events: list[tuple[float, str]] | None,
    semantics: str,
    on_error: str,
    log_options: dict[str, Any] | None,
    max_wait: float | None = None,
    clock: Clock | None = None,
    keep: str = KEEP_DEFAULT,
) -> RunResult:
    """Backend entry point for ``backend="sim"`` (``max_wait`` has no meaning in
    virtual time: every message a snapshot needs exists when it is taken; the sim is
    its own virtual clock, so ``clock`` must be None). ``keep``: which records stay in
    memory (:class:`~retriever.RunResult`)."""
    if clock is not None:
        raise ConfigError(
            "run: the sim backend runs in its own virtual time and takes no clock; "
            "pass clock= to a live backend (backend='trio')"
        )

    def runner(writer: Any = None) -> SimRunner:
        return SimRunner(
            pipe,
            ir,
            until=until,
            seed=seed,
            events=events,
            semantics=semantics,
            on_error=on_error,
            writer=writer,
            keep=keep,
        )

    if log is None:
        return runner().run()
    with open_log(
        log, ir, seed=seed, semantics=semantics, backend="sim", until=until, options=log_options
    ) as w:
        sim = runner(w)
        sim.supervisor.add_listener(w.fault)
        res = sim.run()
    res.log_path = str(log)
    return res
