"""Format version 2 (compact batches) and version 1 logs read and replay alike
(docs/log-format.md, "Versioning").

``data/v1-cli-program.mcap`` was written by the version-1 writer: ``cli_program.py``
run 2 s in sim with seed 3 and its events. The same run logged today (version 2) must
read back to the same records and messages, and both must replay with 0 divergences.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

import retriever
import retriever.log as rlog
from retriever._codec import encode
from retriever._edges import Stream
from retriever._program import load_module

HERE = Path(__file__).resolve().parent
V1 = HERE / "data" / "v1-cli-program.mcap"


@pytest.fixture(scope="module")
def program() -> Any:
    return load_module(str(HERE / "cli_program.py"))


@pytest.fixture(scope="module")
def v2(program: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("v2") / "v2.mcap"
    program.record(path, until=2.0)
    return path


def test_the_version_1_fixture_reads_as_version_1():
    r = rlog.open(V1)
    assert r.version == "1" and not r.truncated
    assert r.step_count() == 350 and len(list(r.messages(values=False))) == 348
    assert rlog.FORMAT_VERSION == "2"


def test_version_2_reads_back_what_version_1_holds(v2):
    old, new = rlog.open(V1), rlog.open(v2)
    assert new.version == "2"
    assert [s.trace_key() for s in new.steps()] == [s.trace_key() for s in old.steps()]
    assert new.faults() == old.faults() and new.drops() == old.drops()
    a = {m.id: m for m in old.messages()}
    b = {m.id: m for m in new.messages()}
    assert a.keys() == b.keys()
    for mid, m in a.items():
        n = b[mid]
        assert (n.tag, n.t_ns, n.logged) == (m.tag, m.t_ns, m.logged)
        assert encode(n.value) == encode(m.value)
    assert new.streams() == old.streams()


@pytest.mark.parametrize("which", ["v1", "v2"])
def test_both_versions_replay_with_no_divergence(program, v2, which):
    rep = retriever.replay(rlog.open(V1 if which == "v1" else v2), program.build())
    assert rep.steps > 0 and rep.ok, rep.summary()


def test_a_version_2_log_is_compact_batches(v2):
    """Steps go as a few StepRows batches, messages as MessageBatch batches per stream,
    not one MCAP message per record."""
    from mcap.reader import make_reader

    with open(v2, "rb") as f:
        reader = make_reader(f)
        schemas: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            schemas[schema.name] = schemas.get(schema.name, 0) + 1
            if schema.name == "retriever.StepRows":
                d = msgpack.unpackb(message.data)
                assert d["fields"] == [
                    "flow", "tick", "key", "skipped", "sels", "outs", "events", "detail",
                    "wall_end", "late",
                ]  # fmt: skip
                assert d["layout"]["streams"] == sorted(d["layout"]["streams"])
                n = d["n"]
                assert len(d["flow"]) == 8 * n and len(d["key"]) == 8 * n  # uint64 columns
            if schema.name == "retriever.MessageBatch":
                d = msgpack.unpackb(message.data)
                assert list(d) == ["seq", "key", "t", "wall", "size", "values", "data"]
                assert channel.topic in ("cam.out", "ctrl.out", "plan.out", "state.out")
    assert set(schemas) >= {"retriever.StepRows", "retriever.MessageBatch"}
    assert schemas["retriever.StepRows"] < 10  # 350 records
    assert "retriever.Message" not in schemas and "retriever.StepRecords" not in schemas


def _u64(values: list[int]) -> bytes:
    return np.array(values, "<u8").tobytes()


def _record_log(monkeypatch: pytest.MonkeyPatch, **bad: Any) -> bytes:
    """A version-2 log of 3 steps of one source flow through ``LogWriter.record``,
    its step batch written with the columns ``bad`` replaced (checksums intact)."""
    from retriever.log import _writer

    def pack_rows(self: Any, recs: Any, wss: Any, hashes: Any) -> bytes:
        cols: dict[str, Any] = {
            "n": len(recs),
            "flow": _u64([r[0] for r in recs]),
            "tick": _u64([r[1] for r in recs]),
            "key": _u64([r[2] for r in recs]),
            "skipped": None,
            "sels": [list(r[4]) for r in recs],
            "outs": _u64([r[5] for r in recs]),
            "events": None,
            "detail": None,
            "wall_end": _u64([r[8] for r in recs]),
            "late": None,
            "wall_start": _u64(wss),
            "hashes": None,
        }
        cols.update(bad)
        n = cols.pop("n")
        return msgpack.packb(n) + b"".join(
            msgpack.packb(k) + msgpack.packb(v) for k, v in cols.items()
        )

    if bad:
        monkeypatch.setattr(_writer._Sink, "_pack_rows", pack_rows)
    st = Stream("src.out")
    out = io.BytesIO()
    w = rlog.LogWriter(out, ir_json="{}", compression="none", background=False)
    w.bind([st], [("src", (), [], st, True)])
    for k in range(3):
        st.values.append(k * 10)
        st.ts.append(k * 1000)
        st.keys.append((k * 1000) << 20 | 1)
        rec = (0, k, (k * 1000) << 20, None, (), k, None, None, 50 + k, None)
        w.record(rec, 40 + k, w.SCALAR)
    w.close()
    return out.getvalue()


def test_records_through_the_layout_read_back(monkeypatch):
    r = rlog.open(io.BytesIO(_record_log(monkeypatch)))
    steps = list(r.steps())
    assert [(s.flow, s.tick, s.tag, s.outputs) for s in steps] == [
        ("src", k, (k * 1000, 0), [f"src.out#{k}"]) for k in range(3)
    ]
    assert [(s.wall_start, s.wall_end) for s in steps] == [(40 + k, 50 + k) for k in range(3)]
    from retriever._codec import hash_value

    assert [s.output_hashes for s in steps] == [[hash_value(k * 10)] for k in range(3)]
    assert [(m.value, m.tag, m.wall_ns) for m in r.messages()] == [
        (k * 10, (k * 1000, 1), 50 + k) for k in range(3)
    ]


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        ({"flow": _u64([0])}, "column 'flow' has 1 values, not 3"),
        ({"flow": _u64([0, 0, 7])}, "bad flow index 7"),
        ({"tick": b"\x00" * 5}, "not a whole number of 64-bit values"),
        ({"n": 2}, "has 3 values, not 2"),
    ],
)
def test_a_malformed_step_batch_is_a_corrupt_log_naming_the_offset(monkeypatch, bad, why):
    data = _record_log(monkeypatch, **bad)
    with pytest.raises(retriever.LogError, match=r"corrupt at byte offset \d+: .*" + why):
        rlog.open(io.BytesIO(data))


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        ({"sels": [[], [5], []]}, "0 ports but selections"),
        ({"hashes": [None, [b"x"], None]}, "bad output hash"),
        ({"hashes": [None, [None, None], None]}, "1 outputs but hashes"),
        ({"skipped": [None, 3, None]}, "column .skipped. holds a value of the wrong type"),
    ],
)
def test_a_malformed_row_is_a_log_error_when_read(monkeypatch, bad, why):
    r = rlog.open(io.BytesIO(_record_log(monkeypatch, **bad)))
    with pytest.raises(retriever.LogError, match="malformed step rows: .*" + why):
        list(r.steps())
