"""Reading field logs: :func:`open` -> :class:`LogReader` (docs/design.md §7).

:func:`open` reads the whole file once, checking it record by record with the ``mcap``
package's record parsers, and keeps a summary per chunk ("page": its records per flow,
messages per stream, tag-key and seq ranges), not an entry per record. Reading re-reads
the pages it needs: iterating merges them in tag order, a lookup by ID finds its page
from the seq ranges, and only the last pages read are kept, so memory does not grow
with the log (docs/replay.md, "Memory").

Guarantees:

- A complete log (one with its summary and footer) is checked end to end: every chunk
  against its CRC, the data section against the data-section CRC, the summary against
  the summary CRC. Any changed byte raises :class:`~retriever.LogError` naming the byte
  offset where reading stopped making sense.
- A log cut short (``kill -9``, power loss, a full disk) reads back up to its last
  complete record; ``reader.truncated`` is then True. Its header is covered by the
  checksums in the ``retriever`` metadata record, its chunks by their CRCs, and the
  message-index records after each chunk are compared with the chunk.
- A file that is empty, not MCAP, not a Retriever log or truncated inside its header
  raises :class:`~retriever.LogError`; a format version this reader does not know raises
  :class:`~retriever.LogVersionError` naming both versions. No other exception escapes
  for bad input, and reading always terminates.

Not guaranteed: in a truncated log a changed length field of the last records can look
like the end of the file, so fewer records read back (never different ones).

``open(path, salvage=True)`` reads past damage in the data section instead of raising:
a chunk that fails its CRC (or cannot be decompressed or parsed) is skipped, and after a
damaged record header reading resumes at the next chunk that checks out. What was
skipped is in ``reader.damaged`` (:class:`DamagedRange`: byte range, why, the chunk's
time range when its header was readable, and the MCAP messages per topic its message
index listed). ``retriever log recover`` writes such a log out as a complete file.
"""

from __future__ import annotations

import bisect
import builtins
import difflib
import glob
import hashlib
import heapq
import importlib
import io
import os
import struct
import zlib
from collections import OrderedDict
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from functools import cached_property
from typing import IO, Any, NamedTuple, cast

import msgpack

from .. import _codec
from .._errors import LogError, LogVersionError
from .._optional import require
from .._records import (
    MICRO_BITS,
    MICRO_MAX,
    Drop,
    Fault,
    Message,
    StepRecord,
    is_exact_row,
    tag_key,
)
from . import _format as fmt
from ._deps import LogUnavailableError, require_mcap
from ._writer import part_path

__all__ = ["DamagedRange", "LogReader", "LoggedMessage", "open"]

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(compression)
_TAIL_LEN = 9 + 20 + 8  # footer record + trailing magic
_MAX_CHUNK = 4 << 30
_INLINE = 1024  # payloads up to this size stay with a page read; larger are re-read
_ENVELOPE_PREFIX = 4096  # the fields before "value" (id, seq, t, tag) fit in this

Buffer = bytes | bytearray | memoryview
_CACHE_BYTES = 32 << 20  # pages read (their entries and small payloads), at most
_CHUNK_CACHE_BYTES = 32 << 20  # chunks read for their large payloads, at most
# What a page read holds per record beyond its payload bytes (entries; a step's decoded
# batch and its row), measured with tracemalloc on the canonical agent's log.
_MSG_BYTES, _STEP_BYTES = 400, 2000

# MCAP opcodes (spec; mirrored from mcap.opcode.Opcode so they can be constants here).
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
_CHUNK_INDEX, _ATTACHMENT, _ATTACHMENT_INDEX, _STATISTICS = 8, 9, 10, 11
_METADATA, _METADATA_INDEX, _SUMMARY_OFFSET, _DATA_END = 12, 13, 14, 15
_DATA_OPS = {_SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX, _ATTACHMENT, _METADATA}
_SUMMARY_OPS = {
    _SCHEMA,
    _CHANNEL,
    _CHUNK_INDEX,
    _ATTACHMENT_INDEX,
    _STATISTICS,
    _METADATA_INDEX,
    _SUMMARY_OFFSET,
}


_RECOVER_HINT = (
    "`retriever log recover LOG -o FIXED` rewrites the log without the damaged part, and "
    "retriever.log.open(path, salvage=True) reads past it"
)


class DamagedRange(NamedTuple):
    """Bytes ``[start, end)`` of a log that ``open(..., salvage=True)`` skipped.

    ``why`` says what failed; ``log_time`` is the ``(first, last)`` MCAP log time (tag
    time, ns) of the skipped chunk when its header was readable, else None; ``lost``
    counts the MCAP messages per topic that the message index after the chunk listed
    (empty when there was none; on ``/retriever/steps`` one MCAP message is a batch).
    """

    start: int
    end: int
    why: str
    log_time: tuple[int, int] | None
    lost: dict[str, int]


class LoggedMessage(Message):
    """A message read back from a log.

    ``logged`` is False for streams logged as IDs only (``value`` is then None and
    does not mean the flow produced None); ``wall_ns`` is the wall time it was logged.
    """

    __slots__ = ("logged", "wall_ns")

    def __init__(
        self,
        stream: str,
        seq: int,
        tag_key: int,
        t_ns: int,
        value: Any,
        *,
        logged: bool,
        wall_ns: int,
    ) -> None:
        super().__init__(stream, seq, tag_key, t_ns, value)
        self.logged = logged
        self.wall_ns = wall_ns

    def __repr__(self) -> str:
        extra = "" if self.logged else ", ids-only"
        return f"LoggedMessage({self.id}, tag={self.tag}, t={self.event_time:.9f}{extra})"


# Entries of a page read (_Collector with entries=True). Payloads are located by
# (seg, start, end): seg >= 0 is a chunk number and start/end are offsets in its
# uncompressed records; seg == -1 means file offsets (messages outside chunks); seg == -2
# means kept with the page (start indexes its inline list). A page keeps its payloads of
# up to _INLINE bytes and decoded step batches, so reading them never re-reads chunks
# full of camera frames.
# step:    (tag_key, flow, seg, start, end, row)    row -1: one record per MCAP message
# (tag key, stream, seq, t_ns, wall, logged, seg, a, b, raw): raw when (seg, a, b) holds
# the value's codec bytes alone rather than a version-1 envelope.
_Msg = tuple[int, str, int, int, int, bool, int, int, int, bool]
_Step = tuple[int, str, int, int, int, int]


class _Chunk:
    __slots__ = ("compression", "crc", "length", "offset", "record_offset", "size")

    def __init__(
        self, record_offset: int, offset: int, length: int, compression: str, size: int, crc: int
    ) -> None:
        self.record_offset = record_offset
        self.offset = offset  # file offset of the (compressed) records
        self.length = length
        self.compression = compression
        self.size = size
        self.crc = crc


class _Source:
    """Where the bytes are: a path (reopened when needed) or a caller's file object."""

    def __init__(self, src: str | os.PathLike[str] | IO[bytes]) -> None:
        self.path: str | None
        self.file: IO[bytes] | None
        if isinstance(src, str | os.PathLike):
            self.path = os.fspath(src)
            self.file = None
            self.name = self.path
        else:
            if not hasattr(src, "read"):
                raise TypeError(
                    f"retriever.log.open: expected a path or a binary file object, "
                    f"got {type(src).__qualname__}"
                )
            self.path = None
            seekable = getattr(src, "seekable", None)
            if seekable is None or not seekable():
                src = io.BytesIO(src.read())  # pipes: keep a copy to seek in
            self.file = src
            self.name = str(getattr(src, "name", "<file object>"))

    def read_at(self, offset: int, length: int) -> bytes:
        if self.file is not None:
            self.file.seek(offset)
            data = self.file.read(length)
        else:
            assert self.path is not None
            with builtins.open(self.path, "rb") as f:
                f.seek(offset)
                data = f.read(length)
        if len(data) != length:
            raise LogError(
                f"{self.name}: ends at byte offset {offset + len(data)}, before the record "
                f"read earlier at {offset}; the file changed since it was opened"
            )
        return data


def _lib(module: str, pip: str, name: str, offset: int) -> Any:
    return require(
        module,
        what=f"{name}: the chunk at byte offset {offset} (compressed with {pip})",
        pip=pip,
        error=LogUnavailableError,
    )


def _decompress(name: str, chunk: _Chunk, data: Buffer) -> Buffer:
    comp = chunk.compression
    out: Buffer
    if comp == "":
        out = data
    elif comp == "lz4":
        out = _lib("lz4.frame", "lz4", name, chunk.record_offset).decompress(data)
    elif comp == "zstd":
        zstd = _lib("zstandard", "zstandard", name, chunk.record_offset)
        out = zstd.ZstdDecompressor().decompress(data, max_output_size=chunk.size)
    else:
        raise ValueError(f"unknown chunk compression {comp!r}")
    if len(out) != chunk.size:
        raise ValueError(f"chunk holds {len(out)} bytes, its header says {chunk.size}")
    if chunk.crc != 0 and zlib.crc32(out) != chunk.crc:
        raise ValueError("chunk CRC mismatch")
    return out


def _envelope(payload: Buffer) -> tuple[dict[str, Any], memoryview | None]:
    """A message envelope's small fields and its encoded value, without copying the value.

    The writer puts ``value`` last (keys sorted); anything else falls back to decoding
    the whole envelope.
    """
    mv = memoryview(payload)
    u = msgpack.Unpacker(raw=False)
    u.feed(mv[:_ENVELOPE_PREFIX])
    try:
        n = u.read_map_header()
        fields: dict[str, Any] = {}
        for i in range(n):
            key = u.unpack()
            if key != "value":
                fields[key] = u.unpack()
                continue
            at = u.tell()
            marker = mv[at]
            hdr = {0xC4: 2, 0xC5: 3, 0xC6: 5}.get(marker)
            if hdr is None:
                raise ValueError("message value is not encoded bytes")
            size = int.from_bytes(mv[at + 1 : at + hdr], "big")
            if i != n - 1 or at + hdr + size != len(mv):
                break  # not the writer's layout: decode it all
            return fields, mv[at + hdr :]
        else:
            if u.tell() == len(mv):
                return fields, None
    except (msgpack.OutOfData, msgpack.UnpackValueError, IndexError):
        pass
    d = _decode(payload)
    if not isinstance(d, dict):
        raise ValueError("message envelope is not a map")
    value = d.pop("value", None)
    if value is not None and type(value) is not bytes:
        raise ValueError("message value is not encoded bytes")
    return d, None if value is None else memoryview(value)


def _decode(data: Buffer) -> Any:
    # msgpack reads any buffer; the codec's annotation just says bytes.
    return _codec.decode(cast(bytes, data))


def _is_int(x: Any) -> bool:
    return type(x) is int


def _tag_key(tag: Any) -> int:
    t, m = tag
    if not (_is_int(t) and _is_int(m) and t >= 0 and 0 <= m <= MICRO_MAX):
        raise ValueError(f"bad tag {tag!r}")
    return tag_key(t, m)


_STEPS, _MESSAGES = 1, 2  # what a page is read for
_WHAT = {"message": _MESSAGES, "messages": _MESSAGES, "step": _STEPS, "steps": _STEPS}
_WHAT["steprows"] = _STEPS  # faults, drops and stats are kept by open()
_LOOSE_PAGE = 4096  # messages outside chunks per page, at most...
_LOOSE_BYTES = 4 << 20  # ...and bytes (then the page ends after the message)


class _PageInfo:
    """What :func:`open` keeps of one page: where it is, how many records of each flow
    and messages of each stream it holds, their tag-key range and each stream's seq
    range. The index of a log is a list of these: proportional to its chunks, not to
    its records (about 2 KB each)."""

    __slots__ = (
        "flows",
        "kinds",
        "loose",
        "msg_lo",
        "n_msgs",
        "n_steps",
        "seg",
        "skip",
        "step_hi",
        "step_lo",
        "streams",
    )

    def __init__(
        self,
        seg: int,
        loose: tuple[int, int] | None,
        kinds: dict[int, tuple[str | None, str]],
        col: _Collector,
        names: dict[str, str],
    ) -> None:
        self.seg = seg  # the chunk number; -1: messages outside chunks...
        self.loose = loose  # ...those of LogReader._loose[i:j]
        self.kinds = kinds  # channel id -> (kind, topic) of this page's file
        self.skip = frozenset(col.undeclared)
        #: flow -> records; the lowest and highest tag key among them
        self.flows: dict[str, int] = {names.setdefault(f, f): v[0] for f, v in col.flow_sum.items()}
        fs = col.flow_sum.values()
        self.step_lo = min((v[1] for v in fs), default=0)
        self.step_hi = max((v[2] for v in fs), default=-1)
        #: stream -> (messages, min seq, max seq); the lowest tag key among them
        self.streams: dict[str, tuple[int, int, int]] = {
            names.setdefault(t, t): (v[0], v[2], v[3]) for t, v in col.stream_sum.items()
        }
        self.msg_lo = min((v[1] for v in col.stream_sum.values()), default=0)
        self.n_steps = sum(self.flows.values())
        self.n_msgs = sum(v[0] for v in self.streams.values())

    def moved(self, seg: int, loose: tuple[int, int] | None) -> _PageInfo:
        """This page at another place (the parts of a split log read as one)."""
        new = _PageInfo.__new__(_PageInfo)
        for name in _PageInfo.__slots__:
            setattr(new, name, getattr(self, name))
        new.seg, new.loose = seg, loose
        return new


class _Collector:
    """The records of one page (a chunk, or a run of messages outside chunks), parsed
    and checked. :func:`open` keeps only a summary of each (``entries=False``: counts and
    key ranges per flow and stream); a reader re-parses a page when it reads it
    (``entries=True``: index entries, the payloads located in the page's ``data``)."""

    def __init__(
        self,
        kinds: dict[int, tuple[str | None, str]],
        salvage: bool,
        entries: bool,
        skip: Collection[int] = (),
        data: Buffer | None = None,
        base: int = 0,
        what: int = 0,
    ) -> None:
        self.kinds = kinds
        self.salvage = salvage
        self.entries = entries
        self.skip = skip  # channels a salvaging open skipped here (declared nowhere then)
        # entries: the chunk's uncompressed records, or the file's bytes from ``base``
        # (messages outside chunks, located by file offset)
        self.data = data
        self.base = base
        self.what = what  # entries: of step records (_STEPS), of messages (_MESSAGES)
        self.messages: list[_Msg] = []
        self.steps: list[_Step] = []
        self.inline: list[bytes] = []
        self.exact: set[tuple[int, int]] = set()  # v1 batches in the writer's layout
        self.decoded: dict[tuple[int, int], Any] = {}  # step batches decoded while parsing
        self.columns: dict[tuple[int, int], tuple[list[Any], dict[str, list[Any]]]] = {}
        # step batches as rows: (seg, a) -> (the flows built or None: all, the batch)
        self.small: dict[tuple[int, int], bytes] = {}  # compact(): payloads kept
        self.nbytes = 0  # compact(): about how much memory the page holds
        self.rows: dict[
            tuple[int, int], tuple[frozenset[str] | None, tuple[list[Any], list[Any], bool]]
        ] = {}
        self.by_id: dict[tuple[str, int], _Msg] | None = None
        self.faults: list[tuple[int, Fault]] = []
        self.drops: list[tuple[int, Drop]] = []
        self.stats: list[tuple[int, bytes]] = []
        self.undeclared: dict[int, int] = {}
        self.n = 0  # MCAP messages
        # summary: flow -> [records, min tag key, max tag key];
        # stream -> [messages, min tag key, min seq, max seq]
        self.flow_sum: dict[str, list[int]] = {}
        self.stream_sum: dict[str, list[int]] = {}

    def compact(self) -> None:
        """Keep the small payloads (copied) and let go of the page's data: a large
        value is re-read from its chunk when asked for."""
        data, base = self.data, self.base
        if data is None:
            return
        small = self.small
        for e in self.messages:
            seg, a, b = e[6], e[7], e[8]
            if e[5] and seg != -2 and b - a <= _INLINE:
                small[(seg, a)] = bytes(data[a - base : b - base])
        for st in self.steps:
            seg, a, b = st[2], st[3], st[4]
            if seg != -2 and (seg, a) not in self.decoded and (seg, a) not in small:
                small[(seg, a)] = bytes(data[a - base : b - base])
        self.data = None
        self.nbytes = (
            sum(map(len, self.inline))
            + sum(map(len, small.values()))
            + _MSG_BYTES * len(self.messages)
            + _STEP_BYTES * len(self.steps)
            + 1024
        )

    def _keep(self, payload: Buffer) -> tuple[int, int, int]:
        if not self.entries:
            return -2, 0, 0
        self.inline.append(bytes(payload))
        return -2, len(self.inline) - 1, 0

    def _step(self, key: int, flow: str, loc: tuple[int, int, int], row: int) -> None:
        if self.entries:
            self.steps.append((key, flow, *loc, row))
            return
        s = self.flow_sum.get(flow)
        if s is None:
            self.flow_sum[flow] = [1, key, key]
            return
        s[0] += 1
        if key < s[1]:
            s[1] = key
        if key > s[2]:
            s[2] = key

    def _msg_sum(self, topic: str, n: int, lo_key: int, lo_seq: int, hi_seq: int) -> None:
        s = self.stream_sum.get(topic)
        if s is None:
            self.stream_sum[topic] = [n, lo_key, lo_seq, hi_seq]
            return
        s[0] += n
        s[1] = min(s[1], lo_key)
        s[2] = min(s[2], lo_seq)
        s[3] = max(s[3], hi_seq)

    def message(
        self, ch: int, log_time: int, pub: int, payload: Buffer, seg: int, a: int, b: int
    ) -> None:
        """One MCAP message whose payload is bytes ``[a, b)`` of page ``seg`` (a chunk
        number; -1: file offsets). ValueError (and others) if it is malformed."""
        self.n += 1
        entry = None if ch in self.skip else self.kinds.get(ch)
        if entry is None:
            if self.salvage:  # declared in a damaged chunk: this message is lost too
                self.undeclared[ch] = self.undeclared.get(ch, 0) + 1
                return
            raise ValueError(f"message on undeclared channel {ch}")
        kind, topic = entry
        if kind is None:
            return
        if self.entries and _WHAT.get(kind) != self.what:
            return  # a page read for its steps or for its messages: the other kind waits
        if kind == "message":
            d, value = _envelope(payload)
            seq, t_ns, tag = d["seq"], d["t"], d["tag"]
            key = _tag_key(tag)
            if not (_is_int(seq) and _is_int(t_ns)) or d["id"] != f"{topic}#{seq}":
                raise ValueError(f"message envelope does not match channel {topic!r}")
            if tag[0] != log_time:
                raise ValueError("message log time is not its tag time")
            if not self.entries:
                self._msg_sum(topic, 1, key, seq, seq)
                return
            raw = False
            if value is not None:
                raw = True  # the encoded value alone: no envelope to parse
                if value.obj is memoryview(payload).obj and b - len(value) >= a:
                    loc = (seg, b - len(value), b)  # the writer's layout: value last
                else:
                    loc = self._keep(value)
            else:
                loc = (seg, a, b)
            self.messages.append((key, topic, seq, t_ns, pub, value is not None, *loc, raw))
            return
        if kind == "messages":
            self._message_batch(topic, log_time, payload, seg, a)
            return
        d = _decode(payload)
        if kind == "step":
            flow = d["flow"]
            if type(flow) is not str:
                raise ValueError("step record without a flow name")
            self._step(_tag_key(d["tag"]), flow, (seg, a, b), -1)
        elif kind == "steps":
            fields, rows = d["fields"], d["rows"]
            fi, ti = fields.index("flow"), fields.index("tag")
            loc = (seg, a, b)
            for i, row in enumerate(rows):
                if type(row[fi]) is not str:
                    raise ValueError("step record without a flow name")
                self._step(_tag_key(row[ti]), row[fi], loc, i)
            if self.entries:
                self.decoded[loc[:2]] = d
                if fields == _STEP_FIELDS and all(map(is_exact_row, rows)):
                    self.exact.add(loc[:2])
        elif kind == "steprows":
            flows, _, cols = _v2_columns(d)
            loc = (seg, a, b)
            if self.entries:
                self.decoded[loc[:2]] = d
                self.columns[loc[:2]] = (flows, cols)
            for i, (fi, key) in enumerate(zip(cols["flow"], cols["key"], strict=True)):
                if not (_is_int(fi) and 0 <= fi < len(flows)):
                    raise ValueError(f"step row {i}: bad flow index {fi!r}")
                self._step(key, flows[fi][0], loc, i)
        elif kind == "fault":
            self.faults.append((_tag_key(d["tag"]), Fault.from_dict(d)))
        elif kind == "drop":
            self.drops.append((_tag_key(d["tag"]), Drop.from_dict(d)))
        elif kind == "stats":
            if not isinstance(d, dict):
                raise ValueError("stats record is not a dict")
            self.stats.append((log_time, bytes(payload)))

    def _message_batch(self, topic: str, log_time: int, payload: Buffer, seg: int, at: int) -> None:
        """A version-2 message batch: one entry per message, each value's bytes located
        in the chunk (or, outside chunks, kept)."""
        cols, data_at, data_len = _columns(payload)
        seqs = _int_col(cols["seq"], "Q")
        keys = _key_col(cols["key"])
        ts, walls = _int_col(cols["t"], "Q"), _int_col(cols["wall"], "Q")
        sizes = _int_col(cols["size"], "q")
        scalars = cols["values"]
        if not self.entries:  # checked once, at open (the chunk CRC covers re-reads)
            self._check_batch(topic, log_time, seqs, keys, ts, walls, sizes, scalars, data_len)
            self._msg_sum(topic, len(seqs), min(keys), min(seqs), max(seqs))
            return
        n = len(seqs)
        off = data_at
        k = 0
        e: _Msg
        append = self.messages.append
        for j in range(n):
            size = sizes[j]
            if size == _IN_VALUES:  # a scalar as itself: its codec bytes are plain msgpack
                s2, a2, b2 = self._keep(_pack_plain(scalars[k]))
                k += 1
                e = (keys[j], topic, seqs[j], ts[j], walls[j], True, s2, a2, b2, True)
            elif size < 0:
                e = (keys[j], topic, seqs[j], ts[j], walls[j], False, -1, 0, 0, True)
            else:
                e = (
                    keys[j],
                    topic,
                    seqs[j],
                    ts[j],
                    walls[j],
                    True,
                    seg,
                    at + off,
                    at + off + size,
                    True,
                )
                off += size
            append(e)

    @staticmethod
    def _check_batch(
        topic: str,
        log_time: int,
        seqs: list[Any],
        keys: list[Any],
        ts: list[Any],
        walls: list[Any],
        sizes: list[Any],
        scalars: Any,
        data_len: int,
    ) -> None:
        if type(scalars) is not list:
            raise ValueError(f"message batch on {topic!r}: its values are not an array")
        n = len(seqs)
        if not n or any(len(c) != n for c in (keys, ts, walls, sizes)):
            raise ValueError(f"message batch on {topic!r} has columns of different lengths")
        if not all(map(_is_int, (*seqs, *keys, *ts, *walls, *sizes))):
            raise ValueError(f"message batch on {topic!r} holds a non-integer column value")
        if keys[0] >> MICRO_BITS != log_time:
            raise ValueError("message batch log time is not its first tag time")
        if min(keys) < 0:
            raise ValueError(f"bad tag key {min(keys)!r}")
        k = sum(1 for size in sizes if size == _IN_VALUES)
        if k != len(scalars):
            raise ValueError(f"message batch on {topic!r}: {k} values in its values array")
        if sum(size for size in sizes if size >= 0) != data_len:
            raise ValueError(f"message batch on {topic!r}: sizes do not add up to its data")
        for v in scalars:
            if type(v) not in (int, float, str, bool, type(None)):
                raise ValueError(f"a message batch's values array holds {type(v).__name__}")

    def finish(self) -> None:
        """Entries: sorted, as the reader hands them out."""
        self.messages.sort()
        self.steps.sort()


class _Scan:
    """One pass over the file: validates every record and builds the index."""

    def __init__(
        self, src: _Source, f: IO[bytes], size: int, mcap: Any, salvage: bool = False
    ) -> None:
        self.src = src
        self.salvage = salvage
        self.damaged: list[DamagedRange] = []
        self.cut_at: int | None = None  # where a truncated log's complete records end
        self.loose: list[tuple[int, int]] = []  # messages outside chunks: (offset, length)
        self.lost_index = False  # the message indexes after a skipped chunk: tallied
        self.undeclared: dict[int, int] = {}  # salvage: channel id -> messages skipped
        self.name = src.name
        self.f = f
        self.size = size
        self.records = mcap.records
        self.data_stream = mcap.data_stream
        self.crc = 0
        self.complete = False
        self.truncated = False
        self.metadata: dict[str, str] = {}
        self.library = ""
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.kinds: dict[int, tuple[str | None, str]] = {}
        self.chunks: list[_Chunk] = []
        # the last chunks checked, uncompressed: handed on to the reader's chunk cache
        self.cache: OrderedDict[int, Buffer] = OrderedDict()
        self.cache_bytes = 0
        self.expect_index: dict[int, list[tuple[int, int]]] = {}
        self.pages: list[_PageInfo] = []
        self.names: dict[str, str] = {}  # flow and stream names, one str object each
        self.loose_page: _Collector | None = None  # messages outside chunks, being read
        self.loose_from = 0  # index in self.loose where loose_page starts
        self.faults: list[tuple[int, int, Fault]] = []
        self.drops: list[tuple[int, int, Drop]] = []
        self.stats: list[tuple[int, int, bytes]] = []
        self.n_mcap_messages = 0
        self.statistics_count: tuple[int, int] | None = None

    # -- errors ----------------------------------------------------------------------

    def corrupt(self, offset: int, why: str) -> LogError:
        return LogError(f"{self.name}: corrupt at byte offset {offset}: {why}")

    def truncated_header(self, at: int) -> LogError:
        return LogError(
            f"{self.name}: truncated inside the log header (the file ends at byte offset "
            f"{at}, before the MCAP header and the 'retriever' metadata record are "
            "complete); nothing in it can be read"
        )

    # -- the pass --------------------------------------------------------------------

    def run(self) -> None:
        f, size = self.f, self.size
        if size == 0:
            raise LogError(f"{self.name}: empty file (0 bytes); not a Retriever log")
        magic = f.read(8)
        if not magic or magic != MAGIC[: len(magic)]:
            raise LogError(
                f"{self.name}: not an MCAP file (bad magic at byte offset 0: {magic!r}, "
                f"expected {MAGIC!r}); not a Retriever log"
            )
        if len(magic) < 8:
            raise self.truncated_header(len(magic))
        self.complete = self._has_footer()
        if self.salvage and self.complete:
            self._preload_summary()
        f.seek(8)
        self.crc = zlib.crc32(magic)
        pos = 8
        phase = "header"
        summary_crc = 0
        summary_start = 0
        while phase != "end":
            head = f.read(9)
            if len(head) < 9:
                self._eof(phase, pos, pos + len(head), "in a record header")
                break
            opcode, length = _HEAD.unpack(head)
            body_at = pos + 9
            if length > size - body_at and self.salvage and phase == "data":
                pos = self._resync(
                    pos,
                    f"a record (opcode 0x{opcode:02x}) of {length} bytes "
                    f"with {size - body_at} left",
                )
                if pos < 0:
                    break
                continue
            if length > size - body_at:
                self._eof(
                    phase,
                    pos,
                    size,
                    f"in a record (opcode 0x{opcode:02x}) of {length} bytes with "
                    f"{size - body_at} left",
                )
                break
            body = f.read(length)
            if len(body) != length:  # the file shrank while we read it
                self._eof(phase, pos, body_at + len(body), "in a record")
                break
            try:
                if phase == "summary":
                    if opcode == _FOOTER:
                        self._footer(body, pos, head, summary_crc, summary_start)
                        phase = "end"
                        continue
                    if opcode not in _SUMMARY_OPS:
                        raise self.corrupt(
                            pos, f"unexpected record opcode 0x{opcode:02x} in the summary"
                        )
                    self._parse(opcode, body, pos)
                    summary_crc = zlib.crc32(body, zlib.crc32(head, summary_crc))
                elif opcode == _DATA_END:
                    if phase != "data":
                        raise self.corrupt(pos, "data end record inside the header")
                    self._data_end(body, pos)
                    phase = "summary"
                    summary_start = body_at + length
                else:
                    phase = self._data_record(phase, opcode, body, pos)
                    self.crc = zlib.crc32(body, zlib.crc32(head, self.crc))
            except Exception as e:
                if phase == "summary" and self.salvage:
                    break  # the summary is rebuilt from the data; nothing in it is lost
                if phase != "data" or isinstance(e, LogUnavailableError | LogVersionError):
                    if isinstance(e, LogError):
                        raise
                    raise self.corrupt(
                        pos, f"cannot read record opcode 0x{opcode:02x}: {type(e).__name__}: {e}"
                    ) from e
                why = str(e) if isinstance(e, LogError) else f"{type(e).__name__}: {e}"
                if self.salvage:
                    pos = self._resync(pos, f"a record (opcode 0x{opcode:02x}) fails: {why}")
                    if pos < 0:
                        break
                    continue
                if not isinstance(e, LogError):
                    why = str(self.corrupt(pos, f"cannot read record opcode 0x{opcode:02x}: {why}"))
                raise LogError(f"{why}; {_RECOVER_HINT}") from e
            pos = body_at + length
        self._end_loose()
        if phase in ("header", "metadata"):
            raise self.truncated_header(pos)

    def _has_footer(self) -> bool:
        # The trailing magic is the writer's very last write: a file that has it was
        # finished, so anything short of a valid summary and footer is corruption.
        if self.size < 8 + 9 + _TAIL_LEN:
            return False
        self.f.seek(self.size - 8)
        return self.f.read(8) == MAGIC

    def _eof(self, phase: str, pos: int, at: int, where: str) -> None:
        if phase in ("header", "metadata"):
            raise self.truncated_header(at)
        if self.complete and not self.salvage:
            hint = f" (the damaged record starts at byte {pos}); {_RECOVER_HINT}"
            raise self.corrupt(
                pos, f"unexpected end of file {where}{hint if phase == 'data' else ''}"
            )
        self.truncated = True
        self.cut_at = pos

    def _preload_summary(self) -> None:
        """Salvage: the schemas and channels the summary repeats, so that chunks after
        a damaged one that declared them still read. A damaged summary adds nothing."""
        f, size = self.f, self.size
        f.seek(size - 8 - 29)
        head = f.read(9 + 20)
        opcode, length = _HEAD.unpack_from(head)
        if opcode != _FOOTER or length != 20:
            return
        (start,) = struct.unpack_from("<Q", head, 9)
        if not 8 < start < size - 37:
            return
        f.seek(start)
        data = f.read(size - 37 - start)
        p = 0
        schemas, channels = {}, {}
        try:
            while p + 9 <= len(data):
                opcode, length = _HEAD.unpack_from(data, p)
                body = data[p + 9 : p + 9 + length]
                if opcode == _SCHEMA:
                    rec = self._parse(_SCHEMA, body, start + p)
                    schemas[rec.id] = rec
                elif opcode == _CHANNEL:
                    rec = self._parse(_CHANNEL, body, start + p)
                    channels[rec.id] = rec
                p += 9 + length
        except Exception:  # a damaged summary: salvage without it
            return
        for rec in schemas.values():
            if rec.id != 0:
                self.schemas.setdefault(rec.id, rec)
        for rec in channels.values():
            if rec.schema_id == 0 or rec.schema_id in self.schemas:
                self._channel(rec, start)

    def _resync(self, pos: int, why: str) -> int:
        """Salvage: the offset of the next chunk after ``pos`` that passes its CRC (its
        header consistent, its records decompressing to the stated size), recording
        ``[pos, that)`` as damaged; -1 if none: then the rest of a complete file is
        damaged, and the rest of a crashed one its unfinished tail."""
        f, size = self.f, self.size
        at = pos + 1
        block = 4 << 20
        while at < size - 9:
            f.seek(at)
            buf = f.read(block + 9)
            i = buf.find(b"\x06")
            while 0 <= i < len(buf) - 9 + 1 and at + i < size - 9:
                c = at + i
                (length,) = struct.unpack_from("<Q", buf, i + 1) if i + 9 <= len(buf) else (0,)
                if _CHUNK_HEAD.size + 8 <= length <= size - c - 9 and self._chunk_ok(c, length):
                    self.damaged.append(DamagedRange(pos, c, why, None, {}))
                    self.lost_index = False
                    self.f.seek(c)
                    return c
                i = buf.find(b"\x06", i + 1)
            at += block
        self.truncated = True
        if self.complete:
            self.damaged.append(DamagedRange(pos, size, why, None, {}))
        else:  # no footer and no chunk after it: the unfinished tail of a crashed run
            self.cut_at = pos
        return -1

    def _chunk_ok(self, c: int, length: int) -> bool:
        """A chunk record at ``c`` whose fields agree and whose CRC (nonzero) checks."""
        self.f.seek(c + 9)
        head = self.f.read(min(length, _CHUNK_HEAD.size + 16))
        if len(head) < _CHUNK_HEAD.size + 8:
            return False
        _t0, _t1, usize, crc, n = _CHUNK_HEAD.unpack_from(head)
        if crc == 0 or n > 4 or usize > _MAX_CHUNK or len(head) < _CHUNK_HEAD.size + n + 8:
            return False
        comp = bytes(head[_CHUNK_HEAD.size : _CHUNK_HEAD.size + n])
        if comp not in (b"", b"lz4", b"zstd"):
            return False
        (rlen,) = struct.unpack_from("<Q", head, _CHUNK_HEAD.size + n)
        data_at = _CHUNK_HEAD.size + n + 8
        if data_at + rlen != length:
            return False
        self.f.seek(c + 9 + data_at)
        chunk = _Chunk(c, c + 9 + data_at, rlen, comp.decode(), usize, crc)
        try:
            _decompress(self.name, chunk, self.f.read(rlen))
        except LogUnavailableError:
            raise
        except Exception:
            return False  # not a chunk after all: keep looking
        return True

    def _stream(self, data: Buffer) -> Any:
        return self.data_stream.ReadDataStream(io.BytesIO(data))

    def _parse(self, opcode: int, body: Buffer, pos: int) -> Any:
        r = self.records
        cls = {
            _HEADER: r.Header,
            _FOOTER: r.Footer,
            _SCHEMA: r.Schema,
            _CHANNEL: r.Channel,
            _CHUNK: r.Chunk,
            _MESSAGE_INDEX: r.MessageIndex,
            _CHUNK_INDEX: r.ChunkIndex,
            _ATTACHMENT: r.Attachment,
            _ATTACHMENT_INDEX: r.AttachmentIndex,
            _STATISTICS: r.Statistics,
            _METADATA: r.Metadata,
            _METADATA_INDEX: r.MetadataIndex,
            _SUMMARY_OFFSET: r.SummaryOffset,
            _DATA_END: r.DataEnd,
        }[opcode]
        s = self._stream(body)
        rec = cls.read(s)
        if s.count != len(body):
            raise self.corrupt(
                pos, f"{cls.__name__} record is {len(body)} bytes but its fields use {s.count}"
            )
        if opcode == _STATISTICS:
            self.statistics_count = (pos, rec.message_count)
        return rec

    def _data_record(self, phase: str, opcode: int, body: bytes, pos: int) -> str:
        if phase == "header":
            if opcode != _HEADER:
                raise self.corrupt(pos, f"expected the MCAP header record, found 0x{opcode:02x}")
            self.library = self._parse(_HEADER, body, pos).library
            return "metadata"
        if phase == "metadata":
            rec = self._parse(opcode, body, pos) if opcode == _METADATA else None
            if rec is None or rec.name != fmt.METADATA_NAME:
                raise LogError(
                    f"{self.name}: not a Retriever log: the record at byte offset {pos} "
                    f"should be the {fmt.METADATA_NAME!r} metadata record"
                )
            self._header_metadata(rec.metadata, pos)
            return "data"
        if opcode not in _DATA_OPS:
            raise self.corrupt(pos, f"unexpected record opcode 0x{opcode:02x} in the data section")
        if opcode != _MESSAGE:
            self._end_loose()
        if opcode != _MESSAGE_INDEX and self.expect_index:
            self.expect_index = {}  # message indexes are optional; wrong ones are not
        if opcode != _MESSAGE_INDEX:
            self.lost_index = False
        if opcode == _MESSAGE_INDEX and self.salvage:
            self._salvage_index(self._parse(opcode, body, pos))
        elif opcode == _CHUNK:
            self._chunk(body, pos)
        elif opcode == _MESSAGE_INDEX:
            rec = self._parse(opcode, body, pos)
            want = self.expect_index.pop(rec.channel_id, None)
            if want != rec.records:
                raise self.corrupt(pos, "message index does not match the chunk before it")
        elif opcode == _SCHEMA:
            self._schema(self._parse(opcode, body, pos), pos)
        elif opcode == _CHANNEL:
            self._channel(self._parse(opcode, body, pos), pos)
        elif opcode == _MESSAGE:
            ch, _seq, log_time, pub = _MSG_HEAD.unpack_from(body)
            self.n_mcap_messages += 1
            at = pos + 9
            if self.loose_page is None:
                self.loose_page = _Collector(self.kinds, self.salvage, False)
                self.loose_from = len(self.loose)
            self.loose_page.message(ch, log_time, pub, body[22:], -1, at + 22, at + len(body))
            self.loose.append((pos, 9 + len(body)))
            if (
                len(self.loose) - self.loose_from >= _LOOSE_PAGE
                or pos + 9 + len(body) - self.loose[self.loose_from][0] >= _LOOSE_BYTES
            ):
                self._end_loose()
        else:  # attachments and other metadata: checked, not used
            self._parse(opcode, body, pos)
        return "data"

    def _salvage_index(self, rec: Any) -> None:
        """Salvage: a message index after a skipped chunk says what the chunk held; one
        after a good chunk may itself be damaged (it is only checked, never needed)."""
        if self.lost_index and self.damaged:
            ch = self.channels.get(rec.channel_id)
            topic = ch.topic if ch is not None else f"<channel {rec.channel_id}>"
            lost = self.damaged[-1].lost
            lost[topic] = lost.get(topic, 0) + len(rec.records)
        else:
            self.expect_index.pop(rec.channel_id, None)

    def _header_metadata(self, md: dict[str, str], pos: int) -> None:
        crc = md.get(fmt.KEY_METADATA_CRC)
        if crc is not None and crc != fmt.metadata_crc(md):
            raise self.corrupt(pos, "the 'retriever' metadata record fails its checksum")
        version = md.get(fmt.KEY_VERSION)
        if version not in fmt.SUPPORTED_VERSIONS:
            raise LogVersionError(
                f"{self.name}: log format version {version!r} cannot be read by this "
                f"version of Retriever, which reads format version "
                f"{' and '.join(fmt.SUPPORTED_VERSIONS)}; read it with the Retriever "
                "release that wrote it"
                + (f" ({md['retriever_version']})" if "retriever_version" in md else "")
            )
        if crc is None or fmt.KEY_IR not in md:
            raise self.corrupt(pos, "the 'retriever' metadata record lacks required entries")
        if md.get(fmt.KEY_HEADER_CRC) != f"{self.crc:08x}":
            raise self.corrupt(0, "the MCAP header fails the checksum stored in the log header")
        self.metadata = md

    def _schema(self, rec: Any, pos: int) -> None:
        old = self.schemas.get(rec.id)
        if rec.id == 0 or (old is not None and old != rec):
            raise self.corrupt(pos, f"schema id {rec.id} is invalid or defined twice")
        self.schemas[rec.id] = rec

    def _channel(self, rec: Any, pos: int) -> None:
        old = self.channels.get(rec.id)
        if old is not None:
            if old != rec:
                raise self.corrupt(pos, f"channel id {rec.id} is defined twice")
            return
        if rec.schema_id == 0:
            kind = None
        elif rec.schema_id in self.schemas:
            kind = fmt.KIND_BY_SCHEMA.get(self.schemas[rec.schema_id].name)
        else:
            raise self.corrupt(pos, f"channel {rec.topic!r} names unknown schema {rec.schema_id}")
        self.channels[rec.id] = rec
        self.kinds[rec.id] = (kind, rec.topic)

    def _chunk(self, body: bytes, pos: int) -> None:
        end = pos + 9 + len(body)
        t_start, t_end, _size, _crc, n = _CHUNK_HEAD.unpack_from(body)
        framed = n <= 4 and _CHUNK_HEAD.size + n + 8 <= len(body)
        if framed:
            (length,) = struct.unpack_from("<Q", body, _CHUNK_HEAD.size + n)
            framed = _CHUNK_HEAD.size + n + 8 + length == len(body)
        if not self.salvage:
            try:
                self._chunk_records(body, pos)
            except LogError as e:
                where = (
                    f"the damaged chunk is bytes {pos} to {end}"
                    if framed
                    else (f"the damaged record starts at byte {pos}")
                )
                raise LogError(f"{e}; {where}") from e
            return
        if not framed:
            raise self.corrupt(pos, "chunk record fields do not agree with its length")
        saved = self._mark()
        try:
            self._chunk_records(body, pos)
        except LogUnavailableError:
            raise
        except LogError as e:
            self._rollback(saved)
            why = str(e).removeprefix(f"{self.name}: corrupt at byte offset {pos}: ")
            self.damaged.append(DamagedRange(pos, end, why, (t_start, t_end), {}))
            self.lost_index = True

    def _mark(self) -> tuple[Any, ...]:
        return (
            len(self.chunks),
            self.n_mcap_messages,
            dict(self.schemas),
            dict(self.channels),
            dict(self.kinds),
        )

    def _rollback(self, saved: tuple[Any, ...]) -> None:
        (nc, count, schemas, channels, kinds) = saved
        for seg in range(nc, len(self.chunks)):
            data = self.cache.pop(seg, None)
            if data is not None:
                self.cache_bytes -= len(data)
        del self.chunks[nc:]
        self.n_mcap_messages = count
        self.schemas, self.channels = schemas, channels
        # the collectors hold this dict: change it in place
        self.kinds.clear()
        self.kinds.update(kinds)
        self.expect_index = {}

    def _commit(self, col: _Collector, seg: int, loose: tuple[int, int] | None) -> None:
        """A page read and checked: its summary joins the index, its faults, drops and
        stats are kept."""
        for key, f in col.faults:
            self.faults.append((key, len(self.faults), f))
        for key, d in col.drops:
            self.drops.append((key, len(self.drops), d))
        for t, payload in col.stats:
            self.stats.append((t, len(self.stats), payload))
        for ch, n in col.undeclared.items():
            self.undeclared[ch] = self.undeclared.get(ch, 0) + n
        if col.flow_sum or col.stream_sum:
            self.pages.append(_PageInfo(seg, loose, self.kinds, col, self.names))

    def _end_loose(self) -> None:
        col = self.loose_page
        if col is not None:
            self.loose_page = None
            self._commit(col, -1, (self.loose_from, len(self.loose)))

    def _chunk_records(self, body: bytes, pos: int) -> None:
        # The fixed chunk header is read here rather than with mcap's Chunk.read, which
        # copies the records; chunks can hold hundreds of MB of camera frames.
        t_start, t_end, size, crc, n = _CHUNK_HEAD.unpack_from(body)
        comp = body[_CHUNK_HEAD.size : _CHUNK_HEAD.size + n].decode()
        (length,) = struct.unpack_from("<Q", body, _CHUNK_HEAD.size + n)
        data_at = _CHUNK_HEAD.size + n + 8
        if data_at + length != len(body):
            raise self.corrupt(pos, f"chunk record is {len(body)} bytes, its fields say otherwise")
        if size > _MAX_CHUNK:
            raise self.corrupt(pos, f"chunk claims {size} uncompressed bytes")
        chunk = _Chunk(pos, pos + 9 + data_at, length, comp, size, crc)
        try:
            data = _decompress(self.name, chunk, memoryview(body)[data_at:])
        except LogUnavailableError:
            raise
        except Exception as e:
            raise self.corrupt(pos, f"bad chunk: {type(e).__name__}: {e}") from e
        seg = len(self.chunks)
        self.chunks.append(chunk)
        col = _Collector(self.kinds, self.salvage, False)
        self.cache[seg] = data
        self.cache_bytes += len(data)
        while self.cache_bytes > _CHUNK_CACHE_BYTES and len(self.cache) > 1:
            _, old = self.cache.popitem(last=False)
            self.cache_bytes -= len(old)
        expect: dict[int, list[tuple[int, int]]] = {}
        lo, hi = None, 0
        data = memoryview(data)
        p, n = 0, len(data)
        while p < n:
            if n - p < 9:
                raise self.corrupt(pos, f"chunk records end mid-record at offset {p}")
            opcode, length = _HEAD.unpack_from(data, p)
            q = p + 9
            end = q + length
            if end > n:
                raise self.corrupt(pos, f"chunk record at offset {p} runs past the chunk")
            try:
                if opcode == _MESSAGE:
                    if length < 22:
                        raise ValueError("message record too short")
                    ch, _seq, log_time, pub = _MSG_HEAD.unpack_from(data, q)
                    expect.setdefault(ch, []).append((log_time, p))
                    lo = log_time if lo is None else min(lo, log_time)
                    hi = max(hi, log_time)
                    self.n_mcap_messages += 1
                    col.message(ch, log_time, pub, data[q + 22 : end], seg, q + 22, end)
                elif opcode == _SCHEMA:
                    self._schema(self._parse(_SCHEMA, data[q:end], pos), pos)
                elif opcode == _CHANNEL:
                    self._channel(self._parse(_CHANNEL, data[q:end], pos), pos)
                else:
                    raise ValueError(f"unexpected record opcode 0x{opcode:02x} in a chunk")
            except LogError:
                raise
            except Exception as e:
                raise self.corrupt(
                    pos, f"in the chunk at uncompressed offset {p}: {type(e).__name__}: {e}"
                ) from e
            p = end
        if (lo or 0, hi) != (t_start, t_end):
            raise self.corrupt(pos, "chunk time range does not match its messages")
        self.expect_index = expect
        self._commit(col, seg, None)

    def _data_end(self, body: bytes, pos: int) -> None:
        rec = self._parse(_DATA_END, body, pos)
        if rec.data_section_crc != 0 and rec.data_section_crc != self.crc:
            if not self.salvage:
                raise self.corrupt(pos, "data section CRC mismatch")
            if not self.damaged:  # every chunk checked out: the change is elsewhere
                self.damaged.append(
                    DamagedRange(8, pos, "data section CRC mismatch outside chunks", None, {})
                )

    def _footer(self, body: bytes, pos: int, head: bytes, crc: int, start: int) -> None:
        rec = self._parse(_FOOTER, body, pos)
        if rec.summary_start not in (0, start) or (rec.summary_start == 0 and pos != start):
            raise self.corrupt(pos, "footer points to the wrong summary start")
        if rec.summary_crc != 0 and zlib.crc32(head + body[:16], crc) != rec.summary_crc:
            raise self.corrupt(pos, "summary section CRC mismatch")
        end = pos + 9 + len(body)
        tail = self.f.read(8)
        if tail != MAGIC or end + 8 != self.size:
            if not self.complete and end + len(tail) == self.size and MAGIC.startswith(tail):
                self.truncated = True  # cut while writing the trailing magic
            else:
                raise self.corrupt(end, "bad trailing magic or bytes after the footer")
        if self.statistics_count is not None and not self.salvage:
            at, count = self.statistics_count
            if count != self.n_mcap_messages:
                raise self.corrupt(
                    at, f"statistics count {count} messages, the file holds {self.n_mcap_messages}"
                )


def open(file: str | os.PathLike[str] | IO[bytes], *, salvage: bool = False) -> LogReader:
    """Open a field log for reading; see :class:`LogReader`.

    ``file`` is a path or a binary file object (read from offset 0, and again later for
    payloads: keep it open while using the reader). A split log (``log_split=``) opens
    as one from its first part or from the directory holding its parts. Raises
    :class:`~retriever.LogError` for anything that is not a readable Retriever log; for
    damage in the data section the error names the damaged bytes. ``salvage=True`` skips
    damaged chunks instead (``reader.damaged`` lists them, in every part); a damaged
    header is still an error.
    """
    mcap = require_mcap()
    if isinstance(file, str | os.PathLike) and os.path.isdir(file):
        return _open_dir(os.fspath(file), mcap, salvage)
    src = _Source(file)
    scan = _scan_source(src, mcap, salvage)
    if src.path is not None and scan.metadata.get(fmt.KEY_PART) == "0":
        more = _later_parts(src.path)
        if more:
            parts = [(src, scan), *((_Source(p), None) for p in more)]
            return _open_parts(src.path, parts, mcap, salvage)
    return LogReader(src, scan)


def _scan_source(src: _Source, mcap: Any, salvage: bool) -> _Scan:
    if src.file is not None:
        return _scan(src, src.file, mcap, salvage)
    assert src.path is not None
    with builtins.open(src.path, "rb") as f:
        return _scan(src, f, mcap, salvage)


def _later_parts(first: str) -> list[str]:
    """The files next to ``first`` named as its later parts, in order; LogError if one
    is missing between them."""
    root, ext = os.path.splitext(first)
    found: dict[int, str] = {}
    for p in glob.glob(f"{glob.escape(root)}.[0-9][0-9][0-9][0-9]{glob.escape(ext)}"):
        found[int(p[len(root) + 1 : len(root) + 5])] = p
    for k in range(1, len(found) + 1):
        if k not in found:
            raise LogError(
                f"{first}: part {k} of this split log is missing "
                f"({part_path(first, k)}); parts {sorted(found)} are there"
            )
    return [found[k] for k in sorted(found)]


def _open_dir(path: str, mcap: Any, salvage: bool) -> LogReader:
    """A directory holding one split log's parts (or one log)."""
    files = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".mcap"))
    scanned = [(s, _scan_source(s, mcap, salvage)) for s in map(_Source, files)]
    runs = {
        (scan.metadata.get(fmt.KEY_RUN_ID), scan.metadata.get(fmt.KEY_PART) is None)
        for _, scan in scanned
    }
    if not scanned:
        raise LogError(f"{path}: a directory without a log (no .mcap files)")
    if len(scanned) == 1 and scanned[0][1].metadata.get(fmt.KEY_PART) is None:
        return LogReader(*scanned[0])
    if len(runs) != 1 or next(iter(runs))[1]:
        raise LogError(
            f"{path}: holds {len(scanned)} logs that are not the parts of one split log; "
            f"open one of them ({', '.join(os.path.basename(f) for f in files[:3])}"
            f"{', ...' if len(files) > 3 else ''})"
        )
    by_part = sorted(scanned, key=lambda e: int(e[1].metadata[fmt.KEY_PART]))
    first = by_part[0][0].path
    assert first is not None
    return _open_parts(first, list(by_part), mcap, salvage)


def _open_parts(
    first: str, parts: list[tuple[_Source, _Scan | None]], mcap: Any, salvage: bool
) -> LogReader:
    """The parts of a split log as one reader: each part checked as a log of its own,
    all of one run, numbered 0, 1, ... with the same program."""
    scans: list[_Scan] = []
    sizes: list[int] = []
    for k, (src, scan) in enumerate(parts):
        if scan is None:
            scan = _scan_source(src, mcap, salvage)
        md, md0 = scan.metadata, (scans[0].metadata if scans else scan.metadata)
        if md.get(fmt.KEY_PART) != str(k) or md.get(fmt.KEY_RUN_ID) != md0.get(fmt.KEY_RUN_ID):
            raise LogError(
                f"{src.name}: not part {k} of the split log {first} (its header says part "
                f"{md.get(fmt.KEY_PART)!r} of run {md.get(fmt.KEY_RUN_ID)!r})"
            )
        if md.get(fmt.KEY_IR) != md0.get(fmt.KEY_IR):
            raise LogError(f"{src.name}: its program differs from the first part's ({first})")
        scans.append(scan)
        sizes.append(scan.size)
    merged = _merge(scans, sizes)
    return LogReader(_Parts(first, [s for s, _ in parts], sizes), merged)


class _Parts(_Source):
    """The files of a split log read as one address space (part k at its offset)."""

    def __init__(self, name: str, sources: list[_Source], sizes: list[int]) -> None:
        self.path = None
        self.file = None
        self.name = name
        self.sources = sources
        self.bases = [sum(sizes[:k]) for k in range(len(sizes))]

    def read_at(self, offset: int, length: int) -> bytes:
        k = bisect.bisect_right(self.bases, offset) - 1
        return self.sources[k].read_at(offset - self.bases[k], length)


def _merge(scans: list[_Scan], sizes: list[int]) -> _Scan:
    """One index over the parts' indexes (chunk numbers and file offsets shifted to the
    parts' place; each page keeps its own part's channel table)."""
    m = _Scan.__new__(_Scan)
    first = scans[0]
    m.metadata = dict(first.metadata)
    m.library = first.library
    m.truncated = any(s.truncated for s in scans)
    m.chunks, m.pages, m.cache, m.cache_bytes = [], [], OrderedDict(), 0
    m.faults, m.drops, m.stats, m.kinds = [], [], [], {}
    m.schemas, m.channels, m.loose, m.undeclared = {}, {}, [], {}
    m.damaged, m.size = [], sum(sizes)
    m.cut_at = None
    base = 0
    for k, (s, size) in enumerate(zip(scans, sizes, strict=True)):
        cb, lb = len(m.chunks), len(m.loose)
        m.chunks += [
            _Chunk(c.record_offset + base, c.offset + base, c.length, c.compression, c.size, c.crc)
            for c in s.chunks
        ]
        m.pages += [
            p.moved(
                p.seg + cb if p.seg >= 0 else p.seg,
                None if p.loose is None else (p.loose[0] + lb, p.loose[1] + lb),
            )
            for p in s.pages
        ]
        m.faults += [(key, len(m.faults) + i, f) for i, (key, _, f) in enumerate(s.faults)]
        m.drops += [(key, len(m.drops) + i, d) for i, (key, _, d) in enumerate(s.drops)]
        m.stats += [(t, len(m.stats) + i, p) for i, (t, _, p) in enumerate(s.stats)]
        # channel ids are per part: number them apart (only the topics are used here)
        m.kinds.update({(k << 16) | ch: v for ch, v in s.kinds.items()})
        m.schemas.update({(k << 16) | i: v for i, v in s.schemas.items()})
        m.channels.update({(k << 16) | ch: v for ch, v in s.channels.items()})
        m.loose += [(at + base, n) for at, n in s.loose]
        for ch, n in s.undeclared.items():
            m.undeclared[(k << 16) | ch] = n
        m.damaged += [d._replace(start=d.start + base, end=d.end + base) for d in s.damaged]
        if s.truncated and s.cut_at is not None:
            m.cut_at = s.cut_at + base
        base += size
    return m


def _scan(src: _Source, f: IO[bytes], mcap: Any, salvage: bool) -> _Scan:
    size = f.seek(0, os.SEEK_END)
    f.seek(0)
    scan = _Scan(src, f, size, mcap, salvage)
    scan.run()
    return scan


class LogReader:
    """A field log opened with :func:`open`.

    Header: ``name`` (the path), ``ir_json``, ``ir`` (the :class:`~retriever.GraphIR`), ``version``,
    ``metadata`` (every header entry except the IR: versions, seed, ...), ``truncated``
    (True when the log was cut short and read back up to its last complete record),
    ``cut_at`` (where a truncated log's last complete record ends, else None),
    ``damaged`` (the :class:`DamagedRange` list ``open(..., salvage=True)`` skipped),
    ``size`` (of the file, in bytes).

    Records: :meth:`steps` (tag order), :meth:`step_count`, :meth:`messages`,
    :meth:`message`, :meth:`message_index`, :meth:`faults`, :meth:`drops`, :meth:`stats`,
    :meth:`streams`. The reader holds a summary per chunk (how many records of each flow
    and stream, their tag and seq ranges), faults, drops and statistics records — not the
    records: iterating re-reads the chunks in order and decodes only what is asked for,
    keeping the last few chunks read (:data:`_CACHE_BYTES`), so memory does not grow
    with the log. A reader opened on a file object needs that object to stay open. Not
    thread-safe: one reader per thread.
    """

    def __init__(self, src: _Source, scan: _Scan) -> None:
        self._src = src
        self._name = src.name
        self.name: str = src.name  # the path opened, or the file object's ``name``
        #: the files read: the path, or a split log's parts in order ([] for a file object)
        self.parts: list[str] = (
            [s.path for s in src.sources if s.path is not None]
            if isinstance(src, _Parts)
            else ([src.path] if src.path is not None else [])
        )
        md = dict(scan.metadata)
        self.ir_json: str = md.pop(fmt.KEY_IR)
        for key in (fmt.KEY_HEADER_CRC, fmt.KEY_METADATA_CRC):
            md.pop(key, None)
        self._metadata = md
        self.version: str = md[fmt.KEY_VERSION]
        self.truncated: bool = scan.truncated
        self.cut_at: int | None = scan.cut_at if scan.truncated else None
        self.damaged: list[DamagedRange] = list(scan.damaged)
        #: salvage: MCAP messages skipped per channel id, their channel declared in a
        #: damaged chunk
        self.undeclared: dict[int, int] = dict(scan.undeclared)
        self.size: int = scan.size
        self._loose = scan.loose
        self._schemas = scan.schemas
        self._channels = scan.channels
        self.library: str = scan.library
        self._chunks = scan.chunks
        self._pages = scan.pages
        self._n_steps = sum(p.n_steps for p in self._pages)
        self._n_msgs = sum(p.n_msgs for p in self._pages)
        # (page number, _STEPS or _MESSAGES) -> the page's entries of those
        self._cache: OrderedDict[tuple[int, int], _Collector] = OrderedDict()
        self._cache_bytes = 0
        self._chunk_cache: OrderedDict[int, Buffer] = scan.cache  # pages, large values
        self._chunk_cache_bytes = scan.cache_bytes
        # stream -> (min seqs, max seqs, running max of max seqs, page numbers), by min seq
        self._seq_index: dict[str, tuple[list[int], list[int], list[int], list[int]]] = {}
        self._faults = [f for *_, f in sorted(scan.faults, key=lambda e: e[:2])]
        self._drops = [d for *_, d in sorted(scan.drops, key=lambda e: e[:2])]
        self._stats = [p for *_, p in sorted(scan.stats, key=lambda e: e[:2])]
        self._streams = sorted(
            {
                kind_topic[1]
                for kind_topic in scan.kinds.values()
                if kind_topic[0] in ("message", "messages")
            }
        )
        self._closed = False

    # -- header ----------------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, str]:
        return dict(self._metadata)

    @cached_property
    def ir(self) -> Any:
        """The run's graph IR (``GraphIR.from_json(self.ir_json)``)."""
        return importlib.import_module("retriever._ir").GraphIR.from_json(self.ir_json)

    def streams(self) -> list[str]:
        """Names of the message streams in the log, sorted."""
        return list(self._streams)

    # -- records ---------------------------------------------------------------------

    def steps(
        self,
        flow: str | Collection[str] | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[StepRecord]:
        """Step records in (tag, flow) order: every one, or those of ``flow`` (a name or
        several) and/or with tag time in ``[start_ns, end_ns)``. Only the selected
        records are decoded."""
        for page, (_, _, seg, a, b, row) in self._step_entries(
            _flow_filter(flow), start_ns, end_ns
        ):
            yield self._step(page, seg, a, b, row)

    def step_count(
        self,
        flow: str | Collection[str] | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> int:
        """How many records :meth:`steps` with these arguments yields (from the index;
        only chunks that straddle ``start_ns`` or ``end_ns`` are read)."""
        want = _flow_filter(flow)
        lo, hi = _key_range(start_ns, end_ns)
        n = 0
        for pno, info in enumerate(self._pages):
            k0, k1 = info.step_lo, info.step_hi
            if not info.flows or k1 < lo or k0 >= hi:
                continue
            if k0 >= lo and k1 < hi:
                n += sum(c for f, c in info.flows.items() if want is None or f in want)
            elif want is None or not want.isdisjoint(info.flows):  # partly inside: count
                n += sum(
                    1
                    for e in self._page(pno, _STEPS).steps
                    if (want is None or e[1] in want) and lo <= e[0] < hi
                )
        return n

    def _step_entries(
        self, want: set[str] | frozenset[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[tuple[_Collector, _Step]]:
        """The index entries of the selected step records, in order, with their pages."""
        lo, hi = _key_range(start_ns, end_ns)
        firsts = []
        for pno, info in enumerate(self._pages):
            if not info.flows or (want is not None and want.isdisjoint(info.flows)):
                continue
            if info.step_lo < hi and info.step_hi >= lo:
                firsts.append((max(lo, info.step_lo), pno))

        def entries(pno: int) -> tuple[_Collector, Sequence[_Step]]:
            page = self._page(pno, _STEPS)
            ents: Sequence[_Step] = page.steps
            if lo > 0 or hi < _NO_KEY:
                ents = ents[bisect.bisect_left(ents, (lo,)) : bisect.bisect_left(ents, (hi,))]
            if want is not None and any(f not in want for f in self._pages[pno].flows):
                ents = [e for e in ents if e[1] in want]
            return page, ents

        return _in_order(firsts, entries)

    def messages(
        self, stream: str | None = None, *, values: bool = True
    ) -> Iterator[LoggedMessage]:
        """Messages in (tag, stream, seq) order, of one ``stream`` or all.

        ``values=False`` skips reading and decoding values (``value`` is then None).
        """
        if stream is not None and stream not in self._streams:
            raise KeyError(self._unknown("stream", stream, self._streams))
        for page, e in self._message_entries(stream):
            yield self._message(page, e, values)

    def _message_entries(self, stream: str | None) -> Iterator[tuple[_Collector, _Msg]]:
        firsts = []
        for pno, info in enumerate(self._pages):
            if info.streams and (stream is None or stream in info.streams):
                firsts.append((info.msg_lo, pno))

        def entries(pno: int) -> tuple[_Collector, Sequence[_Msg]]:
            page = self._page(pno, _MESSAGES)
            if stream is None or len(self._pages[pno].streams) == 1:
                return page, page.messages
            return page, [e for e in page.messages if e[1] == stream]

        return _in_order(firsts, entries)

    def encoded_messages(self) -> Iterator[tuple[LoggedMessage, bytes | None]]:
        """Every message in :meth:`messages` order with its value's codec bytes, not
        decoded (None for an ID-only message; ``value`` is None): for copying logs
        (the dora backend merges its nodes' logs this way)."""
        for page, e in self._message_entries(None):
            key, stream, seq, t_ns, wall, logged, seg, a, b, bare = e
            data: bytes | None = None
            if logged:
                payload = self._payload(page, seg, a, b)
                raw = payload if bare else _envelope(payload)[1]
                if raw is None:
                    raise LogError(f"{self._name}: the value of {stream}#{seq} is missing")
                data = bytes(raw)
            yield LoggedMessage(stream, seq, key, t_ns, None, logged=logged, wall_ns=wall), data

    def message(self, id: str) -> LoggedMessage:
        """The message with this ID (``"cam.out#3"``); ``KeyError`` if it is not logged."""
        return self.message_index()[id]

    def message_index(self) -> Mapping[str, LoggedMessage]:
        """A read-only mapping ID -> message, decoding each value when looked up (the
        chunk holding it is found from the index and read)."""
        return _MessageMap(self)

    def faults(self) -> list[Fault]:
        """Faults in tag order."""
        return list(self._faults)

    def drops(self) -> list[Drop]:
        """Queue-overflow drops in tag order."""
        return list(self._drops)

    def stats(self) -> list[dict[str, Any]]:
        """Statistics dicts in log-time order (fresh objects on every call)."""
        return [_codec.decode(payload) for payload in self._stats]

    def close(self) -> None:
        """Release the chunks read; header attributes stay readable."""
        self._closed = True
        self._cache.clear()
        self._cache_bytes = 0
        self._chunk_cache.clear()
        self._chunk_cache_bytes = 0

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        cut = ", truncated" if self.truncated else ""
        return (
            f"<LogReader {self._name} v{self.version}: {self._n_steps} steps, "
            f"{self._n_msgs} messages{cut}>"
        )

    # -- every entry at once (tests and tools; memory proportional to the log) -------

    @property
    def _msgs(self) -> list[_Msg]:
        return [e for _, e in self._message_entries(None)]

    @property
    def _steps(self) -> list[_Step]:
        return [e for _, e in self._step_entries(None, None, None)]

    @property
    def _exact_batches(self) -> set[tuple[int, int]]:
        """Version-1 step batches in the writer's layout, by (chunk, offset)."""
        out: set[tuple[int, int]] = set()
        for pno in range(len(self._pages)):
            out |= self._page(pno, _STEPS).exact
        return out

    # -- pages -----------------------------------------------------------------------

    def _unknown(self, what: str, name: str, known: list[str]) -> str:
        close = difflib.get_close_matches(name, known, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        return f"no {what} {name!r} in {self._name}{hint}; it has: {', '.join(known) or 'none'}"

    def _chunk_data(self, seg: int) -> Buffer:
        """Chunk ``seg``'s records, uncompressed (read again; open() checked them)."""
        if self._closed:
            raise ValueError("the LogReader is closed")
        chunk = self._chunks[seg]
        raw = self._src.read_at(chunk.offset, chunk.length)
        try:
            return _decompress(self._name, chunk, raw)
        except LogUnavailableError:
            raise
        except Exception as e:
            raise self._changed(chunk.record_offset, e) from e

    def _changed(self, at: int, e: Exception) -> LogError:
        return LogError(
            f"{self._name}: corrupt at byte offset {at}: the log changed since it was "
            f"opened ({type(e).__name__}: {e})"
        )

    def _page(self, pno: int, what: int) -> _Collector:
        """Page ``pno``'s step records (``what`` = _STEPS) or messages (_MESSAGES)
        parsed into index entries; the last few are kept."""
        page = self._cache.get((pno, what))
        if page is not None:
            self._cache.move_to_end((pno, what))
            return page
        info = self._pages[pno]
        at = 0
        try:
            if info.seg >= 0:
                at = self._chunks[info.seg].record_offset
                data = memoryview(self._cached_chunk(info.seg))
                page = _Collector(info.kinds, True, True, info.skip, data, 0, what)
                p, n = 0, len(data)
                while p < n:
                    opcode, length = _HEAD.unpack_from(data, p)
                    q, p = p + 9, p + 9 + length
                    if opcode == _MESSAGE:
                        ch, _seq, log_time, pub = _MSG_HEAD.unpack_from(data, q)
                        page.message(ch, log_time, pub, data[q + 22 : p], info.seg, q + 22, p)
            else:
                assert info.loose is not None
                recs = self._loose[info.loose[0] : info.loose[1]]
                at = recs[0][0]
                end = recs[-1][0] + recs[-1][1]
                if self._closed:
                    raise ValueError("the LogReader is closed")
                data = memoryview(self._src.read_at(at, end - at))
                page = _Collector(info.kinds, True, True, info.skip, data, at, what)
                for pos, n in recs:
                    body = data[pos - at + 9 : pos - at + n]
                    ch, _seq, log_time, pub = _MSG_HEAD.unpack_from(body)
                    page.message(ch, log_time, pub, body[22:], -1, pos + 31, pos + n)
        except (LogError, LogUnavailableError):
            raise
        except ValueError as e:
            if self._closed:
                raise
            raise self._changed(at, e) from e
        except Exception as e:
            raise self._changed(at, e) from e
        page.finish()
        page.compact()
        self._cache[(pno, what)] = page
        self._cache_bytes += page.nbytes
        while self._cache_bytes > _CACHE_BYTES and len(self._cache) > 2:
            _, old = self._cache.popitem(last=False)
            self._cache_bytes -= old.nbytes
        return page

    def _large(self, seg: int, a: int, b: int) -> Buffer:
        """Bytes ``[a, b)`` of chunk ``seg`` (or of the file, ``seg`` -1), for a value
        a page did not keep; the last chunks read are kept."""
        if seg < 0:
            if self._closed:
                raise ValueError("the LogReader is closed")
            return self._src.read_at(a, b - a)
        return memoryview(self._cached_chunk(seg))[a:b]

    def _cached_chunk(self, seg: int) -> Buffer:
        """Chunk ``seg``'s records, through the chunk cache: a page read for its steps
        and then for its messages, or for a large value, decompresses it once."""
        data = self._chunk_cache.get(seg)
        if data is None:
            data = self._chunk_data(seg)
            self._chunk_cache[seg] = data
            self._chunk_cache_bytes += len(data)
            while self._chunk_cache_bytes > _CHUNK_CACHE_BYTES and len(self._chunk_cache) > 1:
                _, old = self._chunk_cache.popitem(last=False)
                self._chunk_cache_bytes -= len(old)
        else:
            self._chunk_cache.move_to_end(seg)
        return data

    def _lookup(self, stream: str, seq: int) -> tuple[_Collector, _Msg] | None:
        """The entry of message ``stream#seq`` and its page, or None."""
        idx = self._seq_index.get(stream)
        if idx is None:
            pages = sorted(
                (info.streams[stream][1], info.streams[stream][2], pno)
                for pno, info in enumerate(self._pages)
                if stream in info.streams
            )
            top, running = -1, []
            for _, hi, _ in pages:
                top = max(top, hi)
                running.append(top)
            idx = self._seq_index[stream] = (
                [p[0] for p in pages],
                [p[1] for p in pages],
                running,
                [p[2] for p in pages],
            )
        los, his, running, pnos = idx
        i = bisect.bisect_right(los, seq) - 1
        while i >= 0 and running[i] >= seq:
            if his[i] >= seq:
                page = self._page(pnos[i], _MESSAGES)
                by_id = page.by_id
                if by_id is None:
                    by_id = page.by_id = {(e[1], e[2]): e for e in page.messages}
                e = by_id.get((stream, seq))
                if e is not None:
                    return page, e
            i -= 1
        return None

    def _payload(self, page: _Collector, seg: int, a: int, b: int) -> Buffer:
        if seg == -2:
            return page.inline[a]
        data = page.data
        if data is not None:
            return data[a - page.base : b - page.base]
        kept = page.small.get((seg, a))
        return kept if kept is not None else self._large(seg, a, b)

    def _decode(self, page: _Collector, seg: int, a: int, b: int) -> Any:
        decoded = page.decoded.get((seg, a))
        if decoded is not None:
            return decoded
        payload = self._payload(page, seg, a, b)
        try:
            return _decode(payload)
        except ValueError as e:
            raise LogError(f"{self._name}: cannot decode a record read earlier: {e}") from e

    def _batch(
        self, page: _Collector, seg: int, a: int, b: int, want: frozenset[str] | None = None
    ) -> tuple[list[Any], list[Any], bool]:
        """A step-record batch: ``(fields, rows, exact)``; ``exact`` when it is in the
        writer's layout (``is_exact_row``). A version-2 batch's rows are built only for
        the flows in ``want`` (others are None). Kept with the page."""
        got = page.rows.get((seg, a))
        if got is not None and (got[0] is None or got[0] == want):
            return got[1]
        raw = self._decode(page, seg, a, b)
        if "layout" in raw:  # version 2: rows by index, made exact rows here
            try:
                rows = _v2_rows(raw, self._hash_of, want, page.columns.get((seg, a)))
            except (LookupError, TypeError, ValueError) as e:
                raise LogError(f"{self._name}: malformed step rows: {e}") from e
            batch = (_STEP_FIELDS, rows, True)
        else:
            batch = (raw["fields"], raw["rows"], (seg, a) in page.exact)
            want = None
        page.rows[(seg, a)] = (want, batch)
        return batch

    def _hash_of(self, mid: str) -> str:
        """The output hash of message ``mid`` from its logged bytes (``hash_value``
        of a value that is not a numpy array is the blake2b-64 of its codec bytes)."""
        stream, _, seq = mid.rpartition("#")
        found = self._lookup(stream, int(seq)) if seq.isdigit() else None
        if found is None or not found[1][5]:
            raise ValueError(f"the hash of output {mid} is left to its value, which is not logged")
        page, e = found
        payload = self._payload(page, e[6], e[7], e[8])
        data = payload if e[9] else _envelope(payload)[1]
        if data is None:
            raise ValueError(f"output {mid} has no value to hash")
        return hashlib.blake2b(data, digest_size=8).hexdigest()

    def _step(self, page: _Collector, seg: int, a: int, b: int, row: int) -> StepRecord:
        d: Any
        if row < 0:
            d = self._decode(page, seg, a, b)
        else:
            fields, rows, exact = self._batch(page, seg, a, b)
            if exact:
                return StepRecord.from_row(rows[row])
            d = rows[row]
        try:
            return StepRecord.from_dict(d if row < 0 else dict(zip(fields, d, strict=True)))
        except Exception as e:
            raise LogError(f"{self._name}: malformed step record {d!r}: {e}") from e

    def _step_rows(self, flows: Collection[str], end_ns: int | None) -> Iterator[list[Any]]:
        """The records ``steps(flows, end_ns=end_ns)`` yields, as rows (values in
        ``StepRecord.FIELDS`` order) — replay's hot path. Rows in the writer's layout
        are handed out as decoded, without building a record: they may be shared with
        later calls, so callers must not change them."""
        want = frozenset(flows)
        last_page: _Collector | None = None
        last_seg = last_a = -3
        rows: list[Any] = []
        exact = False
        for page, (_, _, seg, a, b, row) in self._step_entries(want, None, end_ns):
            if row >= 0:
                if a != last_a or seg != last_seg or page is not last_page:
                    _, rows, exact = self._batch(page, seg, a, b, want)
                    last_page, last_seg, last_a = page, seg, a
                if exact:
                    yield rows[row]
                    continue
            yield self._step(page, seg, a, b, row).to_row()

    def _message(self, page: _Collector, e: _Msg, values: bool) -> LoggedMessage:
        key, stream, seq, t_ns, wall, logged, seg, a, b, bare = e
        value = None
        if values and logged:
            payload = self._payload(page, seg, a, b)
            try:
                raw = payload if bare else _envelope(payload)[1]
                if raw is None:
                    raise ValueError("the value recorded at open is missing")
                value = _decode(raw)
            except ValueError as err:
                raise LogError(
                    f"{self._name}: cannot decode the value of {stream}#{seq}: {err}"
                ) from err
        return LoggedMessage(stream, seq, key, t_ns, value, logged=logged, wall_ns=wall)


_NO_KEY = 1 << 64  # above every tag key


def _key_range(start_ns: int | None, end_ns: int | None) -> tuple[int, int]:
    """Tag keys ``[lo, hi)`` of tag times ``[start_ns, end_ns)``."""
    lo = 0 if start_ns is None else tag_key(max(start_ns, 0), 0)
    hi = _NO_KEY if end_ns is None else tag_key(max(end_ns, 0), 0)
    return lo, max(lo, hi)


def _in_order(
    firsts: list[tuple[int, int]],
    entries: Callable[[int], tuple[_Collector, Sequence[Any]]],
) -> Iterator[tuple[_Collector, Any]]:
    """The entries of several pages merged in order (entries sort by tag key, then
    name; equal ones in page order). ``firsts``: ``(lowest tag key, page number)`` of
    each page to read; ``entries(page number)``: the page and its sorted entries. A
    page is read only when the merge reaches its lowest key, and let go when done, so
    few are held at once (pages of a log overlap little in time)."""
    firsts.sort()
    heap: list[tuple[int, str, int, int]] = []
    held: dict[int, tuple[_Collector, Sequence[Any]]] = {}
    nxt, n = 0, len(firsts)
    while True:
        while nxt < n and (not heap or firsts[nxt][0] <= heap[0][0]):
            pno = firsts[nxt][1]
            nxt += 1
            page, ents = entries(pno)
            if ents:
                held[pno] = (page, ents)
                e = ents[0]
                heapq.heappush(heap, (e[0], e[1], pno, 0))
        if not heap:
            return
        _, _, pno, i = heap[0]
        page, ents = held[pno]
        e = ents[i]
        i += 1
        if i < len(ents):
            nx = ents[i]
            if len(heap) == 1 and (nxt == n or firsts[nxt][0] > nx[0]):
                # the only page open: run on through it while no other page can come first
                heap[0] = (nx[0], nx[1], pno, i)
            else:
                heapq.heapreplace(heap, (nx[0], nx[1], pno, i))
        else:
            heapq.heappop(heap)
            del held[pno]
        yield page, e


_STEP_FIELDS = list(StepRecord.FIELDS)


_UNSET: Any = object()  # no selections seen yet
_IN_VALUES = -2  # a version-2 message batch's size of a value in its values array


def _pack_plain(value: Any) -> bytes:
    """The codec bytes of a scalar from a batch's values array (plain msgpack)."""
    if type(value) not in (int, float, str, bool, type(None)):
        raise ValueError(f"a message batch's values array holds {type(value).__name__}")
    return bytes(msgpack.packb(value, use_bin_type=True))


def _columns(payload: Buffer) -> tuple[dict[str, Any], int, int]:
    """A version-2 message batch's columns, and where its ``data`` bytes start and how
    many there are (the data is not copied)."""
    mv = memoryview(payload)
    for prefix in (min(len(mv), 1 << 16), len(mv)):
        u = msgpack.Unpacker(raw=False)
        u.feed(mv[:prefix])
        try:
            if u.read_map_header() != len(fmt.MESSAGE_COLUMNS):
                raise ValueError("message batch is not a map of its columns")
            cols: dict[str, Any] = {}
            for name in fmt.MESSAGE_COLUMNS[:-1]:
                if u.unpack() != name:
                    raise ValueError("message batch columns are not in the version-2 order")
                col = u.unpack()
                if type(col) not in (list, bytes):
                    raise ValueError(f"message batch column {name!r} is not an array")
                cols[name] = col
            if u.unpack() != "data":
                raise ValueError("message batch lacks its data")
            at = u.tell()
        except msgpack.OutOfData:
            continue
        hdr = {0xC4: 2, 0xC5: 3, 0xC6: 5}.get(mv[at]) if at < len(mv) else None
        if hdr is None:
            raise ValueError("message batch data is not bytes")
        size = int.from_bytes(mv[at + 1 : at + hdr], "big")
        if at + hdr + size != len(mv):
            raise ValueError("message batch data does not end the payload")
        return cols, at + hdr, size
    raise ValueError("message batch is cut short")


def _int_col(col: Any, code: str) -> list[Any]:
    """A version-2 integer column: little-endian 64-bit values (``code`` "Q"/"q") as
    bytes, or an array of the values."""
    if type(col) is bytes:
        if len(col) % 8:
            raise ValueError("an integer column is not a whole number of 64-bit values")
        return list(struct.unpack(f"<{len(col) // 8}{code}", col))
    if type(col) is list:
        return col
    raise ValueError(f"bad column {col!r:.80}")


def _key_col(col: Any) -> list[int]:
    """A version-2 tag-key column: uint64 keys as bytes, or an array of [t_ns, m]."""
    if type(col) is list:
        return [_tag_key(tag) for tag in col]
    return _int_col(col, "Q")


#: Columns of a version-2 step batch: the record's fields, then the log's own two.
_V2_COLUMNS = (*fmt.RECORD_FIELDS, "wall_start", "hashes")


def _v2_columns(d: Any) -> tuple[list[Any], int, dict[str, list[Any]]]:
    """A version-2 step batch, checked: its layout's flows, its row count and its
    columns as lists of ``n`` values (None columns as lists of None). ValueError
    otherwise."""
    if not isinstance(d, dict) or list(d.get("fields") or ()) != list(fmt.RECORD_FIELDS):
        raise ValueError("step rows without the version-2 record fields")
    layout, n = d.get("layout"), d.get("n")
    if not isinstance(layout, dict) or type(n) is not int or n < 0:
        raise ValueError("step rows without a layout or a row count")
    if sorted(d) != sorted(("layout", "fields", "n", *_V2_COLUMNS)):
        raise ValueError(f"step rows with columns {sorted(d)}")
    streams, flows = layout.get("streams"), layout.get("flows")
    if type(streams) is not list or not all(type(x) is str for x in streams):
        raise ValueError("step rows layout: bad stream names")
    if type(flows) is not list:
        raise ValueError("step rows layout: bad flows")
    ns = len(streams)
    for f in flows:
        ok = (
            type(f) is list
            and len(f) == 4
            and type(f[0]) is str
            and type(f[1]) is list
            and type(f[2]) is list
            and len(f[1]) == len(f[2])
            and all(type(p) is str for p in f[1])
            and all(_is_int(i) and 0 <= i < ns for i in f[2])
            and (f[3] is None or (_is_int(f[3]) and 0 <= f[3] < ns))
        )
        if not ok:
            raise ValueError(f"step rows layout: bad flow entry {f!r}")
    cols: dict[str, list[Any]] = {}
    for name in _V2_COLUMNS:
        col = d[name]
        if name == "key":
            col = _key_col(col)
        elif name in ("flow", "tick", "outs", "wall_end", "wall_start"):
            col = _int_col(col, "Q")
        elif col is None and name in ("skipped", "events", "detail", "late", "hashes"):
            col = [None] * n
        elif type(col) is not list:
            raise ValueError(f"step rows column {name!r} is not an array")
        if len(col) != n:
            raise ValueError(f"step rows column {name!r} has {len(col)} values, not {n}")
        cols[name] = col
    return flows, n, cols


def _v2_ids(prefix: str, sel: Any) -> list[str]:
    if sel is None:
        return []
    if type(sel) is int:
        return [f"{prefix}{sel}"]
    if type(sel) is dict:
        a, b = sel["range"]
        if not (_is_int(a) and _is_int(b)):
            raise ValueError(f"bad range selection {sel!r}")
        return [f"{prefix}{i}" for i in range(a, b)]
    if type(sel) is list and all(type(i) is int for i in sel):
        return [f"{prefix}{i}" for i in sel]
    raise ValueError(f"bad selection {sel!r}")


def _str_list(x: Any, what: str) -> list[str]:
    if x is None:
        return []
    if type(x) is list and all(type(v) is str for v in x):
        return x
    raise ValueError(f"bad {what} {x!r}")


def _v2_rows(
    d: dict[str, Any],
    hash_of: Callable[[str], str],
    want: Collection[str] | None = None,
    columns: tuple[list[Any], dict[str, list[Any]]] | None = None,
) -> list[Any]:
    """A version-2 step batch as exact version-1 rows (``StepRow`` order, IDs as
    strings, hashes as hex; ``hash_of(id)`` gives an output's hash the row leaves to
    the logged value); with ``want``, rows of other flows are None (not built). Raises
    ValueError/TypeError/LookupError if malformed. ``columns``: ``_v2_columns(d)``'s
    flows and columns, when they are at hand."""
    if columns is None:
        flows, _, c = _v2_columns(d)
    else:
        flows, c = columns
    skip = [want is not None and f[0] not in want for f in flows]
    prefixes = [f"{name}#" for name in d["layout"]["streams"]]
    # Per flow: name, ports with the ID prefix of the stream each reads, out prefix.
    plan = [
        (
            name,
            list(zip(ports, [prefixes[i] for i in ins], strict=True)),
            None if o is None else prefixes[o],
        )
        for name, ports, ins, o in flows
    ]
    for name in ("skipped", "detail", "late", "events"):  # checked once per column
        kind = str if name == "skipped" else dict if name == "detail" else list
        if not all(x is None or type(x) is kind for x in c[name]):
            raise ValueError(f"step rows column {name!r} holds a value of the wrong type")
    for name in ("tick", "wall_start", "wall_end"):
        if not all(map(_is_int, c[name])):
            raise ValueError(f"step rows column {name!r} holds a non-integer")
    out: list[Any] = []
    append = out.append
    # A fast flow reads a slower stream's same message many steps running: rows with
    # the selections of the flow's previous row share its consumed map (rows are not
    # to be changed; StepRecord.from_row copies).
    last_sels: list[Any] = [_UNSET] * len(flows)
    last_consumed: list[Any] = [None] * len(flows)
    for fi, tick, key, skipped, sels, outs, events, detail, we, late, ws, hashes in zip(
        c["flow"],
        c["tick"],
        c["key"],
        c["skipped"],
        c["sels"],
        c["outs"],
        c["events"],
        c["detail"],
        c["wall_end"],
        c["late"],
        c["wall_start"],
        c["hashes"],
        strict=True,
    ):
        if skip[fi]:
            append(None)
            continue
        name, ports, out_prefix = plan[fi]
        if sels == last_sels[fi]:
            consumed = last_consumed[fi]
        else:
            if type(sels) is not list or len(sels) != len(ports):
                raise ValueError(f"step of {name!r}: {len(ports)} ports but selections {sels!r}")
            consumed = {
                p: [f"{pre}{sel}"] if type(sel) is int else _v2_ids(pre, sel)
                for (p, pre), sel in zip(ports, sels, strict=True)
            }
            last_sels[fi], last_consumed[fi] = sels, consumed
        if outs is None:
            ids: list[str] = []
        elif type(outs) is int:
            if out_prefix is None:
                raise ValueError(f"step of {name!r}: an output index but no out stream")
            ids = [f"{out_prefix}{outs}"]
        else:
            ids = [f"{prefixes[si]}{i}" for si, i in outs]
        if hashes is None:
            hexes = [hash_of(mid) for mid in ids]
        elif type(hashes) is list and len(hashes) == len(ids):
            hexes = []
            for h, mid in zip(hashes, ids, strict=True):
                if h is None:
                    hexes.append(hash_of(mid))
                elif type(h) is bytes and len(h) == 8:
                    hexes.append(h.hex())
                else:
                    raise ValueError(f"step of {name!r}: bad output hash {h!r}")
        else:
            raise ValueError(f"step of {name!r}: {len(ids)} outputs but hashes {hashes!r}")
        append(
            [
                name,
                tick,
                [key >> MICRO_BITS, key & MICRO_MAX],
                consumed,
                ids,
                hexes,
                skipped,
                [] if late is None else _str_list(late, "late ports"),
                ws,
                we,
                [] if events is None else _str_list(events, "events"),
                detail,
            ]
        )
    return out


def _flow_filter(flow: str | Collection[str] | None) -> set[str] | None:
    if flow is None:
        return None
    return {flow} if isinstance(flow, str) else set(flow)


class _MessageMap(Mapping[str, LoggedMessage]):
    """ID -> message; each lookup finds the chunk from the index and decodes the value
    afresh (callers may mutate it)."""

    def __init__(self, reader: LogReader) -> None:
        self._reader = reader

    def _find(self, id: object) -> tuple[_Collector, _Msg] | None:
        if type(id) is not str:
            return None
        stream, _, seq = id.rpartition("#")
        if not seq.isdigit():
            return None
        return self._reader._lookup(stream, int(seq))

    def __getitem__(self, id: str) -> LoggedMessage:
        found = self._find(id)
        if found is None:
            r = self._reader
            raise KeyError(
                f"no message {id!r} in {r._name} (streams: {', '.join(r._streams) or 'none'})"
            )
        return self._reader._message(*found, True)

    def get(self, id: str, default: Any = None) -> Any:
        found = self._find(id)
        return default if found is None else self._reader._message(*found, True)

    def __contains__(self, id: object) -> bool:
        return self._find(id) is not None

    def __iter__(self) -> Iterator[str]:
        return (f"{e[1]}#{e[2]}" for _, e in self._reader._message_entries(None))

    def __len__(self) -> int:
        return self._reader._n_msgs
