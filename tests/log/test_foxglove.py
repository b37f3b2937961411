"""Foxglove: `retriever log export --format foxglove` writes channels Foxglove decodes
(images as foxglove.RawImage, plots as JSON with named fields, steps and faults), and
`retriever run --foxglove` serves a live run on the WebSocket protocol (127.0.0.1)."""

from __future__ import annotations

import json
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import retriever.log as rlog
from retriever import Pipeline, Rate, Source
from retriever.log._foxglove import LiveViewer, topic_of

pytest.importorskip("foxglove")
pytestmark = pytest.mark.timeout(60)

#: What Foxglove decodes: (message encoding, schema encoding).
DECODABLE = {("json", "jsonschema"), ("json", ""), ("protobuf", "protobuf")}


def strict_json(data: bytes) -> Any:
    def bad(name: str) -> Any:
        raise ValueError(f"not JSON: {name}")

    return json.loads(data, parse_constant=bad)


def read_view(path: Path) -> dict[str, list[tuple[Any, Any, Any]]]:
    """topic -> [(schema, channel, decoded message)], protobuf through mcap-protobuf."""
    out: dict[str, list[tuple[Any, Any, Any]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message, decoded in _decoded(reader):
            out.setdefault(channel.topic, []).append((schema, channel, (message, decoded)))
    return out


def _decoded(reader: Any) -> Any:
    factory = DecoderFactory()
    for schema, channel, message in reader.iter_messages(log_time_order=True):
        if channel.message_encoding == "json":
            yield schema, channel, message, strict_json(message.data)
        else:
            decoder = factory.decoder_for(channel.message_encoding, schema)
            assert decoder is not None, channel.topic
            yield schema, channel, message, decoder(message.data)


@pytest.fixture(scope="module")
def cli_view(prog: Any, tmp_path_factory: pytest.TempPathFactory, cli: Any) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("fox")
    log = d / "run.mcap"
    prog.record(log)
    view = d / "view.mcap"
    code, text = cli("log", "export", str(log), "--format", "foxglove", "-o", str(view))
    assert code == 0, text
    assert f"to {view}" in text and "/cam/out: 100" in text
    return log, view


def test_every_channel_has_an_encoding_foxglove_decodes(cli_view):
    _, view = cli_view
    with open(view, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        assert (ch.message_encoding, schema.encoding) in DECODABLE, ch.topic
        if schema.encoding == "jsonschema":
            assert json.loads(schema.data)["type"] == "object"
    topics = {ch.topic for ch in summary.channels.values()}
    assert {"/cam/out", "/state/out", "/plan/out", "/ctrl/out", "/retriever/faults"} <= topics
    assert {"/retriever/log", "/retriever/steps/ctrl", "/retriever/steps/cam"} <= topics


def test_images_decode_as_raw_images(cli_view, corpus, tmp_path):
    log, view = cli_view
    r = rlog.open(log)
    got = read_view(view)
    frames = [m for m in r.messages("cam.out")]
    images = got["/cam/out"]
    assert len(images) == len(frames) == 100
    for (schema, channel, (message, img)), m in zip(images, frames, strict=True):
        assert schema.name == "foxglove.RawImage" and channel.message_encoding == "protobuf"
        assert (img.width, img.height, img.encoding, img.step) == (4, 4, "mono8", 4)
        assert img.data == m.value.tobytes() and message.log_time == m.tag[0]
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == m.tag[0]
    # Colour frames (the corpus: 12 x 16 x 3 uint8).
    path = tmp_path / "corpus.mcap"
    corpus.write(path)
    view2 = tmp_path / "corpus-view.mcap"
    rlog.export_foxglove(rlog.open(path), view2)
    colour = read_view(view2)["/cam/out"]
    assert len(colour) == 60
    _, _, (_, img) = colour[5]
    assert (img.width, img.height, img.encoding, img.step) == (16, 12, "rgb8", 48)
    want = np.full((12, 16, 3), 5, np.uint8)
    want[0, 0] = (1, 2, 3)
    assert img.data == want.tobytes()


def test_plot_channels_hold_the_values_as_named_fields(cli_view):
    log, view = cli_view
    r = rlog.open(log)
    got = read_view(view)
    state = got["/state/out"]
    assert [d["value"] for *_, (_, d) in state] == [
        m.value.tolist() for m in r.messages("state.out")
    ]
    assert [d["seq"] for *_, (_, d) in state] == list(range(500))
    schema = json.loads(state[0][0].data)
    assert schema["properties"]["value"]["type"] == "array"
    plan = got["/plan/out"]  # dicts: one field each, so Plot reads /plan/out.goal
    assert [(d["goal"], d["k"]) for *_, (_, d) in plan] == [
        (m.value["goal"], m.value["k"]) for m in r.messages("plan.out")
    ]
    assert json.loads(plan[0][0].data)["properties"]["goal"] == {"type": "number"}


def test_steps_and_faults_are_json_and_faults_also_foxglove_logs(cli_view):
    log, view = cli_view
    r = rlog.open(log)
    got = read_view(view)
    ctrl = [d for *_, (_, d) in got["/retriever/steps/ctrl"]]
    recs = list(r.steps("ctrl"))
    assert [d["tick"] for d in ctrl] == [s.tick for s in recs]
    assert [d["skipped"] for d in ctrl] == [s.skipped for s in recs]
    assert sum(d["skipped"] == "safety_latched" for d in ctrl) == 15
    (fault,) = r.faults()
    ((_, _, (_, fj)),) = got["/retriever/faults"]
    assert (fj["kind"], fj["source"], fj["tag"]) == (fault.kind, fault.source, list(fault.tag))
    ((schema, _, (message, entry)),) = got["/retriever/log"]
    assert schema.name == "foxglove.Log" and message.log_time == fault.tag[0]
    assert entry.level == 4 and fault.kind in entry.message  # ERROR
    assert entry.name == fault.source


def test_awkward_values_still_export_as_valid_json(corpus, tmp_path):
    path = tmp_path / "c.mcap"
    corpus.write(path)
    view = tmp_path / "v.mcap"
    counts = rlog.export_foxglove(rlog.open(path), view)
    got = read_view(view)  # strict JSON: no NaN, every protobuf decodes
    assert counts["/misc/out"] == 5 and len(got["/misc/out"]) == 5
    vla = [d for *_, (_, d) in got["/vla/out"]]
    assert vla[1]["actions"] == np.arange(14, 28, dtype=np.float32).reshape(7, 2).tolist()
    assert [d["logged"] for *_, (_, d) in got["/vla/progress"]] == [False] * 20
    assert len(got["/retriever/drops"]) == len(corpus.drops)


def test_export_usage_errors_exit_2(cli_view, cli, tmp_path):
    log, _ = cli_view
    assert cli("log", "export", str(log), "--format", "foxglove")[0] == 2
    out = str(tmp_path / "x.mcap")
    assert (
        cli("log", "export", str(log), "--format", "foxglove", "--stream", "cam.out", "-o", out)[0]
        == 2
    )
    assert cli("log", "export", str(log), "-o", out)[0] == 2  # csv/jsonl need --stream


class Counter(Source):
    def step(self, inp: Any) -> dict[str, float]:
        return {"x": float(self.tick), "half": self.tick / 2}


#: The Foxglove WebSocket subprotocol (the SDK's name for it, then the older one).
PROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def subscribe(ws: Any, channel_id: int) -> None:
    sub = {"id": 7, "channelId": channel_id}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))


def ws_client(port: int, topic: str, got: dict[str, Any], stop: threading.Event) -> None:
    """A Foxglove WebSocket client: subscribe to ``topic``, keep the first message."""
    from websockets.sync.client import connect

    try:
        _client(connect, port, topic, got, stop)
    except Exception as e:  # reported by the test, not lost in the thread
        got["error"] = repr(e)


def _client(connect: Any, port: int, topic: str, got: dict[str, Any], stop: Any) -> None:
    with connect(f"ws://127.0.0.1:{port}", subprotocols=PROTOCOLS, open_timeout=10) as ws:
        got["subprotocol"] = ws.subprotocol
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                got.setdefault("ops", []).append(frame[:300])
                if msg["op"] == "advertise":
                    for ch in msg["channels"]:
                        if ch["topic"] == topic:
                            got["channel"] = ch
                            subscribe(ws, ch["id"])
                elif msg["op"] == "status" and "Unknown channel" in msg["message"]:
                    # foxglove-sdk 0.30 can send the advertisement before it records the
                    # channel for this client: a subscription that fast is refused; retry.
                    threading.Event().wait(0.05)
                    subscribe(ws, got["channel"]["id"])
            elif frame[0] == 1:  # message data: opcode, subscription id, log time, payload
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                got["message"] = (sub_id, log_time, json.loads(frame[13:]))
                return


def test_a_live_run_answers_a_websocket_client_on_loopback():
    counter = Counter() @ Rate(hz=50)
    with Pipeline("Live") as pipe:
        pipe.add(counter)
    viewer = LiveViewer("127.0.0.1", 0)
    got: dict[str, Any] = {}
    stop = threading.Event()
    client = threading.Thread(
        target=ws_client, args=(viewer.port, topic_of("counter.out"), got, stop), daemon=True
    )
    try:
        assert viewer.port > 0 and viewer.url().startswith("ws://127.0.0.1:")
        client.start()
        t0 = time.monotonic()
        res = pipe.run(backend="trio", until=3.0, viewer=viewer)
        assert time.monotonic() - t0 < 20
        client.join(10)
    finally:
        stop.set()
        viewer.close()
    assert res.counts["counter"]["steps"] == 150
    assert "error" not in got, got["error"]
    assert got.get("subprotocol") in PROTOCOLS
    ch = got["channel"]
    assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
    assert "message" in got, got["ops"]
    sub_id, log_time, msg = got["message"]
    assert sub_id == 7
    assert msg == {"x": msg["x"], "half": msg["x"] / 2, "seq": msg["seq"]}
    assert log_time == round(msg["seq"] * 0.02 * 1e9)
    assert viewer.dropped == 0 and viewer.sent == 150


def test_a_slow_viewer_drops_for_itself_and_never_blocks_the_run():
    viewer = LiveViewer("127.0.0.1", 0, queue_size=4)
    release = threading.Event()
    real = viewer.view.message

    def slow(*args: Any) -> None:  # a viewer stuck sending
        release.wait(10)
        real(*args)

    viewer.view.message = slow  # type: ignore[method-assign]
    from retriever._codec import encode

    data = encode({"x": 1.0})
    try:
        t0 = time.perf_counter()
        for i in range(2000):
            viewer.write("a.out", i, i << 20, i, data)
        elapsed = time.perf_counter() - t0
    finally:
        release.set()
        viewer.close()
    assert elapsed < 1.0  # 2000 writes, none waiting for the viewer
    assert viewer.dropped >= 2000 - 5 and viewer.sent + viewer.dropped == 2000


def test_run_foxglove_serves_a_trio_run_and_refuses_the_sim(cli, capsys):
    prog = str(Path(__file__).with_name("cli_program.py")) + ":build"
    code, text = cli("run", prog, "--until", "0.3", "--backend", "trio", "--foxglove", ":0")
    assert code == 0, text
    assert "foxglove: serving the run on ws://127.0.0.1:" in capsys.readouterr().err
    code, _ = cli("run", prog, "--until", "0.3", "--foxglove", "127.0.0.1:0")
    assert code == 1
    assert "the 'sim' backend takes no viewer= (given a LiveViewer)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # argparse: a usage error
        cli("run", prog, "--until", "0.3", "--backend", "trio", "--foxglove", "host:99999")
    assert e.value.code == 1
    assert "expected HOST:PORT" in capsys.readouterr().err


def test_a_scalar_stream_plots_as_value(tmp_path):
    from retriever._records import Message, tag_key

    path = tmp_path / "scalar.mcap"
    values = [0.5 * k for k in range(40)] + [float("nan"), np.float32(2.5), 7]
    with rlog.LogWriter(path, ir_json='{"x": 1}', background=False) as w:
        for k, v in enumerate(values):
            w.message(Message("imu.yaw", k, tag_key(k * 10_000_000, 0), k * 10_000_000, v), k)
    view = tmp_path / "view.mcap"
    assert rlog.export_foxglove(rlog.open(path), view) == {"/imu/yaw": len(values)}
    ((schema, channel, _),) = {(s.name, c.topic, 0) for s, c, _ in read_view(view)["/imu/yaw"]}
    assert schema == "retriever.imu.yaw" and channel == "/imu/yaw"
    got = read_view(view)["/imu/yaw"]
    assert [d["value"] for *_, (_, d) in got] == [0.5 * k for k in range(40)] + [None, 2.5, 7]
    assert [m.log_time for *_, (m, _) in got] == [k * 10_000_000 for k in range(len(values))]
    assert json.loads(got[0][0].data)["properties"]["value"] == {"type": "number"}
