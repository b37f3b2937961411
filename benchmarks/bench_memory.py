"""Memory of a long run of the canonical agent, by ``run(keep=...)`` (docs/design.md §7.7).

    python benchmarks/bench_memory.py [--minutes 10] [--no-log]
    python benchmarks/bench_memory.py --read LOG [LOG ...]
    python benchmarks/bench_memory.py --backend dora [--minutes 10]

Each measurement is a fresh subprocess (peak RSS of the whole run, ``ru_maxrss``): the
canonical agent of ``deploy/agents/canonical.py`` on the sim backend for ``--minutes``
of sim time and a tenth of that (at least 2 min: a ``keep="none"`` run compacts every
10 000 records, 41 s of this agent), with ``keep="all"`` and ``keep="none"``, writing a log
in a temporary directory unless ``--no-log``. The growth between the two lengths,
scaled to an hour, is the memory per hour of sim time. Then both ``none`` logs are read
back, each step in a fresh subprocess: ``retriever.log.open`` alone, open and reading
every step record and message value (what ``RunResult.steps()`` of a ``keep="none"`` run
does), and ``retriever.replay`` (0 divergences expected; the most recomputed outputs it
held at once is printed). Peak RSS should not grow with the log (docs/replay.md,
"Memory"). ``--log-dir DIR`` keeps the logs there (``none3600.mcap`` after
``--minutes 60``); ``--read`` measures those three on logs already written (the
canonical agent's).

``--backend dora`` runs the agent live on dora instead (in a private network namespace,
docs/dora.md; ``--minutes`` of wall time, and the shorter run as above), and reports
each node's peak RSS and its growth per hour (docs/dora.md, "Memory").
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

_CHILD = """
import json, resource, sys, time
from retriever import replay
from retriever._program import load_module

canonical = load_module("deploy/agents/canonical.py")
what, until, keep, log = sys.argv[1], float(sys.argv[2]), sys.argv[3], sys.argv[4] or None
backend = sys.argv[5]
t0 = time.perf_counter()
if what == "run":
    res = canonical.build().run(
        backend=backend, until=until, keep=keep, log=log, events=[(12.5, "teleop_event")]
    )
    out = {"steps": sum(c["steps"] for c in res.counts.values())}
    if backend == "dora":
        out["nodes"] = {n: s.get("max_rss_mb") for n, s in sorted(res.stats["nodes"].items())}
        out["compact_ms"] = {n: s.get("compact_ms_max") for n, s in res.stats["nodes"].items()}
elif what == "open":
    import retriever.log as rlog
    out = {"steps": rlog.open(log).step_count()}
elif what == "read":
    import retriever.log as rlog
    r = rlog.open(log)
    out = {"steps": sum(1 for _ in r.steps()), "messages": sum(1 for _ in r.messages())}
else:
    rep = replay(log, canonical.build())
    out = {"steps": rep.steps, "divergences": len(rep.divergences), "held": rep.held_peak}
out["s"] = time.perf_counter() - t0
out["rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""


def child(what: str, until: float, keep: str, log: str, backend: str = "sim") -> dict[str, Any]:
    argv = [sys.executable, "-c", _CHILD, what, str(until), keep, log, backend]
    if backend == "dora":  # dora scouts by multicast: only in a namespace of its own
        sys.path.insert(0, str(ROOT / "experiments"))
        import _netns  # experiments/_netns.py

        os.chdir(ROOT)
        p = _netns.run_isolated(argv, timeout=3 * until + 300)
    else:
        p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=False)
    if p.returncode != 0:
        raise SystemExit(f"bench_memory: the {what} child failed:\n{p.stderr[-4000:]}")
    out: dict[str, Any] = json.loads(p.stdout.strip().splitlines()[-1])
    return out


def dora_nodes(short_s: float, long_s: float, d: str) -> None:
    """Each dora node's peak RSS in a short and a long live run, and the growth."""
    print("canonical agent, dora backend (live: run s = wall s), with a log")
    runs = []
    for until in (short_s, long_s):
        r = child("run", until, "none", os.path.join(d, f"dora{until:g}.mcap"), "dora")
        runs.append(r)
        print(f"  {until:g} s: {r['steps']:.0f} steps in {r['s']:.1f} s", flush=True)
    print(f"{'node':22} {'peak MB':>8} {'peak MB':>8}   MB/hour  longest compaction (ms)")
    print(f"{'':22} {short_s:>7g}s {long_s:>7g}s")
    for n in runs[1]["nodes"]:
        a, b = runs[0]["nodes"].get(n), runs[1]["nodes"][n]
        if a is None or b is None:
            print(f"{n:22} {a!s:>8} {b!s:>8}   (no status: the node died)")
            continue
        slope = (b - a) / (long_s - short_s) * 3600
        print(f"{n:22} {a:>8.1f} {b:>8.1f} {slope:9.1f}  {runs[1]['compact_ms'].get(n)}")
    a, b = runs[0]["rss_mb"], runs[1]["rss_mb"]
    print(f"{'(the launcher)':22} {a:>8.1f} {b:>8.1f} {(b - a) / (long_s - short_s) * 3600:9.1f}")


def read_back(logs: list[str]) -> None:
    """Peak RSS of open, read-back and replay of each log, each in a fresh process."""
    print(f"{'log':28} {'MB':>7} {'what':7} {'records':>9} {'s':>7} {'peak MB':>8}")
    for log in logs:
        size = os.path.getsize(log) / 1e6
        for what in ("open", "read", "replay"):
            r = child(what, 0.0, "", log)
            n = r["steps"] + r.get("messages", 0)
            extra = ""
            if what == "replay":
                extra = f"  {r['divergences']:.0f} divergences, held at most {r['held']:.0f}"
            print(
                f"{os.path.basename(log):28} {size:7.1f} {what:7} {n:>9.0f} {r['s']:>7.1f} "
                f"{r['rss_mb']:>8.1f}{extra}"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="the longer run (sim time)")
    ap.add_argument("--no-log", action="store_true", help="run without writing a log")
    ap.add_argument("--read", nargs="+", metavar="LOG", help="only read back these logs")
    ap.add_argument("--log-dir", help="write the logs here and keep them")
    ap.add_argument("--backend", choices=("sim", "dora"), default="sim", help="(default sim)")
    args = ap.parse_args()
    if args.read:
        read_back(args.read)
        return
    if args.minutes <= 0:
        ap.error(f"--minutes must be > 0, got {args.minutes}")
    long_s = args.minutes * 60
    # the shorter run: long enough that a keep="none" run compacts several times
    short_s = min(max(long_s / 10, 120.0), long_s / 2)
    with tempfile.TemporaryDirectory() as tmp:
        d = os.path.abspath(args.log_dir or tmp)
        os.makedirs(d, exist_ok=True)
        if args.backend == "dora":
            dora_nodes(short_s, long_s, d)
            return
        print(f"canonical agent, sim backend, {'no log' if args.no_log else 'with a log'}")
        print(f"{'keep':6} {'sim s':>7} {'steps':>8} {'run s':>7} {'peak MB':>8}   MB/hour")
        for keep in ("all", "none"):
            peaks = []
            for until in (short_s, long_s):
                log = "" if args.no_log else os.path.join(d, f"{keep}{until:g}.mcap")
                r = child("run", until, keep, log)
                peaks.append(r["rss_mb"])
                slope = ""
                if len(peaks) == 2:
                    slope = f"{(peaks[1] - peaks[0]) / (long_s - short_s) * 3600:9.1f}"
                print(
                    f"{keep:6} {until:>7g} {r['steps']:>8.0f} {r['s']:>7.1f} "
                    f"{r['rss_mb']:>8.1f} {slope}"
                )
        if not args.no_log:
            print("read back (fresh process each):")
            read_back([os.path.join(d, f"none{until:g}.mcap") for until in (short_s, long_s)])


if __name__ == "__main__":
    main()
