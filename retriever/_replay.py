"""Exact replay: re-execute recorded steps on exactly the messages they consumed.

``replay(log_or_result, pipeline)`` walks the step records in tag order. For each
re-executed flow it rebuilds every input from the message IDs the record lists —
taken from the trace for sources and for flows not re-executed, recomputed for
re-executed ones — through the same sync-policy code the backends use, calls the step
in virtual time (same ``now``, ``tick`` and seeded ``rng``) and compares output IDs,
output hashes and emitted events. Skipped records are not re-decided: replay feeds
what was consumed, so a live run with late inputs replays exactly too. docs/design.md §7.

Speed (docs/design.md §9: >= 50x real time when the flows are cheap): records come from a
log as raw rows (``LogReader._step_rows``), not StepRecord objects; each re-executed
flow has one ``_FlowReplay``; and a port whose record lists the same IDs as at its
previous step (a 1 kHz controller reading a 200 Hz state) reuses those messages, and a
plain ``Latest`` port their value, so a message is looked up and decoded once, not
once per step. Every step is still fed its record's messages and every output hashed
and compared. ``benchmarks/bench_log.py`` measures it.

Memory: records stream from the log one at a time. A recomputed output is held only
while a re-executed flow may still read it: each reading port's selections never move
back (every sync policy), so once every reader of a stream has consumed past a
message, the message is freed (``ReplayReport.held_peak`` is the most held at once).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._codec import hash_value
from ._edges import Port, Selection, Stream, make_port, meta_of
from ._errors import ConfigError
from ._flow import Flow
from ._ir import GraphIR
from ._pipeline import Pipeline
from ._program import import_object
from ._records import ROW, Message, StepRecord
from ._result import RunResult
from ._runtime import StepContext, call_step, seed_flow
from ._sync import PortMeta

__all__ = ["Divergence", "ReplayReport", "pipeline_from_ir", "replay"]


@dataclass(frozen=True)
class Divergence:
    """A re-executed step whose result differs from the record.

    ``kind``: ``"outputs"`` (different output IDs), ``"hash"`` (same IDs, different
    values), ``"events"``, ``"missing_input"`` (a consumed message is not in the trace,
    e.g. logged as IDs only) or ``"error"`` (the step raised).
    """

    flow: str
    tick: int
    tag: tuple[int, int]
    kind: str
    consumed: dict[str, list[str]]
    expected: Any
    got: Any

    def __str__(self) -> str:
        return (
            f"{self.flow} tick {self.tick} at tag {self.tag} ({self.tag[0] / 1e9:.9g} s): "
            f"{self.kind} — expected {self.expected!r}, got {self.got!r}; consumed {self.consumed}"
        )


@dataclass
class ReplayReport:
    """``steps``: records replayed (executed and skipped) of the re-executed flows;
    ``divergences``: every mismatch in tag order; ``first_divergence`` or None;
    ``held_peak``: the most recomputed outputs held at once for re-executed readers."""

    steps: int = 0
    executed: int = 0
    divergences: list[Divergence] = field(default_factory=list)
    flows: tuple[str, ...] = ()
    held_peak: int = 0

    @property
    def first_divergence(self) -> Divergence | None:
        return self.divergences[0] if self.divergences else None

    @property
    def ok(self) -> bool:
        return not self.divergences

    def summary(self) -> str:
        s = f"{self.steps} steps, {len(self.divergences)} divergences"
        if self.divergences:
            s += f"\nfirst divergence: {self.divergences[0]}"
        return s


class _Trace:
    """Uniform view of a RunResult or a log reader.

    Messages are looked up one by one: from a log through its lazy ``message_index()``
    (a value is read and decoded only when a replayed step consumes it), with a small
    cache because one message is often consumed by several flows. As in the run that
    recorded them, array values handed to steps are read-only.
    """

    _CACHE = 32

    def __init__(self, source: Any) -> None:
        #: the log file replayed (None for a RunResult): where replay may load code from
        self.log_path: str | None = None
        #: a RunResult of this process (its classes ran here: no trust rules apply)
        self.from_result = isinstance(source, RunResult)
        if isinstance(source, RunResult) and not source.kept_all:
            if source.log_path is None:
                raise ConfigError(
                    f"replay: the run kept {'no' if source.keep == 'none' else 'not all'} "
                    f"records (keep={source.keep!r}) and wrote no log; run with log=PATH "
                    "or keep='all' to replay it"
                )
            source = source.log_path  # its records and messages are in the log
        if isinstance(source, (str, os.PathLike)):
            from . import log as _log

            self.log_path = os.fspath(source)
            source = _log.open(source)
        elif hasattr(source, "message_index"):  # a reader: of a file, or of a buffer
            name = getattr(source, "name", "")
            self.log_path = name if os.path.isfile(name) else os.path.join(os.getcwd(), "-")
        self.source = source
        self.ir: GraphIR = source.ir
        seed = getattr(source, "seed", None)
        if seed is None:
            seed = int(getattr(source, "metadata", {}).get("seed", 0))
        self.seed = int(seed)
        index = getattr(source, "message_index", None)
        self._lazy: Mapping[str, Message] | None = index() if callable(index) else None
        self._index: dict[str, Message] | None = None
        self._cache: OrderedDict[str, Message] = OrderedDict()

    def rows(self, flows: set[str], until_ns: int | None) -> Iterator[Sequence[Any]]:
        """Step records in tag order as rows (values in ``StepRecord.FIELDS`` order,
        not to be changed); from a log only those of ``flows`` before ``until_ns`` are
        decoded (a RunResult yields all: the caller filters)."""
        if self._lazy is not None:
            return iter(self.source._step_rows(flows, until_ns))
        return map(StepRecord.to_row, self.source.steps())

    def lookup(self, msg_id: str) -> Message | None:
        lazy = self._lazy
        if lazy is None:
            if self._index is None:
                self._index = {m.id: m for m in self.source.messages()}
            return self._index.get(msg_id)
        cache = self._cache
        m = cache.get(msg_id)
        if m is not None:
            cache.move_to_end(msg_id)
            return m
        m = lazy.get(msg_id)
        if m is None:
            return None
        if type(m.value) is np.ndarray:
            m.value.setflags(write=False)
        cache[msg_id] = m
        if len(cache) > self._CACHE:
            cache.popitem(last=False)
        return m


class FromLog(Flow):
    """Stands in, in a program rebuilt from a log, for a flow replay cannot rebuild
    (its constructor arguments were not recorded, or its class cannot be imported).
    It has the recorded flow's name, clock and outputs; replay takes its outputs from
    the log and refuses to re-execute it, saying ``why``."""

    replays = False

    def __init__(self, why: str) -> None:
        self.why = why

    def step(self, inp: Any) -> Any:
        raise ConfigError(f"flow {self.name}: replay cannot re-execute it: {self.why}")


def _rebuild_problem(f: Any) -> str | None:
    if f.args is None:
        return "its constructor arguments were not JSON-serializable"
    if "<locals>" in f.class_path:
        return f"its class {f.class_path} is defined inside a function"
    return None


def pipeline_from_ir(ir: GraphIR) -> Pipeline:
    """Rebuild a program from its IR: classes by path, the recorded constructor
    arguments, clocks, and edges in declaration order. A flow that cannot be rebuilt
    becomes a :class:`FromLog` stand-in (its outputs come from the log)."""
    from ._clocks import clock_from_json
    from ._sync import policy_from_json

    flows: dict[str, Flow] = {}
    for f in ir.flows:
        assert f.clock is not None
        why = _rebuild_problem(f)
        if why is not None:
            stand_in: Any = type(
                FromLog.__name__,
                (FromLog,),
                {"outputs": f.outputs, "emits": f.emits, "is_source": f.source},
            )
            flows[f.name] = stand_in(why, name=f.name, log=f.log) @ clock_from_json(f.clock)
            continue
        assert f.args is not None  # _rebuild_problem said so
        cls = import_object(f.class_path)
        if not (isinstance(cls, type) and issubclass(cls, Flow)):
            raise ConfigError(
                f"flow {f.name}: {f.class_path} is not a Flow class; replay calls nothing else"
            )
        make: Any = cls  # the metaclass takes name= and log=
        inst = make(*f.args["args"], name=f.name, log=f.log, **f.args["kwargs"])
        flows[f.name] = inst @ clock_from_json(f.clock)
    with Pipeline(ir.name) as pipe:
        for name in (f.name for f in ir.flows):
            pipe.add(flows[name])
        for ev in ir.external_events:
            pipe.external_event(ev)
        for e in ir.edges:
            flows[e.producer][e.output].then(
                flows[e.consumer], sync=policy_from_json(e.policy), port=e.port
            )
    return pipe


def replays(f: Flow) -> bool:
    """Whether replay re-executes ``f`` by default: every flow but the sources and
    those whose outputs come from the log (``replays = False``: hardware-facing flows
    and :class:`FromLog` stand-ins)."""
    return not f.is_source and f.replays


def _swap_in(original: Flow, repl: Flow | type | str) -> Flow:
    if isinstance(repl, str):
        repl = import_object(repl)
    if isinstance(repl, type):
        if isinstance(original, FromLog):  # no recorded arguments to build it with
            raise ConfigError(
                f"swap for {original.name}: {original.why}, so a class cannot be built "
                "with them; swap in a Flow instance"
            )
        args, kwargs = original._init_args
        repl = repl(*args, name=original.name, **kwargs)
    if not isinstance(repl, Flow):
        raise ConfigError(f"swap for {original.name}: expected a Flow, got {repl!r}")
    repl._name = original.name
    repl.clock = original.clock
    return repl


def _ignore_fault(kind: str, cause: str) -> None:
    return None


def replay(
    source: Any,
    pipeline: Pipeline | None = None,
    *,
    flows: Iterable[str] | None = None,
    swap: dict[str, Flow | type | str] | None = None,
    until: float | None = None,
    progress: Callable[[int], None] | None = None,
    trust_log: bool = False,
) -> ReplayReport:
    """Re-execute ``source`` (a RunResult, a log reader or a log path).

    ``pipeline``: the program (default: rebuilt from the recorded IR — from a log,
    only from the places docs/replay.md "Which code replay runs" trusts, unless
    ``trust_log``; a name that is not a Flow class is never called). ``flows``: names
    to re-execute (default: every flow :func:`replays` selects). ``swap``: {name: Flow instance,
    class or "pkg.mod:Class"} runs a different flow on the recorded inputs
    (counterfactual replay). ``until``: stop at this tag time (s). ``progress`` is
    called with the number of records read so far, every 1000 records (from a log,
    only the records of the re-executed flows are read).
    """
    trace = _Trace(source)
    if pipeline is not None:
        pipe = pipeline
    elif trace.log_path is not None and not trace.from_result:  # from elsewhere: trust rules
        from ._logprogram import pipeline_from_log

        pipe = pipeline_from_log(trace.ir, trace.log_path, trust=trust_log)
    else:  # a RunResult of this process: its classes ran here already
        pipe = pipeline_from_ir(trace.ir)
    by_name = {f.name: f for f in pipe.flows}
    recorded = {f.name for f in trace.ir.flows}
    for name in recorded - set(by_name):
        raise ConfigError(f"replay: the log has flow {name!r}, which the pipeline lacks")
    if flows is None:
        chosen = {n for n, f in by_name.items() if replays(f) and n in recorded}
    else:
        chosen = set(flows)
        for n in sorted(chosen - set(by_name)):
            raise ConfigError(
                f"replay: no flow {n!r} to re-execute; flows: {', '.join(sorted(by_name))}"
            )
        for n in sorted(chosen):
            f = by_name[n]
            if isinstance(f, FromLog) and n not in (swap or {}):
                raise ConfigError(f"replay: flow {n!r} cannot be re-executed: {f.why}")
    for name, repl in (swap or {}).items():
        if name not in by_name:
            raise ConfigError(f"replay: cannot swap {name!r}: no such flow")
        by_name[name] = _swap_in(by_name[name], repl)
        chosen.add(name)

    # Outputs of re-executed flows that a re-executed flow reads; nothing else is kept.
    produced: dict[str, Message] = {}
    keep = {
        f"{e.producer.name}.{e.output}"
        for e in pipe.edges
        if e.producer.name in chosen and e.consumer.name in chosen
    }
    inputs: dict[str, list[_Input]] = {n: [] for n in chosen}
    held: dict[str, _Held] = {}  # kept stream -> its re-executed readers
    for e in pipe.edges:
        c, p = e.consumer.name, e.producer.name
        if c in chosen:
            inp = _Input(make_port(e.port, e.where, e.sync, p), p, p in chosen)
            inputs[c].append(inp)
            if inp.own:
                inp.held = held.setdefault(e.stream, _Held(e.stream))
                inp.held.readers.append(inp)
    report = ReplayReport(flows=tuple(sorted(chosen)))
    runners: dict[str, _FlowReplay] = {}
    for n in sorted(chosen):
        f = by_name[n]
        runners[n] = _FlowReplay(f, inputs[n], trace, produced, keep, report)
        f._ctx.report = _ignore_fault  # replay feeds what was recorded; it decides no faults
        seed_flow(f, trace.seed)
        f.reset()

    until_ns = None if until is None else round(until * 1e9)
    steps = executed = 0
    for i, row in enumerate(trace.rows(chosen, until_ns)):
        if progress is not None and i % 1000 == 0:
            progress(i)
        if until_ns is not None and row[_TAG][0] >= until_ns:
            break
        run = runners.get(row[_FLOW])
        if run is None:
            continue
        steps += 1
        if row[_SKIPPED] is not None:
            continue
        executed += 1
        run(row)
    report.steps, report.executed = steps, executed
    return report


# A step record as a row (``StepRow``: how the log stores it); field indices from ROW.
_FLOW, _TICK, _TAG, _CONSUMED, _OUTPUTS, _HASHES = (
    ROW.flow,
    ROW.tick,
    ROW.tag,
    ROW.consumed,
    ROW.outputs,
    ROW.output_hashes,
)
_SKIPPED, _LATE, _EVENTS, _DETAIL = ROW.skipped, ROW.late, ROW.events, ROW.detail
_NOTHING: tuple[str, ...] = ()  # the IDs of a port the record does not list


class _Held:
    """The recomputed messages of one stream that re-executed flows read, and those
    readers: a message is freed once every reader consumed past it."""

    __slots__ = ("freed", "name", "readers")

    def __init__(self, name: str) -> None:
        self.name = name
        self.readers: list[_Input] = []
        self.freed = 0  # messages with seq < freed are gone

    def release(self, produced: dict[str, Message]) -> None:
        low = min(r.mark for r in self.readers)
        name = self.name
        for seq in range(self.freed, low):
            produced.pop(f"{name}#{seq}", None)
        if low > self.freed:
            self.freed = low


class _Input:
    """One input port of a re-executed flow, and the messages its last step got: a
    high-rate consumer of a slower stream gets the same message many steps running,
    so those steps reuse the lookup (and, for a plain ``Latest``, the value)."""

    __slots__ = (
        "default",
        "held",
        "ids",
        "mark",
        "msgs",
        "name",
        "own",
        "plain",
        "port",
        "producer",
        "stream",
        "value",
    )

    def __init__(self, port: Port, producer: str, own: bool) -> None:
        self.port = port
        self.name = port.name
        self.producer = producer
        self.own = own  # the producer is re-executed: its messages are recomputed
        # Latest without a contract: the message's value, or the default.
        self.plain = port.plain_latest
        self.default = port.policy.default if self.plain else None
        self.ids: Sequence[str] | None = None  # the IDs last fetched...
        self.msgs: list[Message] = []  # ...their messages...
        self.stream: Stream | None = None  # ...as a Stream (non-plain ports)...
        self.value: Any = self.default  # ...and the value they give (plain ports)
        self.held: _Held | None = None  # own: the stream's recomputed messages
        self.mark = 0  # own: the lowest seq this port may still read

    def selection(self) -> Selection:
        return self.port.replay_selection(len(self.msgs))


class _FlowReplay:
    """Re-executes the records of one flow (``__call__(row)``) and compares them."""

    def __init__(
        self,
        flow: Flow,
        inputs: list[_Input],
        trace: _Trace,
        produced: dict[str, Message],
        keep: set[str],
        report: ReplayReport,
    ) -> None:
        self.ctx = StepContext(flow, [i.name for i in inputs])
        self.name = flow.name
        self.inputs = inputs
        self.plain = all(i.plain for i in inputs)
        self.lookup = trace.lookup
        self.produced = produced
        # Per output: [stream name, next seq, kept for a re-executed consumer?]
        self.outs: dict[str, list[Any]] = {}
        for o in self.ctx.outputs:
            sname = f"{flow.name}.{o}"
            self.outs[o] = [sname, 0, sname in keep]
        self.divergences = report.divergences
        self.report = report

    def diverge(self, row: Sequence[Any], kind: str, expected: Any, got: Any) -> None:
        t, m = row[_TAG]
        consumed = {p: list(ids) for p, ids in row[_CONSUMED].items()}
        self.divergences.append(
            Divergence(self.name, row[_TICK], (t, m), kind, consumed, expected, got)
        )

    def fetch(self, inp: _Input, ids: Sequence[str], row: Sequence[Any]) -> bool:
        """Look up the messages ``ids`` for ``inp``; False (a divergence reported) if
        one is not there."""
        own, produced, lookup = inp.own, self.produced, self.lookup
        msgs = []
        for mid in ids:
            m = produced.get(mid) if own else lookup(mid)
            # A message logged as IDs only has no value to feed (``logged`` is False).
            if m is None or (not own and not getattr(m, "logged", True)):
                self.diverge(row, "missing_input", mid, None)
                return False
            msgs.append(m)
        inp.ids, inp.msgs, inp.stream = ids, msgs, None
        if own and msgs:  # this port never reads below what it just consumed
            low = min(m.seq for m in msgs)
            if low > inp.mark:
                inp.mark = low
                assert inp.held is not None
                inp.held.release(produced)
        if inp.plain:
            inp.value = msgs[0].value if msgs else inp.default
        return True

    def resolve(
        self, row: Sequence[Any], t_ns: int, consumed: Mapping[str, Sequence[str]]
    ) -> tuple[list[Any], list[bool]] | None:
        """The step's input values and stale flags through the ports' sync policies
        (the ports' state changes are applied); None if an input is missing."""
        values: list[Any] = []
        stale: list[bool] = []
        applies = []
        for inp in self.inputs:
            ids = consumed.get(inp.name, _NOTHING)
            if ids != inp.ids and not self.fetch(inp, ids, row):
                return None
            if inp.plain:
                values.append(inp.value)
                stale.append(False)
                continue
            stream = inp.stream
            if stream is None:
                stream = inp.stream = Stream.of(f"{inp.producer}.?", inp.msgs)
            detail = row[_DETAIL]
            dropped = detail.get("dropped") if detail else None
            r = inp.port.resolve(
                stream, inp.selection(), t_ns, dropped.get(inp.name, 0) if dropped else 0
            )
            values.append(r.value)
            stale.append(r.stale)
            if r.commit is not None:
                applies.append((inp.port, r.commit))
        for port, commit in applies:
            port.apply(commit)
        return values, stale

    def __call__(self, row: Sequence[Any]) -> None:
        t_ns = row[_TAG][0]
        consumed = row[_CONSUMED]
        stale: list[bool] | None = None
        if self.plain:  # the common case, inline: each value is the one fetched
            values = []
            for inp in self.inputs:
                ids = consumed.get(inp.name, _NOTHING)
                if ids != inp.ids and not self.fetch(inp, ids, row):
                    return
                values.append(inp.value)
        else:
            resolved = self.resolve(row, t_ns, consumed)
            if resolved is None:
                return
            values, stale = resolved
        meta = (_port_meta, self.inputs, stale, row, t_ns)
        try:
            outs, events = call_step(self.ctx, values, meta, t_ns, row[_TICK])
        except Exception as e:
            self.diverge(row, "error", list(row[_OUTPUTS]), repr(e))
            return
        ids, hashes = [], []
        for out, value in outs:
            o = self.outs[out]
            sname, seq, kept = o
            o[1] = seq + 1
            if type(value) is np.ndarray:
                value.setflags(write=False)  # as the backends hand outputs on
            mid = f"{sname}#{seq}"
            if kept:
                produced = self.produced
                produced[mid] = Message(sname, seq, 0, t_ns, value)
                if len(produced) > self.report.held_peak:
                    self.report.held_peak = len(produced)
            ids.append(mid)
            try:
                hashes.append(hash_value(value))
            except TypeError as e:
                hashes.append(f"<unhashable: {e}>")
        if ids != row[_OUTPUTS]:
            self.diverge(row, "outputs", list(row[_OUTPUTS]), ids)
        elif hashes != row[_HASHES]:
            self.diverge(row, "hash", list(row[_HASHES]), hashes)
        elif events != row[_EVENTS]:
            self.diverge(row, "events", list(row[_EVENTS]), events)


def _port_meta(
    inputs: list[_Input], stale: list[bool] | None, row: Sequence[Any], t_ns: int
) -> dict[str, PortMeta]:
    """``inp.meta`` of a replayed step, built only if the step reads it (so during the
    step: ``inputs`` still hold the messages it got)."""
    late = row[_LATE]
    detail = row[_DETAIL]
    dropped = (detail.get("dropped") if detail else None) or {}
    return {
        i.name: meta_of(
            tuple(m.id for m in i.msgs),
            [m.t_ns for m in i.msgs],
            t_ns,
            stale=stale[k] if stale is not None else False,
            late=i.name in late,
            dropped=dropped.get(i.name, 0),
        )
        for k, i in enumerate(inputs)
    }
