"""Logs for days: a run's log split into parts by size or log time, read and replayed
as one; a full disk is a safety fault with a readable log (docs/log-format.md, "Split
logs" and "A full disk")."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import retriever
import retriever.log as rlog
from retriever import (
    ActuatorFlow,
    ConfigError,
    Flow,
    JointLimits,
    Latest,
    LogError,
    Pipeline,
    Rate,
    Source,
)
from retriever._program import load_module, load_program
from retriever.testing import InMemoryActuator

HERE = Path(__file__).resolve().parent
PROGRAM = HERE / "cli_program.py"


@pytest.fixture(scope="module")
def prog() -> Any:
    return load_module(str(PROGRAM))


@pytest.fixture(scope="module")
def split_run(prog: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    """cli_program (4 flows at 5..100 Hz, an e-stop) for 5 s, parts of 1 s of log time."""
    d = tmp_path_factory.mktemp("split")
    pipe = load_program(f"{PROGRAM}:build")
    res = pipe.run(
        until=5.0,
        seed=3,
        log=str(d / "run.mcap"),
        events=prog.EVENTS,
        log_split="1s",
    )
    return d, res


def _parts(d: Path, stem: str = "run") -> list[Path]:
    return sorted(d.glob(f"{stem}*.mcap"))


def test_a_split_log_is_complete_parts_that_read_as_one(split_run):
    d, res = split_run
    parts = _parts(d)
    assert len(parts) >= 4, parts
    assert [p.name for p in parts[:-1]] == [f"run.{k:04d}.mcap" for k in range(1, len(parts))]
    seen = 0
    for k, p in enumerate([d / "run.mcap", *parts[:-1]]):
        part = rlog.open(p) if k else None
        if part is None:  # the first part alone: open it through its directory's copy
            alone = d / "alone"
            alone.mkdir(exist_ok=True)
            shutil.copy(p, alone / "run.mcap")
            part = rlog.open(alone / "run.mcap")
        assert not part.truncated  # every part is a finished MCAP file with its summary
        assert part.metadata["part"] == str(k) and part.metadata["split"] == "1s"
        assert part.ir_json == rlog.open(d / "run.mcap").ir_json
        seen += part.step_count()
    whole = rlog.open(d / "run.mcap")
    assert seen == whole.step_count() == sum(c["steps"] for c in res.counts.values())
    assert list(whole.steps()) == list(res.steps())
    assert whole.faults() == res.faults
    by_dir = rlog.open(d)
    assert list(by_dir.steps()) == list(res.steps())
    assert {m.id for m in by_dir.messages(values=False)} == {m.id for m in res.messages()}
    # log time of each part: about one second (split at a batch boundary after 1 s)
    spans = []
    for p in [d / "run.mcap", *parts[:-1]]:
        r = (
            rlog.open(shutil.copy(p, d / "alone" / "x.mcap"))
            if p.name == "run.mcap"
            else rlog.open(p)
        )
        ts = [s.tag[0] for s in r.steps()]
        spans.append(max(ts) - min(ts))
    assert all(s < 1.5e9 for s in spans), spans


def test_the_mcap_library_reads_each_part(split_run):
    from mcap.reader import make_reader

    d, _ = split_run
    for p in _parts(d):
        with open(p, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count > 0


def test_a_split_log_replays_as_one_with_no_divergence(prog, split_run, cli):
    d, _ = split_run
    rep = retriever.replay(rlog.open(d / "run.mcap"), prog.build())
    assert rep.ok and rep.steps == 275, rep.summary()  # plan 25 + ctrl 250
    for target in (d, d / "run.mcap"):
        code, text = cli("replay", str(target))
        assert code == 0 and "0 divergences" in text, text
        code, text = cli("log", "info", str(target))
        assert code == 0 and "875 steps" in text, text
        assert f"MB in {len(_parts(d))} parts)" in text.splitlines()[0]


def test_split_by_size(tmp_path):
    pipe = load_program(f"{PROGRAM}:build")
    res = pipe.run(
        until=5.0,
        seed=3,
        log=str(tmp_path / "s.mcap"),
        log_split="16KiB",
        log_options={"chunk_size": 4096},
    )
    parts = _parts(tmp_path, "s")
    assert len(parts) >= 3
    for p in parts:
        assert p.stat().st_size < 16 * 1024 + 3 * 4096 + 2048  # one flush past the limit
    assert list(rlog.open(tmp_path / "s.mcap").steps()) == list(res.steps())


@pytest.mark.parametrize("bad", ["1", "1 parsecs", "0MB", "-1h", "", 5])
def test_bad_split_sizes_are_refused(tmp_path, bad):
    with pytest.raises(ConfigError, match="log_split"):
        load_program(f"{PROGRAM}:build").run(until=0.1, log=str(tmp_path / "x.mcap"), log_split=bad)


def test_a_missing_part_and_mixed_directories_are_named(split_run, tmp_path):
    d, _ = split_run
    for p in _parts(d):
        shutil.copy(p, tmp_path / p.name)
    (tmp_path / "run.0002.mcap").unlink()
    with pytest.raises(LogError, match=r"part 2 of this split log is missing .*run\.0002\.mcap"):
        rlog.open(tmp_path / "run.mcap")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(d / "run.0001.mcap", mixed / "a.mcap")
    load_program(f"{PROGRAM}:build").run(until=0.2, log=str(mixed / "b.mcap"))
    with pytest.raises(LogError, match="not the parts of one split log"):
        rlog.open(mixed)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(LogError, match="without a log"):
        rlog.open(empty)


# -- a full disk -------------------------------------------------------------------------


class Noise(Source):
    """1 KiB of incompressible bytes per step: fills a small disk quickly."""

    def step(self, inp: Any) -> np.ndarray:
        return self.rng.integers(0, 255, 1024, dtype=np.uint8)


class Commander(Flow):
    def step(self, inp: Any) -> np.ndarray:
        return np.array([0.001 * self.tick, 0.0])


LIM = JointLimits(lower=[-1.0, -1.0], upper=[1.0, 1.0], max_step=[0.5, 0.5])


def _full_disk_program(dev: InMemoryActuator) -> Pipeline:
    with Pipeline("Full") as pipe:
        (Noise() @ Rate(hz=200)).then(Echo() @ Rate(hz=10), sync=Latest())
        (Commander() @ Rate(hz=50)).then(
            ActuatorFlow(dev, LIM, name="arm") @ Rate(hz=50), sync=Latest()
        )
    return pipe


def test_a_full_disk_is_a_safety_fault_and_the_log_reads_up_to_it(small_disk):
    """Writing in the run's thread (``background=False``), the failure surfaces at the
    step whose record did not fit: the fault's tag is where the log ends."""
    dev = InMemoryActuator(dof=2)
    pipe = _full_disk_program(dev)
    path = small_disk / "run.mcap"
    options = {"chunk_size": 8192, "background": False}
    res = pipe.run(until=10.0, log=str(path), log_options=options)
    assert [f.kind for f in res.faults] == ["log"], res.faults
    fault = res.faults[0]
    assert "No space left on device" in fault.cause and fault.source == "log"
    assert len(dev.safe_stops) == 1  # the actuator's safe action, once
    arm = list(res.steps("arm"))
    assert any(s.skipped == "safety_latched" for s in arm)
    assert all(s.skipped == "safety_latched" for s in arm if s.tag[0] > fault.tag[0])
    assert 0 < fault.tag[0] < 9e9  # the disk filled during the run, which went on
    # the log: readable, cut short, every record in it is the run's
    r = rlog.open(path)
    assert r.truncated
    logged = list(r.steps())
    assert 10 < len(logged) < len(list(res.steps()))
    want = {(s.flow, s.tick): s for s in res.steps()}
    assert all(want[(s.flow, s.tick)] == s for s in logged)
    assert max(s.tag[0] for s in logged) <= fault.tag[0]


class Echo(Flow):
    def step(self, inp: Any) -> int:
        (x,) = inp
        return 0 if x is None else int(x[0])


def test_a_full_disk_with_the_writer_thread_is_a_fault_too(small_disk):
    """With the writer thread (the default) the run may finish before the writer hits
    the full disk: the failure is then found when the run ends, still as a fault with
    the safe action, and the log still reads up to it."""
    dev = InMemoryActuator(dof=2)
    path = small_disk / "run.mcap"
    res = _full_disk_program(dev).run(until=10.0, log=str(path), log_options={"chunk_size": 8192})
    assert [f.kind for f in res.faults] == ["log"], res.faults
    assert "No space left on device" in res.faults[0].cause
    assert len(dev.safe_stops) == 1
    r = rlog.open(path)
    assert r.truncated and 10 < r.step_count() < len(list(res.steps()))
    want = {(s.flow, s.tick): s for s in res.steps()}
    assert all(want[(s.flow, s.tick)] == s for s in r.steps())


def test_a_full_disk_counts_what_it_lost(small_disk):
    """``dropped`` covers every record the file does not hold (zero silent drops)."""
    from retriever._edges import Stream

    st = Stream("src.out")
    w = rlog.LogWriter(small_disk / "w.mcap", ir_json="{}", chunk_size=8192)
    w.bind([st], [("src", (), [], st, True)])
    rng = np.random.default_rng(0)
    n = 0
    try:
        with pytest.raises(LogError, match="No space left on device"):
            for k in range(100_000):
                st.append(k << 20, k, rng.integers(0, 255, 512, dtype=np.uint8))
                rec = (0, k, k << 20, None, (), k, None, None, k, None)
                n += 1
                w.record(rec, k, (retriever._codec.encode(st.values[k]),))
            # the loop may outrun the writer thread: its error then surfaces here
            w.flush()
        assert w.take_error() is not None
    finally:
        w.close()  # no LogError again: the error was taken (and the tmpfs can go)
    stats = w.statistics()
    r = rlog.open(small_disk / "w.mcap")
    held = r.step_count() + len(list(r.messages(values=False)))
    assert r.truncated and held > 0
    assert held + stats["dropped"] >= 2 * n  # n records, each with its message


def test_a_log_path_in_a_new_directory_is_made_and_an_unwritable_one_named(tmp_path) -> None:
    from retriever import LogError, Pipeline, Rate, Source

    class Tick(Source):
        def step(self, inp):
            return self.tick

    with Pipeline("p") as pipe:
        Tick() @ Rate(10)
    log = tmp_path / "runs" / "2026-12-18" / "day.mcap"
    pipe.run(until=0.5, log=str(log))
    assert rlog.open(log).step_count() == 5
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(LogError, match=r"file/x\.mcap: cannot write the log: "):
        pipe.run(until=0.5, log=str(blocker / "x.mcap"))
