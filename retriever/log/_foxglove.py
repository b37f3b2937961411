"""What Foxglove shows of a run: a log exported to an MCAP Foxglove decodes, and a live
run served on the Foxglove WebSocket protocol, both through ``foxglove-sdk``
(``pip install 'retriever[foxglove]'``; docs/foxglove.md).

Our own logs are msgpack with self-describing schemas, which Foxglove does not decode.
Here every stream gets one channel Foxglove can decode (topic ``/flow/output``, so a
message path reads ``/state/out.value[1]`` without quoting):

- images (a 2-D ``uint8`` array, or 3-D with 1, 3 or 4 channels) as ``foxglove.RawImage``
  (protobuf; ``mono8``, ``rgb8``, ``rgba8``): the Image panel;
- anything else as JSON objects with a JSON schema: a number or a 1-D array as
  ``{"value": ...}``, a dict as its fields (so Plot reads ``/plan/out.goal``), larger
  arrays summarized (shape, dtype, min, max, mean), non-finite floats as null;
- step records per flow on ``/retriever/steps/<flow>`` (tick, skipped, late, wall time
  in ms, ...), faults on ``/retriever/faults`` (JSON) and ``/retriever/log``
  (``foxglove.Log``, the Log panel), queue drops on ``/retriever/drops``.

MCAP log time is the record's tag time, as in the log itself.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from .._codec import decode
from .._errors import ConfigError, LogError
from .._optional import require
from .._records import Fault, key_tag, tag_key
from ._deps import LogUnavailableError

__all__ = ["FoxgloveView", "LiveViewer", "export_foxglove", "topic_of"]

_BIG = 4096  # arrays (other than images) with more elements are summarized
_IMAGE_ENCODING = {1: "mono8", 3: "rgb8", 4: "rgba8"}
TOPIC_STEPS = "/retriever/steps/"
TOPIC_FAULTS = "/retriever/faults"
TOPIC_LOG = "/retriever/log"
TOPIC_DROPS = "/retriever/drops"


def require_foxglove() -> Any:
    """Import ``foxglove`` (foxglove-sdk) with the submodules used here."""
    return require(
        "foxglove",
        what="Foxglove export and live view",
        extra="foxglove",
        error=LogUnavailableError,
        submodules=("channels", "messages"),
    )


def topic_of(stream: str) -> str:
    """``"cam.out"`` -> ``"/cam/out"``: Foxglove message paths split on dots."""
    return "/" + stream.replace(".", "/")


def image_encoding(value: Any) -> str | None:
    """The RawImage encoding of ``value`` if it is an image, else None."""
    if type(value) is not np.ndarray or value.dtype != np.uint8 or 0 in value.shape:
        return None
    if value.ndim == 2:
        return "mono8"
    if value.ndim == 3:
        return _IMAGE_ENCODING.get(value.shape[2])
    return None


def _plain(v: Any) -> Any:
    """JSON-ready data: non-finite floats as None, arrays as lists (large ones as a
    summary), tuples as lists, bytes by length, dataclasses as objects."""
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, np.generic):
        return _plain(v.item())
    if isinstance(v, np.ndarray):
        if v.size > _BIG:
            summary: dict[str, Any] = {"shape": list(v.shape), "dtype": str(v.dtype)}
            if v.dtype.kind in "biuf":
                summary.update(
                    min=_plain(v.min().item()),
                    max=_plain(v.max().item()),
                    mean=_plain(float(v.mean())),
                )
            return summary
        return _plain(v.tolist())
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, bytes | bytearray | memoryview):
        return {"bytes": len(v)}
    import dataclasses

    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    return str(v)


def json_message(value: Any) -> dict[str, Any]:
    """A value as the JSON object its channel carries: a dict as its fields, anything
    else under ``"value"``."""
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: _plain(x) for k, x in value.items()}
    return {"value": _plain(value)}


def _schema_of(x: Any) -> dict[str, Any]:
    if isinstance(x, bool):
        return {"type": "boolean"}
    if isinstance(x, int):
        return {"type": "integer"}
    if isinstance(x, float):
        return {"type": "number"}
    if isinstance(x, str):
        return {"type": "string"}
    if isinstance(x, list):
        return {"type": "array", "items": _schema_of(x[0]) if x else {}}
    if isinstance(x, dict):
        return {"type": "object", "properties": {k: _schema_of(v) for k, v in x.items()}}
    return {}


def _dumps(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, allow_nan=False, separators=(",", ":")).encode()


def _timestamp(fg: Any, t_ns: int) -> Any:
    return fg.messages.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


class FoxgloveView:
    """Channels in one ``foxglove.Context``, made on first use, and the conversion of
    streams, step records and faults into them. Not thread-safe."""

    def __init__(self, context: Any = None) -> None:
        fg = self.fg = require_foxglove()
        self.context = context if context is not None else fg.Context()
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self._images: set[str] = set()  # topics with a RawImage channel

    def _json_channel(self, topic: str, name: str, first: dict[str, Any]) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            schema = {"type": "object", "properties": _schema_of(first)["properties"]}
            ch = self.fg.Channel(
                topic,
                message_encoding="json",
                schema=self.fg.Schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode()
                ),
                context=self.context,
            )
            self.channels[topic] = ch
        return ch

    def close(self) -> None:
        """Close every channel (the SDK keeps channels registered until closed)."""
        for ch in self.channels.values():
            ch.close()
        self.channels.clear()

    def _count(self, topic: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def json(self, topic: str, name: str, msg: dict[str, Any], t_ns: int) -> None:
        self._json_channel(topic, name, msg).log(_dumps(msg), log_time=t_ns)
        self._count(topic)

    def message(self, stream: str, seq: int, t_ns: int, value: Any, logged: bool = True) -> None:
        """One message of ``stream`` at tag time ``t_ns``."""
        topic = topic_of(stream)
        enc = image_encoding(value) if logged else None
        ch = self.channels.get(topic)
        if enc is not None and (ch is None or topic in self._images):
            if ch is None:
                ch = self.fg.channels.RawImageChannel(topic, context=self.context)
                self.channels[topic] = ch
                self._images.add(topic)
            h, w = value.shape[:2]
            step = w * (value.shape[2] if value.ndim == 3 else 1)
            img = self.fg.messages.RawImage(
                timestamp=_timestamp(self.fg, t_ns),
                frame_id=stream,
                width=w,
                height=h,
                encoding=enc,
                step=step,
                data=np.ascontiguousarray(value).tobytes(),
            )
            ch.log(img, log_time=t_ns)
            self._count(topic)
            return
        if topic in self._images:  # an image stream that sent something else
            topic += "/other"
        msg: dict[str, Any] = json_message(value) if logged else {"logged": False}
        msg.setdefault("seq", seq)
        self.json(topic, f"retriever.{stream}", msg, t_ns)

    def step(self, rec: Any) -> None:
        t_ns, m = rec.tag
        msg = {
            "tick": rec.tick,
            "t": t_ns / 1e9,
            "microstep": m,
            "skipped": rec.skipped,
            "late": list(rec.late),
            "wall_ms": (rec.wall_end - rec.wall_start) / 1e6 if rec.wall_end else None,
            "consumed": {p: list(ids) for p, ids in rec.consumed.items()},
            "outputs": list(rec.outputs),
            "events": list(rec.events),
            "detail": _plain(rec.detail),
        }
        self.json(TOPIC_STEPS + rec.flow, "retriever.StepRecord", msg, t_ns)

    def fault(self, f: Fault) -> None:
        t_ns = f.tag[0]
        d = f.to_dict()
        d["t"] = t_ns / 1e9
        self.json(TOPIC_FAULTS, "retriever.Fault", _plain(d), t_ns)
        ch = self.channels.get(TOPIC_LOG)
        if ch is None:
            ch = self.channels[TOPIC_LOG] = self.fg.channels.LogChannel(
                TOPIC_LOG, context=self.context
            )
        ch.log(
            self.fg.messages.Log(
                timestamp=_timestamp(self.fg, t_ns),
                level=self.fg.messages.LogLevel.Error,
                message=f"safety fault {f.kind} from {f.source}: {f.cause}",
                name=f.source,
            ),
            log_time=t_ns,
        )
        self._count(TOPIC_LOG)

    def drop(self, d: Any) -> None:
        msg = _plain(d.to_dict())
        msg["t"] = d.tag[0] / 1e9
        self.json(TOPIC_DROPS, "retriever.Drop", msg, d.tag[0])


def export_foxglove(
    reader: Any, path: str | os.PathLike[str], *, progress: Callable[[int], None] | None = None
) -> dict[str, int]:
    """Write the log ``reader`` holds as an MCAP Foxglove shows; returns the number of
    messages per topic. ``progress(n)`` is called with records written so far."""
    fg = require_foxglove()
    view = FoxgloveView()
    try:
        writer = fg.open_mcap(os.fspath(path), allow_overwrite=True, context=view.context)
    except Exception as e:  # the SDK raises its own error types for I/O failures
        raise ConfigError(f"cannot write {os.fspath(path)}: {e}") from e
    n = 0
    try:
        for _, kind, rec in _merged(reader):
            if kind == 0:
                view.message(rec.stream, rec.seq, rec.tag[0], rec.value, rec.logged)
            elif kind == 1:
                view.step(rec)
            elif kind == 2:
                view.fault(rec)
            else:
                view.drop(rec)
            n += 1
            if progress is not None and n % 1000 == 0:
                progress(n)
    finally:
        writer.close()
        view.close()
    if progress is not None:
        progress(n)
    return dict(sorted(view.counts.items()))


def _merged(reader: Any) -> Iterator[tuple[int, int, Any]]:
    """Messages, step records, faults and drops in tag order."""

    def keyed(items: Any, kind: int, key: Callable[[Any], int]) -> Iterator[tuple[int, int, Any]]:
        for x in items:
            yield key(x), kind, x

    def tag(x: Any) -> int:
        return tag_key(*x.tag)

    return heapq.merge(
        keyed(reader.messages(), 0, lambda m: m.tag_key),
        keyed(reader.steps(), 1, tag),
        keyed(reader.faults(), 2, tag),
        keyed(reader.drops(), 3, tag),
        key=lambda e: (e[0], e[1]),
    )


class LiveViewer:
    """A live run on the Foxglove WebSocket protocol, off the hot path.

    :meth:`attach` adds this viewer to the engine's ``taps`` (every published message
    is handed to :meth:`write`, already encoded) and to the safety supervisor's
    listeners. :meth:`write` only puts the message on a bounded queue and counts it as
    ``dropped`` when the queue is full: a slow viewer loses messages, never delays a
    step, and the log is not affected. A thread of its own decodes and sends them.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, queue_size: int = 1024) -> None:
        fg = require_foxglove()
        self.view = FoxgloveView()
        self.queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(queue_size)
        self.dropped = 0  # messages the viewer skipped (the queue was full)
        self.sent = 0  # messages handed to the server
        self._count_lock = threading.Lock()
        try:
            self.server = fg.start_server(
                name="retriever", host=host, port=port, context=self.view.context
            )
        except Exception as e:  # the SDK's own error type for a port in use, ...
            raise ConfigError(f"--foxglove {host}:{port}: cannot serve there: {e}") from e
        self.port: int = self.server.port
        self.host = host
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="foxglove-viewer", daemon=True)
        self._thread.start()

    # -- the run's side: never blocks -------------------------------------------------

    def attach(self, engine: Any) -> None:
        for name in sorted(engine.streams):
            engine.taps.setdefault(name, []).append(_Tap(self, name))
        engine.supervisor.add_listener(self.fault)

    def write(self, stream: str, i: int, key: int, t_ns: int, data: bytes) -> None:
        try:
            self.queue.put_nowait((stream, i, key, data))
        except queue.Full:
            with self._count_lock:  # several threads publish; only drops take it
                self.dropped += 1

    def fault(self, f: Fault) -> None:
        try:
            self.queue.put_nowait(("", 0, 0, f))
        except queue.Full:
            with self._count_lock:
                self.dropped += 1

    # -- the viewer's thread ------------------------------------------------------------

    def _serve(self) -> None:
        try:
            while True:
                item = self.queue.get()
                if item is None:
                    return
                stream, i, key, data = item
                if not stream:
                    self.view.fault(data)
                else:
                    value = decode(data)
                    self.view.message(stream, i, key_tag(key)[0], value)
                self.sent += 1
        except BaseException as e:  # kept for close(), which raises it
            self._error = e

    def close(self) -> None:
        """Stop the thread (after what is queued) and the server; raises a conversion
        error the thread met."""
        while self._thread.is_alive():
            try:
                self.queue.put(None, timeout=0.1)
                break
            except queue.Full:
                continue  # the thread is draining it
        self._thread.join(10)
        self.server.stop()
        if self._error is not None:
            raise LogError(f"the Foxglove viewer failed: {self._error}") from self._error

    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"


class _Tap:
    """One stream's entry in ``Engine.taps`` (the interface realtime-process rings
    have: ``write(i, key, t_ns, data)``)."""

    __slots__ = ("name", "viewer")

    def __init__(self, viewer: LiveViewer, name: str) -> None:
        self.viewer = viewer
        self.name = name

    def write(self, i: int, key: int, t_ns: int, data: bytes) -> None:
        self.viewer.write(self.name, i, key, t_ns, data)
