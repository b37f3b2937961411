"""Messages, step records, faults and drops: the trace a run produces.

These are the records the in-memory ``RunResult`` keeps and the MCAP log stores; the
log serializes them with :meth:`to_dict` / :meth:`from_dict` (plain msgpack-able data),
so both sides share one definition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["Drop", "Fault", "Message", "StepRecord", "Tag"]

Tag = tuple[int, int]
"""``(t_ns, microstep)``, ordered lexicographically."""

# Tags are also packed into one int for fast ordering: t_ns * 2**20 + microstep.
MICRO_BITS = 20
MICRO_MAX = (1 << MICRO_BITS) - 1


def tag_key(t_ns: int, m: int) -> int:
    return (t_ns << MICRO_BITS) | m


def key_tag(key: int) -> Tag:
    return (key >> MICRO_BITS, key & MICRO_MAX)


RawMessage = tuple[str, int, int, int, int, bytes | None]
"""A message as the runtime hands it to the log writer (``LogWriter.step_raw``): stream,
seq, tag key, event time (ns), wall time (ns), codec bytes of the value (None: ID only)."""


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
    """One tick of one flow (DESIGN.md §7), executed or skipped.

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

    FIELDS = (
        "flow",
        "tick",
        "tag",
        "consumed",
        "outputs",
        "output_hashes",
        "skipped",
        "late",
        "wall_start",
        "wall_end",
        "events",
        "detail",
    )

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
