"""The step engine every backend shares (docs/design.md §3, §5, §7).

:class:`Engine` holds one run: flows, streams, ports, the safety supervisor, the step
path (prepare → call → finish, one exception handler), the records and their log
rows. Backends (``_sim``, ``_live``, ``_rtproc``) schedule its steps; none of them
re-implements selection, resolution, publishing or recording.

The hot path keeps step records as :class:`~._records.RawStep`-layout tuples and messages as
stream columns; the :class:`StepRecord`/:class:`Message` objects of the public API are
built on first access (``RunResult.steps()``). Output hashes are computed then too: a
message value is immutable once its step returned it (numpy outputs are made read-only
to enforce it), so hashing later hashes the same bytes. Nothing here reads the wall
clock except for the informational ``wall_start``/``wall_end`` of each record.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from ._clocks import Rate, Trigger
from ._codec import decode, encode, hash_value
from ._edges import Port, Selection, Stream, make_port, port_meta
from ._errors import ConfigError, FlowError, LogError, OutputTypeError
from ._flow import Flow
from ._ir import GraphIR
from ._osclock import wall_ns as time_ns
from ._pipeline import Pipeline
from ._records import (
    MICRO_BITS,
    MICRO_MAX,
    Drop,
    Fault,
    Message,
    R,
    Raw,
    StepRecord,
    key_tag,
)
from ._result import KEEP_DEFAULT, RunResult, parse_keep
from ._runtime import StepContext, call_step, seed_flow
from ._safety import SafetySupervisor
from ._simfast import make_out_publisher, make_plain_step
from ._sync import ActionChunk, ActionChunking, PortMeta

__all__ = [
    "Engine",
    "FlowRT",
    "FrozenGc",
    "Prepared",
    "Trace",
    "builtin_event",
    "open_log",
    "step_row",
    "validate_events",
]

SEMANTICS = ("snapshot", "arrival")
ON_ERROR = ("raise", "fault")

# Records are RawStep-layout tuples (see _records). Steps run back to back, so a record's wall start
# is the previous record's wall end (the run's start for the first).


def builtin_event(sup: SafetySupervisor, key: int, name: str) -> None:
    """``estop`` latches a fault at its tag (before that tag's steps); ``safety_reset``
    clears the latch. Other events only trigger flows."""
    if name == "estop":
        sup.report(
            Fault("estop", "external", key_tag(key), "external e-stop event", time_ns()),
            from_step=False,
        )
    elif name == "safety_reset":
        sup.reset(key_tag(key))


def validate_events(ir: GraphIR, events: list[tuple[float, str]]) -> list[tuple[int, str]]:
    """Check a ``run(events=...)`` schedule; return it as (t_ns, name) pairs."""
    declared = set(ir.external_events)
    out = []
    for item in events:
        try:
            t, name = item
        except (TypeError, ValueError) as e:
            raise ConfigError(f"run: events must be (t_seconds, name) pairs, got {item!r}") from e
        if name not in declared:
            raise ConfigError(
                f"run: event {name!r} at t={t} is not an external event of pipeline "
                f"{ir.name!r}; declare it with pipe.external_event({name!r}) "
                f"(declared: {', '.join(sorted(declared))})"
            )
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
            raise ConfigError(f"run: event time must be finite seconds >= 0, got {t!r}")
        out.append((round(t * 1e9), name))
    return out


class FlowRT:
    """Run-time state of one flow in one run."""

    __slots__ = (
        "actuator",
        "checks",
        "chunk_outs",
        "ctx",
        "fast",
        "flow",
        "in_streams",
        "index",
        "inputs_cls",
        "last_out_ns",
        "latency_ns",
        "latency_rng",
        "live_fast",
        "log_full",
        "name",
        "out_stream",
        "out_streams",
        "plain",
        "plain_inputs",
        "port_names",
        "ports",
        "publish_out",
        "skipped",
        "ticks",
        "zero_latency",
    )

    def __init__(self, flow: Flow, index: int) -> None:
        self.flow = flow
        self.name = flow.name
        self.index = index
        assert flow.clock is not None
        self.latency_ns = flow.clock.latency_ns
        self.actuator = bool(flow.actuator)
        self.ports: list[Port] = []
        self.in_streams: list[Stream] = []
        self.port_names: tuple[str, ...] = ()
        self.out_streams: dict[str, Stream] = {}
        self.out_stream: Stream | None = None  # the "out" stream of single-output flows
        self.chunk_outs: set[str] = set()
        self.checks = False  # outputs go through Engine.checked (actuator, chunk edges)
        self.plain = False  # every input is a plain Latest(): the inlined fast path
        self.ticks = 0
        self.skipped = 0
        self.last_out_ns = 0
        self.log_full = flow.log_policy == "full" or flow.is_source
        self.ctx: StepContext
        self.inputs_cls: type[Any]
        self.plain_inputs: list[tuple[Stream, Any]] = []
        self.zero_latency = False
        self.fast: Callable[[int, int], None]
        self.live_fast: Callable[[int, int], None] | None = None  # set by the live backend
        self.latency_rng: Any = None
        self.publish_out: Callable[..., None]


class _LazyMeta(dict[str, PortMeta]):
    """``inp.meta``: PortMeta built for a port when first read."""

    __slots__ = ("_flags", "_rt", "_sels", "_t")

    def __init__(
        self, rt: FlowRT, sels: list[Selection], t_ns: int, flags: dict[str, Any] | None
    ) -> None:
        super().__init__()
        self._rt, self._sels, self._t, self._flags = rt, sels, t_ns, flags

    def __missing__(self, port: str) -> PortMeta:
        rt = self._rt
        try:
            i = rt.port_names.index(port)
        except ValueError:
            raise KeyError(f"no input port {port!r}; ports: {', '.join(rt.port_names)}") from None
        f = (self._flags or {}).get(port, {})
        m = port_meta(rt.in_streams[i], self._sels[i], self._t, **f)
        self[port] = m
        return m

    def __iter__(self) -> Any:
        return iter(self._rt.port_names)

    def __len__(self) -> int:
        return len(self._rt.port_names)

    def __contains__(self, port: object) -> bool:
        return port in self._rt.port_names

    def keys(self) -> Any:
        return list(self._rt.port_names)

    def items(self) -> Any:
        return [(p, self[p]) for p in self._rt.port_names]

    def values(self) -> Any:
        return [self[p] for p in self._rt.port_names]


def _rec_order(r: Raw) -> tuple[int, int]:
    return (r[R.key], r[R.flow])


def step_row(
    rt: FlowRT,
    r: Raw,
    wall_start: int,
    ids: list[str] | None = None,
    hashes: list[str] | None = None,
) -> tuple[Any, ...]:
    """The one codec from the engine's :class:`RawStep` to a log row (``StepRow``
    layout; ``StepRecord.from_row`` makes the public record of it). ``ids`` and
    ``hashes`` of the outputs when the caller has them (the log writer hashes from the
    encoded values); otherwise computed here."""
    if ids is None:
        outs = r[R.outs]
        if outs is None:
            pairs: Any = ()
        elif type(outs) is int:
            pairs = ((rt.out_stream, outs),)
        else:
            pairs = outs
        ids = [s.id(i) for s, i in pairs]
        hashes = [hash_value(s.values[i]) for s, i in pairs]
    consumed: dict[str, list[str]] = {}
    for name, stream, sel in zip(rt.port_names, rt.in_streams, r[R.sels], strict=True):
        if type(sel) is int and stream.msg_ids is None:  # the common case, inlined
            consumed[name] = [f"{stream.prefix}{sel}"]
        else:
            consumed[name] = stream.ids(sel)
    key = r[R.key]
    return (
        rt.name,
        r[R.tick],
        (key >> MICRO_BITS, key & MICRO_MAX),
        consumed,
        ids,
        hashes,
        r[R.skipped],
        list(r[R.late]) if r[R.late] else [],
        wall_start,
        r[R.wall_end],
        list(r[R.events]) if r[R.events] else [],
        r[R.detail],
    )


class Prepared:
    """A step whose inputs are resolved and committed, ready to call."""

    __slots__ = ("detail", "flags", "key", "late", "rt", "sels", "t_ns", "tick", "values")

    def __init__(
        self,
        rt: FlowRT,
        tick: int,
        key: int,
        t_ns: int,
        sels: list[Selection],
        values: list[Any],
        detail: dict[str, Any] | None,
        flags: dict[str, Any] | None,
        late: frozenset[str],
    ) -> None:
        self.rt, self.tick, self.key, self.t_ns = rt, tick, key, t_ns
        self.sels, self.values, self.detail, self.flags, self.late = (
            sels,
            values,
            detail,
            flags,
            late,
        )


class Trace:
    """The raw trace of a run and its materialization into public records."""

    def __init__(
        self,
        rts: list[FlowRT],
        raw: list[Raw],
        streams: dict[str, Stream],
        start_wall: int,
        keep_n: int | None = None,
    ) -> None:
        self.start_wall = start_wall  # wall end of the record before raw[0]
        self.wall_starts: dict[tuple[int, int], int] | None = None  # live: measured
        self.rts = rts
        self.raw = raw
        self.streams = streams
        self.keep_n = keep_n  # run(keep=...): None all, 0 none, N the last N

    def record(self, r: Raw, wall_start: int) -> StepRecord:
        return StepRecord.from_row(step_row(self.rts[r[R.flow]], r, wall_start))

    def records(self) -> list[StepRecord]:
        """Public records in (tag, flow name) order — the last ``keep_n`` of them when
        the run kept only those; a record's wall start is the end of the step executed
        before it (or measured, in live runs)."""
        out: list[StepRecord] = []
        if self.keep_n == 0:
            return out
        w0 = self.start_wall
        starts = self.wall_starts
        if starts is None:  # execution order: derive each step's wall start
            w_start = {}
            for r in self.raw:
                w_start[(r[R.flow], r[R.tick])] = w0
                w0 = r[R.wall_end]
            starts = w_start
        ordered = sorted(self.raw, key=_rec_order)
        if self.keep_n is not None:
            ordered = ordered[-self.keep_n :]
        for r in ordered:
            out.append(self.record(r, starts.get((r[R.flow], r[R.tick]), r[R.wall_end])))
        return out

    def messages(self) -> dict[str, list[Message]]:
        return {n: [s.message(i) for i in range(len(s))] for n, s in self.streams.items()}

    def counts(self) -> dict[str, dict[str, int]]:
        return {
            rt.name: {"steps": rt.ticks, "skipped": rt.skipped, "late": 0, "faults": 0}
            for rt in self.rts
        }


class FrozenGc:
    """The cyclic garbage collector kept off a run's program, one rule for every
    backend. Python's GC stops every thread while a full collection walks the heap:
    tens of ms for a program with its imports and drivers, and more as the trace grows
    (quadratic in run length), while a realtime thread's tick waits. ``start`` moves
    what exists to the permanent generation (``gc.freeze`` splices lists: O(1)), and
    ``refreeze`` — every ``EVERY`` new records, by :meth:`tick` or the backend's own
    count — what the run made since, after a collection of the young generations (so
    their cyclic garbage is not frozen); ``stop`` unfreezes. Frozen objects are still
    freed by reference counting; cycles among them wait for the end of the run. It
    decides nothing in a trace."""

    EVERY = 20_000

    def __init__(self) -> None:
        self.unfrozen = 0

    def start(self) -> None:
        gc.freeze()
        self.unfrozen = 0

    def tick(self) -> None:
        """One more record."""
        self.unfrozen += 1
        if self.unfrozen >= self.EVERY:
            self.refreeze()

    def refreeze(self) -> None:
        gc.collect(1)
        gc.freeze()
        self.unfrozen = 0

    @staticmethod
    def stop() -> None:
        gc.unfreeze()


class Engine:
    """The step engine every backend shares: one run of a compiled pipeline.

    It owns the run's flows, streams and ports, the safety supervisor, the step path
    (:meth:`prepare` → :meth:`execute` → :meth:`finish`, guarded by
    :meth:`step_failed`; :meth:`run_step` is prepare + execute in one), the records
    (:class:`~._records.RawStep`) and their logging. It knows no scheduler: a backend
    decides when each flow's ticks happen and learns of emitted events through
    ``on_event(key, name)``. ``wall_start``: how the backend measures a record's wall
    start (default: steps run back to back, so it is the previous record's end).
    """

    def __init__(
        self,
        pipe: Pipeline,
        ir: GraphIR,
        *,
        until: float,
        seed: int = 0,
        semantics: str = "snapshot",
        on_error: str = "raise",
        writer: Any = None,
        on_event: Callable[[int, str], None],
        wall_start: Callable[[Raw], int] | None = None,
        keep: str = KEEP_DEFAULT,
    ) -> None:
        self.keep = keep
        self.keep_n = parse_keep(keep)
        if (
            isinstance(until, bool)
            or not isinstance(until, (int, float))
            or not math.isfinite(until)
        ):
            raise ConfigError(f"run: until must be finite seconds, got {until!r}")
        if until < 0:
            raise ConfigError(f"run: until must be >= 0 s, got {until!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"run: seed must be an integer, got {seed!r}")
        if semantics not in SEMANTICS:
            raise ConfigError(
                f"run: semantics must be one of {', '.join(SEMANTICS)}, got {semantics!r}"
            )
        if on_error not in ON_ERROR:
            raise ConfigError(
                f"run: on_error must be one of {', '.join(ON_ERROR)}, got {on_error!r}"
            )
        self.pipe = pipe
        self.ir = ir
        self.until = float(until)
        self.until_ns = round(until * 1e9)
        self.seed = seed
        self.semantics = semantics
        self.arrival = semantics == "arrival"
        self.on_error = on_error
        self.writer = writer
        self._log_bound: Any = None  # the writer given this run's layout (_log_bind)
        #: the writer whose ``record_next`` takes this run's next scalar or empty record
        #: (set by :meth:`_log_step` once a record is logged with steps back to back)
        self.log_next: Any = None
        self.emit_event = on_event
        self._measured_wall_start = wall_start
        self.supervisor = SafetySupervisor()
        self.raw: list[Raw] = []
        self.drops: list[Drop] = []
        self.streams: dict[str, Stream] = {}
        # stream name -> slot rings of realtime processes reading it (see _rtproc)
        self.taps: dict[str, list[Any]] = {}
        self.start_wall = time_ns()
        self._build()
        self._init_keep()

    # -- setup ----------------------------------------------------------------------
    def _build(self) -> None:
        flows = sorted(self.pipe.flows, key=lambda f: f.name)
        self.rt_list = [FlowRT(f, i) for i, f in enumerate(flows)]
        self.rts = {rt.name: rt for rt in self.rt_list}
        for f in flows:
            rt = self.rts[f.name]
            for out in f.outputs:
                s = Stream(f"{f.name}.{out}")
                self.streams[s.name] = s
                rt.out_streams[out] = s
            if tuple(f.outputs) == ("out",):
                rt.out_stream = rt.out_streams["out"]
        for e in self.pipe.edges:
            rt = self.rts[e.consumer.name]
            rt.ports.append(make_port(e.port, e.where, e.sync, e.producer.name))
            rt.in_streams.append(self.streams[e.stream])
            if isinstance(e.sync, ActionChunking):
                self.rts[e.producer.name].chunk_outs.add(e.output)
        for rt in self.rt_list:
            rt.port_names = tuple(p.name for p in rt.ports)
            rt.ctx = StepContext(rt.flow, list(rt.port_names))
            rt.inputs_cls = rt.ctx.inputs_cls
            rt.plain = all(p.plain_latest for p in rt.ports) and not self.arrival
            rt.checks = rt.actuator or bool(rt.chunk_outs)  # outputs need Engine.checked
            if rt.out_stream is not None:
                rt.publish_out = make_out_publisher(rt, self)
            # Rate ticks are at microstep 0, so their outputs at m = 1 cannot overflow.
            rt.zero_latency = (
                rt.latency_ns == 0 and not self.arrival and isinstance(rt.flow.clock, Rate)
            )
            rt.plain_inputs = [
                (s, getattr(p.policy, "default", None))
                for p, s in zip(rt.ports, rt.in_streams, strict=True)
            ]
        #: event name -> the flows it triggers
        self.subs: dict[str, list[FlowRT]] = {}
        for rt in self.rt_list:
            clk = rt.flow.clock
            if isinstance(clk, Trigger):
                self.subs.setdefault(clk.event, []).append(rt)
        for rt in self.rt_list:  # flows with a safe action are actuators (docs/design.md §6)
            if callable(getattr(rt.flow, "safe_stop", None)):
                self.supervisor.register_actuator(rt.flow)  # type: ignore[arg-type]
            rt.ctx.report = self._fault_reporter(rt)

    def start(self, flows: list[FlowRT] | None = None) -> None:
        """Seed and reset every flow (before the first step); ``flows``: only these
        (a dora node runs a subset of the program's flows, docs/dora.md), and only
        their reads hold messages back from :meth:`compact`."""
        for rt in self.rt_list if flows is None else flows:
            rt.latency_rng = seed_flow(rt.flow, self.seed)
            rt.flow.reset()
        if flows is not None:  # the others step elsewhere: what they read is not kept here
            local = {rt.index for rt in flows}
            for readers in self._readers.values():
                readers[:] = [(f, k) for f, k in readers if f in local]
            self._outputs_here = sum(len(rt.out_streams) for rt in flows)
        self.start_wall = time_ns()

    def step_fn(self, rt: FlowRT) -> Callable[[int, int], None]:
        """The function that runs one tick ``(key, t_ns)`` of ``rt`` in this thread:
        the generated plain step (:mod:`._simfast`) or the generic path."""
        return self.plain_step(rt) or self._generic(rt)

    # -- the step path ----------------------------------------------------------------
    def out_key(self, rt: FlowRT, key: int, t_ns: int) -> int:
        """The tag of the outputs of ``rt``'s step at ``key`` (docs/design.md §3)."""
        if rt.zero_latency:  # a Rate tick is at microstep 0: m + 1 cannot overflow
            return key + 1
        if self.arrival:
            return key
        lat = rt.latency_ns
        if lat is None:  # "asap": modelled duration, never before the previous output
            d = max(1, round(float(rt.flow.latency_model(rt.latency_rng)) * 1e9))
            out_t = max(t_ns + d, rt.last_out_ns)
            rt.last_out_ns = out_t
            return out_t << MICRO_BITS
        if lat > 0:
            return (t_ns + lat) << MICRO_BITS
        if (key & MICRO_MAX) == MICRO_MAX:
            raise FlowError(f"flow {rt.name}: microstep overflow at t={t_ns} ns (event storm)")
        return key + 1

    def step_failed(
        self,
        rt: FlowRT,
        tick: int,
        key: int,
        e: Exception,
        sels: tuple[Selection, ...],
        detail: dict[str, Any] | None,
    ) -> None:
        """The one handler of an exception from a step's call, on every backend.

        A broken step contract (:class:`FlowError`: an undeclared output or event, a
        wrong return type) is a programming error: raised, whatever ``on_error`` says.
        Any other exception is raised with ``on_error="raise"``; with ``"fault"`` it
        latches a ``flow_error`` fault and the tick is recorded as skipped ("error").
        Raised exceptions carry a note naming the flow, the tag and the tick."""
        if self.on_error == "raise" or isinstance(e, FlowError):
            e.add_note(f"in step of flow {rt.name!r} at tag {key_tag(key)} (tick {tick})")
            raise e
        self.supervisor.report(
            Fault("flow_error", rt.name, key_tag(key), f"{type(e).__name__}: {e}", time_ns())
        )
        self._skip(rt, tick, key, "error", sels, detail)

    @staticmethod
    def _not_a_chunk(rt: FlowRT, out: str, value: Any) -> None:
        raise OutputTypeError(
            f"flow {rt.name}: output {out!r} feeds an ActionChunking edge but step returned "
            f"{type(value).__name__}; return retriever.ActionChunk(t0, dt, actions)"
        )

    def _fault_reporter(self, rt: FlowRT) -> Callable[[str, str], None]:
        def report(kind: str, cause: str) -> None:
            tag = (round(rt.flow.now * 1e9), 0)
            self.supervisor.report(Fault(kind, rt.name, tag, cause, time_ns()))

        return report

    def _generic(self, rt: FlowRT) -> Callable[[int, int], None]:
        def step(key: int, t_ns: int) -> None:
            self._step(rt, key, t_ns)

        return step

    def _step(self, rt: FlowRT, key: int, t_ns: int) -> None:
        done = self.run_step(rt, key, t_ns)
        if done is not None:
            self.finish(*done)

    def prepare(
        self, rt: FlowRT, key: int, t_ns: int, late: frozenset[str] = frozenset()
    ) -> Prepared | None:
        """Resolve every input of ``rt`` at tag ``key``; record a skipped step and
        return None when the step must not run. ``late``: ports a live backend stopped
        waiting for (recorded, and set in ``meta.late``)."""
        tick = rt.ticks
        rt.ticks = tick + 1
        sup = self.supervisor
        if rt.actuator and sup.stop_key <= key:
            self._skip(rt, tick, key, "safety_latched", (None,) * len(rt.ports), None, late)
            return None
        sels: list[Selection] = []
        values: list[Any] = []
        detail: dict[str, Any] | None = None
        flags: dict[str, Any] | None = None
        skip = None
        commits: list[tuple[Port, Any]] = []
        drops: list[tuple[Port, Stream, range]] = []
        for port, stream in zip(rt.ports, rt.in_streams, strict=True):
            r = port.take(stream, key, t_ns)
            if r.commit is not None:
                commits.append((port, r.commit))
            dropped = r.dropped
            if dropped:
                drops.append((port, stream, dropped))
            sels.append(r.sel)
            values.append(r.value)
            name = port.name
            if r.detail is not None:
                if detail is None:
                    detail = {}
                detail.setdefault(port.detail_key, {})[name] = r.detail
            if r.stale or dropped or name in late:
                if flags is None:
                    flags = {}
                flags[name] = {
                    "stale": r.stale,
                    "dropped": len(dropped or ()),
                    "late": name in late,
                }
            if r.action is not None and skip is None:
                if r.action == "fault":
                    sup.report(Fault(port.fault_kind, port.where, key_tag(key), r.cause, time_ns()))
                    skip = f"fault:{name}"
                elif r.action == "wait":
                    skip = f"waiting:{name}"
                else:
                    skip = f"stale:{name}"
        if skip is None and rt.actuator and sup.stop_key <= key:
            skip = "safety_latched"
        if skip is not None:
            # A skipped step consumes nothing from a Queue: its backlog survives.
            kept = tuple(
                None if p.keeps_backlog else s for p, s in zip(rt.ports, sels, strict=True)
            )
            self._skip(rt, tick, key, skip, kept, detail, late)
            return None
        for port, stream, gone in drops:
            self._drop(port, stream, key, gone)
        for port, commit in commits:
            port.apply(commit)
        return Prepared(rt, tick, key, t_ns, sels, values, detail, flags, late)

    def skip_tick(self, rt: FlowRT, key: int, why: str) -> None:
        """Record ``rt``'s tick at ``key`` as not run, for a reason the backend decided
        (e.g. ``"overrun"``: a live run ended while the tick waited for the flow's
        previous step)."""
        tick = rt.ticks
        rt.ticks = tick + 1
        self._skip(rt, tick, key, why, (None,) * len(rt.ports), None)

    def run_step(
        self, rt: FlowRT, key: int, t_ns: int, late: frozenset[str] = frozenset()
    ) -> tuple[Prepared, list[tuple[str, Any]], list[str]] | None:
        """:meth:`prepare` and :meth:`execute` in this thread, guarded by
        :meth:`step_failed`: the prepared step, its outputs and events, for the caller
        to publish (:meth:`finish`) — or None when the step was skipped or failed (its
        record is made)."""
        prep = self.prepare(rt, key, t_ns, late)
        if prep is None:
            return None
        try:
            outs, events = self.execute(prep)
        except Exception as e:
            self.step_failed(rt, prep.tick, key, e, tuple(prep.sels), prep.detail)
            return None
        return prep, outs, events

    @staticmethod
    def execute(prep: Prepared) -> tuple[list[tuple[str, Any]], list[str]]:
        """Call the step (touches only the flow: safe in a worker thread)."""
        rt = prep.rt
        src = (_LazyMeta, rt, prep.sels, prep.t_ns, prep.flags)
        return call_step(rt.ctx, prep.values, src, prep.t_ns, prep.tick)

    def finish(
        self,
        prep: Prepared,
        outs: list[tuple[str, Any]],
        events: list[str],
        out_key: int | None = None,
    ) -> None:
        """Publish a step's outputs and events and record it. ``out_key``: the output
        tag when the backend measured it (``"asap"`` in live runs)."""
        rt = prep.rt
        if rt.out_stream is not None:  # the single output "out"
            self.publish_out(
                rt,
                prep.tick,
                prep.key,
                prep.t_ns,
                tuple(prep.sels),
                outs[0][1] if outs else None,
                events or None,
                prep.detail,
                tuple(sorted(prep.late)) or None,
                out_key,
            )
            return
        self.publish(
            prep.rt,
            prep.tick,
            prep.key,
            prep.t_ns,
            tuple(prep.sels),
            outs,
            events or None,
            prep.detail,
            tuple(sorted(prep.late)) or None,
            out_key,
        )

    def publish(
        self,
        rt: FlowRT,
        tick: int,
        key: int,
        t_ns: int,
        sels: tuple[Selection, ...],
        outs: Any,
        events: list[str] | None,
        detail: dict[str, Any] | None = None,
        late: tuple[str, ...] | None = None,
        out_key: int | None = None,
    ) -> None:
        """The publish-and-record step of a multi-output flow on every path (generic,
        live, realtime thread; a generated step inlines it: ``_simfast``): check and
        append each output (:meth:`checked`), emit the events at the output tag,
        append the :class:`RawStep` and log it."""
        out_rec: Any = None
        if outs or events:
            if out_key is None:
                out_key = self.out_key(rt, key, t_ns)
            pairs = []
            for out, value in outs:
                tv = type(value)
                if tv is np.ndarray and not rt.checks:
                    value.flags.writeable = False  # outputs are immutable (see module doc)
                elif tv not in _PLAIN or rt.checks:
                    value = self.checked(rt, out, value, key, tick)
                    if value is _DROPPED:
                        continue
                stream = rt.out_streams[out]
                pairs.append((stream, stream.append(out_key, t_ns, value)))
                if self.taps:
                    self.tap(stream, pairs[-1][1])
            if pairs:
                out_rec = pairs[0][1] if rt.out_stream is not None else tuple(pairs)
            for ev in events or ():
                self.emit_event(out_key, ev)
        rec = (rt.index, tick, key, None, sels, out_rec, events, detail, time_ns(), late)
        self.raw.append(rec)
        if self.writer is not None:
            self._log_step(rec)

    def publish_out(
        self,
        rt: FlowRT,
        tick: int,
        key: int,
        t_ns: int,
        sels: tuple[Selection, ...],
        value: Any,
        events: list[str] | None,
        detail: dict[str, Any] | None = None,
        late: tuple[str, ...] | None = None,
        out_key: int | None = None,
    ) -> None:
        """:meth:`publish` for a flow whose one output is ``"out"`` (``value`` None: no
        output): the code the generated steps inline (``_simfast._PUBLISH``), compiled
        once per flow with its stream's columns bound."""
        rt.publish_out(tick, key, t_ns, sels, value, events, detail, late, out_key)

    def checked(self, rt: FlowRT, out: str, value: Any, key: int, tick: int) -> Any:
        """An output value as it is published, or ``_DROPPED``.

        - numpy arrays are made read-only; registered messages (frozen dataclasses)
          get read-only array fields;
        - containers (lists, dicts, tuples of non-scalars) are published as a private
          deep copy (through the log codec), so a flow that keeps mutating what it
          returned cannot change what consumers, the trace or replay saw;
        - a value the codec cannot represent (a set, an arbitrary object) is an
          :class:`OutputTypeError` naming the flow and the output, at the step;
        - an ``ActionChunking`` edge needs an :class:`ActionChunk`;
        - an actuator flow's non-finite numeric command is never published: it latches
          a ``"command"`` fault at the step's tag (docs/design.md §6).
        """
        try:
            return self._checked(rt, out, value, key)
        except FlowError as e:  # a broken contract: raised, with the step's note
            e.add_note(f"in step of flow {rt.name!r} at tag {key_tag(key)} (tick {tick})")
            raise

    def _checked(self, rt: FlowRT, out: str, value: Any, key: int) -> Any:
        if out in rt.chunk_outs and not isinstance(value, ActionChunk):
            self._not_a_chunk(rt, out, value)
        if rt.actuator and not _finite(value):
            self.supervisor.report(
                Fault(
                    "command",
                    rt.name,
                    key_tag(key),
                    f"flow {rt.name}: output {out!r} holds NaN or inf; not sent",
                    time_ns(),
                )
            )
            return _DROPPED
        tv = type(value)
        if tv is np.ndarray:
            value.flags.writeable = False
            return value
        if tv in _PLAIN or isinstance(value, np.generic):
            return value
        if tv is tuple and all(type(v) in _PLAIN for v in value):
            return value
        params = getattr(tv, "__dataclass_params__", None)
        if params is not None and params.frozen:
            for f in dataclasses.fields(value):
                v = getattr(value, f.name)
                if type(v) is np.ndarray:
                    v.flags.writeable = False
            try:
                encode(value)  # a registered message type (else a clear error here)
            except TypeError as e:
                raise OutputTypeError(f"flow {rt.name}: output {out!r}: {e}") from e
            return value
        try:
            return decode(encode(value))
        except TypeError as e:
            raise OutputTypeError(f"flow {rt.name}: output {out!r}: {e}") from e

    def _skip(
        self,
        rt: FlowRT,
        tick: int,
        key: int,
        why: str,
        sels: tuple[Selection, ...],
        detail: dict[str, Any] | None,
        late: frozenset[str] = frozenset(),
    ) -> None:
        rt.skipped += 1
        rec = (
            rt.index,
            tick,
            key,
            why,
            sels,
            None,
            None,
            detail,
            time_ns(),
            tuple(sorted(late)) or None,
        )
        self.raw.append(rec)
        if self.writer is not None:
            self._log_step(rec)

    def _drop(self, port: Port, stream: Stream, key: int, gone: range) -> None:
        d = Drop(port.where, key_tag(key), len(gone), port.policy.overflow, tuple(stream.ids(gone)))
        self.drops.append(d)
        if self.writer is not None:
            self.writer.drop(d)

    def tap(self, stream: Stream, i: int) -> None:
        """Hand message ``i`` of ``stream`` to its taps: ``write(i, key, t_ns, value)``
        with the (immutable) value itself, so a tap encodes only what it needs, on
        its own time (a realtime process's slot ring, a live viewer's queue)."""
        taps = self.taps.get(stream.name)
        if taps:
            value = stream.values[i]
            for tap in taps:
                tap.write(i, stream.keys[i], stream.ts[i], value)

    def plain_step(self, rt: FlowRT) -> Callable[[int, int], None] | None:
        """The generated step function of a plain flow (:mod:`._simfast`: select and
        call; it publishes, records and logs through :meth:`publish`); None for other
        flows."""
        if not rt.plain:
            return None
        return make_plain_step(rt, self, _LazyMeta)

    def _wall_start(self) -> int:
        """Wall start of the record just appended: measured by the backend, or (steps
        run back to back) the end of the one before it."""
        raw = self.raw
        if self._measured_wall_start is not None:
            return self._measured_wall_start(raw[-1])
        return raw[-2][R.wall_end] if len(raw) > 1 else self.start_wall

    def _log_step(self, rec: Raw) -> None:
        """Log the record just appended and the messages it output (the values are
        encoded here, once, for the log and for their hashes; the writer thread does
        the rest: docs/log-format.md, version 2)."""
        w = self.writer
        if self._log_bound is not w:
            self._log_bind(w)
        outs = rec[5]  # R.outs (R.flow 0, R.wall_end 8: constants on this hot path)
        values: tuple[bytes | None, ...] = ()
        if outs is not None:
            rt = self.rt_list[rec[0]]
            if type(outs) is int:
                assert rt.out_stream is not None
                if type(rt.out_stream.values[outs]) in _SCALAR_PACK:
                    values = w.SCALAR  # the writer takes a scalar from the stream
                else:
                    values = (_encode(rt, rt.out_stream, outs),)
            else:
                values = tuple(_encode(rt, s, i) for s, i in outs)
        if self._measured_wall_start is None:  # _wall_start(), inlined
            raw = self.raw
            ws = raw[-2][8] if len(raw) > 1 else self.start_wall
        else:
            ws = self._measured_wall_start(rec)
        try:
            w.record(rec, ws, values)
        except LogError as e:
            self._log_failed(w, rec[2], e)
            return
        if self._measured_wall_start is None:
            self.log_next = w  # what record_next needs holds from here on (_PUBLISH)

    def write_step(self, rec: Raw) -> None:
        """Log a record, not its messages (the caller logged them): the one just
        appended, or (a backend that measures wall starts) any, later."""
        w = self.writer
        if self._log_bound is not w:
            self._log_bind(w)
        hook = self._measured_wall_start
        try:
            w.record(rec, self._wall_start() if hook is None else hook(rec), None)
        except LogError as e:
            self._log_failed(w, rec[2], e)

    def log_message(self, stream: Stream, i: int, wall_ns: int, *, full: bool) -> None:
        """Log message ``i`` of ``stream`` apart from the record of the step that output
        it (a realtime process's outputs; :meth:`write_step` logs the record after);
        a write failure is the run's ``log`` fault, as in :meth:`_log_step`."""
        w = self.writer
        if w is None:
            return
        try:
            w.message(stream.message(i), wall_ns, full=full)
        except LogError as e:
            self._log_failed(w, stream.keys[i], e)

    def close_log(self) -> None:
        """Close the run's log: what is queued, the summary, the footer. A failure (a
        disk that filled up at the end) is the run's ``log`` fault at its last record's
        tag, like one during the run; the file then reads like a crashed log
        (``retriever log recover`` completes it)."""
        w = self.writer
        if w is None:
            return
        try:
            w.close()
        except LogError as e:
            self._log_failed(w, self.raw[-1][R.key] if self.raw else 0, e)

    def _log_failed(self, w: Any, key: int, e: LogError) -> None:
        """The log cannot be written (a full disk, an I/O error): a ``log`` safety fault
        at tag key ``key`` (the record or message being logged; the actuators' safe
        action runs), and the run goes on without a log. The file holds everything up
        to the last complete chunk."""
        cause = w.take_error() or e
        self.writer = self.log_next = None
        self.supervisor.report(
            Fault("log", "log", key_tag(key), f"writing the log failed: {cause}", time_ns()),
            from_step=False,
        )

    def _log_bind(self, writer: Any) -> None:
        """Give the log writer this run's layout (streams and flows by index)."""
        streams = sorted(self.streams.values(), key=lambda s: s.name)
        writer.bind(
            streams,
            [
                (rt.name, rt.port_names, rt.in_streams, rt.out_stream, rt.log_full)
                for rt in self.rt_list
            ],
        )
        self._log_bound = writer
        self.log_next = None  # a writer bound anew is first given a record with record()

    # -- records kept in memory (run(keep=...), docs/design.md §7) ---------------------
    #: records between compactions of a run that does not keep everything (at most)
    COMPACT = 10_000
    #: ... and fewer when the messages a window frees are large: a window's freed
    #: values aim at this many bytes (array ``nbytes``), with at least ``COMPACT_MIN``
    #: records per window
    COMPACT_BYTES = 64 << 20
    COMPACT_MIN = 256
    #: records kept past the last N of ``keep="last:N"`` (and always): tag order may
    #: differ a little from execution order, and the log writer may still read them
    TAIL = 1024

    def _init_keep(self) -> None:
        """State of :meth:`compact`: how far each port has read each stream, how far
        each stream is freed, the records dropped so far."""
        n = self.keep_n
        self.tail = 0 if n is None else n + self.TAIL
        #: a backend calls :meth:`compact` once ``len(raw)`` reaches this
        # the first window is short: its freed bytes size the next ones (_window)
        self.window = self.COMPACT_MIN
        self.compact_at = sys.maxsize if n is None else self.tail + self.window
        self.raw_dropped = 0  # records dropped from the front of ``raw``
        self.late_dropped = [0] * len(self.rt_list)  # of those, with late inputs
        #: per flow, per port: the lowest stream index any later step of it may read
        self._read_lo = [[0] * len(rt.ports) for rt in self.rt_list]
        self._ticks_seen = [0] * len(self.rt_list)
        self._freed = {name: 0 for name in self.streams}  # stream -> slots freed
        self._outputs_here = len(self.streams)  # streams records here output (start)
        self._readers: dict[str, list[tuple[int, int]]] = {name: [] for name in self.streams}
        for rt in self.rt_list:
            for i, s in enumerate(rt.in_streams):
                self._readers[s.name].append((rt.index, i))

    def compact(
        self, *, wait_writer: bool = False, hold: dict[str, int] | None = None
    ) -> list[Raw]:
        """Drop the records a ``keep="none"``/``"last:N"`` run no longer keeps and free
        the messages no step can read again; return the dropped records (a backend
        forgets what it keeps per record). Counts stay exact (they live on the flows).

        A message is freed (its value, tag and time replaced by None/-1, in place: the
        stream index of every later message is its seq) once it is older than (a) what
        each reader port last consumed — a port's selections never move back, for every
        sync policy — (b) every output of a record still in memory, which the log writer
        may not have written yet (the queue's depth bounds how many) or which ``last:N``
        keeps, (c) the stream's newest message, and (d) the message at index
        ``hold[stream]`` (what a backend needs beyond the records, if anything).

        ``wait_writer`` (the sim: virtual time can wait): when the log writer is more
        than a window (:meth:`_window`) of records behind, wait until it has written
        everything, so its queue does not hold the run's records instead."""
        raw = self.raw
        n = len(raw)
        tail = self.tail
        if self.writer is not None:
            depth = self.writer.statistics()["queue_depth"]
            if wait_writer and depth > self.window:
                self.writer.flush()
                depth = self.writer.statistics()["queue_depth"]
            tail = max(tail, depth + self.TAIL)
        cut = max(0, n - tail)
        self._advance_readers(n)
        dropped = raw[:cut]
        if cut:
            del raw[:cut]
            self.raw_dropped += cut
            self.start_wall = dropped[-1][R.wall_end]
            late = self.late_dropped
            for r in dropped:
                if r[R.late] is not None:
                    late[r[R.flow]] += 1
        # messages are freed with no record dropped too (a node of slow flows that
        # reads fast streams: docs/dora.md)
        freed = self._free_streams(hold or {})
        if cut:
            self.window = self._window(freed, cut)
        self.compact_at = len(raw) + self.window
        return dropped

    @property
    def messages_freed(self) -> int:
        """How many messages :meth:`compact` has freed so far, over every stream."""
        return sum(self._freed.values())

    def _window(self, freed_bytes: int, records: int) -> int:
        """Records until the next compaction: :attr:`COMPACT`, or fewer so that a
        window of records like the last one frees about :attr:`COMPACT_BYTES` (a camera's
        frames would otherwise stay in memory for up to 10 000 records)."""
        if freed_bytes <= 0:
            return self.COMPACT
        per_record = freed_bytes / max(records, 1)
        return max(self.COMPACT_MIN, min(self.COMPACT, int(self.COMPACT_BYTES / per_record)))

    def _advance_readers(self, n: int) -> None:
        """Raise each port's read mark to the lowest index of the newest selection of
        its flow (scanning back from the newest record until every flow that ticked
        since the last compaction is found; a port whose newest step selected nothing
        keeps its mark)."""
        raw, rts, lo = self.raw, self.rt_list, self._read_lo
        missing = {rt.index for rt in rts if rt.ticks != self._ticks_seen[rt.index] and rt.ports}
        for rt in rts:
            self._ticks_seen[rt.index] = rt.ticks
        i = n
        while missing and i > 0:
            i -= 1
            r = raw[i]
            f = r[R.flow]
            if f not in missing:
                continue
            missing.discard(f)
            marks = lo[f]
            for k, sel in enumerate(r[R.sels]):
                if sel is None:
                    continue
                low: int | None
                if type(sel) is int:
                    low = sel
                elif type(sel) is range:
                    low = sel.start if len(sel) else None
                else:
                    low = min(sel, default=None)
                if low is not None and low > marks[k]:
                    marks[k] = low

    def _free_streams(self, hold: dict[str, int]) -> int:
        """Free what no step can read again, and below ``hold[stream]`` (the index
        of the oldest message the backend needs kept); the bytes of the arrays freed."""
        held: dict[str, int] = {}  # stream -> lowest output index of a record in memory
        want = self._outputs_here
        for r in self.raw:
            outs = r[R.outs]
            if outs is None:
                continue
            pairs = ((self.rt_list[r[R.flow]].out_stream, outs),) if type(outs) is int else outs
            for s, i in pairs:
                if s.name not in held:
                    held[s.name] = i
            if len(held) == want:
                break
        lo = self._read_lo
        freed = 0
        for name, s in self.streams.items():
            top = len(s) - 1
            top = min(top, held.get(name, top), hold.get(name, top))
            for f, k in self._readers[name]:
                top = min(top, lo[f][k])
            a = self._freed[name]
            if top > a:
                freed += sum(v.nbytes for v in s.values[a:top] if type(v) is np.ndarray)
                s.values[a:top] = [None] * (top - a)
                s.keys[a:top] = [-1] * (top - a)
                s.ts[a:top] = [-1] * (top - a)
                self._freed[name] = top
        return freed

    def trace(self) -> Trace:
        return Trace(self.rt_list, self.raw, self.streams, self.start_wall, self.keep_n)

    def result(self, backend: str = "sim") -> RunResult:
        if self.writer is not None:  # a write error now is a fault of this run too
            self.close_log()
        trace = self.trace()
        return RunResult(
            ir=self.ir,
            seed=self.seed,
            backend=backend,
            semantics=self.semantics,
            until=self.until,
            records=trace.records,
            streams=trace.messages,
            counts=trace.counts(),
            faults=sorted(self.supervisor.faults, key=lambda f: (f.tag, f.source)),
            drops=self.drops,
            keep=self.keep,
        )


#: Output types published as they are (immutable scalars).
_PLAIN = frozenset({int, float, str, bool, bytes, type(None)})
#: ``Engine.checked``'s answer for an output that must not be published.
_DROPPED = object()


def _finite(value: Any) -> bool:
    """Whether a command holds no NaN or inf (non-numeric values pass)."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, np.ndarray | np.generic) and value.dtype.kind in "fc":
        return bool(np.isfinite(value).all())
    if isinstance(value, list | tuple) and value and all(isinstance(v, float) for v in value):
        return all(math.isfinite(v) for v in value)
    return True


#: Scalars the log writer takes from a stream as they are (``LogWriter.SCALAR``).
_SCALAR_PACK = frozenset({int, float, str, bool, type(None)})


def _encode(rt: FlowRT, stream: Stream, i: int) -> bytes | None:
    """The codec bytes of output ``i`` of ``stream`` for the log and its hash; None for
    an array logged as its ID only (an array's hash does not need its encoding)."""
    value = stream.values[i]
    if not rt.log_full and isinstance(value, np.ndarray | np.generic):
        return None
    try:
        return encode(value)
    except TypeError as e:
        raise TypeError(f"cannot log {stream.id(i)}: {e}") from e


def open_log(
    path: str,
    ir: GraphIR,
    *,
    seed: int,
    semantics: str,
    backend: str,
    until: float,
    options: dict[str, Any] | None,
) -> Any:
    """The run's MCAP writer, its header saying how the run was made (every backend)."""
    from .log import LogWriter

    return LogWriter(
        path,
        ir_json=ir.to_json(),
        metadata={
            "seed": str(seed),
            "semantics": semantics,
            "backend": backend,
            "until": repr(float(until)),
        },
        **(options or {}),
    )
