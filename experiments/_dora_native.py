"""The two plain dora-rs Python nodes of the ``dora-native`` latency baseline.

    python _dora_native.py producer|consumer    (started by ``dora run``, not by hand)

The producer sends the payload (a float64 numpy array as an Arrow array) on every tick
of a dora timer, its publish time (``time.perf_counter_ns``) in the metadata; the
consumer takes the array (zero-copy numpy view) and writes publish -> receive latencies
to ``$LAT_OUT``. The first ``$WARM`` ticks send 8 B, so dora's shared-memory routes are
set up before the measured payloads flow (the first sends go the daemon path, which
refuses messages over 64 MB). No retriever code is involved.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import pyarrow as pa
from dora import Node


def producer() -> None:
    size, n, warm = int(os.environ["SIZE"]), int(os.environ["N"]), int(os.environ["WARM"])
    payload = np.zeros(size // 8 or 1, dtype=np.float64)
    small = np.zeros(1, dtype=np.float64)
    node = Node()
    sent = 0
    for ev in node:
        if ev["type"] != "INPUT":
            continue
        w = sent < warm
        t = time.perf_counter_ns()
        node.send_output("out", pa.array(small if w else payload), {"t": t, "warm": w})
        sent += 1
        if sent >= warm + n:
            break


def consumer() -> None:
    n, out = int(os.environ["N"]), os.environ["LAT_OUT"]
    node = Node()
    lat: list[int] = []
    for ev in node:
        if ev["type"] == "STOP":
            break
        if ev["type"] != "INPUT" or ev["metadata"]["warm"]:
            continue
        ev["value"].to_numpy(zero_copy_only=True)
        lat.append(time.perf_counter_ns() - int(ev["metadata"]["t"]))
        if len(lat) >= n:
            break
    with open(out, "w") as f:
        f.write(" ".join(map(str, lat)))


if __name__ == "__main__":
    {"producer": producer, "consumer": consumer}[sys.argv[1]]()
