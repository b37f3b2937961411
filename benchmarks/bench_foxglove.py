"""The live Foxglove viewer's cost in the publishing thread, and the speed of
``retriever log recover`` and ``retriever log export --format foxglove``.

    python benchmarks/bench_foxglove.py [--seconds 20]

- tap: what a published message costs the thread that publishes it when a
  :class:`retriever.log.LiveViewer` is attached — the engine's tap encoding the value
  (``retriever._codec.encode``, as for realtime-process taps) plus the viewer's queue
  put — for a small dict and a 640x480x3 uint8 frame, with the viewer's thread idle
  (stalled) and busy sending (GIL contention). The server binds 127.0.0.1.
- recover: the canonical agent's sim log of ``--seconds``, cut at 90 % (a crash),
  rewritten by :func:`retriever.log.recover` (salvage scan, write, strict re-read).
- export: the whole log through :func:`retriever.log.export_foxglove`.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from retriever._codec import encode  # noqa: E402
from retriever.log import LiveViewer, export_foxglove, recover  # noqa: E402
from retriever.log import open as open_log  # noqa: E402


def tap_cost() -> None:
    from retriever.log._foxglove import _Tap

    values: list[tuple[str, Any, int]] = [
        ("dict of 2 floats", {"x": 1.0, "y": 2.0}, 5000),
        ("640x480x3 uint8", np.zeros((480, 640, 3), np.uint8), 200),
    ]
    for stalled in (True, False):
        viewer = LiveViewer("127.0.0.1", 0, queue_size=1 << 16)
        release = threading.Event()
        if stalled:
            real = viewer.view.message

            def stall(*args: Any, real: Any = real, release: Any = release) -> None:
                release.wait(60)
                real(*args)

            viewer.view.message = stall  # type: ignore[method-assign]
        tap = _Tap(viewer, "bench.out")
        try:
            for name, value, n in values:
                enc = put = 0.0
                for i in range(n):
                    t0 = time.perf_counter()
                    data = encode(value)
                    t1 = time.perf_counter()
                    tap.write(i, i << 20, i, data)
                    put += time.perf_counter() - t1
                    enc += t1 - t0
                state = "viewer stalled" if stalled else "viewer sending"
                print(
                    f"tap, {state:14s} {name:17s}: encode {enc / n * 1e6:7.1f} us + "
                    f"queue {put / n * 1e6:6.1f} us per message"
                )
        finally:
            release.set()
            viewer.close()


def recover_and_export(seconds: float) -> None:
    from retriever._program import load_program

    with tempfile.TemporaryDirectory() as d:
        log = os.path.join(d, "agent.mcap")
        pipe = load_program(str(ROOT / "deploy/agents/canonical.py") + ":build")
        pipe.run(until=seconds, seed=0, log=log, events=[(2.5, "teleop_event")])
        data = Path(log).read_bytes()
        cut = os.path.join(d, "crashed.mcap")
        Path(cut).write_bytes(data[: int(len(data) * 0.9)])
        t0 = time.perf_counter()
        rec = recover(cut, os.path.join(d, "fixed.mcap"))
        dt = time.perf_counter() - t0
        mb = len(data) * 0.9 / 1e6
        print(
            f"recover: {mb:.1f} MB crashed log ({rec.messages} messages, {rec.steps} step "
            f"records) in {dt:.2f} s: {mb / dt:.1f} MB/s"
        )
        t0 = time.perf_counter()
        counts = export_foxglove(open_log(log), os.path.join(d, "view.mcap"))
        dt = time.perf_counter() - t0
        n = sum(counts.values())
        print(
            f"export --format foxglove: {len(data) / 1e6:.1f} MB log, {n} messages on "
            f"{len(counts)} topics in {dt:.2f} s ({n / dt:.0f} messages/s)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="sim time of the log (s)")
    args = ap.parse_args()
    tap_cost()
    recover_and_export(args.seconds)


if __name__ == "__main__":
    main()
