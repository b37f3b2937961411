"""The log reader streams (docs/replay.md, "Memory"): opening a log keeps a summary per
chunk, iterating and replaying read the chunks in order, so peak memory does not grow
with the log; what it reads back is what a run that kept its records holds.

The logs here have small chunks and the reader small caches, so that a 6 s log already
spans many chunks and both lengths run against the same cache bound.
"""

from __future__ import annotations

import io
import random
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

import retriever
import retriever.log as rlog
import retriever.log._reader as reader_mod
from retriever import _codec
from retriever._program import load_module
from retriever._records import Message, StepRecord, tag_key

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
V1 = HERE / "data" / "v1-cli-program.mcap"
CHUNK = 32 << 10  # bytes per chunk in these logs
CACHE = 256 << 10  # the reader's page and chunk caches in these tests
MS = 1_000_000


@pytest.fixture(scope="module")
def canonical() -> Any:
    return load_module(str(ROOT / "deploy" / "agents" / "canonical.py"))


@pytest.fixture(scope="module")
def logs(canonical: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[float, Path]:
    """keep="none" logs of the canonical agent, 6 s and 60 s of sim time."""
    d = tmp_path_factory.mktemp("paged")
    out = {}
    for until in (6.0, 60.0):
        path = d / f"canonical-{until:g}.mcap"
        res = canonical.build().run(
            until=until,
            keep="none",
            log=str(path),
            log_options={"chunk_size": CHUNK},
            events=[(2.5, "teleop_event")],
        )
        assert res.keep == "none"
        out[until] = path
    return out


@pytest.fixture
def small_caches(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(reader_mod, "_CACHE_BYTES", CACHE)
    monkeypatch.setattr(reader_mod, "_CHUNK_CACHE_BYTES", CACHE)


def peak_bytes(fn: Callable[[], Any]) -> tuple[int, Any]:
    """Peak Python heap (tracemalloc) while ``fn`` runs, and what it returned."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        out = fn()
        return tracemalloc.get_traced_memory()[1] - base, out
    finally:
        tracemalloc.stop()


def read_all(path: Path) -> tuple[int, int, int]:
    with rlog.open(path) as r:
        n_steps = sum(1 for _ in r.steps())
        n_msgs = sum(1 for _ in r.messages())
        chunks = len(r._chunks)
    return n_steps, n_msgs, chunks


def test_open_and_reading_everything_take_the_same_memory_for_a_log_ten_times_longer(
    logs: dict[float, Path], small_caches: None
) -> None:
    short, (s_steps, s_msgs, s_chunks) = peak_bytes(lambda: read_all(logs[6.0]))
    long, (l_steps, l_msgs, l_chunks) = peak_bytes(lambda: read_all(logs[60.0]))
    assert l_steps > 9 * s_steps and l_msgs > 9 * s_msgs and l_chunks > 9 * s_chunks
    assert s_chunks >= 10  # the short log already runs into the cache bound
    grown = long - short
    # What grows is the index, a summary per chunk (about 3 KB with its scan state); an
    # entry per record would have grown the peak about ninefold.
    assert grown < 4096 * (l_chunks - s_chunks), (short, long)
    assert grown < 0.2 * short, (short, long)


def test_replay_takes_the_same_memory_for_a_log_ten_times_longer(
    logs: dict[float, Path], canonical: Any, small_caches: None
) -> None:
    def run(path: Path) -> retriever.ReplayReport:
        return retriever.replay(str(path), canonical.build(), trust_log=True)

    short, rep_s = peak_bytes(lambda: run(logs[6.0]))
    long, rep_l = peak_bytes(lambda: run(logs[60.0]))
    assert rep_s.ok and rep_l.ok, (rep_s.summary(), rep_l.summary())
    assert rep_l.steps > 9 * rep_s.steps
    assert rep_l.held_peak <= rep_s.held_peak + 2
    # The index grows by a summary per chunk (about 3 KB each: ~0.5 MB more here, 20-25 %
    # of the short peak); an entry per record grew it 3.7x (5.1 -> 18.8 MB)
    assert long - short < 0.4 * short, (short, long)


def test_read_back_of_a_keep_none_run_equals_the_kept_run(
    canonical: Any, tmp_path: Path, small_caches: None
) -> None:
    kept = canonical.build().run(until=6.0, events=[(2.5, "teleop_event")])
    path = tmp_path / "none.mcap"
    none = canonical.build().run(
        until=6.0,
        keep="none",
        log=str(path),
        log_options={"chunk_size": CHUNK},
        events=[(2.5, "teleop_event")],
    )
    assert list(none.steps()) == list(kept.steps())
    assert none.trace() == kept.trace()
    with rlog.open(path) as r:
        assert len(r._chunks) >= 10
        by_flow = {f: [s for s in kept.steps() if s.flow == f] for f in kept.counts}
        for flow, recs in by_flow.items():
            assert list(r.steps(flow)) == recs
            assert r.step_count(flow) == len(recs)
        lo, hi = 1_500 * MS, 4_250 * MS
        window = [s for s in kept.steps() if lo <= s.tag[0] < hi]
        assert list(r.steps(start_ns=lo, end_ns=hi)) == window
        assert r.step_count(start_ns=lo, end_ns=hi) == len(window)
        index = r.message_index()
        for name in r.streams():
            got = list(r.messages(name))
            want = [m for m in kept.messages() if m.stream == name]
            assert [m.id for m in got] == [m.id for m in want]
            for m, w in zip(got, want, strict=True):
                assert (m.tag, m.t_ns) == (w.tag, w.t_ns)
                if m.logged:
                    assert _codec.encode(m.value) == _codec.encode(w.value)
            # looked up by ID, from the last message back to the first
            for w in reversed(want[:: max(1, len(want) // 7)]):
                assert w.id in index and index[w.id].tag == w.tag
        assert len(index) == sum(1 for _ in r.messages(values=False))
        assert "nope.out#0" not in index and "x#y" not in index
        with pytest.raises(KeyError, match=r"no message .nope\.out#3."):
            r.message("nope.out#3")


def shuffled_log(seed: int) -> tuple[bytes, list[StepRecord], list[Message]]:
    """Records written far out of tag order, in many small chunks: chunks overlap in
    time, and a stream's seqs are spread over chunks out of order."""
    rng = random.Random(seed)
    steps = [
        StepRecord(f"f{k % 3}", k, (k * MS // 3, k % 2), {}, [], [], wall_start=k, wall_end=k)
        for k in range(900)
    ]
    msgs = [
        Message(f"s{k % 2}.out", k // 2, tag_key(k * MS, 0), k * MS, [k] * 9) for k in range(600)
    ]
    items: list[Any] = [*steps, *msgs]
    # locally shuffled: each record lands within ~150 records of its place
    keyed = sorted(enumerate(items), key=lambda e: e[0] + rng.uniform(0, 150))
    buf = io.BytesIO()
    with rlog.LogWriter(
        buf, ir_json='{"name": "x", "flows": [], "edges": []}', chunk_size=2048, step_batch=7
    ) as w:
        for _, rec in keyed:
            if isinstance(rec, StepRecord):
                w.step(rec)
            else:
                w.message(rec, 0)
    return buf.getvalue(), steps, msgs


@pytest.mark.parametrize("seed", [1, 2])
def test_chunks_that_overlap_in_time_merge_in_order(seed: int, small_caches: None) -> None:
    data, steps, msgs = shuffled_log(seed)
    r = rlog.open(io.BytesIO(data))
    assert len(r._chunks) > 20
    assert list(r.steps()) == sorted(steps, key=lambda s: (s.tag, s.flow))
    assert r.step_count() == len(steps) and r.step_count("f1") == 300
    order = sorted(msgs, key=lambda m: (m.tag_key, m.stream, m.seq))
    assert [m.id for m in r.messages()] == [m.id for m in order]
    assert [m.id for m in r.messages("s1.out")] == [m.id for m in order if m.stream == "s1.out"]
    index = r.message_index()
    for m in random.Random(seed).sample(msgs, 60):
        assert index[m.id].value == m.value
    assert list(index) == [m.id for m in order]


def test_the_version_1_fixture_reads_the_same_through_small_caches(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def everything() -> Iterator[Any]:
        with rlog.open(V1) as r:
            yield [s.trace_key() for s in r.steps()]
            yield [(m.id, m.tag, _codec.encode(m.value)) for m in r.messages()]
            yield r.step_count(start_ns=500 * MS, end_ns=1500 * MS)

    want = list(everything())
    monkeypatch.setattr(reader_mod, "_CACHE_BYTES", 1)
    monkeypatch.setattr(reader_mod, "_CHUNK_CACHE_BYTES", 1)
    assert list(everything()) == want


def test_a_reader_holds_a_summary_per_chunk_not_an_entry_per_record(
    logs: dict[float, Path],
) -> None:
    with rlog.open(logs[60.0]) as r:
        assert len(r._pages) <= len(r._chunks) + 1
        assert r.step_count() > 50 * len(r._pages)
        assert not r._cache  # nothing read yet
        assert sum(1 for _ in r.steps()) == r.step_count()
        # reading went through the pages, holding no more than the cache allows
        assert r._cache_bytes <= reader_mod._CACHE_BYTES + max(p.nbytes for p in r._cache.values())


def test_a_split_log_reads_through_its_parts_page_by_page(
    canonical: Any, tmp_path: Path, small_caches: None
) -> None:
    kept = canonical.build().run(until=6.0, events=[(2.5, "teleop_event")])
    path = tmp_path / "split.mcap"
    canonical.build().run(
        until=6.0,
        keep="none",
        log=str(path),
        log_split="1s",
        log_options={"chunk_size": CHUNK},
        events=[(2.5, "teleop_event")],
    )
    with rlog.open(path) as r:
        assert len(r.parts) >= 5
        assert list(r.steps()) == list(kept.steps())
        want = sorted(kept.messages(), key=lambda m: (m.tag_key, m.stream, m.seq))
        assert [m.id for m in r.messages(values=False)] == [m.id for m in want]
        last = {m.stream: m for m in want}
        for m in last.values():  # in the last part
            assert r.message(m.id).tag == m.tag
    rep = retriever.replay(str(path), canonical.build(), trust_log=True)
    assert rep.ok and rep.steps > 0, rep.summary()
