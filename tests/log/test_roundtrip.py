"""Every record kind survives a write/read round trip, and the file is plain MCAP."""

from __future__ import annotations

import io
import sys
import types
from typing import Any

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

import retriever.log as rlog
from retriever import _codec
from retriever._records import Message, StepRecord, tag_key

WRITERS = [
    pytest.param({"compression": "none", "step_batch": 1}, id="none-unbatched"),
    pytest.param({"compression": "lz4"}, id="lz4"),
    pytest.param({"compression": "zstd", "chunk_size": 512}, id="zstd-small-chunks"),
    pytest.param({"background": False, "step_batch": 5}, id="foreground"),
]


def expected_messages(corpus: Any) -> list[tuple[Message, int, bool]]:
    out = [(m, w, full) for m, w, full in corpus.messages]
    out += [(m, 30_000 + i, True) for i, m in enumerate(corpus.misc)]
    return sorted(out, key=lambda e: (e[0].tag_key, e[0].stream, e[0].seq))


@pytest.mark.parametrize("options", WRITERS)
def test_round_trip_every_record_kind(options, corpus, same_value):
    data = corpus.log_bytes(**options)
    r = rlog.open(io.BytesIO(data))
    assert not r.truncated
    assert r.version == rlog.FORMAT_VERSION == "2"
    assert r.ir_json == '{"name": "Agent", "flows": [{"name": "cam"}], "edges": []}'

    steps = list(r.steps())
    want = sorted(corpus.steps, key=lambda s: (s.tag, s.flow))
    assert steps == want  # StepRecord equality is the trace key
    assert [(s.wall_start, s.wall_end, s.detail) for s in steps] == [
        (s.wall_start, s.wall_end, s.detail) for s in want
    ]
    assert all(type(s.tag) is tuple for s in steps)

    got = list(r.messages())
    exp = expected_messages(corpus)
    assert [m.id for m in got] == [m.id for m, _, _ in exp]
    for m, (e, wall, full) in zip(got, exp, strict=True):
        assert (m.stream, m.seq, m.tag, m.t_ns, m.wall_ns) == (e.stream, e.seq, e.tag, e.t_ns, wall)
        assert m.logged is full
        if full:
            same_value(m.value, _codec.decode(_codec.encode(e.value)))
        else:
            assert m.value is None

    assert r.faults() == corpus.faults
    assert r.drops() == corpus.drops
    stats = r.stats()
    assert len(stats) == len(corpus.stats)
    for s, (e, _) in zip(stats, corpus.stats, strict=True):
        same_value(s, _codec.decode(_codec.encode(e)))
    assert r.streams() == ["cam.out", "misc.out", "vla.out", "vla.progress"]


def test_numpy_values_keep_dtype_and_shape(corpus):
    r = rlog.open(io.BytesIO(corpus.log_bytes()))
    img = r.message("cam.out#7").value
    assert img.dtype == np.uint8 and img.shape == (12, 16, 3)
    assert img[0, 0].tolist() == [1, 2, 3] and img[5, 5, 0] == 7
    act = r.message("vla.out#2").value
    assert act["actions"].dtype == np.float32 and act["actions"].shape == (7, 2)
    assert act["actions"][0, 0] == 28.0
    assert act["ok"].dtype == np.bool_ and act["ok"].shape == ()
    assert act["n"].dtype == np.int64 and int(act["n"]) == 2
    empty = r.message("misc.out#2").value
    assert empty.dtype == np.int16 and empty.shape == (0, 3)
    scalar = r.message("misc.out#3").value
    assert scalar.dtype == np.uint64 and scalar.shape == () and int(scalar) == 5
    assert r.message("misc.out#0").value is None and r.message("misc.out#0").logged
    assert r.message("misc.out#1").value == {"a": (1, "x"), 3: [None, b"b"]}
    assert r.message("misc.out#4").value == (1.5, [True, False], "é")
    # Values are decoded afresh: mutating one does not change the log's copy.
    img[:] = 0
    assert r.message("cam.out#7").value[5, 5, 0] == 7


def test_large_image_stream(tmp_path):
    """30 frames of 640x480x3: each frame is bigger than a chunk."""
    path = tmp_path / "cam.mcap"
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(30)]
    with rlog.LogWriter(path, ir_json="{}", compression="lz4") as w:
        for k, f in enumerate(frames):
            t = k * 33_333_333
            w.message(Message("cam.out", k, tag_key(t, 0), t, f), 0)
    stats = w.statistics()
    assert stats["dropped"] == 0 and stats["messages"] == 30
    r = rlog.open(path)
    got = list(r.messages("cam.out"))
    assert len(got) == 30
    for m, f in zip(got, frames, strict=True):
        assert np.array_equal(m.value, f)


def test_ids_only_logging(corpus):
    r = rlog.open(io.BytesIO(corpus.log_bytes()))
    progress = list(r.messages("vla.progress"))
    assert progress and all(not m.logged and m.value is None for m in progress)
    assert [m.id for m in progress] == [f"vla.progress#{j}" for j in range(len(progress))]
    assert progress[1].tag == (99 * 1_000_000, 1)
    assert "ids-only" in repr(progress[0])


def test_values_false_skips_decoding(corpus):
    r = rlog.open(io.BytesIO(corpus.log_bytes()))
    ms = list(r.messages(values=False))
    assert ms and all(m.value is None for m in ms)
    assert any(m.logged for m in ms)


def test_message_index_is_a_lazy_mapping(corpus):
    r = rlog.open(io.BytesIO(corpus.log_bytes()))
    index = r.message_index()
    assert len(index) == len(corpus.messages) + len(corpus.misc)
    assert "cam.out#3" in index and "cam.out#999" not in index
    assert index["cam.out#3"].value[1, 1, 0] == 3
    assert list(index)[:2] == ["cam.out#0", "vla.out#0"]
    with pytest.raises(KeyError, match=r"cam\.out#999"):
        index["cam.out#999"]


def test_unknown_stream_suggests_a_name(corpus):
    r = rlog.open(io.BytesIO(corpus.log_bytes()))
    with pytest.raises(KeyError, match=r"did you mean 'cam.out'\?"):
        list(r.messages("cam.ou"))


def test_steps_come_back_in_tag_then_flow_order():
    buf = io.BytesIO()
    recs = [
        StepRecord(flow, k, (t, m), {}, [], [])
        for k, (flow, t, m) in enumerate(
            [("b", 5, 0), ("a", 5, 0), ("a", 1, 2), ("c", 1, 1), ("a", 0, 0), ("b", 9, 0)]
        )
    ]
    with rlog.LogWriter(buf, ir_json="{}", step_batch=4) as w:
        for rec in recs:
            w.step(rec)
    got = [(s.tag, s.flow) for s in rlog.open(io.BytesIO(buf.getvalue())).steps()]
    assert got == [((0, 0), "a"), ((1, 1), "c"), ((1, 2), "a"), ((5, 0), "a"), ((5, 0), "b"),
                   ((9, 0), "b")]  # fmt: skip


def test_header_metadata(corpus):
    r = rlog.open(io.BytesIO(corpus.log_bytes(metadata={"seed": "7", "semantics": "tag"})))
    md = r.metadata
    assert md["seed"] == "7" and md["semantics"] == "tag"
    assert md["format_version"] == "2"
    assert md["python_version"] == ".".join(map(str, sys.version_info[:3]))
    for sdk in ("python-can", "dynamixel-sdk", "ur-rtde", "mujoco"):
        assert md[f"sdk:{sdk}"]  # a version or "absent"
    assert md["mcap_version"] != "absent"
    assert "ir" not in md and "metadata_crc32" not in md
    assert r.library.startswith("retriever/")


def test_ir_property_uses_graph_ir(monkeypatch, corpus):
    seen = []

    class GraphIR:
        @staticmethod
        def from_json(s: str) -> str:
            seen.append(s)
            return "the-ir"

    monkeypatch.setitem(sys.modules, "retriever._ir", types.SimpleNamespace(GraphIR=GraphIR))
    r = rlog.open(io.BytesIO(corpus.log_bytes()))
    assert r.ir == "the-ir" and r.ir == "the-ir"
    assert seen == [r.ir_json]


def test_path_and_file_object_give_the_same_log(tmp_path, corpus):
    path = tmp_path / "run.mcap"
    corpus.write(path)
    with path.open("rb") as f:
        a = rlog.open(f)
        ids_a = [m.id for m in a.messages()]
        v_a = a.message("cam.out#9").value
    b = rlog.open(str(path))
    assert ids_a == [m.id for m in b.messages()]
    assert np.array_equal(v_a, b.message("cam.out#9").value)
    assert "run.mcap" in repr(b)


def test_closed_reader_refuses_payloads(corpus):
    with rlog.open(io.BytesIO(corpus.log_bytes())) as r:
        ids = [m.id for m in r.messages(values=False)]
    assert ids
    with pytest.raises(ValueError, match="closed"):
        r.message("cam.out#0")


def test_file_is_standard_mcap(corpus):
    data = corpus.log_bytes(compression="zstd")
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {
        "cam.out",
        "vla.out",
        "vla.progress",
        "misc.out",
        "/retriever/steps",
        "/retriever/faults",
        "/retriever/drops",
        "/retriever/stats",
    }
    assert {c.message_encoding for c in topics.values()} == {"msgpack"}
    schema_names = {summary.schemas[c.schema_id].name for c in topics.values()}
    assert schema_names == {
        "retriever.Message",
        "retriever.StepRecords",
        "retriever.Fault",
        "retriever.Drop",
        "retriever.Stats",
    }
    (meta,) = [m for m in reader.iter_metadata() if m.name == "retriever"]
    assert meta.metadata["format_version"] == "2" and meta.metadata["seed"] == "0"

    cam = []
    for _schema, channel, message in reader.iter_messages(topics=["cam.out"]):
        env = msgpack.unpackb(message.data, raw=False)
        assert channel.topic == "cam.out"
        assert message.log_time == env["tag"][0] and message.publish_time == 10_000 + env["seq"]
        assert message.sequence == env["seq"] and env["id"] == f"cam.out#{env['seq']}"
        assert isinstance(env["value"], bytes)
        cam.append(env["seq"])
    assert cam == list(range(60))
    # An ids-only message has no value key; steps are batches with their field names.
    for _s, _c, message in reader.iter_messages(topics=["vla.progress"]):
        assert "value" not in msgpack.unpackb(message.data, raw=False)
    rows = 0
    for _s, _c, message in reader.iter_messages(topics=["/retriever/steps"]):
        batch = msgpack.unpackb(message.data, raw=False, strict_map_key=False)
        assert batch["fields"] == list(StepRecord.FIELDS)
        assert message.log_time == min(row[2][0] for row in batch["rows"])
        rows += len(batch["rows"])
    assert rows == len(corpus.steps)
    assert summary.statistics.message_count == sum(
        summary.statistics.channel_message_counts.values()
    )


def test_unbatched_steps_are_one_to_dict_per_mcap_message(corpus):
    data = corpus.log_bytes(step_batch=1)
    reader = make_reader(io.BytesIO(data))
    got = []
    for schema, _c, message in reader.iter_messages(topics=["/retriever/steps"]):
        assert schema.name == "retriever.StepRecord"
        d = _codec.decode(message.data)
        assert message.log_time == d["tag"][0] and message.publish_time == d["wall_start"]
        got.append(StepRecord.from_dict(d))
    assert sorted(got, key=lambda s: (s.tag, s.flow)) == sorted(
        corpus.steps, key=lambda s: (s.tag, s.flow)
    )


def test_envelope_bytes_are_the_codecs_canonical_encoding():
    buf = io.BytesIO()
    value = {"b": np.arange(3), "a": [1, 2]}
    with rlog.LogWriter(buf, ir_json="{}", compression="none") as w:
        w.message(Message("s.out", 4, tag_key(9, 2), 8, value), 1)
    (_s, _c, message), = make_reader(io.BytesIO(buf.getvalue())).iter_messages()  # fmt: skip
    assert message.data == _codec.encode(
        {"id": "s.out#4", "seq": 4, "t": 8, "tag": [9, 2], "value": _codec.encode(value)}
    )


def test_pre_encoded_values_are_used_as_given():
    buf = io.BytesIO()
    img = np.ones((4, 4), np.uint8)
    with rlog.LogWriter(buf, ir_json="{}") as w:
        w.message(Message("cam.out", 0, tag_key(0, 0), 0, "ignored"), 0, encoded=_codec.encode(img))
        w.message(
            Message("cam.out", 1, tag_key(1, 0), 1, "ignored"),
            0,
            encoded=bytearray(_codec.encode(img)),
        )
    r = rlog.open(io.BytesIO(buf.getvalue()))
    for m in r.messages():
        assert np.array_equal(m.value, img)


def test_empty_log_reads_back():
    buf = io.BytesIO()
    rlog.LogWriter(buf, ir_json='{"x": 1}').close()
    r = rlog.open(io.BytesIO(buf.getvalue()))
    assert (list(r.steps()), list(r.messages()), r.faults(), r.drops(), r.stats()) == (
        [], [], [], [], []
    )  # fmt: skip
    assert r.streams() == [] and not r.truncated and r.ir_json == '{"x": 1}'
