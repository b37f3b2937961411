"""The ``trio`` backend: the same graph in real time. docs/design.md §3 (live guarantee), §5.

- One trio task per distinct ``Rate`` clock sleeps to absolute deadlines
  (``t0 + t_k``); each due flow's tick runs as its own task, so a slow flow never delays
  another. A flow's ticks are serialised by a FIFO lock (a step never overlaps the
  previous one of the same flow).
- Steps that may block — declared latency > 0, ``"asap"``, or ``blocking = True`` —
  run in worker threads (``trio.to_thread``); cheap steps run on the trio thread
  (plain-``Latest`` ones through the sim's generated step function), and the cheap
  trigger ticks a publish causes run in the publishing task, with no scheduler round.
- ``realtime = True`` flows run in a dedicated thread of their own (see
  :class:`_RealtimeThread`): absolute deadlines on the monotonic clock, SCHED_FIFO where
  permitted (a logged warning where not), 1 ns timer slack, and a gap watchdog that
  faults after ``max_missed`` consecutive missed periods. That thread never waits for
  inputs: an input not final at the tick is marked ``late``.
- Snapshot rule with watermarks: before a step at tag τ, the consumer waits until every
  producer's *watermark* — the tag up to which its stream is final — reaches τ, or until
  ``max_wait`` past the tick's deadline; then it proceeds, marks the unfinished inputs
  ``late`` and the record holds exactly what was consumed. Edges from ``"asap"``
  producers are not waited for (explicitly nondeterministic).
- SIGINT / SIGTERM: every actuator's safe action first, then a clean stop; the log is
  closed and readable.

Step semantics (select, resolve, call, publish, record) are the sim engine's, so a live
run whose inputs all arrive in time produces the sim trace.
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import logging
import math
import os
import signal
import sys
import threading
from typing import Any

from ._clocks import Rate, Trigger
from ._engine import Engine, FlowRT, FrozenGc, builtin_event, open_log, validate_events
from ._errors import ConfigError
from ._ir import GraphIR
from ._optional import require
from ._osclock import OS_CLOCK
from ._pipeline import BUILTIN_EVENTS, Pipeline
from ._realtime import RealtimeLoop
from ._records import MICRO_BITS, R, tag_key
from ._result import KEEP_DEFAULT, RunResult
from ._rtproc import ProcessFlow, SharedCounters
from ._rtsched import elevate, max_missed_of
from ._time import Clock, VirtualClock

__all__ = ["LiveRunner", "run_trio"]

log = logging.getLogger("retriever.live")

INF = 1 << 200
_NONE: frozenset[str] = frozenset()
DEFAULT_MAX_WAIT = 0.05  # s; capped at half the consumer's period
# Delivered events are remembered this long (s) to drop a second delivery of the same
# event at the same tag; the set is pruned whenever it has doubled (at least this big).
SEEN_EVENTS_S = 10.0
SEEN_EVENTS_PRUNE = 4096


def _budget_ns(rt: FlowRT) -> int:
    """How long a step may take before it counts as a deadline miss: its declared
    latency, or (latency 0) one period of its Rate clock; 0: unbounded."""
    lat = rt.latency_ns
    if lat is None:
        return 0
    if lat > 0:
        return lat
    clk = rt.flow.clock
    return round(clk.period * 1e9) if isinstance(clk, Rate) else 0


class LiveRunner:
    """One real-time run of a compiled pipeline on trio."""

    def __init__(
        self,
        pipe: Pipeline,
        ir: GraphIR,
        *,
        until: float,
        seed: int,
        events: list[tuple[float, str]] | None,
        on_error: str,
        max_wait: float | None = None,
        clock: Clock | None = None,
        keep: str = KEEP_DEFAULT,
        semantics: str = "snapshot",
    ) -> None:
        require("trio", what="the trio backend", extra="trio")  # fail early, with the hint

        self.clock: Clock = OS_CLOCK if clock is None else clock

        self.engine = Engine(
            pipe,
            ir,
            until=until,
            seed=seed,
            semantics=semantics,
            on_error=on_error,
            on_event=self.on_event,
            wall_start=self._wall_start_of,
            keep=keep,
        )
        self.ir = ir
        self.until_ns = self.engine.until_ns
        self.events = validate_events(ir, list(events or []))
        if max_wait is not None and (not math.isfinite(max_wait) or max_wait < 0):
            raise ConfigError(f"run: max_wait must be finite seconds >= 0, got {max_wait!r}")
        self.max_wait = max_wait
        eng = self.engine
        self.rts = eng.rt_list
        self._wire_watermarks()
        self._place_realtime_flows()
        self.wall0: dict[tuple[int, int], int] = {}
        self.deadline_misses = [0] * len(self.rts)
        self.budget_ns = [_budget_ns(rt) for rt in self.rts]
        self.stopped_by: str | None = None
        self._rt_inbox: collections.deque[tuple[int, str]] = collections.deque()
        # Events already delivered (the same event at the same tag triggers once),
        # forgotten once older than SEEN_EVENTS_S so a long run does not grow it.
        self._seen_events: set[tuple[int, str]] = set()
        self._seen_prune_at = SEEN_EVENTS_PRUNE
        # Set by main() on the trio thread:
        self._progress_event: Any = None
        self._progress_waiters = 0  # tasks waiting on _progress_event
        # Set while a tick publishes (synchronously, on the trio thread): the trigger
        # ticks it causes are collected here and run by that tick's task, right after.
        self._inline: list[tuple[FlowRT, int]] | None = None
        self._trio_ident = 0  # threading.get_ident() of the trio thread
        self.nursery: Any = None
        self._threads: list[_RealtimeThread] = []
        self.locks: list[Any] = []
        self.trio0 = 0.0
        self.mono0 = 0
        self._wake_r = self._wake_w = -1
        in_proc = {p.rt.index for p in self.procs}
        self.actuators = [
            rt.flow
            for rt in self.rts
            if callable(getattr(rt.flow, "safe_stop", None)) and rt.index not in in_proc
        ]
        sup = eng.supervisor
        sup.add_listener(lambda _f: self._share_stop())
        eng.start()  # before any fork: children start from the same state

    def _wall_start_of(self, r: tuple[Any, ...]) -> int:
        """Wall start of a record, as measured here (records of concurrent tasks
        interleave: the one appended before is not this one's predecessor)."""
        return self.wall0.get((r[R.flow], r[R.tick]), r[R.wall_end])

    def _wire_watermarks(self) -> None:
        """Who produces what each flow reads, who emits each event, and the completed
        ticks per flow that producers' watermarks are computed from."""
        rts = self.rts
        # completed ticks per flow (the producers' watermarks); mirrored into memory
        # shared with the realtime processes when there are any (tick_done)
        self.shared = SharedCounters(len(rts))
        self.done = [0] * len(rts)
        self.frozen = FrozenGc()
        self.pending: list[list[int]] = [[] for _ in rts]  # trigger tick keys queued
        self.emitters: dict[str, list[FlowRT]] = {}
        for rt in rts:
            for ev in rt.flow.emits:
                self.emitters.setdefault(ev, []).append(rt)
        name_to_rt = {rt.name: rt for rt in rts}
        self.producers: list[list[FlowRT]] = [
            [name_to_rt[p.producer] for p in rt.ports] for rt in rts
        ]
        self.inputs = [
            [(p.name, prod) for p, prod in zip(rt.ports, prods, strict=True)]
            for rt, prods in zip(rts, self.producers, strict=True)
        ]
        # Watermarks of Rate producers with a fixed latency change only when they
        # complete a tick: kept up to date by tick_done(); None: computed when asked.
        self.rate_wm: list[int | None] = [None] * len(rts)
        for rt in rts:
            if isinstance(rt.flow.clock, Rate) and rt.latency_ns is not None:
                self.rate_wm[rt.index] = self.watermark(rt)

    def _place_realtime_flows(self) -> None:
        """``realtime = True`` flows go to their own thread, ``"process"`` ones to a
        process of their own (refused under a virtual clock)."""
        self.realtime: list[FlowRT] = []  # thread mode
        self.procs: list[ProcessFlow] = []  # process mode
        for rt in self.rts:
            mode = rt.flow.realtime
            if not mode:
                continue
            if not isinstance(rt.flow.clock, Rate):
                raise ConfigError(f"flow {rt.name}: realtime flows need a Rate clock")
            if mode in (True, "thread"):
                self.realtime.append(rt)
            elif mode == "process":
                if self.clock.virtual:
                    raise ConfigError(
                        f"flow {rt.name}: realtime='process' runs on the OS clock only (a "
                        "virtual clock lives in this process); use realtime=True under a "
                        "VirtualClock"
                    )
                self.procs.append(ProcessFlow(self, rt))
            else:
                raise ConfigError(
                    f"flow {rt.name}: realtime={mode!r}; expected False, True/'thread' or 'process'"
                )

    def tick_done(self, rt: FlowRT) -> None:
        """``rt`` completed a tick (stepped or skipped): its watermark advances."""
        i = rt.index
        n = self.done[i] + 1
        self.done[i] = n
        if self.rate_wm[i] is not None:
            self.rate_wm[i] = self.watermark(rt)
        if self.procs:
            self.shared.a[i] = n
        if len(self.engine.raw) >= self.engine.compact_at:
            self._compact()
        self.frozen.tick()  # a full GC pass would stall realtime threads (FrozenGc)

    def _compact(self) -> None:
        """run(keep="none"/"last:N"): drop old records and free old messages — on the
        trio thread only, never a realtime one (which wakes the trio thread after each
        step, see _wake_reader)."""
        if threading.get_ident() != self._trio_ident:
            return
        wall0 = self.wall0
        for r in self.engine.compact():
            wall0.pop((r[R.flow], r[R.tick]), None)

    def _share_stop(self) -> None:
        self.shared.set_stop(self.engine.supervisor.stop_key)

    def start_processes(self) -> None:
        """Fork the realtime processes (before any thread exists in this process)."""
        for p in self.procs:
            p.fork()

    # -- time -----------------------------------------------------------------------
    def logical_now_ns(self) -> int:
        return self.clock.now_ns() - self.mono0

    def _trio_deadline(self, t_ns: int) -> float:
        return self.trio0 + t_ns / 1e9

    # -- watermarks -----------------------------------------------------------------
    def watermark(self, rt: FlowRT, _seen: frozenset[int] = frozenset()) -> int:
        """Tag key up to which every message of ``rt``'s outputs exists."""
        clk = rt.flow.clock
        lat = rt.latency_ns
        if lat is None:
            return INF  # "asap" producers are read as they arrive
        if isinstance(clk, Rate):
            t_next = clk.tick_ns(self.done[rt.index])
            return tag_key(t_next + lat, 0) - 1 if lat > 0 else tag_key(t_next, 0)
        assert isinstance(clk, Trigger)
        if rt.index in _seen:  # a trigger cycle (with latency): no guarantee beyond now
            return tag_key(max(0, self.logical_now_ns()), 0)
        seen = _seen | {rt.index}
        srcs = [self.watermark(e, seen) for e in self.emitters.get(clk.event, ())]
        if clk.event in self.ir.external_events:
            srcs.append(tag_key(max(0, self.logical_now_ns()), 0))
        base = min(srcs) if srcs else INF
        pend = self.pending[rt.index]
        if lat > 0:
            w = tag_key((base >> MICRO_BITS) + lat, 0) - 1 if base < INF else INF
            if pend:
                w = min(w, tag_key((pend[0] >> MICRO_BITS) + lat, 0) - 1)
        else:
            w = base + 1 if base < INF else INF
            if pend:
                w = min(w, pend[0])
        return w

    def _max_wait_s(self, rt: FlowRT) -> float:
        if self.max_wait is not None:
            return self.max_wait
        clk = rt.flow.clock
        if isinstance(clk, Rate):
            return min(DEFAULT_MAX_WAIT, clk.period / 2)
        return DEFAULT_MAX_WAIT

    def _unfinished(self, rt: FlowRT, key: int) -> frozenset[str]:
        """Input ports whose producer's stream is not final up to ``key`` (none under
        ``semantics="arrival"``: a step takes whatever has arrived, never waits)."""
        if self.engine.arrival:
            return _NONE
        names = None
        rate_wm = self.rate_wm
        for name, prod in self.inputs[rt.index]:
            w = rate_wm[prod.index]
            if (self.watermark(prod) if w is None else w) < key:
                if names is None:
                    names = set()
                names.add(name)
        return _NONE if names is None else frozenset(names)

    # -- events ---------------------------------------------------------------------
    def on_event(self, key: int, name: str) -> None:
        """An event at tag ``key`` (called on the trio thread, or from the realtime
        thread through the inbox)."""
        if threading.get_ident() != self._trio_ident:
            if isinstance(self.clock, VirtualClock):
                self.clock.reserve()  # time stands still until the trio thread takes it
            self._rt_inbox.append((key, name))
            os.write(self._wake_w, b"e")
            return
        seen = self._seen_events
        if (key, name) in seen:
            return
        seen.add((key, name))
        if len(seen) >= self._seen_prune_at:
            horizon = tag_key(self.logical_now_ns() - round(SEEN_EVENTS_S * 1e9), 0)
            self._seen_events = seen = {e for e in seen if e[0] >= horizon}
            self._seen_prune_at = max(SEEN_EVENTS_PRUNE, 2 * len(seen))
        if name in BUILTIN_EVENTS:
            builtin_event(self.engine.supervisor, key, name)
            if name == "safety_reset":
                self._share_stop()
        if key >> MICRO_BITS >= self.until_ns:
            return
        for rt in self.engine.subs.get(name, ()):
            pend = self.pending[rt.index]
            if key not in pend:
                bisect.insort(pend, key)
                inline = self._inline
                if inline is not None and rt.latency_ns == 0 and not rt.flow.blocking:
                    inline.append((rt, key))  # run by the publishing task, right after
                else:
                    self.nursery.start_soon(self._trigger_tick, rt, key)

    # -- tasks ----------------------------------------------------------------------
    async def _clock_task(self, group: list[FlowRT]) -> None:
        import trio

        clk = group[0].flow.clock
        assert isinstance(clk, Rate)
        k = 0
        while True:
            t = clk.tick_ns(k)
            if t >= self.until_ns:
                return
            await trio.sleep_until(self._trio_deadline(t))
            for rt in group:
                self.nursery.start_soon(self._tick, rt, tag_key(t, 0))
            k += 1

    async def _trigger_tick(self, rt: FlowRT, key: int) -> None:
        import trio

        deadline = self._trio_deadline(key >> MICRO_BITS)
        if deadline > trio.current_time():  # a future tag (latency > 0); else run now
            await trio.sleep_until(deadline)
        await self._tick(rt, key, trigger=True)

    async def _tick(self, rt: FlowRT, key: int, trigger: bool = False) -> None:
        import trio

        triggered: list[tuple[FlowRT, int]] = []
        lock = self.locks[rt.index]
        try:  # uncontended (the usual case): no extra trip through the scheduler
            lock.acquire_nowait()
        except trio.WouldBlock:
            await lock.acquire()
            if self.logical_now_ns() >= self.until_ns:
                # The run has ended while this tick queued behind the flow's previous
                # step (a device that stopped answering): recorded, not run, so a
                # blocked flow never holds the run past `until` by its backlog.
                try:
                    self.engine.skip_tick(rt, key, "overrun")
                    self.tick_done(rt)
                    if trigger:
                        self.pending[rt.index].remove(key)
                finally:
                    lock.release()
                self._progress()
                return
        try:
            t_ns = key >> MICRO_BITS
            late = self._unfinished(rt, key)
            if late:  # wait for the producers, up to max_wait past the deadline
                deadline = self._trio_deadline(t_ns) + self._max_wait_s(rt)
                self._progress_waiters += 1
                try:
                    with trio.move_on_at(deadline):
                        while self._unfinished(rt, key):
                            await self._progress_event.wait()
                finally:
                    self._progress_waiters -= 1
                late = self._unfinished(rt, key)
            eng = self.engine
            self.wall0[(rt.index, rt.ticks)] = self.clock.wall_ns()  # the tick prepare() takes
            fast = rt.live_fast
            if fast is not None and not late:  # the generated plain-Latest step
                self._inline = triggered
                try:
                    fast(key, t_ns)
                finally:
                    self._inline = None
                self._check_deadline(rt, t_ns)
            else:
                done = None
                if rt.latency_ns != 0 or rt.flow.blocking:  # may block: a worker thread
                    if (prep := eng.prepare(rt, key, t_ns, late)) is not None:
                        try:
                            outs, events = await self._in_thread(eng.execute, prep)
                        except Exception as e:
                            eng.step_failed(rt, prep.tick, key, e, tuple(prep.sels), prep.detail)
                        else:
                            done = (prep, outs, events)
                else:
                    done = eng.run_step(rt, key, t_ns, late)
                if done is not None:
                    out_key = None
                    if rt.latency_ns is None:  # "asap": measured completion time
                        out_key = max(tag_key(self.logical_now_ns(), 0), key + 1)
                    self._check_deadline(rt, t_ns)
                    self._inline = triggered
                    try:
                        eng.finish(*done, out_key)
                    finally:
                        self._inline = None
            self.tick_done(rt)
            if trigger:
                # This trigger tick is done: its output is final up to its tag. (It
                # must leave `pending` before the inline ticks it caused below run:
                # they read its watermark, and would wait max_wait for it.)
                self.pending[rt.index].remove(key)
        finally:
            lock.release()
        self._progress()
        # Cheap trigger ticks this step caused run here and now: a scheduler round
        # sooner than a new task (their tags are this step's output tags: due now).
        if triggered:
            for trt, tkey in triggered:
                await self._trigger_tick(trt, tkey)

    async def _in_thread(self, fn: Any, *args: Any) -> Any:
        """``fn(*args)`` in a worker thread; under a virtual clock the thread is a
        participant, so virtual time stands still while it computes."""
        import trio

        clock = self.clock
        if not clock.virtual:
            return await trio.to_thread.run_sync(fn, *args)
        assert isinstance(clock, VirtualClock)

        def run() -> Any:
            with clock.participating(handoff=True):
                return fn(*args)

        clock.reserve()
        try:
            return await trio.to_thread.run_sync(run)
        finally:
            clock.release()  # the result is taken in: time may move again

    def _check_deadline(self, rt: FlowRT, t_ns: int) -> None:
        budget = self.budget_ns[rt.index]
        if budget and self.logical_now_ns() > t_ns + budget:
            self.deadline_misses[rt.index] += 1

    def _progress(self) -> None:
        """Wake every tick waiting for a producer (nothing to do when none waits)."""
        if self._progress_waiters:
            ev = self._progress_event
            self._progress_event = type(ev)()
            ev.set()

    async def _external(self, t_ns: int, name: str) -> None:
        import trio

        await trio.sleep_until(self._trio_deadline(t_ns))
        self.on_event(tag_key(t_ns, 0), name)
        self._progress()

    async def _wake_reader(self) -> None:
        import trio

        while True:
            await trio.lowlevel.wait_readable(self._wake_r)
            try:
                os.read(self._wake_r, 4096)
            except BlockingIOError:
                continue
            while self._rt_inbox:
                self.on_event(*self._rt_inbox.popleft())
                if isinstance(self.clock, VirtualClock):
                    self.clock.release()
            self._raise_thread_error()
            if len(self.engine.raw) >= self.engine.compact_at:
                self._compact()
            self._progress()

    def wake(self) -> None:
        """Wake the trio loop from another thread (a participant began to wait)."""
        if self._wake_w >= 0:
            with contextlib.suppress(BlockingIOError, OSError):  # a full pipe wakes it too
                os.write(self._wake_w, b"w")

    def _raise_thread_error(self) -> None:
        """Re-raise, on the trio thread, what ended a realtime thread."""
        for th in self._threads:
            if th.error is not None:
                err, th.error = th.error, None
                raise err

    async def _signals(self, cancel: Any) -> None:
        import trio

        with trio.open_signal_receiver(signal.SIGINT, signal.SIGTERM) as sigs:
            async for signum in sigs:
                self.stopped_by = signal.Signals(signum).name
                cancel.cancel()
                return

    async def main(self) -> None:
        import trio

        eng = self.engine
        self._trio_ident = threading.get_ident()
        self._progress_event = trio.Event()
        self.locks = [trio.StrictFIFOLock() for _ in self.rts]
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        groups: dict[tuple[Any, ...], list[FlowRT]] = {}
        for rt in self.rts:
            clk = rt.flow.clock
            if isinstance(clk, Rate) and not rt.flow.realtime:
                groups.setdefault((clk.hz_exact, clk.phase_ns), []).append(rt)
        threads = self._threads = [_RealtimeThread(self, rt) for rt in self.realtime]
        for rt in self.rts:  # after the writer is attached: the fast step logs too
            inline = rt.latency_ns == 0 and not rt.flow.blocking and not rt.flow.realtime
            rt.live_fast = eng.plain_step(rt) if inline else None
        old_switch = sys.getswitchinterval()
        try:
            async with trio.open_nursery() as outer:
                outer.start_soon(self._wake_reader)
                outer.start_soon(self._signals, outer.cancel_scope)
                self.trio0 = trio.current_time()
                self.mono0 = self.clock.now_ns()
                self.shared.a[self.shared.ORIGIN] = self.mono0  # starts the processes
                eng.start_wall = self.clock.wall_ns()
                if threads:
                    sys.setswitchinterval(0.0005)
                self.frozen.start()  # the program, its imports, drivers
                for th in threads:
                    if isinstance(self.clock, VirtualClock):
                        self.clock.reserve()  # taken by the thread (see _RealtimeThread)
                    th.start()
                async with trio.open_nursery() as n:
                    self.nursery = n
                    for g in groups.values():
                        n.start_soon(self._clock_task, g)
                    for t, name in self.events:
                        if t < self.until_ns:  # one at or after `until` never happens
                            n.start_soon(self._external, t, name)
                    for proc in self.procs:
                        n.start_soon(proc.pump)
                for th in threads:
                    await trio.to_thread.run_sync(th.join)
                self._raise_thread_error()
                outer.cancel_scope.cancel()
        finally:
            for th in threads:
                th.stop.set()
            if self.stopped_by is not None:
                self.shared.a[self.shared.QUIT] = 1  # processes: safe action, then exit
            for proc in self.procs:
                if self.stopped_by is not None or proc.error:
                    with trio.CancelScope(shield=True):
                        await trio.to_thread.run_sync(proc.join)
            with trio.CancelScope(shield=True):
                for th in threads:
                    await trio.to_thread.run_sync(th.join)
                if self.stopped_by is not None:
                    for a in self.actuators:
                        a.safe_stop()  # type: ignore[attr-defined]
            sys.setswitchinterval(old_switch)
            self.frozen.stop()
            os.close(self._wake_r)
            os.close(self._wake_w)

    def result(self) -> RunResult:
        eng = self.engine
        eng.close_log()  # a write failure at the end is a fault of this run too
        trace = eng.trace()
        raw = sorted(eng.raw, key=lambda r: (r[R.key], r[R.flow]))  # tag order, ties by name
        trace.raw = raw
        trace.wall_starts = self.wall0
        res = RunResult(
            ir=eng.ir,
            seed=eng.seed,
            backend="trio",
            semantics=eng.semantics,
            until=eng.until,
            records=trace.records,
            streams=trace.messages,
            counts=trace.counts(),
            faults=sorted(eng.supervisor.faults, key=lambda f: (f.tag, f.source)),
            drops=eng.drops,
            stats={
                "deadline_misses": {rt.name: self.deadline_misses[rt.index] for rt in self.rts},
                "stopped_by": self.stopped_by,
            },
            keep=eng.keep,
        )
        for rt in self.rts:
            res.counts[rt.name]["late"] = eng.late_dropped[rt.index] + sum(
                1 for r in raw if r[R.flow] == rt.index and r[R.late] is not None
            )
        return res


class _RealtimeThread(threading.Thread):
    """A ``realtime = True`` flow on a dedicated high-priority thread (the shared
    :class:`~._realtime.RealtimeLoop`). It never waits for inputs: one not final at
    the tick is marked ``late``. An exception ends the thread and is re-raised by the
    run."""

    def __init__(self, live: LiveRunner, rt: FlowRT) -> None:
        super().__init__(name=f"retriever-rt-{rt.name}", daemon=True)
        self.live, self.rt = live, rt
        self.stop = threading.Event()
        self.error: BaseException | None = None
        clk = rt.flow.clock
        assert isinstance(clk, Rate)
        self.loop = RealtimeLoop(
            rt.name,
            clk,
            clock=live.clock,
            supervisor=live.engine.supervisor,
            until_ns=live.until_ns,
            max_missed=max_missed_of(rt.flow),
        )

    def run(self) -> None:
        live, rt, loop = self.live, self.rt, self.loop
        eng = live.engine

        def step(key: int, t: int) -> None:
            late = live._unfinished(rt, key)  # never waits: not final yet = late
            # the wake-up's wall clock (the loop read it) for the tick prepare() takes
            live.wall0[(rt.index, rt.ticks)] = loop.wall_start
            done = eng.run_step(rt, key, t, late)
            if done is not None:
                eng.finish(*done)
            live.tick_done(rt)
            os.write(live._wake_w, b"s")

        clock = live.clock
        try:
            if isinstance(clock, VirtualClock):
                with clock.participating():
                    self.loop.run(live.mono0, step, self.stop.is_set)
            else:
                elevate(rt.name)
                self.loop.run(live.mono0, step, self.stop.is_set)
        except BaseException as e:  # re-raised on the trio thread (see LiveRunner.main)
            self.error = e
            os.write(live._wake_w, b"x")


def _trio_clock(clock: VirtualClock) -> Any:
    """trio's clock for a live run under ``clock``: trio's time is the virtual time;
    when trio is idle and no participant thread runs, time jumps to the earliest
    deadline (trio's or a sleeping thread's) — MockClock's autojump, made aware of
    the realtime and worker threads."""
    import trio

    class VirtualTrioClock(trio.abc.Clock):
        def start_clock(self) -> None:
            pass

        def current_time(self) -> float:
            return clock.now_ns() / 1e9

        def deadline_to_sleep_time(self, deadline: float) -> float:
            target = None
            if not math.isinf(deadline):
                target = math.ceil(deadline * 1e9)
                while target / 1e9 < deadline:  # the first ns trio sees as expired
                    target += 1
                if target <= clock.now_ns():
                    return 0.0
            if clock.idle_advance(target):
                return 0.0
            # A participant runs (or nothing waits at all): block until it wakes us
            # (VirtualClock calls on_wait when one starts to wait) or I/O arrives.
            return 0.05

    return VirtualTrioClock()


def _only_error(group: BaseExceptionGroup) -> BaseException:
    """The one exception a run failed with, out of trio's nested groups (so a step's
    ``ZeroDivisionError`` reaches the caller as on the sim backend); the group itself
    when several different errors happened."""
    leaves: list[BaseException] = []

    def walk(e: BaseException) -> None:
        if isinstance(e, BaseExceptionGroup):
            for sub in e.exceptions:
                walk(sub)
        else:
            leaves.append(e)

    walk(group)
    import trio

    real = [e for e in leaves if not isinstance(e, trio.Cancelled)]
    if len(real) == 1:
        return real[0]
    return group


def run_trio(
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
    viewer: Any = None,
) -> RunResult:
    """Backend entry point for ``backend="trio"``. ``clock``: the time source
    (default :data:`~retriever.OS_CLOCK`; a :class:`~retriever.VirtualClock` runs the
    live backend in virtual time, see :func:`_trio_clock`). ``keep``: which records
    stay in memory (:class:`~retriever.RunResult`). ``viewer``: an object whose
    ``attach(engine)`` adds itself to the engine's ``taps`` (e.g.
    :class:`retriever.log.LiveViewer`); the caller closes it."""
    trio = require("trio", what="the trio backend", extra="trio")
    writer = None
    try:
        live = LiveRunner(
            pipe,
            ir,
            until=until,
            seed=seed,
            events=events,
            on_error=on_error,
            max_wait=max_wait,
            clock=clock,
            keep=keep,
            semantics=semantics,
        )
        if viewer is not None:
            if live.procs:  # its threads would exist before the fork
                raise ConfigError(
                    "run: a live viewer cannot serve a run with realtime='process' flows "
                    f"({', '.join(p.rt.name for p in live.procs)})"
                )
            viewer.attach(live.engine)
        live.start_processes()  # fork before the log writer starts its thread
        if log is not None:
            writer = open_log(
                log,
                ir,
                seed=seed,
                semantics=semantics,
                backend="trio",
                until=until,
                options=log_options,
            )
            live.engine.writer = writer
            live.engine.supervisor.add_listener(writer.fault)
        try:
            if isinstance(live.clock, VirtualClock):
                with live.clock.coordinated(on_wait=live.wake):
                    trio.run(live.main, clock=_trio_clock(live.clock))
            else:
                trio.run(live.main)
        except BaseExceptionGroup as group:
            raise _only_error(group) from None
        res = live.result()
    finally:
        if writer is not None:
            writer.close()
    res.log_path = None if log is None else str(log)
    return res
