"""Sim backend throughput vs a plain heap dispatcher (docs/design.md §9).

    python benchmarks/bench_sim.py [--seconds 20] [--repeat 5]
    python benchmarks/bench_sim.py --only sim+mcap --seconds 4 --repeat 1   # one run

All run the same 6-flow multi-rate graph (2 inputs per flow, cheap steps) in the same
process, interleaved, after a 1 s warm-up run of each; each repeat's ratio is taken to
the baseline run just before it and the median ratio is reported. The baseline is
the simplest correct-looking dispatcher one would write: a heap of (time, flow), the
newest value of each input, one tuple step record per step. Targets: sim >= 0.5x
baseline steps/s with full step records in memory, and >= 0.25x while writing an MCAP
log (``log="run.mcap"`` in a temporary directory; the timing includes closing the log,
and the log writer's thread shares the CPU with the run). The targets are on wall
time; the ``cpu`` ratios beside them (process CPU time: every thread of this process,
the log writer's included) are what to read on a shared, loaded machine, where wall
time also counts the time other processes held the CPU.

Instructions per step, which a loaded machine does not change (docs/log-format.md
quotes them): run one configuration under callgrind for two lengths and divide the
difference by the difference in steps (1880 per simulated second), e.g.

    PYTHONHASHSEED=0 setarch -R valgrind --tool=callgrind --separate-threads=yes \
        python benchmarks/bench_sim.py --only sim+mcap --seconds 4 --repeat 1

and the same with ``--seconds 1``; ``--separate-threads=yes`` splits the run's
thread from the log writer's.
"""

from __future__ import annotations

import argparse
import gc
import heapq
import os
import statistics
import tempfile
import time
from typing import Any

from retriever import Flow, Latest, Pipeline, Rate

RATES = (1000, 500, 200, 100, 50, 30)
# each flow reads two others (a ring plus a chord)
INPUTS = {i: ((i + 1) % 6, (i + 3) % 6) for i in range(6)}


class Node(Flow):
    def step(self, inp: Any) -> int:
        a, b = inp
        return ((a or 0) + (b or 0) + 1) % 1_000_003


def build() -> Pipeline:
    nodes = [Node(name=f"n{i}") @ Rate(hz=hz) for i, hz in enumerate(RATES)]
    with Pipeline("bench") as pipe:
        for i, (a, b) in INPUTS.items():
            nodes[a].then(nodes[i], sync=Latest())
            nodes[b].then(nodes[i], sync=Latest())
    return pipe


def baseline(seconds: float) -> tuple[int, float, float]:
    """Plain heap dispatcher with a tuple step record."""
    until = round(seconds * 1e9)
    latest: list[int | None] = [None] * 6
    ticks = [0] * 6
    heap = [(0, i) for i in range(6)]
    heapq.heapify(heap)
    records: list[tuple[Any, ...]] = []
    append = records.append

    def step(a: int | None, b: int | None) -> int:
        return ((a or 0) + (b or 0) + 1) % 1_000_003

    c0, t0 = time.process_time(), time.perf_counter()
    while heap:
        t, i = heapq.heappop(heap)
        if t >= until:
            break
        a, b = INPUTS[i]
        out = step(latest[a], latest[b])
        k = ticks[i]
        append((i, k, t, a, b, out))
        latest[i] = out
        ticks[i] = k + 1
        heapq.heappush(heap, ((k + 1) * 1_000_000_000 // RATES[i], i))
    return len(records), time.perf_counter() - t0, time.process_time() - c0


def sim(seconds: float) -> tuple[int, float, float]:
    pipe = build()
    c0, t0 = time.process_time(), time.perf_counter()
    res = pipe.run(until=seconds)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    return sum(c["steps"] for c in res.counts.values()), dt, dc


def sim_log(seconds: float) -> tuple[int, float, float]:
    pipe = build()
    with tempfile.TemporaryDirectory() as d:
        c0, t0 = time.process_time(), time.perf_counter()
        res = pipe.run(until=seconds, log=os.path.join(d, "run.mcap"))
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
    return sum(c["steps"] for c in res.counts.values()), dt, dc


RUNS = (("baseline", baseline), ("sim", sim), ("sim+mcap", sim_log))
TARGETS = {"sim": 0.5, "sim+mcap": 0.25}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="sim time per run")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument(
        "--only", choices=[name for name, _ in RUNS], help="run one configuration (callgrind)"
    )
    args = ap.parse_args()
    if args.only is not None:
        fn = dict(RUNS)[args.only]
        for _ in range(args.repeat):
            n, dt, dc = fn(args.seconds)
            print(f"{args.only}: {n} steps, {dt * 1e3:.1f} ms wall, {dc * 1e3:.1f} ms cpu")
        return
    for _, fn in RUNS:  # warm up: imports, code paths, the allocator's arenas
        fn(min(args.seconds, 1.0))
    rate: dict[str, list[float]] = {name: [] for name, _ in RUNS}
    rate_cpu: dict[str, list[float]] = {name: [] for name, _ in RUNS}
    steps: dict[str, int] = {}
    for _ in range(args.repeat):
        for name, fn in RUNS:
            gc.collect()
            n, dt, dc = fn(args.seconds)
            steps[name] = n
            rate[name].append(n / dt)
            rate_cpu[name].append(n / max(dc, 1e-9))
    print(f"graph: 6 flows at {RATES} Hz, 2 Latest inputs each, {args.seconds:g} s sim time")
    print(f"{'':10} {'steps':>8} {'steps/s':>12} {'us/step':>8}   (median of {args.repeat} runs)")
    for name, _ in RUNS:
        med = statistics.median(rate[name])
        print(f"{name:10} {steps[name]:>8} {med:>12,.0f} {1e6 / med:>8.2f}")
    for name, target in TARGETS.items():
        # each repeat's ratio to the baseline run just before it (the same machine state),
        # and the median of those: a lucky or unlucky baseline run moves one ratio only
        ratios = [a / b for a, b in zip(rate[name], rate["baseline"], strict=True)]
        cpu = [a / b for a, b in zip(rate_cpu[name], rate_cpu["baseline"], strict=True)]
        ratio = statistics.median(ratios)
        verdict = "PASS" if ratio >= target else "FAIL"
        print(
            f"{name} / baseline = {ratio:.2f}x  (target >= {target}x)  {verdict}  "
            f"(runs {min(ratios):.2f}-{max(ratios):.2f}x; cpu time: {statistics.median(cpu):.2f}x)"
        )


if __name__ == "__main__":
    main()
