"""`retriever log recover` and `open(salvage=True)`: SIGKILLed runs come back as complete
MCAP files that the mcap library's seeking reader opens and that replay with 0
divergences; a damaged middle chunk is skipped, named in the report, and nothing else
is lost."""

from __future__ import annotations

import random
import re
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

import retriever.log as rlog
from retriever._errors import LogError

CHILD = Path(__file__).with_name("recover_child.py")
KILLS = 20
pytestmark = pytest.mark.timeout(120)


def run_and_kill(path: Path, delay: float, env: dict[str, str]) -> None:
    """Start a logging sim run; kill -9 it ``delay`` s after its log passes 12 KB."""
    p = subprocess.Popen(
        [sys.executable, str(CHILD), str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        deadline = time.monotonic() + 60
        while not (path.exists() and path.stat().st_size > 12_000):
            if p.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"the run ended early: {p.stderr.read()!r}")  # type: ignore[union-attr]
            threading.Event().wait(0.01)
        threading.Event().wait(delay)  # the kill moment is what's randomized
        p.send_signal(signal.SIGKILL)
        p.wait(30)
        assert p.returncode == -signal.SIGKILL
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if p.stderr is not None:
            p.stderr.close()


def mcap_read(path: Path) -> tuple[int, int]:
    """(messages the seeking reader yields, the count in its summary statistics)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes
        n = sum(1 for _ in reader.iter_messages())
        return n, summary.statistics.message_count


@pytest.mark.timeout(120)
def test_recovered_crashed_logs_open_in_make_reader_and_replay_exactly(
    tmp_path: Path, child_env: dict[str, str], cli: Any
) -> None:
    rng = random.Random(16)
    plans = [(tmp_path / f"crash{i}.mcap", rng.uniform(0.0, 0.4)) for i in range(KILLS)]
    with ThreadPoolExecutor(max_workers=4) as pool:
        list(pool.map(lambda plan: run_and_kill(*plan, child_env), plans))
    # Killed at different points (the runs are identical, so two kills between the same
    # two flushes leave identical files).
    assert len({p.stat().st_size for p, _ in plans}) > KILLS // 2
    for i, (path, _) in enumerate(plans):
        with pytest.raises(McapError):
            mcap_read(path)  # the crashed file: no summary
        crashed = rlog.open(path)
        assert crashed.truncated
        fixed = tmp_path / f"fixed{i}.mcap"
        code, text = cli("log", "recover", str(path), "-o", str(fixed))
        assert code == 0, text
        assert "crashed log: bytes" in text and "every complete record was kept" in text
        n, count = mcap_read(fixed)
        assert n == count > 0
        r = rlog.open(fixed)
        assert not r.truncated and not r.damaged
        assert r.step_count() == crashed.step_count() > 0
        assert [m.id for m in r.messages(values=False)] == [
            m.id for m in crashed.messages(values=False)
        ]
        assert r.metadata["recovered"].startswith("crashed: cut at byte")
        code, text = cli("replay", str(fixed))
        assert code == 0 and ", 0 divergences\n" in text, text


@pytest.fixture(scope="module")
def clean_log(prog: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("recover") / "clean.mcap"
    pipe = prog.build()
    pipe.run(until=5.0, seed=3, log=str(path), events=prog.EVENTS, log_options={"chunk_size": 4096})
    return path


def flip_in_chunk(src: Path, dst: Path, c: Any, bit: int) -> None:
    """Write ``src`` to ``dst`` with one bit flipped inside chunk ``c``'s compressed
    records, at the first byte from its middle on where the flip damages the chunk (a
    few bytes of a compressed stream, e.g. unused padding bits, decode the same either
    way; there only the data section's CRC sees the change)."""
    clean = src.read_bytes()
    for at in range(c.offset + c.length // 2, c.offset + c.length):
        data = bytearray(clean)
        data[at] ^= bit
        dst.write_bytes(bytes(data))
        try:
            rlog.open(dst)
        except LogError as e:
            if "the damaged chunk is bytes" in str(e):
                return
    raise AssertionError(f"no single-bit flip damages the chunk at {c.record_offset}")


def damage_middle_chunk(src: Path, dst: Path) -> tuple[int, int, Any]:
    """Flip one bit inside the middle chunk's records; its (start, end, chunk)."""
    r = rlog.open(src)
    chunks = r._chunks
    c = chunks[len(chunks) // 2]
    flip_in_chunk(src, dst, c, 0x04)
    return c.record_offset, c.offset + c.length, c


def test_a_damaged_middle_chunk_is_named_and_everything_else_is_kept(
    clean_log: Path, tmp_path: Path, cli: Any
) -> None:
    bad = tmp_path / "bad.mcap"
    start, end, _ = damage_middle_chunk(clean_log, bad)
    with pytest.raises(LogError) as e:
        rlog.open(bad)
    msg = str(e.value)
    assert f"corrupt at byte offset {start}" in msg
    assert f"the damaged chunk is bytes {start} to {end}" in msg
    assert "retriever log recover" in msg and "salvage=True" in msg

    clean = rlog.open(clean_log)
    salvaged = rlog.open(bad, salvage=True)
    (d,) = salvaged.damaged
    assert (d.start, d.end) == (start, end) and d.log_time is not None
    # Every record outside the damaged chunk is there, exactly.
    lost_ids = {m.id for m in clean.messages(values=False)} - {
        m.id for m in salvaged.messages(values=False)
    }
    # d.lost counts MCAP messages per topic (a version-2 batch is one): the topics are
    # exactly those of the lost messages, and the step topic when steps were lost
    lost_topics = {i.rsplit("#", 1)[0] for i in lost_ids}
    if clean.step_count() > salvaged.step_count():
        lost_topics.add("/retriever/steps")
    assert set(d.lost) == lost_topics and all(n >= 1 for n in d.lost.values())
    for m in salvaged.messages():
        assert m.id not in lost_ids
        ref = clean.message(m.id)
        assert (m.tag, m.t_ns, m.wall_ns) == (ref.tag, ref.t_ns, ref.wall_ns)
    kept = {(s.flow, s.tick): s.trace_key() for s in salvaged.steps()}
    assert all(
        kept[(s.flow, s.tick)] == s.trace_key() for s in clean.steps() if (s.flow, s.tick) in kept
    )
    # The lost messages' tags start in the damaged chunk's time range (a version-2
    # batch has its first message's tag as its MCAP log time, so the last lost batch
    # may run past the chunk's end, up to the next batch of its stream).
    lo, hi = d.log_time
    assert lost_ids and all(lo <= clean.message(i).tag[0] for i in lost_ids)
    assert min(clean.message(i).tag[0] for i in lost_ids) <= hi

    fixed = tmp_path / "fixed.mcap"
    code, text = cli("log", "recover", str(bad), "-o", str(fixed))
    assert code == 1, text
    assert f"damaged bytes {start}-{end}" in text
    assert f"tags {lo / 1e9:.9g} s to {hi / 1e9:.9g} s" in text
    by_stream: dict[str, list[int]] = {}
    for i in lost_ids:
        stream, seq = i.split("#")
        by_stream.setdefault(stream, []).append(int(seq))
    for stream, seqs in by_stream.items():
        assert f"lost stream {stream}: {len(seqs)} (seq {min(seqs)}-{max(seqs)})" in text
    n, count = mcap_read(fixed)
    assert n == count
    r = rlog.open(fixed)
    assert r.step_count() == salvaged.step_count()
    assert sorted(m.id for m in r.messages(values=False)) == sorted(
        m.id for m in salvaged.messages(values=False)
    )


def test_a_damaged_record_header_resyncs_at_the_next_chunk(clean_log: Path, tmp_path: Path) -> None:
    r = rlog.open(clean_log)
    c = r._chunks[len(r._chunks) // 3]
    nxt = r._chunks[len(r._chunks) // 3 + 1]
    data = bytearray(clean_log.read_bytes())
    data[c.record_offset + 5] ^= 0x80  # the chunk record's length field: framing lost
    bad = tmp_path / "framing.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError, match="retriever log recover"):
        rlog.open(bad)
    s = rlog.open(bad, salvage=True)
    (d,) = s.damaged
    assert d.start == c.record_offset and d.end == nxt.record_offset
    assert len(s._chunks) == len(r._chunks) - 1
    assert s.step_count() <= r.step_count() and len(s._msgs) < len(r._msgs)
    # Crashed as well (no footer): without salvage the bad length looks like the end.
    cut = tmp_path / "framing-crashed.mcap"
    cut.write_bytes(bytes(data[: r._chunks[-1].offset + 10]))
    plain = rlog.open(cut)
    assert plain.truncated and len(plain._chunks) == len(r._chunks) // 3
    salvaged = rlog.open(cut, salvage=True)
    assert salvaged.truncated and salvaged.damaged[0].start == c.record_offset
    assert len(salvaged._chunks) == len(r._chunks) - 2  # the damaged one and the cut one


def test_recover_refuses_to_overwrite_its_source_and_bad_headers(
    clean_log: Path, tmp_path: Path, cli: Any
) -> None:
    code, _ = cli("log", "recover", str(clean_log), "-o", str(clean_log))
    assert code == 2
    bad = tmp_path / "header.mcap"
    data = bytearray(clean_log.read_bytes())
    data[30] ^= 0x01
    bad.write_bytes(bytes(data))
    code, _ = cli("log", "recover", str(bad), "-o", str(tmp_path / "x.mcap"))
    assert code == 2
    code, text = cli("log", "recover", str(clean_log), "-o", str(tmp_path / "same.mcap"))
    assert code == 0 and "no damaged chunks" in text and "crashed" not in text


def test_a_damaged_first_chunk_loses_only_its_own_records(
    clean_log: Path, tmp_path: Path, cli: Any
) -> None:
    """The first chunk declares the schemas and the first channels: a complete log's
    summary repeats them; a crashed one loses the messages on channels declared only
    there, and says how many."""
    r = rlog.open(clean_log)
    first, second = r._chunks[0], r._chunks[1]
    bad = tmp_path / "first.mcap"
    flip_in_chunk(clean_log, bad, first, 0x01)
    data = bytearray(bad.read_bytes())
    s = rlog.open(bad, salvage=True)
    assert [(d.start, d.end) for d in s.damaged] == [
        (first.record_offset, first.offset + first.length)
    ]
    assert len(s._chunks) == len(r._chunks) - 1 and not s.undeclared
    lost = {e[1:4] for e in r._msgs} - {e[1:4] for e in s._msgs}
    (d,) = s.damaged
    assert d.log_time is not None and lost
    assert all(d.log_time[0] <= t for *_, t in lost)
    # d.lost counts MCAP messages (a version-2 batch is one) on exactly the lost streams
    assert {stream for stream, *_ in lost} == {t for t in d.lost if not t.startswith("/")}
    # The same damage in a crashed log (cut in its last chunk): no summary to fall back on.
    cut = tmp_path / "first-crashed.mcap"
    last = r._chunks[-1]
    cut.write_bytes(bytes(data[: last.offset + 10]))
    c = rlog.open(cut, salvage=True)
    assert c.truncated and c.undeclared and len(c._chunks) >= 1
    fixed = tmp_path / "fixed.mcap"
    code, text = cli("log", "recover", str(cut), "-o", str(fixed))
    assert code == 1 and "declared only in a damaged chunk" in text
    assert len(rlog.open(fixed)._msgs) == len(c._msgs)
    assert second.record_offset > first.record_offset


def reported_gaps(text: str) -> set[str]:
    """The message IDs the report's "lost stream" lines name."""
    ids = set()
    for stream, a, b in re.findall(r"lost stream (\S+): \d+ \(seq (\d+)-(\d+)\)", text):
        ids |= {f"{stream}#{n}" for n in range(int(a), int(b) + 1)}
    return ids


@pytest.mark.parametrize("which", [0, 1, -2])
def test_the_report_names_every_lost_message_a_kept_record_knows_of(
    which: int, clean_log: Path, tmp_path: Path, cli: Any
) -> None:
    """A stream's lost seqs run up to the highest one a kept message or step names, so a
    stream whose first or only batch was in the damaged chunk is named too."""
    clean = rlog.open(clean_log)
    bad = tmp_path / "bad.mcap"
    flip_in_chunk(clean_log, bad, clean._chunks[which], 0x02)
    salvaged = rlog.open(bad, salvage=True)
    kept = {m.id for m in salvaged.messages(values=False)}
    lost = {m.id for m in clean.messages(values=False)} - kept
    named: set[str] = set(kept)
    for s in salvaged.steps():
        named.update(s.outputs, *s.consumed.values())
    top: dict[str, int] = {}
    for i in named:
        stream, seq = i.rsplit("#", 1)
        top[stream] = max(top.get(stream, -1), int(seq))
    knowable = {i for i in lost if int(i.rsplit("#", 1)[1]) <= top.get(i.rsplit("#", 1)[0], -1)}
    assert knowable, "the damage hits no message a kept record names"
    code, text = cli("log", "recover", str(bad), "-o", str(tmp_path / "fixed.mcap"))
    assert code == 1, text
    assert reported_gaps(text) == knowable


def test_a_crash_inside_a_record_is_a_cut_not_damage(
    clean_log: Path, tmp_path: Path, cli: Any
) -> None:
    r = rlog.open(clean_log)
    last = r._chunks[-1]
    data = clean_log.read_bytes()
    for cut_at in (last.record_offset + 3, last.record_offset + 9 + 40, last.offset + 100):
        cut = tmp_path / f"cut{cut_at}.mcap"
        cut.write_bytes(data[:cut_at])
        s = rlog.open(cut, salvage=True)
        assert s.truncated and not s.damaged and s.cut_at == last.record_offset
        code, text = cli("log", "recover", str(cut), "-o", str(tmp_path / f"fixed{cut_at}.mcap"))
        assert code == 0, text
        assert f"crashed log: bytes {last.record_offset}-{cut_at}" in text
