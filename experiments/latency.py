"""Latency vs payload: a producer -> consumer pair on every backend, 8 B .. 64 MB.

    python experiments/latency.py [--quick] --out DIR [--backends trio,process,...] [--rounds R]

writes DIR/latency.csv (``backend,payload_bytes,p50_us,p99_us,trials``) and
DIR/latency.png (log-log). Latency is the producer's publish -> the consumer's step
start, both read from ``time.perf_counter_ns`` (one monotonic clock for every process
of this machine). Backends:

  channel      a raw trio memory channel handoff of the same payload (the floor)
  trio         retriever, trio backend; the consumer is triggered by each publish
  process      retriever, trio backend, the consumer a 1 kHz realtime="process" flow:
               it polls (never waits for an input), so its latency includes waiting
               for its next tick, and the payload is copied through shared memory
  dora         retriever on dora-rs (``pipe.run(backend="dora")``), one node per flow
  dora-native  two plain dora-rs Python nodes, the same payloads and dataflow shape

The producer runs at 200 Hz up to 1 MB, 50 Hz up to 16 MB, 20 Hz above, so no edge is
throughput-bound (``process`` above 128 KB: 50, 5 and 2 Hz, as its parent copies every
message into shared memory, slower than that period); ``--hz N`` runs every size and
backend at N Hz (a rate at which a retriever producer's log keeps up with hashing
every large output: docs/experiments.md). A periodic consumer may miss a
message (a newer one arrived first): ``trials`` counts the messages measured. The dora
rows run inside a private network namespace that this command makes
(``experiments/_netns.py``); a backend that is not installed gets a row with no
numbers and 0 trials, never made-up ones.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "benchmarks"))

import _netns  # noqa: E402  (experiments/_netns.py)
import bench_live  # noqa: E402  (benchmarks/bench_live.py: the edge mechanism)

BACKENDS = ("channel", "trio", "process", "dora-native", "dora")
DORA = ("dora", "dora-native")
SIZES = [8, 1 << 10, 1 << 14, 1 << 17, 1 << 20, 4 << 20, 16 << 20, 64 << 20]
QUICK_SIZES = [8, 1 << 10, 1 << 20, 16 << 20, 64 << 20]
COLUMNS = ("backend", "payload_bytes", "p50_us", "p99_us", "trials")
DORA_NATIVE_WARMUP_S = 2.0  # 8 B messages first: dora's shared-memory routes come up
DORA_WARMUP_S = 0.5  # retriever on dora starts its nodes 2 s before t = 0 already


#: ``--hz``: one producer rate for every size and backend, overriding the defaults below
HZ: int | None = None


def rate_hz(size: int, backend: str = "") -> int:
    if HZ is not None:
        return HZ
    if backend == "process" and size > 128 << 10:
        # the parent encodes each message into the child's shared-memory slot (a copy,
        # ~3 ms/MB here): large payloads need a slower producer for it to keep up
        return 50 if size <= 1 << 20 else 5 if size <= 16 << 20 else 2
    return 200 if size <= 1 << 20 else 50 if size <= 16 << 20 else 20


#: ``--trials``: the number of trials per row, overriding the defaults below
TRIALS: int | None = None


def trials(size: int, quick: bool, backend: str = "") -> int:
    if TRIALS is not None:
        return TRIALS
    if quick or (backend == "process" and size > 1 << 20):
        return 30
    return 300 if size <= 1 << 20 else 100


def unavailable(backend: str) -> str | None:
    """Why ``backend`` cannot run here, or None."""
    if backend in DORA:
        try:
            import dora  # noqa: F401
        except ImportError:
            return "dora-rs is not installed (pip install 'retriever[dora]')"
        why = _netns.available()
        if why is not None:
            return why
    if backend == "dora":
        from retriever._backends import _all

        if "dora" not in _all():
            return "retriever has no dora backend in this build"
    return None


def measure(backend: str, size: int, n: int) -> list[float]:
    hz = rate_hz(size, backend)
    if backend == "channel":
        return bench_live.channel_latency(size, n, hz=hz)
    if backend == "trio":
        return bench_live.edge_latency(size, n, backend="trio", hz=hz)
    if backend == "process":
        return bench_live.edge_latency(size, n, backend="trio", hz=hz, mode="process")
    if backend == "dora":  # an 8 B warm-up too
        warm = round(DORA_WARMUP_S * hz)
        return bench_live.edge_latency(size, n, backend="dora", hz=hz, warm=warm)
    if backend == "dora-native":
        return dora_native(size, n, hz)
    raise ValueError(f"unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")


DATAFLOW = """\
nodes:
  - id: producer
    path: {node}
    args: producer
    inputs:
      tick: dora/timer/millis/{period_ms}
    outputs: [out]
    shared_memory_pool_size: {pool}
  - id: consumer
    path: {node}
    args: consumer
    inputs:
      payload: producer/out
"""


def dora_native(size: int, n: int, hz: int) -> list[float]:
    """Two plain dora nodes (experiments/_dora_native.py) under ``dora run``; must be
    called inside a private network namespace."""
    warm = round(DORA_NATIVE_WARMUP_S * hz)
    with tempfile.TemporaryDirectory(prefix="dora-native-") as tmp:
        df = Path(tmp) / "dataflow.yml"
        # the producer's shared-memory pool holds a few payloads in flight
        pool = f"{max(64, 4 * (size >> 20) + 64)}MB"
        df.write_text(
            DATAFLOW.format(node=HERE / "_dora_native.py", period_ms=1000 // hz, pool=pool)
        )
        out = Path(tmp) / "lat.txt"
        env = {
            **os.environ,
            "SIZE": str(size),
            "N": str(n + bench_live.WARMUP),
            "WARM": str(warm),
            "LAT_OUT": str(out),
            "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        }
        dora = Path(sys.executable).parent / "dora"
        cmd = [str(dora if dora.exists() else "dora"), "run", str(df), "--exit-when-nodes-finish"]
        budget = 60 + (warm + n) / hz * 3
        done = subprocess.run(cmd, env=env, cwd=tmp, capture_output=True, text=True, timeout=budget)
        if done.returncode != 0 or not out.exists():
            tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
            raise RuntimeError(f"dora-native at {size} B failed: {' | '.join(tail)}")
        lat = [int(x) / 1e3 for x in out.read_text().split()]
    return lat[bench_live.WARMUP :]


def row(backend: str, size: int, lat: list[float]) -> dict[str, object]:
    if not lat:
        return {"backend": backend, "payload_bytes": size, "p50_us": "", "p99_us": "",
                "trials": 0}  # fmt: skip
    p50, p99 = np.percentile(lat, [50, 99])
    return {"backend": backend, "payload_bytes": size, "p50_us": round(float(p50), 1),
            "p99_us": round(float(p99), 1), "trials": len(lat)}  # fmt: skip


def run_backends(
    backends: list[str], sizes: list[int], quick: bool, rounds: int = 1
) -> list[dict[str, object]]:
    """Every backend at every size, size by size (the backends of one size measured
    back to back, under the same machine load), ``rounds`` times over; a row pools
    its rounds' samples."""
    rows = []
    ready = []
    for b in backends:
        why = unavailable(b)
        if why is not None:
            print(f"{b}: unavailable ({why}); its rows have no numbers", flush=True)
            rows += [row(b, s, []) for s in sizes]
        else:
            ready.append(b)
    for s in sizes:
        lats: dict[str, list[float]] = {b: [] for b in ready}
        failed: set[str] = set()
        for k in range(rounds):
            for b in ready:
                if b in failed:
                    continue
                try:
                    lat = measure(b, s, trials(s, quick, b))
                except Exception as e:  # a failed row is reported as such, never left out
                    why = " ".join(str(e).split())[:400]
                    print(f"{b:>12} {fmt(s):>7} FAILED: {type(e).__name__}: {why}", flush=True)
                    failed.add(b)
                    lats[b] = []
                    continue
                lats[b] += lat
                r = row(b, s, lat)
                tag = f" (round {k + 1}/{rounds})" if rounds > 1 else ""
                print(f"{b:>12} {fmt(s):>7} p50 {r['p50_us']:>9} us  p99 {r['p99_us']:>9} us  "
                      f"n={r['trials']}{tag}", flush=True)  # fmt: skip
        rows += [row(b, s, lats[b]) for b in ready]
    return rows


def isolated(
    backends: list[str], sizes: list[int], quick: bool, rounds: int = 1
) -> list[dict[str, object]]:
    """The dora rows: this command again, inside a private network namespace."""
    with tempfile.TemporaryDirectory(prefix="latency-netns-") as tmp:
        argv = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--out",
            tmp,
            "--inside",
            "--backends",
            ",".join(backends),
            "--sizes",
            ",".join(map(str, sizes)),
        ]
        argv += ["--quick"] if quick else []  # fmt: skip
        argv += [] if TRIALS is None else ["--trials", str(TRIALS)]
        argv += ["--rounds", str(rounds)]
        argv += [] if HZ is None else ["--hz", str(HZ)]
        budget = (
            300
            + sum(trials(s, quick) / rate_hz(s) * 6 + 30 for s in sizes) * len(backends) * rounds
        )
        done = _netns.run_isolated(argv, timeout=budget)
        sys.stdout.write(done.stdout)
        if done.returncode != 0:
            raise RuntimeError(
                f"the dora rows failed (exit {done.returncode}): "
                + " | ".join(done.stderr.strip().splitlines()[-5:])
            )
        return read_csv(Path(tmp) / "latency.csv")


def read_csv(path: Path) -> list[dict[str, object]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_csv(path: Path, rows: list[dict[str, object]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)


def fmt(n: int) -> str:
    return bench_live.fmt_size(n)


def plot(path: Path, rows: list[dict[str, object]], quick: bool) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    style = {"channel": ("k", ":o"), "trio": ("C0", "-s"), "process": ("C1", "-^"),
             "dora": ("C2", "-D"), "dora-native": ("C3", "--v")}  # fmt: skip
    for b in BACKENDS:
        rs = [r for r in rows if r["backend"] == b]
        pts = [(int(r["payload_bytes"]), float(r["p50_us"])) for r in rs if r["p50_us"] != ""]
        if not rs:
            continue
        if not pts:
            ax.plot([], [], style[b][1], color=style[b][0], label=f"{b}: unavailable")
            continue
        xs, ys = zip(*pts, strict=True)
        p99 = [float(r["p99_us"]) for r in rs if r["p99_us"] != ""]
        ax.loglog(xs, ys, style[b][1], color=style[b][0], label=f"{b} (p50)")
        ax.fill_between(xs, ys, p99, color=style[b][0], alpha=0.08, linewidth=0)
    ax.set_xlabel("payload (bytes)")
    ax.set_ylabel("publish -> consumer step start (us)")
    rate = f", all at {HZ} Hz" if HZ is not None else ""
    ax.set_title(f"latency vs payload{' (--quick)' if quick else ''}{rate}; band: p50..p99")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def summary(rows: list[dict[str, object]]) -> None:
    by = {(r["backend"], int(r["payload_bytes"])): r for r in rows}
    sizes = sorted({int(r["payload_bytes"]) for r in rows})
    print(f"\n{'payload':>8} " + " ".join(f"{b:>12}" for b in BACKENDS) + "  dora/native")
    for s in sizes:
        cells = []
        for b in BACKENDS:
            r = by.get((b, s))
            cells.append(f"{r['p50_us']:>12}" if r and r["p50_us"] != "" else f"{'-':>12}")
        d, n = by.get(("dora", s)), by.get(("dora-native", s))
        ratio = (
            f"{float(d['p50_us']) / float(n['p50_us']):.2f}"
            if d and n and d["p50_us"] != "" and n["p50_us"] != ""
            else "-"
        )
        print(f"{fmt(s):>8} " + " ".join(cells) + f"  {ratio:>11}")
    print("p50 in us;", platform.machine(), f"{os.cpu_count()} cores")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--quick", action="store_true", help="5 sizes, 30 trials each")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--trials", type=int, help="trials per size (default 300/100; quick 30)")
    ap.add_argument("--hz", type=int, help="one producer rate (Hz) for every size and backend")
    ap.add_argument(
        "--rounds", type=int, default=1,
        help="measure every size this many times, the backends alternating (pooled)",
    )  # fmt: skip
    ap.add_argument("--sizes", help=argparse.SUPPRESS)  # the isolated child's sizes
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    backends = _netns.backend_list(ap, args.backends, BACKENDS)
    if args.trials is not None and args.trials < 1:
        ap.error(f"--trials must be >= 1, got {args.trials}")
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    if args.hz is not None and not 1 <= args.hz <= 1000:
        ap.error(f"--hz must be in 1..1000, got {args.hz}")
    global TRIALS, HZ
    TRIALS, HZ = args.trials, args.hz
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else (
        QUICK_SIZES if args.quick else SIZES)  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    if args.inside:  # already in the private namespace: run everything asked
        write_csv(args.out / "latency.csv", run_backends(backends, sizes, args.quick, args.rounds))
        return
    local = [b for b in backends if b not in DORA]
    remote = [b for b in backends if b in DORA]
    rows = run_backends(local, sizes, args.quick, args.rounds)
    if remote:
        ready = [b for b in remote if unavailable(b) is None]
        rows += run_backends([b for b in remote if b not in ready], sizes, args.quick)
        if ready:
            try:
                rows += isolated(ready, sizes, args.quick, args.rounds)
            except (RuntimeError, subprocess.TimeoutExpired) as e:
                print(f"the isolated dora rows failed: {e}", flush=True)
                rows += [row(b, s, []) for b in ready for s in sizes]
    order = {b: i for i, b in enumerate(BACKENDS)}
    rows.sort(key=lambda r: (order[str(r["backend"])], int(r["payload_bytes"])))
    write_csv(args.out / "latency.csv", rows)
    plot(args.out / "latency.png", rows, args.quick)
    summary(rows)
    print(f"wrote {args.out / 'latency.csv'} and {args.out / 'latency.png'}")


if __name__ == "__main__":
    main()
