"""The log writer's own MCAP layer writes exactly the bytes ``mcap.writer.Writer`` does."""

from __future__ import annotations

import io
import random
from typing import Any

import pytest
from mcap.writer import CompressionType, Writer

from retriever.log import _writer
from retriever.log._deps import require_mcap

COMPRESSIONS = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4}
try:
    import zstandard  # noqa: F401

    COMPRESSIONS["zstd"] = CompressionType.ZSTD
except ImportError:
    pass


def script(seed: int) -> list[tuple[Any, ...]]:
    """Schemas, channels, messages (times out of order, empty and large payloads) and
    flushes, interleaved."""
    rng = random.Random(seed)
    ops: list[tuple[Any, ...]] = [("schema", "a.S"), ("schema", "b.S")]
    channels = 0
    for k in range(3000):
        r = rng.random()
        if r < 0.01 or channels == 0:
            channels += 1
            ops.append(("channel", f"topic{channels}", rng.randint(1, 2)))
        elif r < 0.015:
            ops.append(("flush",))
        else:
            size = rng.choice((0, 5, 40, 300, 5000))
            t = max(0, k * 1000 + rng.randint(-5000, 5000))
            ops.append(("message", rng.randint(1, channels), t, rng.randbytes(size), k))
    return ops


def play(w: Any, ops: list[tuple[Any, ...]]) -> None:
    w.start(profile="", library="test")
    w.add_metadata("retriever", {"k": "v", "format_version": "1"})
    for op in ops:
        if op[0] == "schema":
            w.register_schema(op[1], "", b"")
        elif op[0] == "channel":
            w.register_channel(topic=op[1], message_encoding="msgpack", schema_id=op[2])
        elif op[0] == "flush":
            w.flush()
        else:
            _, ch, t, data, seq = op
            w.add_message(ch, log_time=t, data=data, publish_time=t + 7, sequence=seq)
    w.finish()


@pytest.mark.parametrize("compression", sorted(COMPRESSIONS))
@pytest.mark.parametrize("chunk_size", [1, 4096, 1 << 20])
def test_same_bytes_as_mcap_python(compression, chunk_size):
    ops = script(chunk_size)
    want = io.BytesIO()
    play(
        Writer(
            want,
            chunk_size=chunk_size,
            compression=COMPRESSIONS[compression],
            enable_crcs=True,
            enable_data_crcs=True,
        ),
        ops,
    )
    got = io.BytesIO()
    play(_writer._Mcap(require_mcap(), got, chunk_size=chunk_size, compression=compression), ops)
    assert got.getvalue() == want.getvalue()


def test_an_empty_file_is_the_same_too():
    want = io.BytesIO()
    play(Writer(want, compression=CompressionType.NONE, enable_data_crcs=True), [])
    got = io.BytesIO()
    play(_writer._Mcap(require_mcap(), got, chunk_size=1 << 20, compression="none"), [])
    assert got.getvalue() == want.getvalue()
