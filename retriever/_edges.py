"""How each sync policy turns upstream history into one port's input. docs/design.md §2–§3.

One mechanism serves every backend and replay. A :class:`Stream` holds a stream's
messages as columns (tag keys, event times, values; the seq of a message is its
index). ``select`` picks what the policy consumes at a tag — a *selection*: ``None``
(nothing), an ``int`` (one message), a ``range`` (a contiguous run) or a ``tuple`` of
indices — and ``resolve`` turns a selection into the port's value. Replay builds a
small Stream from the messages a record says were consumed and calls the same
``resolve``. State a policy carries across ticks (a Queue's cursor, the chunk an
ActionChunking edge follows) changes only through ``apply``, when the step runs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from bisect import bisect_right
from typing import Any

import numpy as np

from ._errors import OutputTypeError
from ._records import Message
from ._sync import ActionChunk, ActionChunking, ActionWindow, Latest, PortMeta, Queue, Window

__all__ = [
    "Port",
    "Resolved",
    "Selection",
    "Stream",
    "make_port",
    "meta_of",
    "port_meta",
    "sel_indices",
]

Selection = None | int | range | tuple[int, ...]


def sel_indices(sel: Selection) -> tuple[int, ...] | range:
    if sel is None:
        return ()
    if isinstance(sel, int):
        return (sel,)
    return sel


class Stream:
    """All messages of one ``"<flow>.<output>"`` stream, in tag order, as columns."""

    __slots__ = ("keys", "msg_ids", "name", "prefix", "ts", "values")

    def __init__(self, name: str) -> None:
        self.name = name
        self.prefix = name + "#"
        self.keys: list[int] = []
        self.ts: list[int] = []
        self.values: list[Any] = []
        self.msg_ids: list[str] | None = None  # set when seq != index (Stream.of)

    def __len__(self) -> int:
        return len(self.keys)

    def append(self, key: int, t_ns: int, value: Any) -> int:
        keys = self.keys
        if keys and key < keys[-1]:
            raise AssertionError(f"stream {self.name}: tags must not decrease")
        # keys last: a reader in another thread finds a message through its key only
        # once its value and time are in place.
        self.values.append(value)
        self.ts.append(t_ns)
        keys.append(key)
        return len(keys) - 1

    def visible(self, key: int) -> int:
        """Number of messages with tag key <= ``key``."""
        keys = self.keys
        if not keys or keys[-1] <= key:
            return len(keys)
        return bisect_right(keys, key)

    def id(self, i: int) -> str:
        if self.msg_ids is not None:
            return self.msg_ids[i]
        return f"{self.prefix}{i}"

    def ids(self, sel: Selection) -> list[str]:
        if self.msg_ids is not None:
            return [self.msg_ids[i] for i in sel_indices(sel)]
        p = self.prefix
        return [f"{p}{i}" for i in sel_indices(sel)]

    def message(self, i: int) -> Message:
        return Message(self.name, i, self.keys[i], self.ts[i], self.values[i])

    @classmethod
    def of(cls, name: str, msgs: list[Message]) -> Stream:
        """A stream holding ``msgs`` (replay: the messages one record consumed)."""
        s = cls(name)
        s.msg_ids = [m.id for m in msgs]
        for m in msgs:
            s.keys.append(m.tag_key)
            s.ts.append(m.t_ns)
            s.values.append(m.value)
        return s


class Resolved:
    """One port's input for one tick (the generic path)."""

    __slots__ = ("action", "cause", "commit", "detail", "dropped", "sel", "stale", "value")

    def __init__(
        self,
        value: Any,
        sel: Selection,
        action: str | None = None,
        cause: str = "",
        commit: Any = None,
        detail: Any = None,
        stale: bool = False,
    ) -> None:
        self.value = value
        self.sel = sel
        self.action = action  # None (run), "wait", "skip", "fault"
        self.cause = cause
        self.commit = commit
        self.detail = detail  # extra fact for the record (chunk index, drop count)
        self.stale = stale
        self.dropped: range | None = None  # messages this tick's consumption drops


def meta_of(
    ids: tuple[str, ...],
    times_ns: Any,
    t_ns: int,
    *,
    stale: bool = False,
    late: bool = False,
    dropped: int = 0,
) -> PortMeta:
    """``inp.meta[port]``: the one builder every backend and replay use."""
    return PortMeta(
        ids,
        tuple((t_ns - t) / 1e9 for t in times_ns),
        stale=stale,
        late=late,
        missing=not ids,
        dropped=dropped,
    )


def port_meta(
    stream: Stream,
    sel: Selection,
    t_ns: int,
    *,
    stale: bool = False,
    late: bool = False,
    dropped: int = 0,
) -> PortMeta:
    """:func:`meta_of` for the selection ``sel`` of ``stream``."""
    ts = stream.ts
    return meta_of(
        tuple(stream.ids(sel)),
        [ts[i] for i in sel_indices(sel)],
        t_ns,
        stale=stale,
        late=late,
        dropped=dropped,
    )


class Port(ABC):
    """One input edge, seen from its consumer.

    Each policy's port class carries everything the engine, the backends and replay
    need to know about the policy, so none of them tests for a policy type:
    selection (:meth:`take`), resolution (:meth:`resolve`), what replay selects from
    the messages a record lists (:meth:`replay_selection`), the key of its per-port
    record detail (:attr:`detail_key`), the fault it raises (:attr:`fault_kind`),
    whether a skipped step leaves its backlog in place (:attr:`keeps_backlog`) and
    whether a realtime process can read it from shared-memory slots
    (:attr:`process_ok`).
    """

    policy: Any
    plain_latest = False
    #: the kind of the safety fault this policy raises ("" for one that never faults)
    fault_kind = ""
    #: key under which the record's ``detail`` holds this port's extra fact ("": none)
    detail_key = ""
    #: a skipped step consumes nothing: the record lists no IDs for this port
    keeps_backlog = False
    #: readable by a ``realtime="process"`` flow (newest message from a slot ring)
    process_ok = False
    #: selects only the newest visible message: a message is never read again once a
    #: newer one is visible at every tag still to come (the dora backend frees it)
    newest_only = False

    def __init__(self, name: str, where: str, policy: Any, producer: str) -> None:
        self.name = name
        self.where = where
        self.policy = policy
        self.producer = producer

    def reset(self) -> None:  # noqa: B027 - stateless policies keep the default
        """Forget state carried across ticks (start of a run or replay)."""

    @abstractmethod
    def select(self, stream: Stream, key: int, t_ns: int) -> tuple[Selection, int]:
        """What this policy consumes at tag ``key``, and the number of visible
        messages (a Queue's cursor after the step)."""

    @abstractmethod
    def resolve(self, stream: Stream, sel: Selection, t_ns: int, dropped: int = 0) -> Resolved:
        """The port's value for the selection ``sel`` of ``stream``."""

    def take(self, stream: Stream, key: int, t_ns: int) -> Resolved:
        """Select and resolve this port's input at tag ``key`` (nothing applied yet)."""
        sel, _n = self.select(stream, key, t_ns)
        return self.resolve(stream, sel, t_ns)

    def replay_selection(self, n: int) -> Selection:
        """The selection of the ``n`` messages a record lists for this port, as replay
        hands them over (in record order)."""
        return range(n)

    def apply(self, commit: Any) -> None:  # noqa: B027 - stateless policies keep the default
        """Apply the state change of a resolved input whose step ran."""


class LatestPort(Port):
    policy: Latest
    fault_kind = "stale"
    process_ok = True
    newest_only = True

    def __init__(self, name: str, where: str, policy: Latest, producer: str) -> None:
        super().__init__(name, where, policy, producer)
        # The sim backend inlines this case (no contract: never skips) on its hot path.
        self.plain_latest = policy.staleness is None and not policy.required

    def select(self, stream: Stream, key: int, t_ns: int) -> tuple[Selection, int]:
        n = stream.visible(key)
        return (n - 1 if n else None), n

    def replay_selection(self, n: int) -> Selection:
        return 0 if n else None

    def resolve(self, stream: Stream, sel: Selection, t_ns: int, dropped: int = 0) -> Resolved:
        pol = self.policy
        if sel is None:
            if pol.required:
                return Resolved(None, None, "wait", f"waiting for the first message on {self.name}")
            return Resolved(pol.default, None)
        assert isinstance(sel, int)
        age = t_ns - stream.ts[sel]
        lim = pol.staleness_ns
        if lim is not None and age > lim:
            how = pol.on_stale
            if how == "hold":
                return Resolved(stream.values[sel], sel, stale=True)
            if how == "none":
                return Resolved(None, sel, stale=True)
            cause = (
                f"input {self.name} ({stream.id(sel)}) is {age / 1e9:.6g} s old, over the "
                f"{pol.staleness:g} s staleness limit"
            )
            return Resolved(None, sel, how, cause, stale=True)
        return Resolved(stream.values[sel], sel)


class WindowPort(Port):
    policy: Window

    def select(self, stream: Stream, key: int, t_ns: int) -> tuple[Selection, int]:
        n = stream.visible(key)
        size = self.policy.size
        if size is not None:
            return range(max(0, n - size), n), n
        lo_t = t_ns - (self.policy.duration_ns or 0)
        # Event times are non-decreasing along a stream: first index with t > lo_t.
        lo = bisect_right(stream.ts, lo_t, 0, n)
        hi = bisect_right(stream.ts, t_ns, lo, n)
        return range(lo, hi), n

    def resolve(self, stream: Stream, sel: Selection, t_ns: int, dropped: int = 0) -> Resolved:
        vals = stream.values
        return Resolved(tuple(vals[i] for i in sel_indices(sel)), sel)


class QueuePort(Port):
    policy: Queue
    fault_kind = "queue_overflow"
    detail_key = "dropped"
    keeps_backlog = True

    def reset(self) -> None:
        self.cursor = 0

    def select(self, stream: Stream, key: int, t_ns: int) -> tuple[Selection, int]:
        n = stream.visible(key)
        lo, maxlen = self.cursor, self.policy.maxlen
        if n - lo > maxlen:
            if self.policy.overflow == "drop_newest":
                return range(lo, lo + maxlen), n
            return range(n - maxlen, n), n  # drop_oldest; "fault" decides in resolve
        return range(lo, n), n

    def take(self, stream: Stream, key: int, t_ns: int) -> Resolved:
        sel, n = self.select(stream, key, t_ns)
        dropped = self.dropped(sel, n)
        r = self.resolve(stream, sel, t_ns, len(dropped))
        r.commit = n
        if dropped:
            r.dropped = dropped
        return r

    def dropped(self, sel: Selection, n: int) -> range:
        """Indices this tick's consumption drops (visible, unconsumed, not selected)."""
        r = sel_indices(sel)
        assert isinstance(r, range)
        if self.policy.overflow == "drop_newest":
            return range(r.stop, n)
        return range(self.cursor, r.start)

    def resolve(self, stream: Stream, sel: Selection, t_ns: int, dropped: int = 0) -> Resolved:
        vals = stream.values
        r = Resolved(tuple(vals[i] for i in sel_indices(sel)), sel)
        if dropped:
            r.detail = dropped
            if self.policy.overflow == "fault":
                r.action = "fault"
                r.cause = (
                    f"queue {self.name} overflowed: {dropped} messages over maxlen="
                    f"{self.policy.maxlen}"
                )
        return r

    def apply(self, commit: Any) -> None:
        self.cursor = commit


class ChunkPort(Port):
    policy: ActionChunking
    fault_kind = "underrun"
    detail_key = "chunk_index"
    process_ok = True

    def reset(self) -> None:
        # The chunk being followed and the one before it (blended out), each as
        # (message ID, chunk, stream index); the tick time the current one took over.
        self.current: tuple[str, ActionChunk, int] | None = None
        self.prev: tuple[str, ActionChunk, int] | None = None
        self.takeover_ns = 0

    def replay_selection(self, n: int) -> Selection:
        return tuple(range(n)) if n else None

    def select(self, stream: Stream, key: int, t_ns: int) -> tuple[Selection, int]:
        # The newest chunk only; the chunk being blended out comes from edge state.
        n = stream.visible(key)
        return (n - 1 if n else None), n

    def resolve(self, stream: Stream, sel: Selection, t_ns: int, dropped: int = 0) -> Resolved:
        pol = self.policy
        if sel is None:
            w = ActionWindow(
                t=t_ns / 1e9,
                times=np.empty(0),
                actions=np.empty((0, 0)),
                chunk_id=None,
                elapsed=0.0,
                index=0,
                underrun=True,
            )
            return Resolved(w, None)
        idx = sel_indices(sel)
        ni = idx[-1]
        chunk = stream.values[ni]
        cid = stream.id(ni)
        if not isinstance(chunk, ActionChunk):
            raise OutputTypeError(
                f"edge {self.where}: ActionChunking needs ActionChunk values, but "
                f"{self.producer} sent {type(chunk).__name__} ({cid}); return "
                "retriever.ActionChunk(t0, dt, actions) from its step"
            )
        # Takeover bookkeeping: one rule for sim, live and replay.
        if self.current is None or self.current[0] != cid:
            prev, takeover = self.current, t_ns
        else:
            prev, takeover = self.prev, self.takeover_ns
        if len(idx) > 1:  # replay hands over (blended-out chunk, newest)
            prev = (stream.id(idx[0]), stream.values[idx[0]], idx[0])
        blend_ns = pol.blend_ns
        blending = prev is not None and blend_ns > 0 and t_ns - takeover < blend_ns
        old = prev if blending else None
        w = _window(chunk, old[1] if old else None, t_ns, pol.horizon_ns, takeover, blend_ns, cid)
        r = Resolved(
            w,
            (old[2], ni) if old else ni,
            commit=((cid, chunk, ni), prev, takeover),
            detail=w.index,
        )
        if w.underrun and pol.on_underrun == "fault":
            r.action = "fault"
            r.cause = (
                f"chunk {cid} on {self.name} ended at {chunk.end_ns / 1e9:.6g} s; "
                f"no newer chunk by {t_ns / 1e9:.6g} s (underrun)"
            )
        return r

    def apply(self, commit: Any) -> None:
        self.current, self.prev, self.takeover_ns = commit


def _window(
    c: ActionChunk,
    prev: ActionChunk | None,
    t_ns: int,
    horizon_ns: int,
    takeover_ns: int,
    blend_ns: int,
    chunk_id: str,
) -> ActionWindow:
    t0, dt, n = c.t0_ns, c.dt_ns, len(c.actions)
    elapsed = (t_ns - t0) / 1e9
    if t_ns > c.end_ns:
        return ActionWindow(
            t=t_ns / 1e9,
            times=np.empty(0),
            actions=c.actions[:0],
            chunk_id=chunk_id,
            elapsed=elapsed,
            index=n,
            underrun=True,
            _chunk=c,
        )
    i0 = max(0, -(-(t_ns - t0) // dt))
    i1 = min(n - 1, (t_ns + horizon_ns - t0) // dt)
    idx = np.arange(i0, i1 + 1)
    times_ns = t0 + idx * dt
    actions = c.actions[i0 : i1 + 1]
    alpha = 1.0
    if prev is not None:
        alpha = min(1.0, (t_ns - takeover_ns) / blend_ns)
        a = np.clip((times_ns - takeover_ns) / blend_ns, 0.0, 1.0)[:, None]
        old = np.stack([prev.at_ns(int(tt)) for tt in times_ns]) if len(idx) else actions
        actions = (1.0 - a) * old + a * actions
    return ActionWindow(
        t=t_ns / 1e9,
        times=times_ns / 1e9,
        actions=actions,
        chunk_id=chunk_id,
        elapsed=elapsed,
        index=int(i0),
        underrun=False,
        blend=alpha,
        _chunk=c,
        _prev=prev,
        _takeover_ns=takeover_ns,
        _blend_ns=blend_ns,
    )


_PORTS: dict[type, type[Port]] = {
    Latest: LatestPort,
    Window: WindowPort,
    Queue: QueuePort,
    ActionChunking: ChunkPort,
}


def make_port(name: str, where: str, policy: Any, producer: str) -> Port:
    p = _PORTS[type(policy)](name, where, policy, producer)
    p.reset()
    return p
