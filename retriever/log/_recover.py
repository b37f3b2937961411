"""Recovering crashed and damaged logs: :func:`recover` (``retriever log recover``).

A log whose run was killed has no summary section (no chunk index, statistics or CRC
of the data section): only stream readers open it. A log with a damaged chunk does not
open at all without ``salvage=True``. :func:`recover` reads the log with
``open(path, salvage=True)`` and writes every intact chunk's records to a new, complete
MCAP file through the ``mcap`` library's writer (summary, chunk and message indexes,
statistics, CRCs), then reads the new file back strictly and checks that it holds the
same records. The report says what could not be kept: the damaged byte ranges, the time
range and per-topic MCAP message counts the file still states for them, and, from the
records around each gap, which sequence numbers of which streams and which ticks of
which flows are missing.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .._errors import LogError
from .._records import key_tag
from . import _format as fmt
from ._deps import require_mcap
from ._reader import DamagedRange, LogReader
from ._reader import open as open_log

__all__ = ["Gap", "Recovery", "recover"]

_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")
_MESSAGE = 5
KEY_RECOVERED = "recovered"


@dataclass(frozen=True)
class Gap:
    """Consecutive records missing from one stream (``seq``) or flow (``tick``):
    ``first..last`` inclusive, between the tags ``after`` and ``before`` (ns) of the
    records kept on either side (None at the start). ``through`` marks a gap known only
    from the steps kept: ``before`` is then the tag of the step that named ``last``."""

    name: str
    first: int
    last: int
    after: int | None
    before: int | None
    through: bool = False

    @property
    def count(self) -> int:
        return self.last - self.first + 1


@dataclass
class Recovery:
    """What :func:`recover` kept and lost."""

    source: str
    output: str
    damaged: list[DamagedRange]
    cut_at: int | None  # a crashed log: its complete records end here
    size: int  # of the source
    steps: int = 0
    messages: int = 0
    faults: int = 0
    drops: int = 0
    stats: int = 0
    lost_messages: list[Gap] = field(default_factory=list)
    lost_steps: list[Gap] = field(default_factory=list)
    undeclared: dict[int, int] = field(default_factory=dict)  # channel id -> messages

    @property
    def lost(self) -> bool:
        """True when damaged ranges were skipped (a crash's cut-off tail aside)."""
        return bool(self.damaged)

    def lines(self) -> list[str]:
        """The report, one fact a line."""
        kept = (
            f"kept {self.steps} step records, {self.messages} messages, {self.faults} "
            f"faults, {self.drops} drops, {self.stats} stats records"
        )
        out = [f"{self.output}: {kept}"]
        if self.cut_at is not None:
            out.append(
                f"crashed log: bytes {self.cut_at}-{self.size} ({self.size - self.cut_at} "
                "bytes) were an unfinished record after the last flush and are dropped"
            )
        for d in self.damaged:
            what = f"damaged bytes {d.start}-{d.end}: {d.why}"
            if d.log_time is not None:
                what += f"; its records had tags {_s(d.log_time[0])} to {_s(d.log_time[1])}"
            out.append(what)
            if d.lost:
                listed = ", ".join(f"{t} {n}" for t, n in sorted(d.lost.items()))
                out.append(f"  its message index listed MCAP messages per topic: {listed}")
        for ch, n in sorted(self.undeclared.items()):
            out.append(
                f"skipped {n} MCAP messages on channel {ch}, declared only in a damaged chunk"
            )
        for kind, gaps, unit in (
            ("stream", self.lost_messages, "seq"),
            ("flow", self.lost_steps, "tick"),
        ):
            for g in gaps:
                until = "up to a step at" if g.through else "and before"
                out.append(
                    f"lost {kind} {g.name}: {g.count} ({unit} {g.first}-{g.last}), "
                    f"tags after {_s(g.after)} {until} {_s(g.before)}"
                )
        if not self.damaged:
            out.append("no damaged chunks: every complete record was kept")
        return out


def _s(t_ns: int | None) -> str:
    return "the start" if t_ns is None else f"{t_ns / 1e9:.9g} s"


def recover(
    source: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    progress: Callable[[int, int], None] | None = None,
) -> Recovery:
    """Write every intact record of the log ``source`` to a complete log ``output``.

    ``progress(done, total)`` is called with source bytes copied so far. Raises
    :class:`~retriever.LogError` when ``source`` is not a readable Retriever log (e.g.
    its header is damaged) or ``output`` is the same file.
    """
    src, dst = os.fspath(source), os.fspath(output)
    if os.path.exists(dst) and os.path.samefile(src, dst):
        raise LogError(f"{dst}: is the log being recovered; write the fixed log elsewhere")
    mcap = require_mcap()
    reader = open_log(src, salvage=True)
    if len(reader.parts) > 1:  # each part is an MCAP file of its own
        reader.close()
        raise LogError(
            f"{src}: is the first of {len(reader.parts)} parts of a split log; recover "
            "each damaged part on its own (a part is a complete MCAP file)"
        )
    try:
        rec = Recovery(src, dst, list(reader.damaged), reader.cut_at, reader.size)
        rec.undeclared = dict(reader.undeclared)
        _write(reader, dst, mcap, rec, progress)
        if rec.damaged:
            rec.lost_messages, rec.lost_steps = _gaps(reader)
    finally:
        reader.close()
    _check(dst, rec)
    return rec


def _compression(reader: LogReader, mcap: Any) -> Any:
    ct = mcap.writer.CompressionType
    comp = reader._chunks[0].compression if reader._chunks else ""
    for name, module in (("lz4", "lz4.frame"), ("zstd", "zstandard")):
        if comp == name:
            try:
                __import__(module)
            except ImportError:
                return ct.NONE
            return ct.LZ4 if name == "lz4" else ct.ZSTD
    return ct.NONE


def _summary(rec: Recovery) -> str:
    parts = []
    if rec.cut_at is not None:
        parts.append(f"crashed: cut at byte {rec.cut_at} of {rec.size}")
    for d in rec.damaged:
        parts.append(f"skipped damaged bytes {d.start}-{d.end}")
    return "; ".join(parts) or "complete, nothing skipped"


def _write(
    reader: LogReader,
    dst: str,
    mcap: Any,
    rec: Recovery,
    progress: Callable[[int, int], None] | None,
) -> None:
    md = dict(reader._metadata)
    md[fmt.KEY_IR] = reader.ir_json
    md[KEY_RECOVERED] = _summary(rec)
    try:
        f = open(dst, "wb")  # noqa: SIM115
    except OSError as e:
        raise LogError(f"{dst}: cannot write it: {e.strerror or e}") from e
    with f:
        w = mcap.writer.Writer(
            f, compression=_compression(reader, mcap), enable_crcs=True, enable_data_crcs=True
        )
        library = reader.library
        rb = mcap.data_stream.RecordBuilder()
        mcap.records.Header(profile="", library=library).write(rb)
        md[fmt.KEY_HEADER_CRC] = f"{zlib.crc32(mcap.writer.MCAP0_MAGIC + rb.end()):08x}"
        md[fmt.KEY_METADATA_CRC] = fmt.metadata_crc(md)
        w.start(profile="", library=library)
        w.add_metadata(fmt.METADATA_NAME, md)
        schemas = {
            sid: w.register_schema(s.name, s.encoding, s.data)
            for sid, s in sorted(reader._schemas.items())
        }
        channels = {
            cid: w.register_channel(
                c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata
            )
            for cid, c in sorted(reader._channels.items())
        }
        # Chunks and loose messages in file order.
        items: list[tuple[int, int, int]] = [
            (c.record_offset, seg, 0) for seg, c in enumerate(reader._chunks)
        ]
        items += [(at, -1, n) for at, n in reader._loose]
        items.sort()
        total = reader.size
        for at, seg, n in items:
            if seg >= 0:
                data = memoryview(reader._chunk_data(seg))
                p = 0
                while p < len(data):
                    opcode, length = _HEAD.unpack_from(data, p)
                    if opcode == _MESSAGE:
                        _add(w, channels, data[p + 9 : p + 9 + length])
                    p += 9 + length
            else:
                _add(w, channels, memoryview(reader._src.read_at(at, n))[9:])
            if progress is not None:
                progress(at, total)
        w.finish()
    rec.steps = reader.step_count()
    rec.messages = reader._n_msgs
    rec.faults = len(reader.faults())
    rec.drops = len(reader.drops())
    rec.stats = len(reader._stats)
    if progress is not None:
        progress(total, total)


def _add(w: Any, channels: dict[int, int], body: memoryview) -> None:
    ch, seq, log_time, pub = _MSG_HEAD.unpack_from(body)
    if ch not in channels:
        return  # declared in a damaged chunk (reader.undeclared counts these)
    w.add_message(
        channels[ch], log_time=log_time, data=bytes(body[22:]), publish_time=pub, sequence=seq
    )


def _gaps(reader: LogReader) -> tuple[list[Gap], list[Gap]]:
    """Missing seqs per stream and missing ticks per flow, from the records kept.

    A stream's seqs run up to the highest one any kept record knows of: its kept
    messages, and the outputs and consumed IDs of the kept steps. So a stream whose
    first (or every) message batch was in a damaged chunk is named too, as long as a
    kept step produced or read one of its messages."""
    streams: dict[str, list[tuple[int, int]]] = {}
    for _, (key, stream, seq, *_) in reader._message_entries(None):
        streams.setdefault(stream, []).append((seq, key_tag(key)[0]))
    flows: dict[str, list[tuple[int, int]]] = {}
    known: dict[str, tuple[int, int]] = {}  # stream -> (highest seq named, its step's tag)
    for r in reader.steps():
        flows.setdefault(r.flow, []).append((r.tick, r.tag[0]))
        for ids in (r.outputs, *r.consumed.values()):
            for i in ids:
                name, _, digits = i.rpartition("#")
                if name and digits.isdigit() and int(digits) >= known.get(name, (-1, 0))[0]:
                    known[name] = (int(digits), r.tag[0])
    msgs = []
    for name in sorted(streams.keys() | known.keys()):
        kept = streams.get(name, [])
        msgs += _runs(name, kept)
        top, t_ns = known.get(name, (-1, 0))
        last = max((n for n, _ in kept), default=-1)
        if top > last:  # lost after its last kept message (or all of them)
            after = next((t for n, t in kept if n == last), None)
            msgs.append(Gap(name, last + 1, top, after, t_ns, through=True))
    steps = [g for name in sorted(flows) for g in _runs(name, flows[name])]
    return msgs, steps


def _runs(name: str, kept: list[tuple[int, int]]) -> list[Gap]:
    kept.sort()
    out = []
    prev_n: int = -1
    prev_t: int | None = None
    for n, t_ns in kept:
        if n > prev_n + 1:
            out.append(Gap(name, prev_n + 1, n - 1, prev_t, t_ns))
        prev_n, prev_t = n, t_ns
    return out


def _check(dst: str, rec: Recovery) -> None:
    """The fixed file opens strictly and holds exactly the records kept."""
    r = open_log(dst)
    try:
        got = (r.step_count(), r._n_msgs, len(r.faults()), len(r.drops()), len(r._stats))
        want = (rec.steps, rec.messages, rec.faults, rec.drops, rec.stats)
        if got != want or r.truncated or r.damaged:
            raise LogError(
                f"{dst}: the recovered log does not read back as written "
                f"(steps, messages, faults, drops, stats: {got}, expected {want})"
            )
    finally:
        r.close()
