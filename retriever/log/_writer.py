"""Writing field logs: :class:`LogWriter` (docs/design.md §7; layout in ``_format``).

Guarantees:

- The file is a valid MCAP file once :meth:`LogWriter.close` returns, and a readable
  prefix at every moment before: complete chunks reach the operating system (and, with
  ``fsync=True``, the disk) at least every ``flush_interval`` seconds while records
  arrive. After ``kill -9`` or power loss everything up to the last flush reads back.
- Nothing is dropped silently. Records queue without limit except bulk message values
  (>= 4 KiB), which stop the caller once ``max_pending_bytes`` are waiting
  (backpressure, counted in :meth:`LogWriter.statistics`). Records that could not be
  written after a failure are counted as ``dropped``; after an I/O failure that also
  counts every record not yet flushed when it happened (the file holds what was
  flushed, and perhaps some more), so ``dropped`` is then an upper bound.
- An error on the writer thread (disk full, an unserializable step record) is raised as
  :class:`~retriever.LogError` from the original on the next call and by ``close()``;
  the writer stops writing at that point.

Not guaranteed: with ``background=False`` flushes happen only inside calls, so a pause
in logging longer than ``flush_interval`` leaves the last records unflushed until the
next call or ``close()``.

Ownership: message values and stats dicts are serialized during the call (a snapshot;
mutate them afterwards at will). ``StepRecord``, ``Fault`` and ``Drop`` objects (and the
``raw`` of :meth:`LogWriter.step_raw`) are handed over and serialized on the writer
thread: do not mutate them after logging.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import importlib.metadata
import itertools
import json
import math
import operator
import os
import platform
import re
import stat
import struct
import sys
import threading
import weakref
import zlib
from collections.abc import Sequence
from typing import IO, Any

import msgpack
import numpy as np

from .. import _codec
from .._errors import ConfigError, LogError
from .._osclock import monotonic_ns
from .._records import MICRO_BITS, MICRO_MAX, Drop, Fault, Message, StepRecord
from . import _format as fmt
from ._deps import require_mcap

__all__ = ["LogWriter"]

_SDKS = ("python-can", "dynamixel-sdk", "ur-rtde", "mujoco")
_LIBS = ("mcap", "msgpack", "numpy")
_COMPRESSIONS = ("auto", "none", "lz4", "zstd")
_BIG = 4096  # message values at least this large count against max_pending_bytes
_DRAIN = 0.02  # seconds between the writer thread's passes over the queue
_U64 = 1 << 64

_SCALARS = frozenset({int, float, str, bool, bytes, type(None)})
_blake2b = hashlib.blake2b
_INT_MIN, _UINT_MAX = -(1 << 63), (1 << 64) - 1  # the ints msgpack writes
_IN_VALUES = -2  # a message batch's size for a value in its values array

#: ``LogWriter.record``'s ``values`` for a step whose one output is a scalar (int, float,
#: str, bool, None): the writer takes it from the stream as it is.
SCALAR: Any = object()
_NEVER = 1 << 256  # a tag key beyond any
_MSG_BATCH_BYTES = 64 << 10  # a stream's message batch is written once its values reach this
_RUN = 1024  # queue items the writer thread takes at a time (counted in queue_depth)

# Queue items: a step record of LogWriter.record_next as it is (a RawStep tuple, whose
# first element, the flow index, is >= 0), or a tuple whose first element is its kind:
_MSG, _STEP, _REC, _FAULT, _DROP, _STATS, _FLUSH = range(-7, 0)
_STOP = (-8,)  # close(): the last item


def _io_now() -> float:
    """Seconds on the OS monotonic clock: paces flushes only (crash safety is about
    real time); nothing in a trace depends on it."""
    return monotonic_ns() / 1e9


@functools.cache
def _dist_version(name: str) -> str:
    """An installed distribution's version (read once per process: reading package
    metadata costs milliseconds, which a short logged run would feel)."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


def _u64(what: str, value: int) -> int:
    if not (type(value) is int and 0 <= value < _U64):
        raise ValueError(f"{what} must be an int in 0 .. 2**64-1 (ns), got {value!r}")
    return value


def _pack(obj: Any) -> bytes:
    """Plain msgpack (fast), falling back to the codec for numpy values and the like.

    Either way ``_codec.decode`` reads it back; plain msgpack only loses the
    tuple/list distinction, which record fields do not carry.
    """
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except TypeError:
        return _codec.encode(obj)


class _RecordError(Exception):
    """Records could not be serialized (``dropped`` of them); the MCAP writer is intact."""

    def __init__(self, message: str, dropped: int = 1) -> None:
        super().__init__(message)
        self.dropped = dropped


class _BatchLost(Exception):
    """Writing a batch failed (I/O); ``dropped`` records went with it (counted here, so
    not again for the item that triggered it)."""

    def __init__(self, error: BaseException, dropped: int) -> None:
        super().__init__(str(error))
        self.error = error
        self.dropped = dropped


class _FlushRequest:
    __slots__ = ("done",)

    def __init__(self) -> None:
        self.done = threading.Event()


_first = operator.itemgetter(0)
_popleft = collections.deque.popleft
_third = operator.itemgetter(2)
_sixth = operator.itemgetter(5)  # a record's outs
_ninth = operator.itemgetter(8)  # a record's wall end


_SIZES = {"b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12}
_SIZES.update({"kib": 1 << 10, "mib": 1 << 20, "gib": 1 << 30, "tib": 1 << 40})
_TIMES = {"s": 10**9, "min": 60 * 10**9, "h": 3600 * 10**9, "d": 86400 * 10**9}


def parse_split(text: Any) -> tuple[str, int]:
    """``"1GB"`` -> ``("bytes", 10**9)``, ``"1h"`` -> ``("time", 3600 * 10**9)`` (ns of
    log time); units B, KB, MB, GB, TB, KiB .. TiB, s, min, h, d."""
    m = (
        re.fullmatch(r"\s*([0-9]+(?:\.[0-9]*)?)\s*([A-Za-z]+)\s*", text)
        if isinstance(text, str)
        else None
    )
    unit = m.group(2).lower() if m else ""
    if m is None or (unit not in _SIZES and unit not in _TIMES):
        raise ConfigError(
            f"log_split: expected a size like '1GB' or '500MiB' or a log time like '1h' or "
            f"'30min', got {text!r}"
        )
    kind = "bytes" if unit in _SIZES else "time"
    limit = round(float(m.group(1)) * (_SIZES.get(unit) or _TIMES[unit]))
    if limit <= 0:
        raise ConfigError(f"log_split: must be more than zero, got {text!r}")
    return kind, limit


def part_path(path: str, k: int) -> str:
    """Where part ``k`` of a split log whose first part is ``path`` goes
    (``run.mcap``, ``run.0001.mcap``, ``run.0002.mcap``, ...)."""
    if k == 0:
        return path
    root, ext = os.path.splitext(path)
    return f"{root}.{k:04d}{ext or '.mcap'}"


def _resolve_compression(name: str) -> str:
    if name != "auto":
        return name
    for candidate, module in (("lz4", "lz4.frame"), ("zstd", "zstandard")):
        try:
            __import__(module)
        except ImportError:
            continue
        return candidate
    return "none"


class _Sink:
    """Owns the ``mcap`` writer; used by one thread at a time (the writer thread)."""

    def __init__(
        self,
        mcap: Any,
        stream: IO[bytes],
        *,
        chunk_size: int,
        compression: str,
        fsync: bool,
        step_batch: int,
        split: tuple[str, int] | None = None,
        path: str | None = None,
    ) -> None:
        w = mcap.writer
        self._ctype = {
            "none": w.CompressionType.NONE,
            "lz4": w.CompressionType.LZ4,
            "zstd": w.CompressionType.ZSTD,
        }[compression]
        self._mcap = mcap
        self._chunk_size = chunk_size
        self._fsync = fsync
        self._open(stream)
        # Splitting into parts (LogWriter split=): by file bytes or by log time (ns).
        self._split = split
        self._path = path
        self._split_due = False
        self._part_t0: int | None = None
        # Record path: the tag key from which a record starts the next part (time split).
        self._split_key = 0 if split is not None and split[0] == "time" else _NEVER
        self._metadata: dict[str, str] = {}
        self.parts: list[str] = [] if path is None else [path]
        self._step_batch = step_batch
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._rows: list[Sequence[Any]] = []
        self._batches = 0
        self._packer = msgpack.Packer(use_bin_type=True)
        # Version-2 record path (bind / record): see LogWriter.record.
        self._layout: bytes | None = None
        self._streams: list[Any] = []
        self._stream_index: dict[int, int] = {}
        self._flows: list[tuple[int | None, bool, Any]] = []  # out stream index, full, it
        self._cols: list[_Columns | None] = []
        self._col_order: list[int] = []  # streams with pending messages, first come first
        self._recs: list[tuple[Any, ...]] = []
        self._wss: list[int] = []
        self._hash_at: dict[int, Any] = {}  # pending row -> its output hashes, if stored
        # Rows per version-2 step batch (each costs an mcap message per stream with
        # messages in it, plus one). 16 * step_batch saves ~5 % of a logged sim step's
        # instructions, but shifts what a damaged chunk loses: `retriever log recover`
        # then names fewer lost messages (tests/log/test_recover.py).
        self._rec_batch = 1 if step_batch == 1 else 4 * step_batch
        self._by_flow: collections.defaultdict[int, list[tuple[Any, ...]]] = (
            collections.defaultdict(list)
        )
        self.taken = 0  # records of the last put_records() call done
        self._wall_end = 0  # of the last record taken: record_next's wall start
        self._row_packer = msgpack.Packer(use_bin_type=True, default=self._row_default)
        self._dirty = False
        self.records = 0
        self.records_flushed = 0
        self.payload_bytes = 0
        self.file_bytes = 0
        self.flushes = 0
        self.counts = {"messages": 0, "steps": 0, "faults": 0, "drops": 0, "stats": 0}

    def _open(self, stream: IO[bytes]) -> None:
        """Start an MCAP writer on ``stream`` (the file, or the next part)."""
        self._stream = stream
        self._w = self._mcap.writer.Writer(
            stream,
            chunk_size=self._chunk_size,
            compression=self._ctype,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._fd: int | None = None
        if self._fsync:
            try:
                fd = stream.fileno()
                if stat.S_ISREG(os.fstat(fd).st_mode):
                    self._fd = fd
            except (AttributeError, OSError, ValueError):
                self._fd = None  # memory buffers and pipes have nothing to fsync

    def _check_split(self, log_time: int) -> None:
        """After a write: is the part full (bytes) or long enough (log time)?"""
        kind, limit = self._split  # type: ignore[misc]
        if kind == "bytes":
            self._split_due = self._stream.tell() >= limit
        elif self._part_t0 is None:
            self._part_t0 = log_time
        else:
            self._split_due = log_time - self._part_t0 >= limit

    def rotate(self) -> None:
        """Close this part (a complete MCAP file) and continue in the next one, which
        starts with the same header (``part`` = its number)."""
        self._split_due = False
        self._close_part()
        assert self._path is not None
        path = part_path(self._path, len(self.parts))
        stream = open(path, "wb")  # noqa: SIM115 - closed at the next part or by close()
        self._stream.close()
        self.parts.append(path)
        self._open(stream)
        self._schemas = {}
        self._channels = {}
        self._part_t0 = None
        if self._split_key != _NEVER:
            self._split_key = 0
        md = dict(self._metadata)
        md[fmt.KEY_PART] = str(len(self.parts) - 1)
        self.start(md)

    def start(self, metadata: dict[str, str]) -> None:
        self._metadata = metadata
        mcap = self._mcap
        library = f"retriever/{metadata['retriever_version']} {mcap.writer.LIBRARY_IDENTIFIER}"
        rb = mcap.data_stream.RecordBuilder()
        mcap.records.Header(profile="", library=library).write(rb)
        md = dict(metadata)
        md[fmt.KEY_HEADER_CRC] = f"{zlib.crc32(mcap.writer.MCAP0_MAGIC + rb.end()):08x}"
        md[fmt.KEY_METADATA_CRC] = fmt.metadata_crc(md)
        self._w.start(profile="", library=library)
        self._w.add_metadata(fmt.METADATA_NAME, md)
        for name in fmt.KIND_BY_SCHEMA:
            self._schemas[name] = self._w.register_schema(name, fmt.SCHEMA_ENCODING, b"")
        self._dirty = True
        self.flush()  # the header is on disk before the first record

    def _channel(self, topic: str, schema: str) -> int:
        ch = self._channels.get(topic if schema == fmt.SCHEMA_MESSAGE else f"{schema}:{topic}")
        if ch is None:
            ch = self._w.register_channel(topic, fmt.MESSAGE_ENCODING, self._schemas[schema])
            self._channels[topic if schema == fmt.SCHEMA_MESSAGE else f"{schema}:{topic}"] = ch
        return ch

    def _add(
        self,
        kind: str,
        topic: str,
        schema: str,
        log_time: int,
        wall: int,
        seq: int,
        data: bytes,
        n: int = 1,
    ) -> None:
        """Write one MCAP message holding ``n`` records of ``kind``."""
        ch = self._channel(topic, schema)
        self._w.add_message(ch, log_time=log_time, data=data, publish_time=wall, sequence=seq)
        if self._split is not None:
            self._check_split(log_time)
        self.payload_bytes += len(data)
        self.records += n
        self.counts[kind] += n
        self._dirty = True

    def put(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == _MSG:
            self._message(*item[1:])
        elif kind == _REC:
            self._record(item[1], item[2], item[3])
        elif kind == _STEP:
            rec = item[1]
            t, m = rec.tag
            self._row(
                [
                    rec.flow,
                    rec.tick,
                    [t, m],
                    rec.consumed,
                    rec.outputs,
                    rec.output_hashes,
                    rec.skipped,
                    rec.late,
                    rec.wall_start,
                    rec.wall_end,
                    rec.events,
                    rec.detail,
                ]
            )
        elif kind in (_FAULT, _DROP):
            _, rec, log_time, wall = item
            try:
                data = _pack(rec.to_dict())
            except Exception as e:
                raise _RecordError(f"cannot serialize {rec!r}: {e}") from e
            if kind == _FAULT:
                self._add("faults", fmt.TOPIC_FAULTS, fmt.SCHEMA_FAULT, log_time, wall, 0, data)
            else:
                self._add("drops", fmt.TOPIC_DROPS, fmt.SCHEMA_DROP, log_time, wall, 0, data)
        else:
            _, data, log_time, wall = item
            self._add("stats", fmt.TOPIC_STATS, fmt.SCHEMA_STATS, log_time, wall, 0, data)

    def _message(
        self, stream: str, seq: int, key: int, t_ns: int, wall: int, value: bytes | None
    ) -> None:
        t = key >> MICRO_BITS
        env: dict[str, Any] = {
            "id": f"{stream}#{seq}",
            "seq": seq,
            "t": t_ns,
            "tag": (t, key & MICRO_MAX),
        }
        if value is not None:
            env["value"] = value
        data = self._packer.pack(env)
        ch = self._channels.get(stream)
        if ch is None:
            ch = self._channel(stream, fmt.SCHEMA_MESSAGE)
        self._w.add_message(ch, log_time=t, data=data, publish_time=wall, sequence=seq & 0xFFFFFFFF)
        if self._split is not None:
            self._check_split(t)
            if self._split_due:
                self.rotate()
        self.payload_bytes += len(data)
        self.records += 1
        self.counts["messages"] += 1
        self._dirty = True

    def _row(self, row: Sequence[Any]) -> None:
        """One step record as a row in ``StepRecord.FIELDS`` order (tag ``[t, m]``)."""
        if self._step_batch == 1:
            try:
                data = _pack(dict(zip(StepRecord.FIELDS, row, strict=True)))
            except Exception as e:
                raise _RecordError(
                    f"cannot serialize the step record of flow {row[0]!r} tick {row[1]}: {e}"
                ) from e
            self._add("steps", fmt.TOPIC_STEPS, fmt.SCHEMA_STEP, row[2][0], row[8], 0, data)
            return
        self._rows.append(row)
        if len(self._rows) >= self._step_batch:
            self._emit_steps()
            if self._split_due:
                self.rotate()

    # -- version-2 record path ------------------------------------------------------

    def bind(self, streams: Sequence[Any], flows: Sequence[tuple[Any, ...]]) -> None:
        """The run's layout: ``streams`` (objects with ``name``, ``keys``, ``ts``,
        ``values``), and per flow index ``(name, port names, input stream per port,
        out stream or None, log values in full)``, streams given as objects of
        ``streams``."""
        index = {id(st): i for i, st in enumerate(streams)}
        self._streams = list(streams)
        self._stream_index = index
        self._flows = [
            (None if out is None else index[id(out)], full, out) for *_, out, full in flows
        ]
        self._cols = [None] * len(streams)
        layout = {
            "streams": [st.name for st in streams],
            "flows": [
                [
                    name,
                    list(ports),
                    [index[id(st)] for st in ins],
                    None if out is None else index[id(out)],
                ]
                for name, ports, ins, out, _ in flows
            ],
        }
        self._layout = (
            b"\x8f"  # a map of 15 entries: layout, fields, n and 12 columns
            + self._packer.pack("layout")
            + self._packer.pack(layout)
            + self._packer.pack("fields")
            + self._packer.pack(list(fmt.RECORD_FIELDS))
            + self._packer.pack("n")
        )

    def _row_default(self, obj: Any) -> Any:
        """msgpack's hook for the two non-plain things a record holds: a stream in
        ``outs`` (written as its index) and a ``range`` selection (``{"range": [a, b]}``)."""
        if type(obj) is range and obj.step == 1:
            return {"range": [obj.start, obj.stop]}
        i = self._stream_index.get(id(obj))
        if i is not None:
            return i
        if isinstance(obj, range):
            return list(obj)
        raise TypeError(f"cannot serialize {type(obj).__qualname__} in a step record")

    def _split_at(self, key: int) -> None:
        """A record at tag key ``key`` reached the time split: start the part there."""
        if self._part_t0 is not None:
            self.rotate()
        self._part_t0 = t0 = key >> MICRO_BITS
        assert self._split is not None
        self._split_key = (t0 + self._split[1]) << MICRO_BITS

    def put_records(self, recs: list[tuple[Any, ...]]) -> None:
        """Records of :meth:`LogWriter.record_next`, in order: what :meth:`_record` does
        record by record (``values`` :data:`SCALAR` or none, the wall start the wall end
        of the record before), a step batch at a time and column by column (list slices
        of the streams) where it can; the file is the same either way. ``self.taken``
        counts the records done, also when one raises."""
        self.taken = 0
        n = len(recs)
        while self.taken < n:
            i = self.taken
            room = max(1, self._rec_batch - len(self._recs))
            chunk = recs[i : i + room] if i or room < n else recs
            if self._split_key != _NEVER or not self._columns(chunk):
                record = self._record
                for rec in chunk:
                    self.taken += 1
                    record(rec, self._wall_end, SCALAR if rec[5] is not None else ())
                continue
            self.taken += len(chunk)
            if len(self._recs) >= self._rec_batch:
                self._emit_records()
                if self._split_due:
                    self.rotate()

    def _columns(self, chunk: list[tuple[Any, ...]]) -> bool:
        """:meth:`put_records` of a chunk (no more than fills the step batch); False
        (and nothing done) when :meth:`_record` must take it: a flow in it logs IDs
        only (hashes), or an output is an int msgpack cannot write (past 64 bits)."""
        by_flow = self._by_flow
        by_flow.clear()
        for r in chunk:
            if r[5] is not None:
                by_flow[r[0]].append(r)
        flows = self._flows
        cols: list[tuple[int, list[Any], list[int], list[int], list[int], list[Any]]] = []
        for f, rs in by_flow.items():
            sidx, full, st = flows[f]
            if not full or sidx is None:
                return False  # IDs only (hashes per message), or no "out" stream
            seqs = list(map(_sixth, rs))
            a, m = seqs[0], len(seqs)
            if seqs[-1] - a == m - 1:  # consecutive (the usual case): slices
                keys, ts, values = st.keys[a : a + m], st.ts[a : a + m], st.values[a : a + m]
            else:
                keys = [st.keys[i] for i in seqs]
                ts = [st.ts[i] for i in seqs]
                values = [st.values[i] for i in seqs]
            if not _packable_scalars(values):
                return False
            cols.append((sidx, rs, seqs, keys, ts, values))
        by_flow.clear()
        wss = self._wss
        wss.append(self._wall_end)
        wss += map(_ninth, chunk)
        self._wall_end = wss.pop()
        self._recs += chunk
        for sidx, rs, seqs, keys, ts, values in cols:
            c = self._cols[sidx]
            if c is None:
                c = self._cols[sidx] = _Columns()
                self._col_order.append(sidx)
            c.seq += seqs
            c.key += keys
            c.t += ts
            c.wall += map(_ninth, rs)
            c.size += [_IN_VALUES] * len(seqs)
            c.values += values
        return True

    def _record(self, rec: tuple[Any, ...], wall_start: int, values: Any) -> None:
        if rec[2] >= self._split_key:
            self._split_at(rec[2])
        self._wall_end = rec[8]
        self._recs.append(rec)
        self._wss.append(wall_start)
        outs = rec[5]
        if outs is None:
            pass
        elif type(outs) is int:
            sidx, full, st = self._flows[rec[0]]
            assert sidx is not None
            if values is SCALAR:
                v = st.values[outs]
                if full and (type(v) is not int or _INT_MIN <= v <= _UINT_MAX):
                    # The common case: the value goes as itself into the batch's values
                    # array; its hash is the reader's to compute from it.
                    cols = self._cols[sidx]
                    if cols is None:
                        cols = self._cols[sidx] = _Columns()
                        self._col_order.append(sidx)
                    cols.add(outs, st.keys[outs], st.ts[outs], rec[8], _IN_VALUES)
                    cols.values.append(v)
                    if len(self._recs) >= self._rec_batch:
                        self._emit_records()
                        if self._split_due:
                            self.rotate()
                    return
                try:
                    values = (_codec.encode(v),)
                except TypeError as e:
                    self._recs.pop()
                    self._wss.pop()
                    raise _RecordError(f"cannot log {st.name}#{outs}: {e}") from e
            h = self._out(sidx, outs, rec[8], values, 0, full)
            if h is not None:
                self._hash_at[len(self._recs) - 1] = [h]
        else:
            index = self._stream_index
            full = self._flows[rec[0]][1]
            hashes = [
                self._out(index[id(st)], i, rec[8], values, k, full)
                for k, (st, i) in enumerate(outs)
            ]
            if any(h is not None for h in hashes):
                self._hash_at[len(self._recs) - 1] = hashes
        if len(self._recs) >= self._rec_batch:
            self._emit_records()
            if self._split_due:
                self.rotate()

    def _out(self, sidx: int, i: int, wall: int, values: Any, k: int, full: bool) -> bytes | None:
        """Output ``k`` of a step (message ``i`` of stream ``sidx``): its message queued
        in its stream's batch (unless ``values`` is None: the caller logged it), and its
        hash (8 bytes, as ``_codec.hash_value``) — None when it is the blake2b of the
        value bytes the log holds, which the reader computes from them."""
        st = self._streams[sidx]
        if values is None:
            return bytes.fromhex(_codec.hash_value(st.values[i]))
        data = values[k]
        cols = self._cols[sidx]
        if cols is None:
            cols = self._cols[sidx] = _Columns()
            self._col_order.append(sidx)
        value = st.values[i]
        t = type(value)
        if full and data is not None:
            cols.add(i, st.keys[i], st.ts[i], wall, len(data))
            cols.data.append(data)
            cols.nbytes += len(data)
            if cols.nbytes >= _MSG_BATCH_BYTES:
                self._emit_messages(sidx)
            if t in _SCALARS or not (t is np.ndarray or isinstance(value, np.generic)):
                return None  # hash_value hashes the codec bytes, which the log holds
            return bytes.fromhex(_codec.hash_value(value))
        cols.add(i, st.keys[i], st.ts[i], wall, -1)
        if data is not None and (
            t in _SCALARS or not (t is np.ndarray or isinstance(value, np.generic))
        ):
            return _blake2b(data, digest_size=8).digest()
        return bytes.fromhex(_codec.hash_value(value))

    def _emit_messages(self, sidx: int) -> None:
        cols = self._cols[sidx]
        if cols is None:
            return
        self._cols[sidx] = None
        self._col_order.remove(sidx)
        seq, key, t, wall, size = cols.seq, cols.key, cols.t, cols.wall, cols.size
        p = self._packer
        data = b"".join(
            (
                b"\x87",
                p.pack("seq"),
                _ints(p, seq, "Q"),
                p.pack("key"),
                _keys(p, key),
                p.pack("t"),
                _ints(p, t, "Q"),
                p.pack("wall"),
                _ints(p, wall, "Q"),
                p.pack("size"),
                _ints(p, size, "q"),
                p.pack("values"),
                p.pack(cols.values),
                p.pack("data"),
                p.pack(b"".join(cols.data)),
            )
        )
        n = len(seq)
        ch = self._channel(self._streams[sidx].name, fmt.SCHEMA_MESSAGES)
        try:
            self._w.add_message(
                ch,
                log_time=key[0] >> MICRO_BITS,
                data=data,
                publish_time=wall[0],
                sequence=seq[0] & 0xFFFFFFFF,
            )
        except Exception as e:
            raise _BatchLost(e, n) from e
        if self._split is not None:
            self._check_split(key[0] >> MICRO_BITS)
        self.payload_bytes += len(data)
        self.records += n
        self.counts["messages"] += n
        self._dirty = True

    def _emit_records(self) -> None:
        """Write the pending messages of every stream, then the pending step rows (a
        message is in the file before the row of the step that output it)."""
        while self._col_order:
            self._emit_messages(self._col_order[0])
        recs = self._recs
        if not recs:
            return
        wss, hash_at = self._wss, self._hash_at
        self._recs, self._wss, self._hash_at = [], [], {}
        hashes = [hash_at.get(i) for i in range(len(recs))] if hash_at else None
        assert self._layout is not None
        try:
            body = self._pack_rows(recs, wss, hashes)
        except Exception as e:
            hs = hashes or [None] * len(recs)
            ok = [self._row_packable(r, h) for r, h in zip(recs, hs, strict=True)]
            bad = recs[ok.index(False)] if False in ok else recs[0]
            if any(ok) and not all(ok):  # write the good rows (all good: the batch failed)
                for r, w, h, good in zip(recs, wss, hs, ok, strict=True):
                    if good:
                        self._recs.append(r)
                        self._wss.append(w)
                        if h is not None:
                            self._hash_at[len(self._recs) - 1] = h
                self._emit_records()
            raise _RecordError(
                f"cannot serialize the step record of flow index {bad[0]} tick {bad[1]}: {e}",
                dropped=len(recs) if all(ok) else ok.count(False),
            ) from e
        log_time = min(map(_third, recs)) >> MICRO_BITS  # the earliest tag
        self._add_batch(fmt.SCHEMA_STEP_ROWS, log_time, min(wss), self._layout + body, len(recs))

    def _add_batch(self, schema: str, log_time: int, wall: int, data: bytes, n: int) -> None:
        """Write one batch of ``n`` step records (the next batch seq); a failure loses
        all ``n``."""
        try:
            self._add("steps", fmt.TOPIC_STEPS, schema, log_time, wall, self._batches, data, n)
        except Exception as e:
            raise _BatchLost(e, n) from e
        self._batches = (self._batches + 1) & 0xFFFFFFFF

    def _pack_rows(
        self, recs: list[tuple[Any, ...]], wss: list[int], hashes: list[Any] | None
    ) -> bytes:
        """The columns of a version-2 step batch (after its layout; docs/log-format.md)."""
        p = self._row_packer
        n = len(recs)
        flow, tick, key, skipped, sels, outs, events, detail, wall_end, late = zip(
            *recs, strict=True
        )
        parts = [p.pack(n)]
        parts += (p.pack("flow"), _ints(p, flow, "Q"), p.pack("tick"), _ints(p, tick, "Q"))
        parts += (p.pack("key"), _keys(p, key))
        parts += (p.pack("skipped"), p.pack(None if skipped.count(None) == n else skipped))
        parts += (p.pack("sels"), p.pack(sels))
        parts += (p.pack("outs"), _ints(p, outs, "Q"))
        for name, col in (("events", events), ("detail", detail)):
            parts += (p.pack(name), p.pack(None if col.count(None) == n else col))
        parts += (p.pack("wall_end"), _ints(p, wall_end, "Q"))
        parts += (p.pack("late"), p.pack(None if late.count(None) == n else late))
        parts += (p.pack("wall_start"), _ints(p, wss, "Q"))
        parts += (p.pack("hashes"), p.pack(hashes))
        return b"".join(parts)

    def pending(self) -> int:
        """Records taken but not yet in a batch written to the file."""
        msgs = sum(len(c.seq) for c in self._cols if c is not None)
        return len(self._recs) + len(self._rows) + msgs

    def _row_packable(self, rec: tuple[Any, ...], hashes: Any) -> bool:
        try:
            self._row_packer.pack((rec, hashes))
        except Exception:
            return False
        return True

    def _emit_steps(self) -> None:
        rows = self._rows
        if not rows:
            return
        self._rows = []
        try:
            data = _pack({"fields": list(StepRecord.FIELDS), "rows": rows})
        except Exception as e:
            # Write the good records, drop (and report) the bad ones.
            good = [r for r in rows if _packable(r)]
            bad = next((r for r in rows if not _packable(r)), rows[0])
            if len(good) == len(rows):  # every row packs alone: the batch failed
                good = []
            if good:
                self._rows = good
                self._emit_steps()
            raise _RecordError(
                f"cannot serialize the step record of flow {bad[0]!r} tick {bad[1]}: {e}",
                dropped=len(rows) - len(good),
            ) from e
        self._add_batch(
            fmt.SCHEMA_STEPS, min(r[2][0] for r in rows), min(r[8] for r in rows), data, len(rows)
        )

    def flush(self) -> None:
        self._emit_records()
        self._emit_steps()
        if self._split_due:
            self.rotate()
        if not self._dirty:
            return
        self._w.flush()
        if self._fd is not None:
            os.fsync(self._fd)
        self._dirty = False
        self.flushes += 1
        self.records_flushed = self.records
        self.file_bytes = self._stream.tell()
        split = self._split
        if split is not None and split[0] == "bytes" and self.file_bytes >= split[1]:
            self.rotate()  # chunks reach the file at flushes

    def _close_part(self) -> None:
        """Write what is batched and the summary, and sync the file."""
        self._emit_records()
        self._emit_steps()
        self._w.finish()
        self._stream.flush()
        if self._fd is not None:
            os.fsync(self._fd)

    def finish(self) -> None:
        self._close_part()
        self.flushes += 1
        self.records_flushed = self.records
        self.file_bytes = self._stream.tell()


class _Columns:
    """The pending messages of one stream (a version-2 message batch), as columns: seq,
    tag key, t_ns, wall_ns, size (bytes in ``data``, -1 not logged, -2 in ``values``);
    the scalar values and the other values' codec bytes."""

    __slots__ = ("data", "key", "nbytes", "seq", "size", "t", "values", "wall")

    def __init__(self) -> None:
        self.seq: list[int] = []
        self.key: list[int] = []
        self.t: list[int] = []
        self.wall: list[int] = []
        self.size: list[int] = []
        self.values: list[Any] = []  # scalars written as themselves (size _IN_VALUES)
        self.data: list[bytes] = []
        self.nbytes = 0

    def add(self, seq: int, key: int, t: int, wall: int, size: int) -> None:
        self.seq.append(seq)
        self.key.append(key)
        self.t.append(t)
        self.wall.append(wall)
        self.size.append(size)


def _packable_scalars(values: list[Any]) -> bool:
    """Whether msgpack writes every one of these scalars (no int past 64 bits)."""
    try:  # numbers (the usual case): two passes in C
        return min(values) >= _INT_MIN and max(values) <= _UINT_MAX
    except TypeError:  # strings, None, a mix
        pass
    return not any(type(v) is int and not _INT_MIN <= v <= _UINT_MAX for v in values)


# Integer columns are little-endian 64-bit values. Where the machine's own ``long`` is
# just that, struct packs them with its native codes: ~4x faster for large ints (wall
# times, tag keys) than the standard-size codes, which go through _PyLong_AsByteArray.
_NATIVE = sys.byteorder == "little" and struct.calcsize("L") == 8
_CODE = {"Q": "L", "q": "l"} if _NATIVE else {"Q": "<Q", "q": "<q"}


def _ints(p: Any, col: Sequence[Any], code: str) -> bytes:
    """A column of integers as msgpack bytes of little-endian 64-bit values (``code``
    ``"Q"`` unsigned, ``"q"`` signed), or as a msgpack array of the values when one does
    not fit (None, a list, a larger int)."""
    try:
        data = struct.pack(f"{len(col)}{_CODE[code]}", *col)
    except (struct.error, TypeError, OverflowError):
        return bytes(p.pack(col))
    return bytes(p.pack(data))


def _keys(p: Any, col: Sequence[int]) -> bytes:
    """A column of tag keys: bytes of uint64 keys, or (a tag time past 2**44 ns, about
    4.9 hours, makes keys wider than 64 bits) a msgpack array of ``[t_ns, m]`` pairs."""
    try:
        data = struct.pack(f"{len(col)}{_CODE['Q']}", *col)
    except (struct.error, OverflowError):
        return bytes(p.pack([[k >> MICRO_BITS, k & MICRO_MAX] for k in col]))
    return bytes(p.pack(data))


def _values_size(values: tuple[bytes | None, ...]) -> int:
    size = 0
    for v in values:
        if v is not None:
            size += len(v)
    return size


def _size(item: Any) -> int:
    """Bytes of message values in a queue item (what ``max_pending_bytes`` counts)."""
    kind = item[0]
    if kind >= 0:
        return 0  # a record of record_next (its one output, if any, is a scalar)
    if kind == _MSG:
        return len(item[6]) if item[6] is not None else 0
    if kind == _REC:
        return item[4]
    return 0


def _count(item: tuple[Any, ...]) -> int:
    """Records in a queue item: a step record brings the messages it output."""
    if item[0] >= 0:
        return 1 if item[5] is None else 2  # a record of record_next
    if item[0] != _REC:
        return 1
    values = item[3]
    return 1 + (0 if not values else 1 if values is SCALAR else len(values))


def _packable(row: Sequence[Any]) -> bool:
    try:
        _pack(row)
    except Exception:
        return False
    return True


class _Core:
    """State shared by the front object and the writer thread (never refers to the front)."""

    def __init__(
        self,
        sink: _Sink,
        file: IO[bytes] | None,
        *,
        background: bool,
        flush_interval: float,
        max_pending_bytes: int | None,
    ) -> None:
        self.sink = sink
        self.owned_file = file
        self.flush_interval = flush_interval
        self.max_pending = max_pending_bytes
        # Re-entrant: in foreground mode process() runs under the lock and may call fail().
        self.lock = threading.RLock()
        self.cond = threading.Condition(self.lock)
        # Producers append without waking the writer; it drains every _DRAIN seconds
        # (waking per record costs ~50 us of GIL hand-offs, measured), and at once for
        # flush requests, close() and backpressure.
        self.q: collections.deque[Any] = collections.deque()
        self.wake = threading.Event()
        self.error: BaseException | None = None
        self.error_taken = False  # take_error(): the owner handles it (no LogError again)
        self.io_broken = False
        self.closed = False
        self.dropped = 0
        self.pending = 0
        self.waiters = 0
        self.backpressure_waits = 0
        self.max_depth = 0
        self.inflight = 0  # step records taken off the queue, not yet written (drain)
        self.deadline = _io_now() + flush_interval
        #: record_next's one test: a writer thread, no error, not closed (cleared by
        #: fail() and close() before anything else sees the change)
        self.taking = background
        self.thread: threading.Thread | None = None
        if background:
            self.thread = threading.Thread(
                target=self.run, name="retriever-log-writer", daemon=True
            )
            self.thread.start()

    # -- caller side ---------------------------------------------------------------

    def check(self) -> None:
        if self.error is not None and not self.error_taken:
            raise LogError(f"writing the log failed: {self.error}") from self.error
        if self.closed and not self.error_taken:
            raise ValueError("the LogWriter is closed")

    def submit(self, item: tuple[Any, ...], size: int) -> None:
        if self.error is not None or self.closed:
            self.check()
            if self.closed:  # failed, the owner took the error (take_error): dropped
                with self.lock:
                    self.dropped += _count(item)
                return
        if self.thread is None:
            with self.cond:
                self.check()
                self.process(item)
                if _io_now() >= self.deadline:
                    self.do_flush()
                self.check()
            return
        # Under the lock, so nothing is appended after close() has taken the queue.
        if size < _BIG or self.max_pending is None:
            with self.lock:  # the condition's lock, without the Condition's Python wrapper
                self.check()
                self.q.append(item)
            return
        with self.cond:
            while (
                self.pending > 0
                and self.pending + size > self.max_pending
                and self.error is None
                and not self.closed
            ):
                self.backpressure_waits += 1
                self.waiters += 1
                self.wake.set()
                self.cond.wait()
                self.waiters -= 1
            self.check()
            self.pending += size
            if self.pending * 2 > self.max_pending:
                self.wake.set()
            self.q.append(item)

    def flush(self) -> None:
        self.check()
        if self.thread is None:
            with self.cond:
                self.do_flush()
                self.check()
            return
        req = _FlushRequest()
        with self.cond:
            self.check()
            self.q.append((_FLUSH, req))
        self.wake.set()
        thread = self.thread
        while not req.done.wait(0.5):
            if not thread.is_alive():
                break
        self.check()

    def statistics(self) -> dict[str, Any]:
        s = self.sink
        with self.cond:
            return {
                "records": s.records,
                "records_flushed": s.records_flushed,
                **s.counts,
                "payload_bytes": s.payload_bytes,
                "file_bytes": s.file_bytes,
                "flushes": s.flushes,
                "dropped": self.dropped,
                "queue_depth": len(self.q) + self.inflight,
                "max_queue_depth": self.max_depth,
                "pending_bytes": self.pending,
                "backpressure_waits": self.backpressure_waits,
                "failed": self.error is not None,
            }

    # -- writer side ---------------------------------------------------------------

    def fail(self, e: BaseException, *, io: bool) -> None:
        with self.cond:
            self.taking = False
            if self.error is None:
                self.error = e
            if io and not self.io_broken:
                # Records handed to the MCAP writer since the last flush may sit in a
                # chunk that never reaches the file: count them lost (at most).
                self.dropped += self.sink.records - self.sink.records_flushed
            self.io_broken = self.io_broken or io
            self.cond.notify_all()

    def process(self, item: tuple[Any, ...]) -> None:
        if self.error is not None:
            self.dropped += _count(item)
            return
        try:
            self.sink.put(item)
        except Exception as e:
            self.lost(e)

    def lost(self, e: Exception) -> None:
        """A record (or a batch) the sink could not write: count it, keep the error."""
        if isinstance(e, _RecordError):
            self.dropped += e.dropped
            self.fail(e, io=False)
        elif isinstance(e, _BatchLost):
            self.dropped += e.dropped
            self.fail(e.error, io=True)
        else:
            self.dropped += 1
            self.fail(e, io=True)

    def do_flush(self) -> None:
        self.deadline = _io_now() + self.flush_interval
        if self.error is not None and self.io_broken:
            return
        try:
            self.sink.flush()
        except _RecordError as e:  # a pending step batch could not be serialized
            self.dropped += e.dropped
            self.fail(e, io=False)
        except _BatchLost as e:
            self.dropped += e.dropped
            self.fail(e.error, io=True)
        except Exception as e:
            self.fail(e, io=True)

    def _release(self, item: Any) -> None:
        size = _size(item)
        if size >= _BIG and self.max_pending is not None:
            with self.cond:
                self.pending -= size
                if self.waiters:
                    self.cond.notify_all()

    def run(self) -> None:
        try:
            self._run()
        except BaseException as e:  # not expected; fail loudly rather than hang callers
            self.fail(e, io=True)
            raise

    def _run(self) -> None:
        period = min(_DRAIN, self.flush_interval)
        while True:
            timeout = min(period, self.deadline - _io_now())
            if timeout > 0:
                self.wake.wait(timeout)
            self.wake.clear()
            if self.drain():
                return
            if _io_now() >= self.deadline:
                self.do_flush()

    def drain(self) -> bool:
        """Write everything queued; True when the stop marker was reached.

        Items come off the queue :data:`_RUN` at a time; a run of ``record_next``
        records goes to the sink at once (``_Sink.put_records``). Taken items count in
        ``queue_depth`` until written (``inflight``), which the engine's compaction
        reads to keep their messages."""
        q = self.q
        depth = len(q) - self.closed  # not counting the stop marker
        if depth > self.max_depth:
            self.max_depth = depth
        while q:
            k = min(len(q), _RUN)
            self.inflight = k
            items = list(map(_popleft, itertools.repeat(q, k)))  # a C loop of k pops
            if self.error is None and min(map(_first, items)) >= 0:
                self._records(items)  # the sim's common case: records only
            elif self._items(items):
                self.inflight = 0
                return True
            self.inflight = 0
            if _io_now() >= self.deadline:
                self.do_flush()  # a long backlog still gets flushed on time
        return False

    def _items(self, items: list[tuple[Any, ...]]) -> bool:
        """Queue items one by one (runs of ``record_next`` records at once); True at
        the stop marker (the items after it go back to the queue)."""
        record = self.sink._record
        run: list[tuple[Any, ...]] = []
        for j, item in enumerate(items):
            kind = item[0]
            if kind >= 0 and self.error is None:
                run.append(item)
                continue
            if run:
                self._records(run)
                run = []
            if kind == _REC and self.error is None:
                try:  # the common case of record(), without process()'s indirection
                    record(item[1], item[2], item[3])
                except Exception as e:
                    self.lost(e)
                if item[4] >= _BIG:
                    self._release(item)
            elif item is _STOP:
                self.q.extendleft(reversed(items[j + 1 :]))
                return True
            elif kind == _FLUSH:
                self.do_flush()
                item[1].done.set()
            else:
                self.process(item)
                self._release(item)
        if run:
            self._records(run)
        return False

    def _records(self, run: list[tuple[Any, ...]]) -> None:
        """A run of records to the sink; after a failure the rest count as dropped
        (and the error stays for the caller)."""
        sink = self.sink
        try:
            sink.put_records(run)
        except Exception as e:
            self.lost(e)
            for item in run[sink.taken :]:
                self.dropped += _count(item)

    def close(self) -> None:
        with self.cond:
            if self.closed:
                return
            self.taking = False
            self.closed = True
            self.cond.notify_all()  # producers waiting on backpressure see it
        try:
            if self.thread is not None:
                self.q.append(_STOP)
                self.wake.set()
                self.thread.join()
            # Nothing is left unless the writer thread died; then write it here.
            while self.drain():
                pass
            if not self.io_broken:
                for _ in range(2):  # a bad pending step batch is dropped, then finish again
                    try:
                        self.sink.finish()
                    except _RecordError as e:
                        self.dropped += e.dropped
                        self.fail(e, io=False)
                        continue
                    except _BatchLost as e:
                        self.dropped += e.dropped
                        self.fail(e.error, io=True)
                    except Exception as e:
                        self.fail(e, io=True)
                    break
            if self.io_broken:  # what was still waiting for a batch is lost too
                self.dropped += self.sink.pending()
        finally:
            if self.owned_file is not None:
                try:
                    self.sink._stream.close()  # the last part's file (the first unless split)
                except OSError as e:
                    self.fail(e, io=True)
        if self.error is not None and not self.error_taken:
            raise LogError(f"writing the log failed: {self.error}") from self.error


class LogWriter:
    """Write a field log (an MCAP file) for one run.

    ``file`` is a path (created or truncated; closed by :meth:`close`) or a binary file
    object supporting ``write``/``tell``/``flush`` (left open). ``ir_json`` is the graph
    IR as JSON; ``metadata`` adds ``str -> str`` entries to the header (seed, semantics,
    backend, ...). Options:

    - ``flush_interval``: seconds between flushes of complete chunks (default 1.0).
    - ``background``: write on a dedicated thread (default) so logging never waits for
      the disk; ``False`` writes inside each call (tests, tools).
    - ``compression``: ``"auto"`` (lz4, else zstd, else none — whatever is installed),
      ``"none"``, ``"lz4"``, ``"zstd"``.
    - ``chunk_size``: bytes per MCAP chunk before it is closed early (default 1 MiB).
    - ``step_batch``: step records per MCAP message on ``/retriever/steps`` (default 64:
      mcap-python costs ~5 µs per message, which a 1 kHz controller would feel; ``1``
      writes one ``StepRecord.to_dict()`` per message). :meth:`record` batches four
      times as many rows (256 by default; 1 with ``step_batch=1``).
    - ``max_pending_bytes``: backpressure bound for bulk message values waiting for the
      writer thread (default 256 MiB; ``None``: unbounded).
    - ``fsync``: also ``os.fsync`` a regular file at each flush (power-loss safety).
    - ``split``: ``"1GB"`` (file size) or ``"1h"`` (log time) per part: the log goes
      into parts ``run.mcap``, ``run.0001.mcap``, ... each a complete MCAP file with the
      header (``part``, ``split``, ``run_id`` entries); ``retriever.log.open`` of the
      first part or of their directory reads them as one. Needs a path.

    See the module docstring for guarantees and ownership of logged objects.
    """

    SCALAR = SCALAR  # see record()

    def __init__(
        self,
        file: str | os.PathLike[str] | IO[bytes],
        *,
        ir_json: str,
        metadata: dict[str, str] | None = None,
        flush_interval: float = 1.0,
        background: bool = True,
        compression: str = "auto",
        chunk_size: int = 1 << 20,
        step_batch: int = 64,
        max_pending_bytes: int | None = 256 << 20,
        fsync: bool = True,
        split: str | None = None,
    ) -> None:
        if not (
            isinstance(flush_interval, int | float)
            and math.isfinite(flush_interval)
            and flush_interval > 0
        ):
            raise ConfigError(
                f"LogWriter: flush_interval must be a positive number of seconds, "
                f"got {flush_interval!r}"
            )
        if compression not in _COMPRESSIONS:
            raise ConfigError(
                f"LogWriter: unknown compression {compression!r}; use one of {_COMPRESSIONS}"
            )
        for name, value in (("chunk_size", chunk_size), ("step_batch", step_batch)):
            if type(value) is not int or value < 1:
                raise ConfigError(f"LogWriter: {name} must be an int >= 1, got {value!r}")
        if max_pending_bytes is not None and (
            type(max_pending_bytes) is not int or max_pending_bytes < 1
        ):
            raise ConfigError(
                f"LogWriter: max_pending_bytes must be an int >= 1 or None, "
                f"got {max_pending_bytes!r}"
            )
        split_at = None if split is None else parse_split(split)
        if split_at is not None and not isinstance(file, str | os.PathLike):
            raise ConfigError("LogWriter: split= needs a path (parts are files next to it)")
        header = _header_metadata(ir_json, metadata)
        if split is not None:
            header[fmt.KEY_SPLIT] = split
            header[fmt.KEY_PART] = "0"
            header[fmt.KEY_RUN_ID] = f"{os.getpid():x}-{monotonic_ns():x}-{id(self):x}"
        mcap = require_mcap()
        compression = _resolve_compression(compression)

        owned: IO[bytes] | None = None
        if isinstance(file, str | os.PathLike):
            self.path: str | None = os.fspath(file)
            parent = os.path.dirname(os.path.abspath(self.path))
            try:  # a field log's directory (runs/2026-12-18/) is made for it
                os.makedirs(parent, exist_ok=True)
                owned = open(self.path, "wb")  # noqa: SIM115 - closed by close()
            except OSError as e:
                raise LogError(f"{self.path}: cannot write the log: {e.strerror or e}") from e
            stream: IO[bytes] = owned
        else:
            self.path = None
            stream = file
        try:
            sink = _Sink(
                mcap,
                stream,
                chunk_size=chunk_size,
                compression=compression,
                fsync=fsync,
                step_batch=step_batch,
                split=split_at,
                path=self.path,
            )
            sink.start(header)
        except BaseException:
            if owned is not None:
                owned.close()
            raise
        self.compression = compression
        self._bound = False
        self._core = _Core(
            sink,
            owned,
            background=background,
            flush_interval=float(flush_interval),
            max_pending_bytes=max_pending_bytes,
        )
        # Finish the file even if the owner forgets close() (or at interpreter exit).
        self._finalizer = weakref.finalize(self, self._core.close)

    # -- records -------------------------------------------------------------------

    def message(
        self,
        msg: Message,
        wall_ns: int,
        *,
        full: bool = True,
        encoded: bytes | None = None,
    ) -> None:
        """Log one message on channel ``msg.stream`` (log time = tag time).

        ``full=False`` logs the ID, seq, tag and event time only. ``encoded`` may pass
        ``_codec.encode(msg.value)`` when the caller already has it (the runtime encodes
        every output once to hash it), which saves encoding large values twice.
        """
        core = self._core
        if core.error is not None or core.closed:
            core.check()
        key = msg.tag_key
        t = key >> MICRO_BITS
        _u64(f"{msg.id}: tag time", t)
        _u64(f"{msg.id}: wall_ns", wall_ns)
        stream = msg.stream
        if stream.startswith("/"):
            raise ValueError(
                f"{msg.id}: stream names starting with '/' are reserved for the log's own channels"
            )
        value: bytes | None = None
        if full:
            if encoded is None:
                try:
                    value = _codec.encode(msg.value)
                except TypeError as e:
                    raise TypeError(f"cannot log {msg.id}: {e}") from e
            else:
                value = encoded if type(encoded) is bytes else bytes(encoded)
        core.submit(
            (_MSG, stream, msg.seq, key, msg.t_ns, wall_ns, value),
            len(value) if value is not None else 0,
        )

    def bind(self, streams: Sequence[Any], flows: Sequence[tuple[Any, ...]]) -> None:
        """Declare the run's layout for :meth:`record` (once, before the first record).

        ``streams``: the run's message streams (objects with ``name`` and the columns
        ``keys``, ``ts``, ``values``, indexed by sequence number). ``flows``: per flow
        index, ``(name, port names, the stream each port reads, the "out" stream or
        None, whether values are logged in full)``; streams as objects of ``streams``.
        Every step batch carries this layout, so each batch reads on its own.
        """
        self._core.check()
        with self._core.lock:
            self._core.sink.bind(streams, flows)
        self._bound = True

    def record(
        self, rec: tuple[Any, ...], wall_start: int, values: tuple[bytes | None, ...] | None
    ) -> None:
        """Log one step record in the runtime's own layout (``RawStep`` field order), and
        the messages it output (format version 2: compact rows, messages batched per
        stream). ``values``: the outputs' codec bytes in ``outs`` order, encoded by the
        caller (None for an ID-only array), or :data:`SCALAR` (``LogWriter.SCALAR``)
        for a step whose one output is an int, float, str, bool or None, which the
        writer takes from the stream; ``values=None`` logs the record only (the
        caller logged its messages with :meth:`message`). The record and the streams
        it points into must not change after the call (they are append-only). Needs
        :meth:`bind` first."""
        if not self._bound:
            raise ValueError("LogWriter.record: call bind() with the run's layout first")
        if not values or values is SCALAR:
            size = 0
        elif len(values) == 1:
            size = 0 if values[0] is None else len(values[0])
        else:
            size = _values_size(values)
        core = self._core
        if size < _BIG and core.thread is not None:  # submit()'s common case, inlined
            # Without the lock: close() marks the writer closed before it queues its stop
            # marker, so a record that still finds it open is written before the stop.
            core.q.append((_REC, rec, wall_start, values, 0))
            if core.error is not None or core.closed:
                core.check()
            return
        core.submit((_REC, rec, wall_start, values, size), size)

    def record_next(self, rec: tuple[Any, ...]) -> bool:
        """:meth:`record` of a record that outputs nothing or one value whose type is
        int, float, str, bool or None (``values`` :data:`SCALAR` or ``()``), and whose
        wall start is the wall end of the record logged before it (steps run back to
        back, every record logged): the sim's hot path. Returns False, logging nothing,
        when the writer cannot take it this way (no writer thread, a failure, closed):
        then call :meth:`record`, which raises what there is to raise."""
        core = self._core
        if not core.taking:
            return False
        core.q.append(rec)  # close() clears taking before its stop marker (see record)
        return True

    def step(self, rec: StepRecord) -> None:
        """Log one step record on ``/retriever/steps`` (log time = its tag time)."""
        _u64(f"step of {rec.flow}: tag time", rec.tag[0])
        _u64(f"step of {rec.flow}: wall_start", rec.wall_start)
        self._core.submit((_STEP, rec), 0)

    def fault(self, f: Fault, *, t_ns: int | None = None) -> None:
        """Log a fault on ``/retriever/faults`` (log time ``t_ns``, default its tag time)."""
        log_time = f.tag[0] if t_ns is None else t_ns
        self._core.submit(
            (_FAULT, f, _u64("fault log time", log_time), _u64("fault wall_ns", f.wall_ns)), 0
        )

    def drop(self, d: Drop, *, t_ns: int | None = None, wall_ns: int = 0) -> None:
        """Log a queue overflow on ``/retriever/drops`` (log time default: its tag time)."""
        log_time = d.tag[0] if t_ns is None else t_ns
        self._core.submit(
            (_DROP, d, _u64("drop log time", log_time), _u64("drop wall_ns", wall_ns)), 0
        )

    def stats(self, d: dict[str, Any], t_ns: int, *, wall_ns: int = 0) -> None:
        """Log a free-form statistics dict (driver statistics, counts) at log time ``t_ns``."""
        if not isinstance(d, dict):
            raise TypeError(f"stats: expected a dict, got {type(d).__qualname__}")
        try:
            data = _codec.encode(d)
        except TypeError as e:
            raise TypeError(f"stats: {e}") from e
        self._core.submit(
            (_STATS, data, _u64("stats log time", t_ns), _u64("stats wall_ns", wall_ns)), 0
        )

    # -- control -------------------------------------------------------------------

    def flush(self) -> None:
        """Write everything logged so far and flush it to the OS; returns when done."""
        self._core.flush()

    @property
    def parts(self) -> list[str]:
        """The files written so far: the path, then (``split=``) the further parts."""
        return list(self._core.sink.parts)

    def take_error(self) -> BaseException | None:
        """The write error that stopped this writer (None if none), handed to the caller
        to handle: from here on, calls and :meth:`close` no longer raise it, and what is
        logged after it is counted as ``dropped`` (the runtime turns it into a ``log``
        safety fault)."""
        core = self._core
        with core.cond:
            if core.error is None:
                return None
            core.error_taken = True
            return core.error

    def statistics(self) -> dict[str, Any]:
        """Counters: ``records`` (written to the file buffer), ``records_flushed`` (on
        the OS side of the last flush), per-kind counts, ``payload_bytes``,
        ``file_bytes`` (at the last flush), ``flushes``, ``dropped``, ``queue_depth``,
        ``max_queue_depth``, ``pending_bytes``, ``backpressure_waits``, ``failed``."""
        return self._core.statistics()

    @property
    def closed(self) -> bool:
        return self._core.closed

    def close(self) -> None:
        """Write what is queued, the summary and the footer; close an owned file.

        Idempotent. Raises :class:`~retriever.LogError` if writing failed; after an I/O
        failure no summary is written, so the file reads back like a crashed log.
        """
        self._finalizer.detach()
        self._core.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        where = self.path if self.path is not None else "<file object>"
        state = "closed" if self.closed else "open"
        return f"<LogWriter {where} {state}>"


def _header_metadata(ir_json: str, metadata: dict[str, str] | None) -> dict[str, str]:
    if not isinstance(ir_json, str):
        raise TypeError(f"LogWriter: ir_json must be a str, got {type(ir_json).__qualname__}")
    try:
        json.loads(ir_json)
    except ValueError as e:
        raise ConfigError(f"LogWriter: ir_json is not valid JSON: {e}") from e
    retriever = sys.modules.get("retriever")
    version = _dist_version("retriever")
    if version == "absent":
        version = str(getattr(retriever, "__version__", "unknown"))
    md = {
        fmt.KEY_VERSION: fmt.FORMAT_VERSION,
        fmt.KEY_IR: ir_json,
        "retriever_version": version,
        "python_version": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "platform": f"{sys.platform}-{platform.machine()}",
    }
    for lib in _LIBS:
        md[f"{lib}_version"] = _dist_version(lib)
    for sdk in _SDKS:
        md[f"sdk:{sdk}"] = _dist_version(sdk)
    reserved = {
        *md,
        fmt.KEY_HEADER_CRC,
        fmt.KEY_METADATA_CRC,
        fmt.KEY_SPLIT,
        fmt.KEY_PART,
        fmt.KEY_RUN_ID,
    }
    for key, value in (metadata or {}).items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError(
                f"LogWriter: metadata must map str to str; got {key!r}: {value!r} "
                f"(write str({value!r}))"
            )
        if key in reserved:
            raise ConfigError(
                f"LogWriter: metadata key {key!r} is reserved for the log header "
                f"(reserved: {', '.join(sorted(reserved))})"
            )
        md[key] = value
    return md
