"""Field-log writer and reader throughput, and replay speed (docs/design.md §9, "Logging").

    python benchmarks/bench_log.py [--seconds 10] [--live 3] [--compression auto]

- program: a real program on the sim backend with ``log=`` — a 30 Hz 640x480x3 uint8
  camera, a 200 Hz state stream, a 1 kHz controller reading the state and a 2 Hz
  policy that reads the camera (the canonical graph's shape, cheap steps). The sim
  runs as fast as it can, so the writer sees the load faster than real time. Reports
  records/s and MB/s written, dropped records (records the run made that the log does
  not hold; target 0), the writer thread's CPU (process CPU minus the sim thread's),
  the sim thread's extra CPU for logging, and both as a share of one core at real time.
- replay: ``retriever.replay`` of that log, re-executing the policy and the controller
  on the recorded camera and state messages, as a multiple of real time (target
  >= 50x; best of five). Opening the log (one pass checking every chunk's CRC) is
  reported apart, and the two together.
- offline: the canonical graph's logging load (30 Hz camera, 1 kHz controller, 2 Hz
  policy with 50x7 chunks) fed straight to a LogWriter for ``--seconds`` of logical
  time. Baseline: the same payload bytes with plain ``file.write``. Reports the
  writer's cost per logical second (< 1 s keeps up in real time) and dropped records.
- live: the same load paced in real time for ``--live`` seconds, reporting how long the
  caller's ``message()``/``step()`` calls take (p50/p99/max): logging must not block the
  scheduler. The controller's calls are the ones that matter.
- read: ``retriever.log.open`` plus reading every step and message value.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np

import retriever
import retriever.log as rlog
from retriever import Flow, Latest, Pipeline, Rate, Source, _codec
from retriever._records import Message, StepRecord, tag_key

CAM_HZ, CTRL_HZ, VLA_HZ = 30, 1000, 2


def load(seconds: float) -> Iterator[tuple[int, str, Any]]:
    """(t_ns, kind, record) in time order; kind is 'msg' or 'step'."""
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    events: list[tuple[int, int, str]] = []
    for name, hz in (("camera", CAM_HZ), ("controller", CTRL_HZ), ("vla", VLA_HZ)):
        n = int(seconds * hz)
        events += [(k * 1_000_000_000 // hz, k, name) for k in range(n)]
    events.sort()
    for t, k, name in events:
        if name == "camera":
            f = frame.copy()
            f[0, 0, 0] = k % 256
            yield t, "msg", Message("camera.out", k, tag_key(t, 0), t, f)
            rec = StepRecord("camera", k, (t, 0), {}, [f"camera.out#{k}"], ["0" * 16])
        elif name == "vla":
            chunk = rng.standard_normal((50, 7)).astype(np.float32)
            yield t, "msg", Message("vla.out", k, tag_key(t, 1), t, chunk)
            consumed = {"camera": [f"camera.out#{k * 15}"]}
            rec = StepRecord("vla", k, (t, 0), consumed, [f"vla.out#{k}"], ["1" * 16])
        else:
            yield t, "msg", Message("controller.out", k, tag_key(t, 0), t, np.full(7, k * 1e-3))
            rec = StepRecord(
                "controller",
                k,
                (t, 0),
                {"vla": [f"vla.out#{k // 500}"]},
                [f"controller.out#{k}"],
                ["2" * 16],
                detail={"chunk_index": {"vla": k % 50}},
            )
        yield t, "step", rec


# -- program: the sim backend writing a log ---------------------------------------------

FRAME = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)


class Camera(Source):
    """640x480x3 uint8 frames (incompressible noise: the writer's worst case)."""

    def step(self, inp: Any) -> np.ndarray:
        f = FRAME.copy()
        f[0, 0, 0] = self.tick % 256
        return f


class State(Source):
    def step(self, inp: Any) -> np.ndarray:
        return np.full(14, self.now)


class Policy(Flow):
    """2 Hz, reads the newest frame (as the canonical graph's skill policy does)."""

    def step(self, inp: Any) -> np.ndarray:
        (frame,) = inp
        return np.full(7, 0.0 if frame is None else float(frame[0, 0, 0]))


class Controller(Flow):
    def step(self, inp: Any) -> np.ndarray:
        state, target = inp
        q = np.zeros(7) if state is None else state[:7] * 0.5
        return q if target is None else q + target


def program() -> Pipeline:
    cam = Camera() @ Rate(hz=30)
    state = State() @ Rate(hz=200)
    policy = Policy() @ Rate(hz=2)
    ctrl = Controller() @ Rate(hz=1000)
    with Pipeline("BenchLog") as pipe:
        cam.then(policy, sync=Latest())
        state.then(ctrl, sync=Latest())
        policy.then(ctrl, sync=Latest())
    return pipe


def _rss() -> int:
    """Resident set size of this process (bytes, Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return 0


def _cpu() -> tuple[float, float, float]:
    return time.perf_counter(), time.process_time(), time.thread_time()


def bench_program(seconds: float, tmp: str, compression: str) -> str:
    pipe = program()
    pipe.run(until=0.2)  # warm up imports and code paths
    w0, _, t0 = _cpu()
    res0 = pipe.run(until=seconds)
    w1, p1, t1 = _cpu()
    path = os.path.join(tmp, "program.mcap")
    rss0 = _rss()
    res = pipe.run(until=seconds, log=path, log_options={"compression": compression})
    w2, p2, t2 = _cpu()
    held = _rss() - rss0  # what the logged run's result keeps: every record and frame
    wall_nolog, main_nolog = w1 - w0, t1 - t0
    wall, main_cpu, proc_cpu = w2 - w1, t2 - t1, p2 - p1
    writer_cpu = proc_cpu - main_cpu  # every thread but the sim's: the log writer
    size = os.path.getsize(path)
    r = rlog.open(path)
    n_steps = sum(1 for _ in r.steps())
    n_msgs = sum(1 for _ in r.messages(values=False))
    made_steps = sum(c["steps"] for c in res.counts.values())
    made_msgs = sum(1 for _ in res.messages())
    dropped = (made_steps - n_steps) + (made_msgs - n_msgs)
    assert res0.trace() == res.trace()
    del res0, res
    rss1 = _rss()
    pipe.run(until=seconds, log=os.path.join(tmp, "none.mcap"), keep="none")
    held_none = _rss() - rss1
    records = n_steps + n_msgs
    lines = [
        f"program: 30 Hz 640x480x3 camera, 200 Hz state, 1 kHz controller; {seconds:g} s "
        f"logical, compression {compression}",
        f"  sim run without log {wall_nolog:.3f} s, with log {wall:.3f} s "
        f"({seconds / wall:.1f}x real time)",
        f"  log: {records} records ({n_steps} steps, {n_msgs} messages), {size / 1e6:.1f} MB: "
        f"{records / wall:.0f} records/s, {size / 1e6 / wall:.0f} MB/s; "
        f"real time needs {records / seconds:.0f} records/s, {size / 1e6 / seconds:.1f} MB/s",
        f"  dropped: {dropped} (run made {made_steps + made_msgs} records, log holds {records})",
        f"  writer thread CPU {writer_cpu:.3f} s = {writer_cpu / seconds:.1%} of a core at "
        f"real time; sim thread +{main_cpu - main_nolog:.3f} s for logging "
        f"({(main_cpu - main_nolog) / seconds:.1%})",
        f"  per hour of run: log {size / 1e9 / seconds * 3600:.1f} GB on disk, "
        f"memory +{held / 1e6 / seconds * 3600:.0f} MB held by a keep='all' run "
        f"(RSS growth over the logged run, scaled); a keep='none' run grew "
        f"{held_none / 1e6:.0f} MB in {seconds:g} s (writer queue and caches, bounded: "
        f"benchmarks/bench_memory.py measures it across run lengths)",
    ]
    t_open = time.perf_counter()
    reader = rlog.open(path)
    t_opened = time.perf_counter()
    rep = retriever.replay(reader)
    t_done = time.perf_counter()
    assert rep.ok, rep.summary()
    best = t_done - t_opened
    for _ in range(4):  # re-execution is short: take the best of five
        t = time.perf_counter()
        retriever.replay(reader)
        best = min(best, time.perf_counter() - t)
    opened = t_opened - t_open
    lines += [
        f"replay: open {opened:.3f} s ({size / 1e6 / opened:.0f} MB/s, every chunk checked), "
        f"re-execute policy + controller ({rep.summary()}) "
        f"{best:.3f} s = {seconds / best:.0f}x real time (target >= 50x), "
        f"{best / rep.executed * 1e6:.1f} us per step; "
        f"open + re-execute {seconds / (opened + best):.1f}x",
    ]
    return "\n".join(lines)


# -- offline / live / read: the LogWriter fed directly -----------------------------------


def baseline(records: list[tuple[int, str, Any]], path: str) -> float:
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        for _t, kind, rec in records:
            if kind == "msg":
                f.write(_codec.encode(rec.value))
            else:
                f.write(msgpack.packb(rec.to_dict()))
    return time.perf_counter() - t0


def offline(records: list[tuple[int, str, Any]], path: str, compression: str) -> tuple[float, dict]:
    t0 = time.perf_counter()
    w = rlog.LogWriter(path, ir_json="{}", compression=compression)
    for _t, kind, rec in records:
        if kind == "msg":
            w.message(rec, 0)
        else:
            w.step(rec)
    w.close()
    return time.perf_counter() - t0, w.statistics()


def live(
    records: list[tuple[int, str, Any]], path: str, compression: str
) -> dict[str, list[float]]:
    lat: dict[str, list[float]] = {"camera": [], "controller": [], "vla": []}
    w = rlog.LogWriter(path, ir_json="{}", compression=compression)
    t0 = time.monotonic()
    pause = __import__("threading").Event()
    for t, kind, rec in records:
        delay = t0 + t / 1e9 - time.monotonic()  # absolute deadlines
        if delay > 0:
            pause.wait(delay)
        a = time.perf_counter()
        if kind == "msg":
            w.message(rec, time.time_ns())
        else:
            w.step(rec)
        flow = rec.stream.split(".")[0] if kind == "msg" else rec.flow
        lat[flow].append(time.perf_counter() - a)
    w.close()
    return lat


def read(path: str) -> tuple[float, int]:
    t0 = time.perf_counter()
    r = rlog.open(path)
    n = sum(1 for _ in r.steps())
    for m in r.messages():
        n += m.value is not None
    return time.perf_counter() - t0, n


def pct(xs: list[float], q: float) -> float:
    return sorted(xs)[min(len(xs) - 1, int(q * len(xs)))] * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="logical seconds (offline)")
    ap.add_argument("--live", type=float, default=3.0, help="real-time seconds (0: skip)")
    ap.add_argument("--compression", default="auto")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_log-") as tmp:
        run(args, tmp)


def run(args: argparse.Namespace, tmp: str) -> None:
    print(bench_program(args.seconds, tmp, args.compression))
    records = list(load(args.seconds))
    n = len(records)
    base = baseline(records, os.path.join(tmp, "raw.bin"))
    path = os.path.join(tmp, "log.mcap")
    dt, st = offline(records, path, args.compression)
    size = os.path.getsize(path)
    print(f"load: {n} records in {args.seconds:g} s of logical time ({n / args.seconds:.0f}/s)")
    print(
        f"baseline (codec + file.write): {base:.3f} s  ({base / args.seconds:.3f} s per logical s)"
    )
    print(
        f"LogWriter ({st['records']} records, {size / 1e6:.1f} MB): {dt:.3f} s "
        f"({dt / args.seconds:.3f} s per logical s) = {dt / base:.2f}x baseline; "
        f"dropped {st['dropped']}, max queue {st['max_queue_depth']}, "
        f"backpressure waits {st['backpressure_waits']}, flushes {st['flushes']}"
    )
    rt, nread = read(path)
    print(
        f"read back: {nread} records in {rt:.3f} s = {nread / rt:.0f} records/s, "
        f"{args.seconds / rt:.1f}x real time"
    )
    if args.live > 0:
        lat = live(list(load(args.live)), os.path.join(tmp, "live.mcap"), args.compression)
        for flow, xs in lat.items():
            print(
                f"live {flow:10s} call latency: p50 {pct(xs, 0.5):7.1f} us  "
                f"p99 {pct(xs, 0.99):7.1f} us  max {max(xs) * 1e6:8.1f} us  "
                f"(mean {statistics.fmean(xs) * 1e6:.1f} us, n={len(xs)})"
            )


if __name__ == "__main__":
    main()
