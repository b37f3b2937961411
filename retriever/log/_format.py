"""What a Retriever field log looks like inside its MCAP container (format version 2;
this reader also reads version 1, which lacks the two compact batch schemas).

Shared by the writer and the reader; nothing here imports ``mcap``.

Layout:

- The header is the MCAP magic, the MCAP Header record and one Metadata record named
  ``"retriever"`` (:data:`METADATA_NAME`) holding ``format_version``, ``ir`` (the graph
  IR as JSON), package/SDK versions, the caller's metadata (seed, semantics, backend,
  ...), ``header_crc32`` (CRC-32 of every byte before the Metadata record) and
  ``metadata_crc32`` (CRC-32 of the other entries, see :func:`metadata_crc`). The two
  checksums let a reader trust the header of a log that was cut short by a crash,
  which has no data-section CRC.
- One channel per message stream: topic = stream name (``"cam.out"``), schema
  :data:`SCHEMA_MESSAGE`, MCAP log time = the message's tag time, publish time = wall
  time (ns), sequence = the stream seq (mod 2**32). Payload (msgpack, keys sorted, as
  :func:`retriever._codec.encode` writes them): ``{"id", "seq", "t", "tag": [t_ns, m],
  "value": <codec bytes>}``; ``value`` is absent for streams logged as IDs only.
- ``/retriever/steps``: step records. Schema :data:`SCHEMA_STEP` carries one record per
  MCAP message (payload: ``StepRecord.to_dict()``); schema :data:`SCHEMA_STEPS` carries
  a batch (payload ``{"fields": [...], "rows": [[...], ...]}``, row values in
  ``fields`` order, log time = the earliest tag time in the batch).
- Version 2 adds two compact batch schemas, written by the runtime's record path
  (``LogWriter.record``): :data:`SCHEMA_MESSAGES` on a stream's topic (many messages
  of one stream as columns, values concatenated in ``data``) and
  :data:`SCHEMA_STEP_ROWS` on ``/retriever/steps`` (rows that name flows and streams
  by index into a ``layout`` carried by every batch, messages by sequence number).
  docs/log-format.md describes both.
- ``/retriever/faults``, ``/retriever/drops``, ``/retriever/stats``: ``Fault.to_dict()``,
  ``Drop.to_dict()``, and free-form dicts (driver statistics, counts).

Every payload is msgpack that :func:`retriever._codec.decode` reads (numpy arrays as
raw bytes + dtype + shape; never pickle). Schemas have the empty ("self-describing")
schema encoding of the MCAP registry; the schema *name* says what a channel holds.
"""

from __future__ import annotations

import zlib

__all__ = [
    "FORMAT_VERSION",
    "KIND_BY_SCHEMA",
    "METADATA_NAME",
    "SUPPORTED_VERSIONS",
    "metadata_crc",
]

FORMAT_VERSION = "2"
SUPPORTED_VERSIONS = ("1", "2")

METADATA_NAME = "retriever"
KEY_VERSION = "format_version"
KEY_IR = "ir"
KEY_HEADER_CRC = "header_crc32"
KEY_METADATA_CRC = "metadata_crc32"
# Split logs (LogWriter split=): each part's header says which part of which run it is.
KEY_SPLIT = "split"
KEY_PART = "part"
KEY_RUN_ID = "run_id"

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = ""  # MCAP registry: self-describing encodings need no schema text

SCHEMA_MESSAGE = "retriever.Message"
SCHEMA_STEP = "retriever.StepRecord"
SCHEMA_STEPS = "retriever.StepRecords"
SCHEMA_FAULT = "retriever.Fault"
SCHEMA_DROP = "retriever.Drop"
SCHEMA_STATS = "retriever.Stats"
# Version 2: compact batches written by the runtime's record path (LogWriter.record).
SCHEMA_MESSAGES = "retriever.MessageBatch"
SCHEMA_STEP_ROWS = "retriever.StepRows"

TOPIC_PREFIX = "/retriever/"
TOPIC_STEPS = "/retriever/steps"
TOPIC_FAULTS = "/retriever/faults"
TOPIC_DROPS = "/retriever/drops"
TOPIC_STATS = "/retriever/stats"

KIND_BY_SCHEMA = {
    SCHEMA_MESSAGE: "message",
    SCHEMA_STEP: "step",
    SCHEMA_STEPS: "steps",
    SCHEMA_FAULT: "fault",
    SCHEMA_DROP: "drop",
    SCHEMA_STATS: "stats",
    SCHEMA_MESSAGES: "messages",
    SCHEMA_STEP_ROWS: "steprows",
}

#: Fields of a version-2 step row's record (``retriever._records.RawStep`` order).
RECORD_FIELDS = (
    "flow",
    "tick",
    "key",
    "skipped",
    "sels",
    "outs",
    "events",
    "detail",
    "wall_end",
    "late",
)
#: Columns of a version-2 message batch, in payload order (``data`` last).
MESSAGE_COLUMNS = ("seq", "key", "t", "wall", "size", "values", "data")


def metadata_crc(entries: dict[str, str]) -> str:
    """CRC-32 (8 hex digits) of every entry except ``metadata_crc32``, in key order."""
    crc = 0
    for key in sorted(entries):
        if key == KEY_METADATA_CRC:
            continue
        for s in (key, entries[key]):
            b = s.encode()
            crc = zlib.crc32(len(b).to_bytes(4, "little"), crc)
            crc = zlib.crc32(b, crc)
    return f"{crc:08x}"
