"""Live (trio backend) benchmarks, docs/design.md §9:

    python benchmarks/bench_live.py [--part all|edge|rt] [--png live_latency.png] [--cycles 15000]

1. Edge latency, producer publish -> consumer step start, zero-copy payloads 8 B ... 64 MB,
   against a raw trio memory channel handoff of the same payload, in the same run.
   Target: p50 <= 1.5x the channel and flat across sizes.
2. A realtime controller at 1 kHz: p50/p99/max lateness and missed periods, idle vs.
   while a canonical-like graph runs with a 20 ms pure-Python policy step, thread mode
   vs process mode side by side.
   Target: p99 <= 50 us, 0 missed. A "floor" row runs a bare Python SCHED_FIFO loop
   with the same sleep + spin, no retriever code: what the machine itself can do.

Benchmark flows read the OS clock to measure; that is what a benchmark is for (flows in
programs must not).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from retriever import ActionChunk, ActionChunking, Flow, Latest, Pipeline, Rate, Source, Trigger

SIZES = [8, 1 << 10, 1 << 16, 1 << 20, 16 << 20, 64 << 20]


# -- 1. edge latency ---------------------------------------------------------------------
# The mechanism is shared with experiments/latency.py: the producer's publish time
# travels with the payload (its output "t"), and the consumer outputs it with its own
# step start, so it measures flows that run in another process (realtime="process",
# dora nodes) too; both are read from time.perf_counter_ns, one monotonic clock for
# every process on this machine. The producer is a Flow without inputs, not a Source,
# so that its outputs can be logged as IDs only (``log="ids"``: a dora run always logs,
# and 64 MB payloads are not worth writing).
WARMUP = 5  # messages dropped at the start of each run


class Producer(Flow):
    """Publishes the payload (8 B during the first ``warm`` ticks) and its publish time."""

    outputs = ("out", "t")
    emits = ("sent",)

    def __init__(self, size: int, warm: int = WARMUP) -> None:
        self.size, self.warm = size, warm

    def reset(self) -> None:
        self.payload = np.zeros(self.size // 8 or 1, dtype=np.float64)
        self.small = np.zeros(1, dtype=np.float64)

    def step(self, inp: Any) -> dict[str, Any]:
        self.emit("sent")
        # the same buffer each time: zero-copy, read-only to consumers
        out = self.small if self.tick < self.warm else self.payload
        return {"out": out, "t": time.perf_counter_ns()}


class Consumer(Flow):
    def step(self, inp: Any) -> np.ndarray | None:
        t = time.perf_counter_ns()
        if inp.t is None:
            return None
        return np.array([inp.t, t], dtype=np.int64)  # publish time, step start


class ProcessConsumer(Consumer):
    """A realtime-process consumer: periodic (it never waits for an input), so it sees
    a message at its first tick after the publish."""

    realtime: Any = "process"
    max_missed = 1_000_000  # measure, do not fault

    def __init__(self, slot_bytes: int) -> None:
        self.slot_bytes = slot_bytes


#: the process consumer's rate (Hz): it polls, so its latency includes waiting for a tick
PROCESS_HZ = 1000


def edge_pipeline(
    size: int, hz: float, mode: str = "trigger", warm: int = WARMUP
) -> tuple[Pipeline, str, str]:
    """A producer -> consumer pair: the producer at ``hz``; the consumer triggered by
    each publish (``mode="trigger"``) or a 1 kHz realtime process (``"process"``).
    Returns the pipeline and the two flow names."""
    prod = Producer(size, warm, name="producer", log="ids") @ Rate(hz=hz)
    if mode == "process":
        cons: Flow = ProcessConsumer(size + 4096, name="consumer") @ Rate(hz=PROCESS_HZ)
    elif mode == "trigger":
        cons = Consumer(name="consumer") @ Trigger("sent")
    else:
        raise ValueError(f"edge_pipeline: mode must be 'trigger' or 'process', not {mode!r}")
    with Pipeline("edge") as pipe:
        prod.then(cons, sync=Latest(), port="payload")
        prod["t"].then(cons, sync=Latest(), port="t")
    return pipe, prod.name, cons.name


def edge_samples(res: Any, cons: str = "consumer", warm: int = WARMUP) -> list[float]:
    """Latencies (us) publish -> consumer step start from a run of
    :func:`edge_pipeline`: each message counted once, at the first consumer step that
    consumed it; the first ``warm`` messages dropped."""
    stamps = {m.id: m.value for m in res.messages(f"{cons}.out")}
    seen: set[str] = set()
    out: list[tuple[int, float]] = []
    broken: list[int] = []
    for r in res.steps(cons):
        ids = r.consumed.get("payload") or []
        if r.skipped is not None or not ids or not r.outputs or ids[0] in seen:
            continue
        seen.add(ids[0])
        seq = int(ids[0].rpartition("#")[2])
        t_ids = r.consumed.get("t") or [""]
        if int(t_ids[0].rpartition("#")[2] or -1) != seq:
            # "out" and "t" of one step share a tag: a snapshot holds both or neither
            broken.append(r.tick)
            continue
        sent, start = (int(x) for x in stamps[r.outputs[0]])
        out.append((seq, (start - sent) / 1e3))
    if broken:
        print(
            f"  {len(broken)} consumer steps saw a payload without its publish time "
            f"(ticks {broken[:5]}...): not counted",
            flush=True,
        )
    return [lat for seq, lat in sorted(out) if seq >= warm]


def edge_latency(
    size: int,
    n: int,
    backend: str = "trio",
    hz: float = 200,
    mode: str = "trigger",
    warm: int = WARMUP,
) -> list[float]:
    """``n`` latencies (us) of ``size`` B messages at ``hz``, after ``warm`` 8 B ones
    and ``WARMUP`` of ``size`` B (not counted, as every baseline here drops its first
    ``WARMUP``: the first large messages of a run map fresh shared memory)."""
    pipe, _prod, cons = edge_pipeline(size, hz, mode, warm)
    res = pipe.run(backend=backend, until=(n + warm + WARMUP) / hz)
    return edge_samples(res, cons, warm + WARMUP)


def channel_latency(size: int, n: int, hz: float = 200) -> list[float]:
    """The baseline: a raw trio memory channel handoff of the same payload."""
    import trio

    payload = np.zeros(size // 8 or 1, dtype=np.float64)
    out: list[float] = []

    async def main() -> None:
        send, recv = trio.open_memory_channel[Any](1)

        async def consumer() -> None:
            async for t0, _p in recv:
                out.append((time.perf_counter_ns() - t0) / 1e3)

        async with trio.open_nursery() as nursery:
            nursery.start_soon(consumer)
            for _ in range(n + WARMUP):
                await trio.sleep(1 / hz)
                await send.send((time.perf_counter_ns(), payload))
            await send.aclose()

    trio.run(main)
    return out[WARMUP:]


# -- 2. realtime controller ----------------------------------------------------------------
class Ctrl(Flow):
    realtime: Any = True
    max_missed = 1_000_000  # measure, do not fault

    def step(self, inp: Any) -> float:
        w = inp[0] if len(inp) else None
        return 0.0 if w is None or w.underrun else float(w.at(self.now)[0])


class CtrlProcess(Ctrl):
    realtime = "process"


class Cam(Source):
    def step(self, inp: Any) -> np.ndarray:
        return np.zeros((480, 640, 3), np.uint8)


class SlowPolicy(Flow):
    """A 20 ms pure-Python policy step at 2 Hz (runs on a worker thread)."""

    blocking = True

    def step(self, inp: Any) -> ActionChunk:
        t_end = time.perf_counter() + 0.02
        x = 0
        while time.perf_counter() < t_end:
            x += 1
        return ActionChunk(t0=self.now, dt=0.01, actions=np.zeros((100, 6)))


class Busy(Flow):
    def step(self, inp: Any) -> int:
        return sum(i * i for i in range(2000))


def controller_lateness(mode: str, loaded: bool, cycles: int) -> tuple[np.ndarray, int]:
    """Lateness of each controller step's start (wall) against its deadline, us."""
    cls = CtrlProcess if mode == "process" else Ctrl
    ctrl = cls(name="ctrl") @ Rate(hz=1000)
    with Pipeline("rt") as pipe:
        if loaded:
            cam = Cam() @ Rate(hz=30)
            pol = SlowPolicy(name="policy") @ Rate(hz=2, latency=0.1)
            cam.then(pol, sync=Latest())
            pol.then(ctrl, sync=ActionChunking(horizon_ms=50))
            cam.then(Busy() @ Rate(hz=10), sync=Latest())
        else:
            pipe.add(ctrl)
    res = pipe.run(backend="trio", until=cycles / 1000)
    origin = min(r.wall_start for r in res.steps())
    lat = np.array([(r.wall_start - origin) / 1e3 - r.tag[0] / 1e3 for r in res.steps("ctrl")])
    lat -= min(0.0, float(lat.min()))  # the origin is the earliest step start
    missed = int(np.sum(lat > 1000))
    return lat, missed


_FLOOR = """
import gc, os, sys, time
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(11))
except OSError:
    pass
gc.freeze()
n, spin = int(sys.argv[1]), int(sys.argv[2])
mono = time.monotonic_ns
t0 = mono() + 10_000_000
lat = []
for k in range(n):
    d = t0 + k * 1_000_000
    while (left := d - mono() - spin) > 0:
        time.sleep(left / 1e9)
    while mono() < d:
        pass
    lat.append(mono() - d)
    sum(range(200))
sys.stdout.write(" ".join(map(str, lat)))
"""


def floor_lateness(cycles: int, spin_us: int) -> tuple[np.ndarray, int]:
    """The machine's own floor: a bare Python SCHED_FIFO loop in a process of its own,
    sleeping to absolute 1 ms deadlines with the same spin as process mode (no
    retriever code at all)."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _FLOOR, str(cycles), str(spin_us * 1000)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    lat = np.array([int(x) for x in out.split()]) / 1e3
    return lat, int(np.sum(lat > 1000))


def steal_ms() -> float:
    """CPU time stolen from this VM by the hypervisor so far, all cores (ms)."""
    import os

    with open("/proc/stat") as f:
        fields = f.readline().split()
    return int(fields[8]) * 1000 / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def fmt_size(n: int) -> str:
    for unit, f in (("MB", 1 << 20), ("KB", 1 << 10)):
        if n >= f:
            return f"{n // f} {unit}"
    return f"{n} B"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--png", default="live_latency.png")
    ap.add_argument("--samples", type=int, default=300, help="messages per payload size")
    ap.add_argument("--cycles", type=int, default=15000, help="controller cycles per case")
    ap.add_argument("--part", choices=("all", "edge", "rt"), default="all")
    args = ap.parse_args()
    if args.part in ("all", "edge"):
        edge_part(args)
    if args.part in ("all", "rt"):
        rt_part(args)


def edge_part(args: argparse.Namespace) -> None:
    print("1. edge latency, publish -> consumer step start (us)")
    print(f"{'payload':>8} {'chan p50':>9} {'edge p50':>9} {'edge p99':>9} {'ratio':>6}")
    rows = []
    for size in SIZES:
        ch = channel_latency(size, args.samples)
        ed = edge_latency(size, args.samples)
        c50, e50 = statistics.median(ch), statistics.median(ed)
        rows.append((size, c50, e50))
        e99 = float(np.percentile(ed, 99))
        print(f"{fmt_size(size):>8} {c50:>9.1f} {e50:>9.1f} {e99:>9.1f} {e50 / c50:>6.2f}")
    flat = rows[-1][2] / rows[0][2]
    print(
        f"64 MB / 8 B edge p50 = {flat:.2f} (target <= 1.2); "
        f"worst ratio to channel = {max(e / c for _, c, e in rows):.2f} (target <= 1.5)"
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    xs = [r[0] for r in rows]
    ax.loglog(xs, [r[1] for r in rows], "o-", label="trio memory channel")
    ax.loglog(xs, [r[2] for r in rows], "s-", label="retriever edge (trio backend)")
    ax.set_xlabel("payload (bytes)")
    ax.set_ylabel("p50 latency (us)")
    ax.set_ylim(1, 10_000)  # decades on both axes: flat means flat
    ax.set_title("publish -> consumer step start, zero-copy")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.png, dpi=120)
    print(f"wrote {args.png}")


def rt_part(args: argparse.Namespace) -> None:
    print(f"\n2. realtime controller at 1 kHz, {args.cycles} cycles: step-start lateness (us)")
    print(
        f"{'mode':>8} {'case':>22} {'p50':>8} {'p99':>8} {'max':>9} {'missed':>7} {'steal ms':>9}"
    )
    from retriever._rtproc import DEFAULT_SPIN_US

    cases: list[tuple[str, str, Any]] = [
        ("floor", "bare FIFO loop", lambda: floor_lateness(args.cycles, DEFAULT_SPIN_US))
    ]
    for mode in ("thread", "process"):
        for loaded in (False, True):
            name = "canonical + 20 ms step" if loaded else "idle"
            cases.append(
                (mode, name, lambda m=mode, ld=loaded: controller_lateness(m, ld, args.cycles))
            )
    for mode, name, run in cases:
        s0 = steal_ms()
        lat, missed = run()
        stolen = steal_ms() - s0
        p50, p99, mx = np.percentile(lat, [50, 99, 100])
        print(f"{mode:>8} {name:>22} {p50:>8.1f} {p99:>8.1f} {mx:>9.1f} {missed:>7} {stolen:>9.0f}")
    print(
        "floor: no retriever code, the same sleep + spin as process mode — the periods this "
        "machine itself misses. steal: CPU time the hypervisor took from this VM during the "
        "case (/proc/stat), all cores"
    )


if __name__ == "__main__":
    main()
