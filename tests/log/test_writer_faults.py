"""Write failures the run turns into its ``log`` safety fault (docs/design.md §7): a disk
that fills up by the time the log is closed, and a realtime process's messages."""

from __future__ import annotations

import errno
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import retriever
import retriever.log as rlog
from retriever import ActuatorFlow, Flow, JointLimits, Latest, Pipeline, Rate, Source
from retriever._edges import Stream
from retriever.testing import InMemoryActuator


def _fill(d: Path) -> None:
    """Write a file in ``d`` until the disk is full."""
    with open(d / "filler", "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\xff" * 4096)
        except OSError as e:
            assert e.errno == errno.ENOSPC


class Filler(Source):
    """Fills the log's disk at its tick 20 (the log writer has written nothing since
    the header: its chunks reach the file at flushes, none before close here)."""

    def __init__(self, disk: str) -> None:
        self.disk = disk

    def step(self, inp: Any) -> int:
        if self.tick == 20:
            _fill(Path(self.disk))
        return self.tick


class Commander(Flow):
    def step(self, inp: Any) -> np.ndarray:
        return np.array([0.001 * self.tick, 0.0])


LIM = JointLimits(lower=[-1.0, -1.0], upper=[1.0, 1.0], max_step=[0.5, 0.5])


def test_a_disk_full_at_close_is_the_runs_log_fault_and_the_file_reads(small_disk):
    dev = InMemoryActuator(dof=2)
    with Pipeline("FullAtClose") as pipe:
        cmd = Commander(name="cmd") @ Rate(hz=50)
        (Filler(str(small_disk), name="filler") @ Rate(hz=100)).then(cmd, sync=Latest())
        cmd.then(ActuatorFlow(dev, LIM, name="arm") @ Rate(hz=50), sync=Latest())
    path = small_disk / "run.mcap"
    res = pipe.run(until=2.0, log=str(path), log_options={"flush_interval": 60.0})
    assert [f.kind for f in res.faults] == ["log"], res.faults
    fault = res.faults[0]
    assert "No space left on device" in fault.cause and fault.source == "log"
    last = max(r.tag for r in res.steps())
    assert fault.tag == last  # found at close: the run's last record
    assert len(dev.safe_stops) == 1
    r = rlog.open(path)  # a readable file, cut short (`retriever log recover` fixes it)
    assert r.truncated
    want = {(s.flow, s.tick): s for s in res.steps()}
    assert all(want[(s.flow, s.tick)] == s for s in r.steps())


class _LimitedFile(io.BytesIO):
    """Fails like a full disk once ``limit`` is set and reached."""

    limit: int | None = None

    def write(self, b: Any) -> int:
        data = bytes(b)
        if self.limit is not None and self.tell() + len(data) > self.limit:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(data)


def test_a_summary_that_does_not_fit_leaves_every_flushed_record_readable():
    st = Stream("src.out")
    f = _LimitedFile()
    w = rlog.LogWriter(f, ir_json="{}", chunk_size=4096)
    w.bind([st], [("src", (), [], st, True)])
    for k in range(500):
        i = st.append((k * 1000) << 20 | 1, k * 1000, k)
        w.record((0, k, (k * 1000) << 20, None, (), i, None, None, 10 + k, None), 9 + k, w.SCALAR)
    w.flush()
    f.limit = f.tell() + 16  # the summary does not fit
    with pytest.raises(retriever.LogError, match="No space left on device"):
        w.close()
    assert w.statistics()["dropped"] == 0  # every record was flushed before
    r = rlog.open(io.BytesIO(f.getvalue()))
    assert r.truncated
    assert [(s.tick, r.message(s.outputs[0]).value) for s in r.steps()] == [
        (k, k) for k in range(500)
    ]


class Camera(Source):
    """32 KiB of incompressible bytes per step (the first one the tick), from a
    realtime process: fills a 1 MiB disk in a third of a second."""

    realtime = "process"

    def step(self, inp: Any) -> np.ndarray:
        frame = self.rng.integers(0, 255, 32 << 10, dtype=np.uint8)
        frame[0] = self.tick % 251
        return frame


def test_a_realtime_process_whose_messages_do_not_fit_is_a_log_fault(small_disk):
    with Pipeline("ProcFull") as pipe:
        Camera(name="cam") @ Rate(hz=100)
    path = small_disk / "proc.mcap"
    opts = {"chunk_size": 8192, "flush_interval": 0.02}
    res = pipe.run(backend="trio", until=1.5, log=str(path), log_options=opts)
    assert [f.kind for f in res.faults] == ["log"], res.faults
    assert "No space left on device" in res.faults[0].cause
    assert res.counts["cam"]["steps"] > 100  # the run went on without its log
    r = rlog.open(path)
    assert r.truncated
    n = r.step_count()
    assert 0 < n < res.counts["cam"]["steps"]
    for s in r.steps():
        (mid,) = s.outputs
        assert int(r.message(mid).value[0]) == s.tick % 251
