"""The program of one dora node of a ``dora`` run: ``python -m retriever._dora_node [RUNDIR NODE]``
(dora starts it with both in ``RETRIEVER_DORA_RUNDIR`` and ``RETRIEVER_DORA_NODE``).

It rebuilds the whole program from the run's IR (class paths and recorded arguments,
as replay does: never unpickling), builds the step engine over it, and schedules only
its own flows, in tag order, on the OS clock from the run's common start time. The
other nodes' flows exist here only as streams their messages are appended to.

Time (docs/dora.md "Time"): before a step at tag τ reads a remote producer, the node
waits until that producer's node's *watermark* says nothing with tag ≤ τ can still
arrive, at most ``max_wait`` past the tick's deadline (then the port is ``late``, as on
the trio backend). A node's watermark is the smallest tag at which one of its flows can
still step — its next tick, or the smallest tag at which a remote event could still
trigger one — because every output is published at a later tag than its step. It is
sent on output ``wm`` after every tag, whether the steps there produced anything or were
skipped, with the number of messages sent on each output so far, so a receiver applies
it only once it has every message it covers.

Values travel as Arrow arrays: numeric numpy arrays as themselves (zero-copy), every
other value as its codec bytes (msgpack, never pickle). Tag, event time and sequence
number travel in dora metadata.
"""

from __future__ import annotations

import bisect
import functools
import heapq
import json
import os
import resource
import signal
import sys
import traceback
from typing import Any

import msgpack
import numpy as np

from ._clocks import Rate
from ._codec import decode, encode
from ._engine import Engine, FlowRT, FrozenGc, builtin_event
from ._ir import GraphIR
from ._logprogram import pipeline_from_log
from ._osclock import monotonic_ns, sleep_until_ns, wall_ns
from ._pipeline import BUILTIN_EVENTS
from ._records import MICRO_BITS, Fault, R, key_tag, tag_key
from ._rtsched import elevate, max_missed_of
from ._safety import GapWatchdog

__all__ = ["NodeRun", "main"]

INF = 1 << 62
DEFAULT_MAX_WAIT_NS = 50_000_000
#: Every node hears dora's timer at this period (input ``WAKE``), so a wait with no
#: deadline this close blocks in ``next()`` without a timeout. A timeout costs: dora
#: arms a timer on a helper thread at each ``next(timeout)`` and wakes that thread
#: again when an input ends the wait early (about 60 us per message, median over six
#: paired runs of two plain dora nodes at 8 B: docs/dora.md "Waiting").
WAKE = "wake"
WAKE_MS = 10  # each tick wakes every node (a Python loop pass): not more often than needed
WAKE_NS = WAKE_MS * 1_000_000
WAKE_SLACK_NS = 1_000_000  # a deadline within WAKE_NS + this is waited for with a timeout
RESCUE_NS = 2_000_000_000  # see _log_dead_inputs
START_MARGIN_NS = 500_000_000
SEND_RETRY_NS = 50_000_000
SWITCH_INTERVAL_S = 0.0005
#: Work that can wait until a step's data reached its consumers, done this much later
#: (not competing with them for the CPU): the lossless copies of the control data that
#: the data carried (_send_outputs), and logging the step (_log_new).
CTRL_DEFER_NS = 2_000_000
#: how often a node drops the records it has logged and the messages no step here can
#: read again (Engine.compact): it holds about this much of the run, the last
#: Engine.TAIL records, and the last RESCUE_NS of each received stream
COMPACT_EVERY_NS = 1_000_000_000
SHM_MIN_BYTES = 4096  # dora sends messages this large through shared memory
BUNDLE_MAX = 64  # messages per dora message
#: The value bytes a dora message carries in its metadata (as hex), at most: those of
#: a value below dora's shared-memory threshold go through the daemon in any case, and
#: the Arrow payload path costs more (pyarrow buffers on each side: 85 us per 1 KB
#: message here, measured in paired runs).
INLINE_MAX = SHM_MIN_BYTES - 1
RELEASE_BACKLOG = 1  # superseded arrays a stream may hold in shared memory between steps
NACK_AFTER_NS = 30_000_000  # a message this overdue is asked for again
NACK_GAP_NS = 5_000_000  # a message missing this long after a later one came: see _repair
NACK_MAX = 256  # sequence numbers per nack
START_TIMEOUT_NS = 60_000_000_000  # for every node to be ready and t = 0 named


class _Released:
    """The value of a received message no step can read any more, dropped to free
    dora's shared memory (its producer's log holds its ID, as ``log="ids"`` says)."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "<released dora buffer>"


RELEASED = _Released()
_EMPTY = np.zeros(0, dtype=np.uint8)


#: what the last dora message of a bundle carries besides its messages: the watermark
#: promise (the watermark and the message counts it covers) and the step's events,
#: flat ``index, key, name`` triples
Extra = tuple[int | None, list[int] | None, list[Any] | None]
NO_EXTRA: Extra = (None, None, None)


def pack_bundle(pa: Any, msgs: list[tuple[Any, str, int]], extra: Extra) -> tuple[Any, str]:
    """One dora message of messages ``(stream, stream id, seq)``: its Arrow payload and
    its one metadata entry ``h``. ``h`` is the hex of a msgpack array ``[rows, w, wc,
    evs]`` (one metadata string: dora converts and copies each metadata entry on every
    hop, about 0.1 ms per message for a dozen of them here), a row ``[stream
    id, seq, tag key, event time ns, dtype, shape, inline]`` per message. A numeric
    numpy array travels as its own bytes (``dtype`` is its ``dtype.str``, ``shape`` a
    list), a Python int (within 64 bits), float or bool as itself in ``inline``
    (``dtype`` ``"="``: msgpack keeps its type and value), anything else as its codec
    bytes (``dtype`` ``""``). Values are ``inline`` in order while the message's
    inline bytes stay within ``INLINE_MAX``; the others (``inline`` nil) are the
    payload, zero-copy: the one array itself, or a struct array with a field per value,
    each a one-element list of its bytes."""
    room = INLINE_MAX  # inline bytes left
    rows: list[tuple[Any, ...]] = []
    big: list[Any] = []  # pyarrow buffers over the values' own bytes
    for stream, i, q in msgs:
        v = stream.values[q]
        tv = type(v)
        if tv in _AS_IS and (tv is not int or _INT_MIN <= v <= _INT_MAX):
            rows.append((i, q, stream.keys[q], stream.ts[q], "=", None, v))
            continue
        dt = tv is np.ndarray and _DTYPE_STR[v.dtype]
        if dt:
            shape = v.shape
            nb = v.nbytes
            if nb <= room:
                inline: bytes | None = v.tobytes()
                room -= nb
            else:
                inline = None
                # its own bytes if C-contiguous: below 2-D, as any contiguous array
                # is (py_buffer refuses one that is not; reading the flags costs more)
                try:
                    if v.ndim > 1 and not v.flags.c_contiguous:
                        raise BufferError
                    big.append(pa.py_buffer(v))
                except (BufferError, ValueError):  # ValueError: py_buffer's refusal
                    big.append(pa.py_buffer(np.ascontiguousarray(v)))
        else:
            data = encode(v)
            dt, shape = "", None
            if len(data) <= room:
                inline = data
                room -= len(data)
            else:
                inline = None
                big.append(pa.py_buffer(data))
        rows.append((i, q, stream.keys[q], stream.ts[q], dt, shape, inline))
    head = _pack((rows, *extra)).hex()
    if not big:
        return _empty_payload(pa), head
    u8 = pa.uint8()
    if len(big) == 1:
        return pa.Array.from_buffers(u8, big[0].size, [None, big[0]]), head
    kids = [
        pa.LargeListArray.from_arrays(
            _offsets(pa, b.size), pa.Array.from_buffers(u8, b.size, [None, b])
        )
        for b in big
    ]
    return pa.StructArray.from_arrays(kids, names=[str(j) for j in range(len(big))]), head


#: one msgpack packer for the node's main thread, which alone sends (msgpack.packb
#: makes a new one per call: a third of a header's packing time)
_pack = msgpack.Packer().pack
_AS_IS = frozenset({int, float, bool})  # travel as themselves in a row (pack_bundle)
_INT_MIN, _INT_MAX = -(1 << 63), (1 << 64) - 1  # what msgpack packs as an int


class _DtypeStr(dict[Any, str]):
    """``dtype.str`` of the numeric native-order numpy dtypes (those that travel as
    their bytes), by dtype; '' for any other."""

    def __missing__(self, dt: Any) -> str:
        s = self[dt] = dt.str if dt.kind in "biuf" and dt.isnative else ""
        return s


class _Dtypes(dict[str, Any]):
    """The numpy dtype of a ``dtype.str`` that :data:`_DTYPE_STR` gives."""

    def __missing__(self, s: str) -> Any:
        dt = np.dtype(s)
        if _DTYPE_STR[dt] != s:
            raise RuntimeError(f"a malformed dora message: dtype {s!r}")
        self[s] = dt
        return dt


_DTYPE_STR = _DtypeStr()
_DTYPE = _Dtypes()


@functools.cache
def _uint8() -> Any:
    import pyarrow as pa

    return pa.uint8()


@functools.cache
def _empty_payload(pa: Any) -> Any:
    return pa.array(_EMPTY)


@functools.lru_cache(maxsize=256)
def _offsets(pa: Any, n: int) -> Any:
    """The offsets ``[0, n]`` of a one-element list array (kept: sizes repeat)."""
    return pa.array(np.array([0, n], dtype=np.int64))


def unpack_bundle(value: Any, head: str) -> tuple[list[tuple[str, int, int, int, Any]], Extra]:
    """The messages ``(stream id, seq, tag key, event time ns, value)`` of one dora
    message of a bundle (see :func:`pack_bundle`), and what else it carries. A numeric
    array is a read-only view of the received buffer (no copy)."""
    rows, w, wc, evs = msgpack.unpackb(bytes.fromhex(head))
    big: list[tuple[Any, int, int]] | None = None  # read at the first large value
    out = []
    at = 0
    for iid, q, k, t, dt, shape, inline in rows:
        if dt == "=":
            out.append((iid, q, k, t, inline))
        elif inline is None:
            if big is None:
                big = _payload(value, sum(1 for r in rows if r[6] is None))
            buf, offset, size = big[at]
            at += 1
            if dt:
                arr = np.ndarray(shape, _DTYPE[dt], buf, offset)
                arr.setflags(write=False)
                out.append((iid, q, k, t, arr))
            else:
                out.append((iid, q, k, t, _decoded(bytes(memoryview(buf)[offset : offset + size]))))
        elif dt:  # a view of the bytes: read-only, as they are
            out.append((iid, q, k, t, np.ndarray(shape, _DTYPE[dt], inline)))
        else:
            out.append((iid, q, k, t, _decoded(inline)))
    return out, (w, wc, evs)


def _decoded(data: bytes) -> Any:
    """A value from its codec bytes; an array read-only, as every message is."""
    v = decode(data)
    if type(v) is np.ndarray:
        v.flags.writeable = False
    return v


def _payload(value: Any, n: int) -> list[tuple[Any, int, int]]:
    """Where the ``n`` large values of a bundle's payload are: ``(buffer, offset,
    size)`` in dora's received buffers (see :func:`pack_bundle`)."""
    if n == 0:
        return []
    bufs = value.buffers()
    if n == 1 and len(bufs) == 2 and bufs[1] is not None and value.type == _uint8():
        return [(bufs[1], value.offset, len(value))]
    # a struct: its validity, then per value the list's validity and offsets, the
    # bytes' validity and the bytes
    if len(bufs) != 1 + 4 * n or value.offset or any(b is None for b in bufs[4::4]):
        raise RuntimeError(f"a malformed dora message: {n} large values in a {value.type}")
    out = []
    for j in range(n):
        lo, hi = np.frombuffer(bufs[2 + 4 * j], dtype=np.int64, count=2)
        out.append((bufs[4 + 4 * j], int(lo), int(hi - lo)))
    return out


def _rescue_from(stream: Any) -> int:
    """The index of a received stream's oldest message within ``RESCUE_NS`` (tag
    time) of its newest (a freed slot's key is -1: never)."""
    since = (stream.keys[-1] >> MICRO_BITS) - RESCUE_NS
    return bisect.bisect_left(stream.keys, max(since, 0) << MICRO_BITS)


class _Stop(Exception):
    """The dataflow was stopped (dora STOP, SIGINT, SIGTERM)."""


class _Lost(Exception):
    """This node can no longer reach its dora daemon."""


class NodeRun:
    """One dora node's share of a run."""

    def __init__(self, rundir: str, name: str) -> None:
        import pyarrow as pa

        self.pa = pa
        self.rundir, self.name = rundir, name
        with open(os.path.join(rundir, "run.json")) as f:
            run = json.load(f)
        with open(os.path.join(rundir, "ir.json")) as f:
            ir = GraphIR.from_json(f.read())
        self.run_cfg = run
        wired = run["wiring"]
        me = wired["nodes"][name]
        self.me = me
        self.until_ns = round(run["until"] * 1e9)
        self.arrival = run["semantics"] == "arrival"
        self.start_wall = int(run["start_wall_ns"])
        self.lost_after_ns = round(float(run["lost_after"]) * 1e9)
        pipe = pipeline_from_log(ir, run["log"], trust=True)  # the launcher wrote this IR
        from .log import LogWriter

        opts = {"flush_interval": 0.2, **run.get("log_options", {})}
        self.writer = LogWriter(
            os.path.join(rundir, f"{name}.mcap"),
            ir_json=ir.to_json(),
            metadata={
                "seed": str(run["seed"]),
                "semantics": run["semantics"],
                "backend": "dora",
                "until": repr(float(run["until"])),
                "dora_node": name,
            },
            **opts,
        )
        self.wall0: dict[tuple[int, int], int] = {}  # (flow, tick) -> wall start
        self.engine = eng = Engine(
            pipe,
            ir,
            until=run["until"],
            seed=run["seed"],
            semantics=run["semantics"],
            on_error=run["on_error"],
            writer=None,  # the node logs each step after sending its outputs (_log_new)
            on_event=self._on_event,
            wall_start=self._wall_start,
            keep="none",  # what is logged is dropped (_log_new); the run's result is the log's
        )
        local = set(me["flows"])
        self.local = [rt for rt in eng.rt_list if rt.name in local]
        self.actuators: list[Any] = [
            rt.flow for rt in self.local if callable(getattr(rt.flow, "safe_stop", None))
        ]
        eng.supervisor.rewire(self.actuators, [self.writer.fault, self._send_fault])
        # Realtime flows on a Rate: the gap watchdog sees each tick's lateness at its
        # step (a flow sharing the node can starve it), as on the trio backend.
        self.watchdogs: dict[int, GapWatchdog] = {
            rt.index: GapWatchdog(
                eng.supervisor,
                rt.name,
                round(rt.flow.clock.period * 1e9),
                max_missed_of(rt.flow),
            )
            for rt in self.local
            if rt.flow.realtime and isinstance(rt.flow.clock, Rate)
        }
        node_of = {f: n for n, d in wired["nodes"].items() for f in d["flows"]}
        sid: dict[str, str] = wired["streams"]
        # Streams this node sends, and receives.
        by_id = {i: s for s, i in sid.items()}
        self.out: list[tuple[Any, str]] = [(eng.streams[by_id[i]], i) for i in me["outputs"]]
        # The dora output (bundle) of each stream sent, and the streams of each received.
        self.bundle_out = {i: b for b, ss in me["bundles"].items() for i in ss}
        self.out_bundles = [(stream, i, self.bundle_out[i]) for stream, i in self.out]
        self.bundle_from = {
            b: n for n, d in wired["nodes"].items() if n != name for b in d["bundles"]
        }
        self.sent = {i: 0 for _, i in self.out}
        self.n_logged = 0
        self.compact_due = 0  # when _log_new next drops what is logged (COMPACT_EVERY_NS)
        self.compact_ns_max = 0  # the longest it took
        self.log_due = 0  # when the records not logged yet are (0: none waiting)
        self.frozen = FrozenGc()
        self.n_drops = 0
        self.out_by_id = {i: stream for stream, i in self.out}
        self.nacked: dict[str, int] = {}  # input -> last nack (monotonic ns)
        self.nacks = self.resent = self.resend_gone = 0
        self.late_why = {"dead": 0, "lost": 0, "max_wait": 0}
        self.closed_by: str | None = None
        self.ready: set[str] = set()  # nodes that said they are up (the first node)
        self.inputs = {i: eng.streams[s] for s, i in sid.items() if i in set(me["inputs"])}
        self.early: dict[str, dict[int, tuple[int, int, Any]]] = {i: {} for i in self.inputs}
        self.gap_since: dict[str, int] = {}  # input -> when a message came after a gap
        self.dora_errors = 0  # dora's error events other than a timed-out wait (status)
        self.dora_error_msgs: list[str] = []
        # Received arrays leave dora's shared memory (_release_inputs): those no local
        # port can read again are dropped when the log needs no copy of them (their
        # producer logs IDs only), the others copied once a newer message arrived.
        self.released = dict.fromkeys(self.inputs, 0)
        self.n_freed = {"dropped": 0, "copied": 0}
        self.shm_in = False  # a large value arrived since the last _release_inputs
        readers: dict[str, list[Any]] = {i: [] for i in self.inputs}
        stream_iid = {id(st): i for i, st in self.inputs.items()}
        for rt in self.local:
            for pt, st in zip(rt.ports, rt.in_streams, strict=True):
                if id(st) in stream_iid:
                    readers[stream_iid[id(st)]].append(pt)
        self.droppable = {
            i
            for i, st in self.inputs.items()
            if all(p.newest_only for p in readers[i])
            and not eng.rts[st.name.rpartition(".")[0]].log_full
        }
        # The remote ports of each local flow: (port, producer node); "asap" producers
        # are never waited for (docs/design.md §3.9).
        self.remote_ports: dict[int, list[tuple[str, str]]] = {}
        for rt in self.local:
            ports = []
            for port, stream in zip(rt.port_names, rt.in_streams, strict=True):
                producer = stream.name.rpartition(".")[0]
                if producer not in local and eng.rts[producer].latency_ns is not None:
                    ports.append((port, node_of[producer]))
            self.remote_ports[rt.index] = ports
        # Watermarks heard: node -> effective tag key; pending ones wait for their messages.
        self.wm_from: list[str] = list(me["wm_from"])
        # The nodes that hear this node's watermark (on "wm", or as a promise with data)
        self.wm_to = {n for n, d in wired["nodes"].items() if name in d["wm_from"]}
        self.wm = {p: -1 for p in self.wm_from}
        # per producer: its watermarks still waiting for messages, as (watermark, the
        # message counts it covers, arrived monotonic ns); counts as a promise carries
        # them: [events, faults, one per output of that producer]
        self.wm_pending: dict[str, list[tuple[int, list[int], int]]] = {p: [] for p in self.wm_from}
        self.got: dict[str, int] = dict.fromkeys(self.inputs, 0)
        # Events heard, by producer node: each comes twice (in the data message of the
        # step that emitted it, to be early, and on the lossless "ev" output), by index:
        # ``got_ev`` counts those received without a gap, ``ev_ahead`` those past it.
        self.got_ev: dict[str, int] = dict.fromkeys(me["events_from"], 0)
        self.ev_ahead: dict[str, set[int]] = {p: set() for p in me["events_from"]}
        self.ev_queue: list[tuple[int, int, str]] = []  # (index, key, name) to send
        self.ev_to = {n for n, d in wired["nodes"].items() if name in d["events_from"]}
        # the nodes that hear this node's control outputs, and those each bundle reaches
        self.ctrl_to = self.ev_to | self.wm_to
        self.bundle_to = {
            b: {n for n, d in wired["nodes"].items() if set(d["inputs"]) & set(ss)}
            for b, ss in me["bundles"].items()
        }
        # lossless copies of what data messages carried, due at ``ctrl_due`` (0: none)
        self.ev_copies: list[tuple[int, int, str]] = []
        self.ctrl_promise: tuple[int, list[int]] = (-1, [])
        self.ctrl_due = 0
        self.events_from = list(me["events_from"])
        self.outputs_of = {n: d["outputs"] for n, d in wired["nodes"].items()}
        self.producer_of = {i: n for n, outs in self.outputs_of.items() for i in outs}
        # per producer node: the outputs this node receives, and where each one's count
        # is in a watermark's message counts
        self.heard_at = {
            n: [(i, 2 + j) for j, i in enumerate(outs) if i in self.inputs]
            for n, outs in self.outputs_of.items()
        }
        self.dead: set[str] = set()  # input closed before its final watermark
        self.timed_out: dict[str, int] = {}  # node -> first missed wait (monotonic ns)
        self.lost: set[str] = set()
        self.n_ev_sent = 0
        self.n_fault_sent = 0
        self.got_faults: dict[str, int] = {}
        self.events_to: dict[str, list[str]] = me["events_to"]
        self.subs = {ev: [rt for rt in rts if rt.name in local] for ev, rts in eng.subs.items()}
        self.announced = -2
        self.cur_key = INF
        self.remaining: list[FlowRT] = []  # flows of the running tag not finished yet
        # Local trigger flows that an event from another node can start.
        remote_events = {
            ev
            for n, d in wired["nodes"].items()
            if n != name
            for ev, to in d["events_to"].items()
            if name in to
        }
        self.remote_triggered = [rt for ev in sorted(remote_events) for rt in self.subs.get(ev, ())]
        self.stop_reason: str | None = None
        self.closed = False
        self.disconnected: str | None = None
        self.late_steps = 0
        # The schedule: (key, prio, order, payload) as in the sim (events before Rate ticks).
        self.heap: list[tuple[int, int, int, Any]] = []
        self._order = 0
        self._pending: set[tuple[int, str]] = set()
        groups: dict[tuple[Any, ...], list[FlowRT]] = {}
        for rt in self.local:
            clk = rt.flow.clock
            if isinstance(clk, Rate):
                groups.setdefault((clk.hz_exact, clk.phase_ns), []).append(rt)
        for (hz, phase), rts in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            g = [0, phase, 1_000_000_000 * hz.denominator, hz.numerator, rts]
            self._push_rate(g)
        for t_ns, ev in run["events"]:
            if self.subs.get(ev) or ev in BUILTIN_EVENTS:
                self._push_event(tag_key(int(t_ns), 0), ev)
        self.max_wait_ns = {rt.index: self._max_wait(rt, run["max_wait"]) for rt in self.local}

    # -- schedule --------------------------------------------------------------------
    def _push_rate(self, g: list[Any]) -> None:
        t = g[1] + g[0] * g[2] // g[3]
        if t < self.until_ns:
            self._order += 1
            heapq.heappush(self.heap, (t << MICRO_BITS, 1, self._order, g))

    def _push_event(self, key: int, name: str) -> None:
        if (key, name) in self._pending:
            return
        self._pending.add((key, name))
        self._order += 1
        heapq.heappush(self.heap, (key, 0, self._order, name))

    @staticmethod
    def _max_wait(rt: FlowRT, given: float | None) -> int:
        if rt.flow.realtime:
            return 0  # realtime flows never wait (docs/design.md §3.9)
        if given is not None:
            return round(given * 1e9)
        clk = rt.flow.clock
        if isinstance(clk, Rate):
            return min(DEFAULT_MAX_WAIT_NS, round(clk.period * 1e9) // 2)
        return DEFAULT_MAX_WAIT_NS

    def _wall_start(self, r: Any) -> int:
        """Wall start of record ``r``, as ``_step`` measured it (records are logged
        later, in batches: see ``_log_new``); a record made outside a step (a tick
        skipped at the end) started when it ended."""
        return self.wall0.pop((r[R.flow], r[R.tick]), r[R.wall_end])

    # -- engine hooks ------------------------------------------------------------------
    def _on_event(self, key: int, name: str) -> None:
        if self.subs.get(name) or name in BUILTIN_EVENTS:
            self._push_event(key, name)
        if name in self.events_to:  # sent with the step's outputs (_send_outputs)
            self.ev_queue.append((self.n_ev_sent, key, name))
            self.n_ev_sent += 1

    def _flush_events(self, promise: dict[str, Any] | None = None) -> None:
        """Send the queued events on ``ev`` (the lossless path) in one message, with
        ``promise`` (a watermark and its counts) if given."""
        if self.ctrl_due:
            self._flush_copies()
        queue, self.ev_queue = self.ev_queue, []
        self._send_events(queue, promise)

    def _send_events(
        self, queue: list[tuple[int, int, str]], promise: dict[str, Any] | None
    ) -> None:
        if not queue:
            return
        md: dict[str, Any] = {"i": [e[0] for e in queue], "n": [e[2] for e in queue]}
        if promise:
            md.update(promise)
        self._out("ev", self.pa.array([e[1] for e in queue], type=self.pa.int64()), md)

    def _flush_copies(self) -> None:
        """Send the lossless copies of what the data messages already carried (their
        events, the watermark promise); see _send_outputs."""
        self.ctrl_due = 0
        w, wc = self.ctrl_promise
        queue, self.ev_copies = self.ev_copies, []
        self._send_events(queue, {"w": w, "wc": wc})
        if self.wm_to and not (queue and self.ev_to >= self.wm_to):
            self._out("wm", self.pa.array([w, *wc], type=self.pa.int64()))

    def _event(self, p: str, i: int, key: int, name: str) -> None:
        """Event number ``i`` of node ``p`` (at tag ``key``), once however often it comes."""
        ahead, got = self.ev_ahead[p], self.got_ev[p]
        if i == got and not ahead:  # the next one, none waiting: the usual case
            self.got_ev[p] = got + 1
        elif i < got or i in ahead:
            return
        else:
            ahead.add(i)
            while self.got_ev[p] in ahead:
                ahead.discard(self.got_ev[p])
                self.got_ev[p] += 1
        if self.subs.get(name) or name in BUILTIN_EVENTS:
            self._push_event(key, name)

    def _send_fault(self, fault: Fault) -> None:
        self.n_fault_sent += 1
        self._out(
            "fault", self.pa.array([0], type=self.pa.int64()), {"f": json.dumps(fault.to_dict())}
        )

    # -- messages ------------------------------------------------------------------------
    def _send_outputs(self, promise: int | None = None) -> None:
        """Send the local outputs remote nodes consume that are not sent yet, then the
        queued events. With ``promise`` (the watermark as of now), the data carries it
        with the message counts it covers, and the events ride along too, so a consumer
        (even one triggered by such an event) has all it needs in one message.

        The lossless copies of both (events on ``ev``, the watermark on ``wm``: the data
        path can drop) follow ``CTRL_DEFER_NS`` later when the data reached every node
        that hears this node's control outputs, not while those nodes are handling the
        data: a second message at once would compete with them for the CPU, and a
        consumer that lost the data learns of it that much later (it asks again)."""
        # one pass (this runs between a step and its consumers): the counts, and the
        # new messages by bundle
        sent = self.sent
        counts = [self.n_ev_sent, self.n_fault_sent]
        bundles: dict[str, list[tuple[Any, str, int]]] = {}
        for stream, i, b in self.out_bundles:
            n = len(stream.keys)
            counts.append(n)
            q = sent[i]
            if q < n:
                msgs = bundles.get(b)
                if msgs is None:
                    msgs = bundles[b] = []
                while q < n:
                    msgs.append((stream, i, q))
                    q += 1
                sent[i] = n
        if not bundles:
            if self.ev_queue:
                self._flush_events()
            return
        w, wc = promise, (None if promise is None else counts)
        evs = [x for e in self.ev_queue for x in e] if self.ev_queue else None
        reached: set[str] = set()
        for b, msgs in bundles.items():
            self._send_bundle(b, msgs, (w, wc, evs))
            reached = reached | self.bundle_to[b] if reached else self.bundle_to[b]
        if w is not None and wc is not None and reached >= self.ctrl_to:
            self.ev_copies += self.ev_queue
            self.ev_queue = []
            self.ctrl_promise = (w, wc)
            self.announced = max(self.announced, w)  # the copy will say so, losslessly
            if not self.ctrl_due:
                self.ctrl_due = monotonic_ns() + CTRL_DEFER_NS
        elif self.ev_queue:
            self._flush_events(None if w is None else {"w": w, "wc": wc})
            if w is not None and w > self.announced and self.ev_to >= self.wm_to:
                self.announced = w

    def _send_bundle(self, b: str, msgs: list[tuple[Any, str, int]], extra: Extra) -> None:
        """Send messages ``(stream, stream id, seq)`` on dora output ``b``, as one dora
        message per ``BUNDLE_MAX`` (:func:`pack_bundle`); the watermark promise and the
        events in ``extra`` ride on the last one (it covers them all)."""
        for at in range(0, len(msgs), BUNDLE_MAX):
            last = at + BUNDLE_MAX >= len(msgs)
            payload, head = pack_bundle(
                self.pa, msgs[at : at + BUNDLE_MAX], extra if last else NO_EXTRA
            )
            self._out(b, payload, {"h": head})

    def _log_new(self) -> None:
        """Log the records made since the last call and the messages they output
        (after their messages were sent: encoding a large value for the log never
        delays its consumers); then drop what is logged and no step here can read
        again (``Engine.compact``), so a node does not hold a long run's records and
        values (docs/dora.md, "Memory")."""
        self.log_due = 0
        eng, w = self.engine, self.writer
        raw = eng.raw
        if self.n_logged < len(raw):
            eng.writer = w
            try:
                for rec in raw[self.n_logged :]:
                    eng.write_step(rec)
                    outs = rec[R.outs]
                    if outs is None:
                        continue
                    rt = eng.rt_list[rec[R.flow]]
                    pairs = ((rt.out_stream, outs),) if type(outs) is int else outs
                    for stream, i in pairs:
                        w.message(stream.message(i), rec[R.wall_end], full=rt.log_full)
                self.n_logged = len(raw)
                now = monotonic_ns()
                # eng.writer is set: compact keeps what the writer's queue still reads
                if now >= self.compact_due:
                    self.compact_due = now + COMPACT_EVERY_NS
                    self.n_logged -= len(eng.compact(hold=self._rescued()))
                    self.compact_ns_max = max(self.compact_ns_max, monotonic_ns() - now)
            finally:
                eng.writer = None
        while self.n_drops < len(eng.drops):
            w.drop(eng.drops[self.n_drops])
            self.n_drops += 1

    def _out(self, output: str, data: Any, md: dict[str, Any] | None = None) -> None:
        """Send on a dora output. A failure means this node lost its daemon (its
        machine went away): sending stops and the loop ends the node (``_Lost``)."""
        if self.disconnected is not None:
            return
        try:
            self.node.send_output(output, data, md)
        except RuntimeError:
            # Once more, a little later: a full shared-memory pool frees as consumers
            # release buffers; a daemon that is gone stays gone.
            sleep_until_ns(monotonic_ns() + SEND_RETRY_NS)
            try:
                self.node.send_output(output, data, md)
            except RuntimeError as e:
                self.disconnected = f"{output}: {e}".splitlines()[0]

    def _out_bound(self, rt: FlowRT, key: int) -> int:
        """The smallest tag key an output of ``rt``'s step at ``key`` can have
        (docs/design.md §3.3): ``(t + L, 0)`` for a latency L > 0, else a microstep
        later (``"asap"``: at least that), its own tag under ``semantics="arrival"``."""
        if self.arrival:
            return key
        lat = rt.latency_ns
        if lat:
            return ((key >> MICRO_BITS) + lat) << MICRO_BITS
        return key + 1

    def _watermark(self) -> int:
        """The tag key up to which this node's outputs are final: one below the
        smallest output tag any of its steps still to come can have — the rest of
        the current tag, the scheduled ticks and events, and the trigger flows a
        remote event could still start. With a latency L > 0 that is up to L ahead
        of the step itself (its consumers need not wait while it computes)."""
        b = INF
        for rt in self.remaining:
            b = min(b, self._out_bound(rt, self.cur_key))
        for key, prio, _, payload in self.heap:
            for rt in payload[4] if prio else self.subs.get(payload, ()):
                b = min(b, self._out_bound(rt, key))
        if self.remote_triggered:
            e = self._events_bound()
            if e < INF:
                b = min(b, *(self._out_bound(rt, e) for rt in self.remote_triggered))
        return INF if b >= INF else b - 1

    def _announce(self, force: bool = False) -> None:
        """Send this node's watermark on ``wm`` if it moved (and any queued event)."""
        if self.ev_queue:
            self._flush_events()
        if not self.wm_to:
            return  # nobody waits on this node
        wm = self._watermark()
        if wm > self.announced or force:
            self.announced = wm
            self._send_wm(wm)

    def _send_wm(self, wm: int) -> None:
        if self.ev_queue or self.ctrl_due:
            self._flush_events()
        if not self.wm_to:
            return  # nobody waits on this node
        counts = [self.n_ev_sent, self.n_fault_sent, *(self.sent[i] for _, i in self.out)]
        self._out("wm", self.pa.array([wm, *counts], type=self.pa.int64()))

    def _events_bound(self) -> int:
        """The smallest tag key at which a remote event could still arrive."""
        b = INF
        for p in self.events_from:
            if p in self.dead or p in self.lost:
                continue
            w = self.wm[p]
            b = min(b, INF if w >= INF else w + 1)
        return b

    def _apply_wm(self, p: str) -> None:
        """Apply the highest watermark of ``p`` whose messages have all arrived (they
        come on other dora paths, and a data message may carry one too)."""
        pend = self.wm_pending[p]
        if not pend:
            return
        best = self.wm[p]
        for wm, counts, _ in pend:
            if wm > best and self._covered(p, counts):
                best = wm
        if best > self.wm[p]:
            self._raise_wm(p, best)
        self.wm_pending[p] = [e for e in pend if e[0] > best]

    def _covered(self, p: str, counts: list[int]) -> bool:
        """Whether everything a watermark of ``p`` counts has arrived: its events, the
        faults it latched before it (taken first), the messages of each output heard."""
        n_got_ev = self.got_ev.get(p)
        if n_got_ev is not None and n_got_ev < counts[0]:
            return False
        if self.got_faults.get(p, 0) < counts[1]:
            return False
        got = self.got
        # a loop, not all(...): a generator is one more code object on the path from
        # a message to its step, 5-7 us there (measured), as each runs cold
        for i, j in self.heard_at[p]:  # noqa: SIM110
            if got[i] < counts[j]:
                return False
        return True

    def _raise_wm(self, p: str, wm: int) -> None:
        self.wm[p] = wm
        self.timed_out.pop(p, None)
        self.lost.discard(p)

    def _repair(self) -> None:
        """Ask producers to resend data messages that were sent but have not arrived
        (dora's direct path can drop them):

        - a gap: a later message of the stream came ``NACK_GAP_NS`` ago and this one
          did not (a producer's messages on one path come in order; the grace covers
          one that took the daemon path, e.g. too large for shared memory);
        - a watermark: the oldest one still waiting for its messages (the first: they
          are kept in arrival order) came ``NACK_AFTER_NS`` ago; then what the newest
          one counts is asked for (not by the newest's age: a steady stream keeps that
          young). It finds a lost last message, which leaves no gap.

        A message still missing is asked for again every ``NACK_AFTER_NS``."""
        now = monotonic_ns()
        for i, since in list(self.gap_since.items()):
            if now - since >= NACK_GAP_NS:
                self._nack(i, max(self.early[i]), now)
        for p, pend in self.wm_pending.items():
            if not pend or p in self.dead or now - pend[0][2] < NACK_AFTER_NS:
                continue
            newest = max(pend, key=lambda e: e[0])[1]
            for i, j in self.heard_at[p]:
                self._nack(i, newest[j], now)

    def _nack(self, i: str, upto: int, now: int) -> None:
        """Ask for the messages of input ``i`` before ``upto`` that have not arrived,
        unless that was asked less than ``NACK_AFTER_NS`` ago."""
        have, p = self.got[i], self.producer_of[i]
        if have >= upto or p in self.dead or now - self.nacked.get(i, -INF) < NACK_AFTER_NS:
            return
        early = self.early[i]
        missing = [q for q in range(have, upto) if q not in early][:NACK_MAX]
        if missing:
            self.nacked[i] = now
            self.nacks += len(missing)
            self._out(
                "nack", self.pa.array([0], type=self.pa.int64()), {"p": p, "o": i, "q": missing}
            )

    def _resend(self, md: dict[str, Any]) -> None:
        if md.get("p") != self.name:
            return
        out_id = md["o"]
        stream = self.out_by_id.get(out_id)
        if stream is None:
            return
        qs = [int(q) for q in md["q"] if 0 <= int(q) < self.sent[out_id]]
        # a message dropped from memory (Engine.compact) is not sent again: it was
        # logged, and the consumer's staleness and loss rules take it from there
        kept = [q for q in qs if stream.keys[q] >= 0]
        self.resend_gone += len(qs) - len(kept)
        qs = kept
        self.resent += len(qs)
        if qs:
            self._send_bundle(self.bundle_out[out_id], [(stream, out_id, q) for q in qs], NO_EXTRA)

    def _handle(self, ev: dict[str, Any]) -> None:
        kind = ev["type"]
        if kind == "INPUT":
            iid: str = ev["id"]
            if iid == WAKE:
                return
            md = ev.get("metadata") or {}
            if iid in self.bundle_from:
                self._bundle(iid, ev["value"], md)
            elif iid.startswith("w_"):
                p = iid[2:]
                vals = ev["value"].to_pylist()  # the watermark, then its counts
                self._promise(p, vals[0], vals[1:])
            elif iid.startswith("e_"):
                p = iid[2:]
                for i, key, name in zip(md["i"], ev["value"].to_pylist(), md["n"], strict=True):
                    self._event(p, i, key, name)
                self._promise(p, md.get("w"), md.get("wc"))
            elif iid.startswith("n_"):
                self._resend(md)
            elif iid.startswith("f_") and "ready" in md:
                self.ready.add(md["ready"])
            elif iid.startswith("f_"):
                p = iid[2:]
                self.got_faults[p] = self.got_faults.get(p, 0) + 1
                f = Fault.from_dict(json.loads(md["f"]))
                # Latched in another node: safe actions here, recorded where raised.
                self.engine.supervisor.mirror(f, tag_key(*f.tag) + 1)
                if p in self.wm_pending:
                    self._apply_wm(p)
        elif kind == "INPUT_CLOSED":
            iid = ev["id"]
            if iid.startswith("w_"):
                p = iid[2:]
                if self.wm[p] < INF:
                    self.dead.add(p)
        elif kind == "ERROR":
            err = str(ev.get("error")).splitlines()[0]
            if "fatal" in err:  # dora: the connection to this node's daemon broke
                self.disconnected = err
            elif "timed out" not in err:  # a timed-out wait is not an error here
                self.dora_errors += 1
                if len(self.dora_error_msgs) < 3:
                    self.dora_error_msgs.append(err)
        elif kind == "STOP":
            if ev.get("id") == "ALL_INPUTS_CLOSED":  # upstream ended or died: run on
                self.closed_by = "ALL_INPUTS_CLOSED"
                self._closed()
            elif self.stop_reason is None:
                self.stop_reason = "dora stop"

    def _bundle(self, b: str, value: Any, md: dict[str, Any]) -> None:
        """One dora message of bundle ``b`` (:func:`pack_bundle`): its messages
        appended, then its events and the watermark promise it carries."""
        msgs, (w, wc, evs) = unpack_bundle(value, md["h"])
        if len(value):
            self.shm_in = True
        for iid, q, k, t, v in msgs:
            if iid in self.inputs:
                self._message(iid, q, k, t, v)
        p = self.bundle_from[b]
        if evs and p in self.ev_ahead:
            for j in range(0, len(evs), 3):
                self._event(p, evs[j], evs[j + 1], evs[j + 2])
        self._promise(p, w, wc)

    def _promise(self, p: str, w: int | None, counts: list[int] | None) -> None:
        """Take the watermark promise ``w`` (and the message ``counts`` it covers) a
        message of node ``p`` carries, if any; apply what can be applied."""
        if w is not None and counts is not None:
            pend = self.wm_pending[p]
            if not pend and w > self.wm[p] and self._covered(p, counts):
                self._raise_wm(p, w)  # the usual case: complete on arrival
                return
            pend.append((w, counts, monotonic_ns()))
        self._apply_wm(p)

    def _message(self, iid: str, q: int, k: int, t: int, v: Any) -> None:
        stream, early = self.inputs[iid], self.early[iid]
        n = len(stream.keys)
        if q == n and not early:  # the next one, none waiting: the usual case
            stream.append(k, t, v)
            self.got[iid] = n + 1
            return
        if q < n:
            return  # a resent copy of a message that arrived after all
        early[q] = (k, t, v)
        while len(stream) in early:  # append in sequence order (IDs are positions)
            k, t, v = early.pop(len(stream))
            stream.append(k, t, v)
            self.got[iid] += 1
        if early:  # a gap before it: see _repair
            if iid not in self.gap_since:
                self.gap_since[iid] = monotonic_ns()
        elif iid in self.gap_since:
            del self.gap_since[iid]

    def _progress(self) -> int:
        """A tag key no local step still to come is below."""
        b = min(self.cur_key, self.heap[0][0] if self.heap else INF)
        return min(b, self._events_bound()) if self.remote_triggered else b

    def _release_inputs(self, copy_backlog: int = 0) -> None:
        """Move received arrays out of dora's shared memory: a stream keeps every
        message, and a pool whose buffers stay referenced fills up (then the
        producer's next large send fails). A message of a ``droppable`` stream that
        no step still to come can read (a newer one is visible at every such tag) is
        dropped; any other is copied once a newer one arrived (the copy holds the same
        bytes: same hash, same trace) — before a wait only past ``copy_backlog`` of
        them, else after a step, off the path to the next step. The newest stays
        zero-copy."""
        self.shm_in = False
        progress = -1
        for iid, stream in self.inputs.items():
            i, last = self.released[iid], len(stream) - 1
            if i >= last:
                continue
            vals, keys = stream.values, stream.keys
            if iid in self.droppable:
                if progress < 0:
                    progress = self._progress()
                while i < last and keys[i + 1] <= progress:
                    v = vals[i]
                    if type(v) is np.ndarray and v.nbytes >= SHM_MIN_BYTES and not v.flags.owndata:
                        vals[i] = RELEASED
                        self.n_freed["dropped"] += 1
                    i += 1
            elif last - i > copy_backlog:
                while i < last:
                    v = vals[i]
                    if type(v) is np.ndarray and v.nbytes >= SHM_MIN_BYTES and not v.flags.owndata:
                        c = v.copy()
                        c.flags.writeable = False
                        vals[i] = c
                        self.n_freed["copied"] += 1
                    i += 1
            self.released[iid] = i

    def _poll(self, timeout_s: float | None) -> None:
        """Handle what has arrived, waiting up to ``timeout_s`` for the first event
        (None: until one arrives; the wake timer's comes within ``WAKE_NS``). What
        arrived is handled and nothing else, so a step it makes due follows at once;
        the repairs and watermark announcements it leads to come at the next poll
        (after that step, which carries this node's newest promise anyway)."""
        self._repair()
        self._announce()
        if self.ctrl_due or self.log_due:
            now = monotonic_ns()
            if self.ctrl_due and now >= self.ctrl_due:
                self._flush_copies()
            if self.log_due and now >= self.log_due:
                self._log_new()
        if self.shm_in and timeout_s != 0:
            # a large array arrived (in dora's shared memory) and no step ran since:
            # let go of what it superseded before waiting, not on the way to a step
            self._release_inputs(RELEASE_BACKLOG)
        batch: list[Any] = []
        if self.closed:  # every sender is gone: nothing more will arrive
            if timeout_s != 0:
                sleep_until_ns(monotonic_ns() + round((timeout_s or WAKE_MS / 1e3) * 1e9))
        else:
            try:
                if timeout_s is None:
                    ev = self.node.next()
                    if ev is None:  # the event stream ended
                        self.closed_by = "event stream ended"
                        self._closed()
                else:
                    ev = self.node.next(timeout=timeout_s) if timeout_s > 0 else None
                # the one that woke us is handled at once (it may be all a step
                # waits for); the others at the next poll
                batch = [ev] if ev is not None else self.node.drain() or []
            except RuntimeError as err:  # dora: "Channel is closed" once all inputs closed
                self.closed_by = str(err).splitlines()[0]
                self._closed()
        for e in batch:
            if e is not None:
                self._handle(e)
        if self.stop_reason is not None:
            raise _Stop
        if self.disconnected is not None:
            raise _Lost(self.disconnected)

    def _closed(self) -> None:
        self.closed = True
        for p, w in self.wm.items():
            if w < INF:
                self.dead.add(p)

    def _poll_until(self, deadline_ns: int) -> None:
        """Poll, waiting at most until ``deadline_ns``. A far deadline is waited for
        without a timeout (see ``WAKE``): the loop comes back within ``WAKE_NS`` and
        waits again. Deferred work (``ctrl_due``, ``log_due``) shortens only a wait
        that has a timeout anyway; else it is done at the next wake, at most
        ``WAKE_NS`` after it was due."""
        now = monotonic_ns()
        left = deadline_ns - now
        if left > WAKE_NS + WAKE_SLACK_NS:
            self._poll(None)
            return
        for due in (self.ctrl_due, self.log_due):
            if due and due - now < left:
                left = due - now
        self._poll(left / 1e9 if left > 0 else 0)

    # -- the loop --------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from dora import Node

        self.node: Any = Node()
        if self.watchdogs:
            # This thread runs the node's realtime flows: SCHED_FIFO and 1 ns timer
            # slack where permitted (dora's threads, made above, and the log
            # writer's keep their priority).
            elevate(self.name)
        # This thread's steps and sends are what the latency is made of; the log
        # writer's thread yields the GIL to it within 0.5 ms, not 5 (as on the trio
        # backend with a realtime thread).
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.engine.start(self.local)
        for rt in self.local:
            rt.fast = self.engine.step_fn(rt)
        self.frozen.start()  # a full GC pass would stall this loop (FrozenGc)
        status: dict[str, Any] = {"node": self.name, "flows": [rt.name for rt in self.local]}
        try:
            self.start_wall = self._common_start()
            self.mono0 = monotonic_ns() + (self.start_wall - wall_ns())
            status["ready_before_start_ms"] = (self.mono0 - monotonic_ns()) / 1e6
            self._announce(force=True)
            self._loop()
            status["ended"] = "until"
        except (_Stop, _Lost) as e:
            lost = isinstance(e, _Lost)
            status["ended"] = "disconnected" if lost else "stopped"
            if lost:
                status["detail"] = str(e)
            else:
                status["stopped_by"] = self.stop_reason
            stopped = []
            for act in self.actuators:  # safe actions first, then the log
                try:
                    act.safe_stop()
                    stopped.append(getattr(act, "name", type(act).__name__))
                except Exception as err:  # one broken actuator must not stop the others
                    status.setdefault("safe_stop_errors", []).append(f"{type(err).__name__}: {err}")
            status["safe_stop"] = stopped
            self._log_new()
            why = f"disconnected: {e}" if lost else self.stop_reason
            self.writer.stats({"dora_node": self.name, "stopped_by": why, "safe_stop": stopped}, 0)
        except Exception as e:
            status["ended"] = "error"
            notes = "; ".join(getattr(e, "__notes__", []))
            status["error"] = f"{type(e).__name__}: {e}" + (f" ({notes})" if notes else "")
            status["traceback"] = traceback.format_exc()
            self._log_new()  # what ran before the failing step
            return status
        self.cur_key = INF
        self._log_dead_inputs()
        self._send_outputs()
        self._send_wm(INF)
        self._log_new()
        status["late_steps"] = self.late_steps
        status["late_ports"] = self.late_why
        status["closed_by"] = self.closed_by
        status["received"] = {
            self.inputs[i].name: [len(self.inputs[i]), sorted(self.early[i])[:3]]
            for i in sorted(self.inputs)
        }
        status["watermarks"] = {p: self.wm[p] for p in sorted(self.wm)}
        status["nacked"] = self.nacks
        status["shm_released"] = self.n_freed
        status["resent"] = self.resent
        status["resend_gone"] = self.resend_gone
        status["records_dropped"] = self.engine.raw_dropped
        status["messages_freed"] = self.engine.messages_freed
        status["compact_ms_max"] = round(self.compact_ns_max / 1e6, 3)
        status["max_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        status["pending_watermarks"] = {p: len(v) for p, v in sorted(self.wm_pending.items())}
        status["dead_inputs"] = sorted(self.dead)
        status["dora_errors"] = [self.dora_errors, self.dora_error_msgs]
        status["lost_inputs"] = sorted(self.lost | set(self.timed_out))
        return status

    def _common_start(self) -> int:
        """The run's t = 0 (wall ns): the launcher's, unless the nodes came up after
        it. Every node tells the first node (by name) it is ready (on ``fault``, which
        every node hears); once all are, that node names t = 0 — the launcher's or
        ``START_MARGIN`` from now, whichever is later — and sends it on ``t0``."""
        names = sorted(self.run_cfg["wiring"]["nodes"])
        leader = self.name == names[0]
        if not leader:
            self._out("fault", self.pa.array([0], type=self.pa.int64()), {"ready": self.name})
        end = monotonic_ns() + START_TIMEOUT_NS
        while monotonic_ns() < end:
            if leader and self.ready >= set(names[1:]):
                t0 = max(self.start_wall, wall_ns() + START_MARGIN_NS)
                if len(names) > 1:
                    self._out("t0", self.pa.array([t0], type=self.pa.int64()))
                return t0
            ev = self.node.next(timeout=0.05)
            if ev is None:
                if self.stop_reason is not None:
                    raise _Stop
                continue
            if ev["type"] == "INPUT" and ev["id"] == "t0":
                return int(ev["value"].to_pylist()[0])
            self._handle(ev)
        waiting = sorted(set(names[1:]) - self.ready) if leader else [names[0]]
        raise RuntimeError(f"node {self.name}: no start: waited 60 s for {', '.join(waiting)}")

    def _rescued(self) -> dict[str, int]:
        """Per input stream, the oldest message ``_log_dead_inputs`` would log now
        (compaction keeps them: their producer may die before its log has them)."""
        return {s.name: _rescue_from(s) for s in self.inputs.values() if len(s)}

    def _log_dead_inputs(self) -> None:
        """Log what this node received from nodes that died in its last
        ``RESCUE_NS``: a dead node's part loses its unflushed tail (up to its flush
        interval), so replay finds those messages here (the merge keeps one copy), as
        their producer logs them: IDs only for a ``log="ids"`` flow."""
        for iid, stream in sorted(self.inputs.items()):
            p = next((n for n, outs in self.outputs_of.items() if iid in outs), None)
            if p is None or (p not in self.dead and p not in self.lost) or not len(stream):
                continue
            full = self.engine.rts[stream.name.rpartition(".")[0]].log_full
            for i in range(_rescue_from(stream), len(stream)):
                self.writer.message(stream.message(i), wall_ns(), full=full)

    def _loop(self) -> None:
        until_key = self.until_ns << MICRO_BITS
        heap = self.heap
        polled = False  # a wait just polled: what arrived is handled already
        while True:
            if not polled:
                self._poll(0)
            polled = True
            key = heap[0][0] if heap else INF
            ebound = self._events_bound()
            if key >= until_key:
                if ebound >= until_key:
                    return
                # A remote event before until may still come: wait for it, bounded.
                end = self.mono0 + self.until_ns + DEFAULT_MAX_WAIT_NS
                if monotonic_ns() >= end:
                    self._mark_lost_events()
                    if self._events_bound() >= until_key:
                        return
                    polled = False
                    continue
                self._poll_until(end)
                continue
            t_ns = key >> MICRO_BITS
            deadline = self.mono0 + t_ns
            if monotonic_ns() < deadline:
                self._poll_until(deadline)
                continue
            if ebound <= key and not self.arrival:
                if monotonic_ns() < deadline + DEFAULT_MAX_WAIT_NS:
                    self._poll_until(deadline + DEFAULT_MAX_WAIT_NS)
                    continue
                self._mark_lost_events()
                if self._events_bound() <= key:
                    polled = False
                    continue
            self._run_tag(key, t_ns, deadline)
            polled = False

    def _mark_lost_events(self) -> None:
        now = monotonic_ns()
        for p in self.events_from:
            if p not in self.dead and p not in self.lost:
                first = self.timed_out.setdefault(p, now)
                if now - first >= self.lost_after_ns:
                    self.lost.add(p)

    def _run_tag(self, key: int, t_ns: int, deadline: int) -> None:
        heap = self.heap
        due: list[FlowRT] = []
        self.cur_key = key
        while heap and heap[0][0] == key:
            _, prio, _, payload = heapq.heappop(heap)
            if prio:
                payload[0] += 1
                self._push_rate(payload)
                flows = payload[4]
            else:
                self._pending.discard((key, payload))
                if payload in BUILTIN_EVENTS:
                    builtin_event(self.engine.supervisor, key, payload)
                flows = self.subs.get(payload, ())
            for rt in flows:
                if rt not in due:
                    due.append(rt)
        if len(due) > 1:
            due.sort(key=lambda rt: rt.index)
        self.remaining = due[:]
        for rt in due:
            self._step(rt, key, t_ns, deadline)
        self.cur_key = INF
        self._announce()

    def _step(self, rt: FlowRT, key: int, t_ns: int, deadline: int) -> None:
        late: list[str] = []
        if not self.arrival:
            end = deadline + self.max_wait_ns[rt.index]
            for port, p in self.remote_ports[rt.index]:
                while self.wm[p] < key:
                    if p in self.dead or p in self.lost:
                        late.append(port)
                        self.late_why["dead" if p in self.dead else "lost"] += 1
                        break
                    now = monotonic_ns()
                    if now >= end:
                        late.append(port)
                        self.late_why["max_wait"] += 1
                        first = self.timed_out.setdefault(p, now)
                        if now - first >= self.lost_after_ns:
                            self.lost.add(p)
                        break
                    self._poll_until(end)
        self.wall0[(rt.index, rt.ticks)] = w0 = wall_ns()  # the tick it is about to get
        if self.watchdogs and rt.index in self.watchdogs:
            self.watchdogs[rt.index].tick(monotonic_ns() - deadline, key_tag(key), w0)
        if not late:
            rt.fast(key, t_ns)
        else:
            self.late_steps += 1
            eng = self.engine
            done = eng.run_step(rt, key, t_ns, frozenset(late))
            if done is not None:
                eng.finish(*done)
        self.remaining.remove(rt)
        self._send_outputs(self._watermark())
        if not self.log_due:  # logged a little later: see CTRL_DEFER_NS
            self.log_due = monotonic_ns() + CTRL_DEFER_NS
        self.frozen.tick()
        self._release_inputs()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args:  # as dora starts it: the run directory and node name by environment
        args = [
            os.environ.get("RETRIEVER_DORA_RUNDIR", ""),
            os.environ.get("RETRIEVER_DORA_NODE", ""),
        ]
    if len(args) != 2 or not all(args):
        sys.stderr.write("usage: python -m retriever._dora_node RUNDIR NODE\n")
        return 2
    rundir, name = args
    cwd = os.environ.get("RETRIEVER_DORA_CWD")
    if cwd:
        os.chdir(cwd)
    status_path = os.path.join(rundir, f"{name}.status.json")
    node: NodeRun | None = None
    try:
        node = NodeRun(rundir, name)

        def on_signal(signum: int, frame: Any) -> None:
            assert node is not None
            if node.stop_reason is None:
                node.stop_reason = signal.Signals(signum).name

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
        status = node.run()
    except Exception as e:
        status = {
            "node": name,
            "ended": "error",
            "error": f"{type(e).__name__}: {e}",
            "traceback": traceback.format_exc(),
        }
    finally:
        if node is not None:
            node.writer.close()
    with open(status_path + ".tmp", "w") as f:
        json.dump(status, f)
    os.replace(status_path + ".tmp", status_path)
    return 1 if status.get("ended") == "error" else 0


if __name__ == "__main__":
    raise SystemExit(main())
