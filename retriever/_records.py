"""Messages, step records, faults and drops: the trace a run produces.

These are the records the in-memory ``RunResult`` keeps and the MCAP log stores; the
log serializes them with :meth:`to_dict` / :meth:`from_dict` (plain msgpack-able data),
so both sides share one definition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

__all__ = ["ROW", "Drop", "Fault", "Message", "R", "RawStep", "StepRecord", "StepRow", "Tag"]

Tag = tuple[int, int]
"""``(t_ns, microstep)``, ordered lexicographically."""

# Tags are also packed into one int for fast ordering: t_ns * 2**20 + microstep.
MICRO_BITS = 20
MICRO_MAX = (1 << MICRO_BITS) - 1


def tag_key(t_ns: int, m: int) -> int:
    return (t_ns << MICRO_BITS) | m


def key_tag(key: int) -> Tag:
    return (key >> MICRO_BITS, key & MICRO_MAX)


class RawStep(NamedTuple):
    """A step record as the engine keeps it while a run goes: the one in-memory layout
    that the sim and live backends, the realtime thread and process, the trace and the
    log writer share.

    The engine stores records as plain tuples in this field order and reads them
    through the indices in :data:`R` (``r[R.key]``): the garbage collector untracks a
    plain tuple of scalars, but never an instance of a tuple subclass, and a traced run
    keeps every record — as ``RawStep`` instances they cost 26 % more instructions per
    sim step (callgrind). ``RawStep._make(r)`` gives the named view where speed does not
    matter.

    ``outs``: None, an int (the index of the one message on the flow's ``"out"``
    stream), or ``((Stream, index), ...)``. ``sels``: one selection per input port
    (see ``_edges.Selection``). A record's wall start is not kept here: in sim it is
    the previous record's ``wall_end``; live backends measure it apart.
    """

    flow: int  # index of the flow in the run (flows sorted by name)
    tick: int
    key: int  # tag key (tag_key(t_ns, m))
    skipped: str | None
    sels: tuple[Any, ...]
    outs: Any
    events: list[str] | None
    detail: dict[str, Any] | None
    wall_end: int
    late: tuple[str, ...] | None


#: A step record as stored: a plain tuple in :class:`RawStep`'s field order.
Raw = tuple[Any, ...]
#: Field indices of a :class:`RawStep` (``r[R.outs]``).
R: Any = RawStep(*range(len(RawStep._fields)))  # ints, not the field types


class StepRow(NamedTuple):
    """A step record as the log stores it: its fields in this order, as a msgpack
    array (``StepRecord.to_row`` / ``StepRecord.from_row`` are its codec; the reader
    and replay read rows through the indices in :data:`ROW`)."""

    flow: str
    tick: int
    tag: Any  # [t_ns, m]
    consumed: dict[str, list[str]]
    outputs: list[str]
    output_hashes: list[str]
    skipped: str | None
    late: Any  # list of ports
    wall_start: int
    wall_end: int
    events: Any  # list of event names
    detail: dict[str, Any] | None


#: Field indices of a :class:`StepRow` (``row[ROW.tag]``).
ROW: Any = StepRow(*range(len(StepRow._fields)))  # ints, not the row types


def is_exact_row(row: Any) -> bool:
    """Whether ``row`` is a list with the types the writer gives a record's fields (the
    flow name and the tag's values are checked apart)."""
    return (
        type(row) is list
        and len(row) == 12
        and type(row[1]) is int
        and type(row[2]) in (list, tuple)
        and type(row[3]) is dict
        and type(row[4]) is list
        and type(row[5]) is list
        and (row[6] is None or type(row[6]) is str)
        and type(row[7]) is list
        and type(row[8]) is int
        and type(row[9]) is int
        and type(row[10]) is list
        and (row[11] is None or type(row[11]) is dict)
        and all(type(ids) is list for ids in row[3].values())
    )


class Message:
    """One message on a stream: ``id = "<flow>.<output>#<seq>"``.

    ``tag_key`` packs the message's tag; ``t_ns`` is its event time (the tick time of
    the step that produced it, or a source sample's time).
    """

    __slots__ = ("id", "seq", "stream", "t_ns", "tag_key", "value")

    def __init__(self, stream: str, seq: int, tag_key: int, t_ns: int, value: Any) -> None:
        self.stream = stream
        self.seq = seq
        self.id = f"{stream}#{seq}"
        self.tag_key = tag_key
        self.t_ns = t_ns
        self.value = value

    @property
    def tag(self) -> Tag:
        return key_tag(self.tag_key)

    @property
    def event_time(self) -> float:
        return self.t_ns / 1e9

    def __repr__(self) -> str:
        return f"Message({self.id}, tag={self.tag}, t={self.event_time:.9f})"


class StepRecord:
    """One tick of one flow (docs/design.md §7), executed or skipped.

    Fields: ``flow``, ``tick``, ``tag`` ``(t_ns, m)``, ``consumed`` {port: [ids]},
    ``outputs`` [ids], ``output_hashes`` [hex], ``skipped`` (reason or None), ``late``
    [ports], ``wall_start`` / ``wall_end`` (ns, wall clock; informational only),
    ``events`` [event names emitted], ``detail`` (None, or extra per-port facts:
    ``{"chunk_index": {port: i}, "dropped": {port: n}}``).
    """

    __slots__ = (
        "consumed",
        "detail",
        "events",
        "flow",
        "late",
        "output_hashes",
        "outputs",
        "skipped",
        "tag",
        "tick",
        "wall_end",
        "wall_start",
    )

    FIELDS = StepRow._fields

    def __init__(
        self,
        flow: str,
        tick: int,
        tag: Tag,
        consumed: dict[str, list[str]],
        outputs: list[str],
        output_hashes: list[str],
        skipped: str | None = None,
        late: list[str] | None = None,
        wall_start: int = 0,
        wall_end: int = 0,
        events: list[str] | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        self.flow = flow
        self.tick = tick
        self.tag = tag
        self.consumed = consumed
        self.outputs = outputs
        self.output_hashes = output_hashes
        self.skipped = skipped
        self.late = late if late is not None else []
        self.wall_start = wall_start
        self.wall_end = wall_end
        self.events = events if events is not None else []
        self.detail = detail

    @property
    def time(self) -> float:
        """Tick time in seconds."""
        return self.tag[0] / 1e9

    def trace_key(self) -> tuple[Any, ...]:
        """Everything the determinism guarantee covers (no wall times)."""
        return (
            self.flow,
            self.tick,
            tuple(self.tag),
            tuple((p, tuple(ids)) for p, ids in self.consumed.items()),
            tuple(self.outputs),
            tuple(self.output_hashes),
            self.skipped,
            tuple(self.late),
            tuple(self.events),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "flow": self.flow,
            "tick": self.tick,
            "tag": [self.tag[0], self.tag[1]],
            "consumed": {p: list(ids) for p, ids in self.consumed.items()},
            "outputs": list(self.outputs),
            "output_hashes": list(self.output_hashes),
            "skipped": self.skipped,
            "late": list(self.late),
            "wall_start": self.wall_start,
            "wall_end": self.wall_end,
            "events": list(self.events),
            "detail": self.detail,
        }

    def to_row(self) -> list[Any]:
        """This record as a :class:`StepRow` list (the container types a log's rows
        have; the tag as ``(t, m)``)."""
        t, m = self.tag
        return [
            self.flow,
            self.tick,
            (t, m),
            self.consumed,
            list(self.outputs),
            list(self.output_hashes),
            self.skipped,
            list(self.late),
            self.wall_start,
            self.wall_end,
            list(self.events),
            self.detail,
        ]

    @classmethod
    def from_row(cls, row: Any) -> StepRecord:
        """The record of an exact row (:func:`is_exact_row`), with fresh containers (a
        decoded batch is shared)."""
        flow, tick, tag, consumed, outputs, hashes, skipped, late, ws, we, events, detail = row
        return cls(
            flow,
            tick,
            (tag[0], tag[1]),
            {p: ids[:] for p, ids in consumed.items()},
            outputs[:],
            hashes[:],
            skipped,
            late[:],
            ws,
            we,
            events[:],
            detail,
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StepRecord:
        t, m = d["tag"]
        return cls(
            flow=d["flow"],
            tick=int(d["tick"]),
            tag=(int(t), int(m)),
            consumed={p: list(ids) for p, ids in d["consumed"].items()},
            outputs=list(d["outputs"]),
            output_hashes=list(d["output_hashes"]),
            skipped=d.get("skipped"),
            late=list(d.get("late") or []),
            wall_start=int(d.get("wall_start") or 0),
            wall_end=int(d.get("wall_end") or 0),
            events=list(d.get("events") or []),
            detail=d.get("detail"),
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StepRecord):
            return NotImplemented
        return self.trace_key() == other.trace_key()

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        state = f" skipped={self.skipped!r}" if self.skipped else ""
        return (
            f"StepRecord({self.flow} tick={self.tick} tag={tuple(self.tag)}"
            f" consumed={self.consumed} outputs={self.outputs}{state})"
        )


@dataclass(frozen=True, slots=True)
class Fault:
    """A safety fault as latched by the supervisor.

    ``kind``: ``"stale"``, ``"underrun"``, ``"queue_overflow"``, ``"estop"``,
    ``"flow_error"``, ``"driver"``, ``"deadline"``, ``"command"``; ``source``: the flow,
    edge ``"a -> b"`` or driver that raised it; ``tag``: where it fired.
    """

    kind: str
    source: str
    tag: Tag
    cause: str
    wall_ns: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "source": self.source,
            "tag": [self.tag[0], self.tag[1]],
            "cause": self.cause,
            "wall_ns": self.wall_ns,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Fault:
        t, m = d["tag"]
        return cls(d["kind"], d["source"], (int(t), int(m)), d["cause"], int(d.get("wall_ns", 0)))


@dataclass(frozen=True, slots=True)
class Drop:
    """Messages dropped by a ``Queue`` edge on overflow (never silent)."""

    edge: str
    tag: Tag
    count: int
    policy: str
    ids: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "edge": self.edge,
            "tag": [self.tag[0], self.tag[1]],
            "count": self.count,
            "policy": self.policy,
            "ids": list(self.ids),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Drop:
        t, m = d["tag"]
        return cls(d["edge"], (int(t), int(m)), int(d["count"]), d["policy"], tuple(d["ids"]))
