"""``run(keep=...)``: bounded memory for long runs (docs/design.md §7).

A run that does not keep its records compacts them as it goes and frees the messages
no step can read again; its counts stay exact and, with a log, ``steps()`` reads the
same records back. Memory is measured in subprocesses (peak RSS of a whole run)."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import textwrap
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from retriever import (
    ActionChunk,
    ActionChunking,
    ConfigError,
    Flow,
    Latest,
    Pipeline,
    Queue,
    Rate,
    Source,
    Window,
    replay,
)
from retriever._engine import Engine
from retriever._program import load_module
from retriever.testing import VirtualTime

canonical = load_module("deploy/agents/canonical.py")
ROOT = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-c", "from retriever._cli import main; raise SystemExit(main())"]


@pytest.fixture
def small_compaction(monkeypatch: pytest.MonkeyPatch) -> None:
    """Compact every 300 records keeping a 16-record margin, so short runs compact
    many times (the defaults are 10 000 and 1024)."""
    monkeypatch.setattr(Engine, "COMPACT", 300)
    monkeypatch.setattr(Engine, "TAIL", 16)


def rows(records: Any) -> list[list[Any]]:
    return [r.to_row() for r in records]


def without_wall(records: Any) -> list[list[Any]]:
    out = []
    for r in rows(records):
        r[8] = r[9] = 0  # wall_start, wall_end: informational, differ between runs
        out.append(r)
    return out


# -- the option ------------------------------------------------------------------------


BAD_KEEPS = ["some", "last:0", "last:-3", "last:x", "last:", "", "ALL", 3, None]


@pytest.mark.parametrize("bad", BAD_KEEPS)
def test_an_invalid_keep_is_a_one_line_error_naming_it(bad: Any) -> None:
    with pytest.raises(ConfigError) as e:
        canonical.build().run(until=0.1, keep=bad)
    msg = str(e.value)
    assert "\n" not in msg
    assert repr(bad) in msg and "'all', 'none' or 'last:N'" in msg


def test_the_cli_refuses_an_invalid_keep_naming_it() -> None:
    p = subprocess.run(
        [*CLI, "run", "deploy/agents/canonical.py", "--until", "0.1", "--keep", "last:zero"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 1
    assert "keep must be 'all', 'none' or 'last:N'" in p.stderr and "'last:zero'" in p.stderr


def test_the_cli_keeps_only_what_its_summary_needs(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    p = subprocess.run(
        [*CLI, "run", "deploy/agents/canonical.py", "--until", "2", "--log", str(log)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    assert "controller_flow" in p.stdout and log.exists()


# -- what a run keeps ------------------------------------------------------------------


def test_last_n_keeps_exactly_the_last_n_records(small_compaction: None) -> None:
    full = canonical.build().run(until=20.0, events=[(12.5, "teleop_event")])
    last = canonical.build().run(until=20.0, events=[(12.5, "teleop_event")], keep="last:50")
    kept = list(last.steps())
    assert len(kept) == 50
    assert without_wall(kept) == without_wall(list(full.steps())[-50:])
    assert last.counts == full.counts
    assert [f.to_dict() for f in last.faults] == [f.to_dict() for f in full.faults]
    assert list(last.steps("controller_flow")) == [r for r in kept if r.flow == "controller_flow"]


def test_last_n_in_memory_are_the_logs_last_n_wall_times_too(
    tmp_path: Path, small_compaction: None
) -> None:
    res = canonical.build().run(until=10.0, keep="last:30", log=str(tmp_path / "l.mcap"))
    assert len(res._records) == 30
    assert rows(res._records) == rows(list(res.steps())[-30:])  # steps(): from the log
    assert len(list(res.steps())) == sum(c["steps"] for c in res.counts.values())


class RT(Flow):
    realtime = True

    def step(self, inp: Any) -> float:
        return self.now


def test_a_pipeline_of_realtime_threads_only_is_compacted_too(
    small_compaction: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    dropped: list[int] = []
    compact = Engine.compact

    def counting(self: Engine, **kw: Any) -> Any:
        out = compact(self, **kw)
        dropped.append(len(out))
        return out

    monkeypatch.setattr(Engine, "compact", counting)
    with Pipeline("OnlyRT") as p:
        p.add(RT(name="a") @ Rate(hz=500), RT(name="b") @ Rate(hz=300))
    with VirtualTime() as vt:
        res = vt.run(p, until=4.0, keep="last:10")
    assert res.counts["a"]["steps"] == 2000 and res.counts["b"]["steps"] == 1200
    assert sum(dropped) > 2500  # of 3200 records: all but the last ~26 + 300 were dropped
    assert len(res._records) == 10
    assert (res._records[-1].flow, res._records[-1].tag) == ("a", (3_998_000_000, 0))


def test_none_with_a_log_reads_back_the_records_a_kept_run_has(
    tmp_path: Path, small_compaction: None
) -> None:
    kw: dict[str, Any] = {"until": 20.0, "events": [(12.5, "teleop_event")], "seed": 3}
    full = canonical.build().run(log=str(tmp_path / "all.mcap"), **kw)
    none = canonical.build().run(log=str(tmp_path / "none.mcap"), keep="none", **kw)
    assert none.kept_all is False and full.kept_all is True
    back = list(none.steps())
    assert len(back) == sum(c["steps"] for c in full.counts.values()) == 4861
    assert without_wall(back) == without_wall(full.steps())
    assert none.trace() == full.trace()
    assert none.counts == full.counts
    assert list(none.steps("vla_skill_flow")) == list(full.steps("vla_skill_flow"))
    # messages come back from the log too (a source's values are logged in full)
    cams = list(none.messages("camera_source.out"))
    kept_cams = list(full.messages("camera_source.out"))
    assert [m.id for m in cams] == [m.id for m in kept_cams]
    assert np.array_equal(cams[-1].value, kept_cams[-1].value)
    assert none.message("camera_source.out#7").t_ns == full.message("camera_source.out#7").t_ns
    assert none.streams == full.streams
    # and replay from the result replays the log
    rep = replay(none, canonical.build())
    assert rep.ok and rep.steps == replay(full, canonical.build()).steps


def test_lookups_by_id_on_a_run_that_kept_nothing_open_its_log_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import retriever.log as rlog

    res = canonical.build().run(until=5.0, log=str(tmp_path / "none.mcap"), keep="none")
    opened: list[str] = []
    real_open = rlog.open

    def counting_open(path: Any, **kw: Any) -> Any:
        opened.append(str(path))
        return real_open(path, **kw)

    monkeypatch.setattr(rlog, "open", counting_open)
    ids = [f"camera_source.out#{i}" for i in (0, 40, 7, 149)]
    assert [res.message(i).id for i in ids] == ids
    assert "camera_source.out" in res.streams
    assert opened == [str(tmp_path / "none.mcap")]


def test_a_run_that_kept_nothing_and_logged_nothing_says_so(small_compaction: None) -> None:
    res = canonical.build().run(until=5.0, keep="none")
    assert res.counts["controller_flow"] == {"steps": 1000, "skipped": 0, "late": 0, "faults": 0}
    with pytest.raises(ConfigError, match=r"steps\(\): the run kept no step records"):
        list(res.steps())
    with pytest.raises(ConfigError, match=r"keep='none'.*wrote no log"):
        list(res.messages())
    with pytest.raises(ConfigError, match="replay: the run kept no records"):
        replay(res, canonical.build())


class Burst(Source):
    def step(self, inp: Any) -> int:
        return self.tick


class Slow(Flow):
    """Reads a Queue, a Window and a Latest of one stream: every way a port reads back."""

    def step(self, inp: Any) -> float:
        q, w, last = inp.burst, inp.burst_2, inp.burst_3
        return float(sum(q) + sum(w) + (last or 0))


def test_freed_messages_are_never_read_again(small_compaction: None) -> None:
    # Every sync policy reads from a stream whose old messages are being freed: the
    # outputs (hashed from the values read) are those of a run that keeps everything.
    def build() -> Pipeline:
        with Pipeline("Ports") as p:
            b = Burst(name="burst") @ Rate(hz=100)
            s = Slow(name="slow") @ Rate(hz=7)
            b.then(s, sync=Queue(maxlen=30), port="burst")
            b.then(s, sync=Window(duration=0.25), port="burst_2")
            b.then(s, sync=Latest(), port="burst_3")
        return p

    full = build().run(until=30.0)
    last = build().run(until=30.0, keep="last:5")
    assert last.counts == full.counts
    assert without_wall(last.steps()) == without_wall(list(full.steps())[-5:])


# -- live -----------------------------------------------------------------------------


class Sensor(Source):
    def step(self, inp: Any) -> np.ndarray:
        return self.rng.normal(size=2)


class Policy(Flow):
    output_types = {"out": ActionChunk}

    def step(self, inp: Any) -> ActionChunk:
        x = np.zeros(2) if inp.sensor is None else inp.sensor
        a = np.tile(x, (25, 1)) + np.arange(25)[:, None]
        return ActionChunk(t0=self.now, dt=0.02, actions=a)


class Ctrl(Flow):
    realtime = True

    def step(self, inp: Any) -> Any:
        w = inp.policy
        return None if w.underrun else w.at(self.now)


class CtrlProc(Ctrl):
    realtime = "process"


def build_live(ctrl: type[Flow]) -> Pipeline:
    with Pipeline("Live") as p:
        sensor = Sensor(name="sensor") @ Rate(hz=50)
        policy = Policy(name="policy") @ Rate(hz=5)
        c = ctrl(name="ctrl") @ Rate(hz=200)
        sensor.then(policy, sync=Latest())
        policy.then(c, sync=ActionChunking(horizon_ms=50))
    return p


def test_live_realtime_thread_keeps_the_last_n_and_logs_everything(
    tmp_path: Path, small_compaction: None
) -> None:
    log = tmp_path / "live.mcap"
    with VirtualTime() as vt:
        res = vt.run(build_live(Ctrl), until=6.0, seed=2, log=str(log), keep="last:40")
    sim = build_live(Ctrl).run(until=6.0, seed=2)
    assert res.counts == sim.counts
    assert res.trace() == sim.trace()  # read back from the log
    kept = res._records  # what stayed in memory: the log's last 40, wall times too
    assert len(kept) == 40 and rows(kept) == rows(list(res.steps())[-40:])


def test_live_realtime_process_keeps_nothing_and_reads_the_log_back(
    tmp_path: Path, small_compaction: None
) -> None:
    log = tmp_path / "proc.mcap"
    res = build_live(CtrlProc).run(backend="trio", until=2.0, seed=1, log=str(log), keep="none")
    back = list(res.steps())
    assert len(back) == sum(c["steps"] for c in res.counts.values())
    assert res.counts["ctrl"]["steps"] == 400
    assert res._records == []
    # what was freed in memory was logged and read right: the log replays exactly
    # (every logged output hash is of the value the step produced)
    rep = replay(res, build_live(CtrlProc))
    assert rep.ok and rep.executed > 400


# -- bounded memory ---------------------------------------------------------------------

_SOAK = textwrap.dedent(
    """
    import json, resource, sys
    import numpy as np
    from retriever import Flow, Latest, Pipeline, Rate, Source, Window, replay
    from retriever._engine import Engine

    class Tick(Source):
        def step(self, inp):
            return self.tick

    class Arm(Flow):
        def step(self, inp):
            return np.full(128, float(inp.tick or 0))  # 1 KiB per step

    class Watch(Flow):
        def step(self, inp):
            return float(sum(a[0] for a in inp.arm))

    def build():
        with Pipeline("Soak") as p:
            t = Tick() @ Rate(hz=1000)
            a = Arm() @ Rate(hz=1000)
            w = Watch() @ Rate(hz=50)
            t.then(a, sync=Latest())
            a.then(w, sync=Window(size=4))
        return p

    until, log, what = float(sys.argv[1]), sys.argv[2], sys.argv[3]
    Engine.COMPACT = 2000
    if what == "run":
        res = build().run(until=until, keep="none", log=log)
        out = {"steps": sum(c["steps"] for c in res.counts.values())}
    else:
        rep = replay(log, build())
        out = {"steps": rep.steps, "divergences": len(rep.divergences), "held": rep.held_peak}
    out["rss_kib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps(out))
    """
)


def _soak(tmp_path: Path, until: float, what: str) -> dict[str, Any]:
    p = subprocess.run(
        [sys.executable, "-c", _SOAK, str(until), str(tmp_path / f"soak{until:g}.mcap"), what],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=100,
    )
    assert p.returncode == 0, p.stderr
    out: dict[str, Any] = json.loads(p.stdout)
    return out


def test_a_long_logged_run_that_keeps_nothing_runs_in_flat_memory(tmp_path: Path) -> None:
    short = _soak(tmp_path, 6.0, "run")
    long = _soak(tmp_path, 60.0, "run")
    assert long["steps"] == 10 * short["steps"] == 123_000
    # keep="all" would hold ~110k more 1 KiB arrays and records (> 150 MB); what grows
    # is the 24 B per message of the streams' index columns (~2.7 MB here)
    growth_mib = (long["rss_kib"] - short["rss_kib"]) / 1024
    assert growth_mib < 12, (short, long)
    # the long log replays with 0 divergences, holding a bounded number of outputs
    rs = _soak(tmp_path, 6.0, "replay")
    rl = _soak(tmp_path, 60.0, "replay")
    assert rl["divergences"] == rs["divergences"] == 0
    assert rl["steps"] == 10 * rs["steps"]
    # Arm's outputs since Watch's last step (1000 / 50 Hz) and its Window(size=4), +1
    assert rl["held"] == rs["held"] == 25


def test_a_backend_without_keep_runs_with_the_default_and_refuses_others(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import retriever._backends as backends
    from retriever._sim import run_sim

    def older(pipe: Any, ir: Any, *, until: float, **options: Any) -> Any:
        """A backend written before keep= (its parameters do not name it)."""
        return run_sim(pipe, ir, until=until, **options)

    monkeypatch.setattr(backends, "get_backend", lambda name: older)
    assert canonical.build().run(backend="old", until=1.0).kept_all
    with pytest.raises(ConfigError, match=r"the 'old' backend takes no keep= \(given 'none'\)"):
        canonical.build().run(backend="old", until=1.0, keep="none")
    # retriever run's default keep is the backend's default there
    from retriever._cli import main

    out = io.StringIO()
    assert (
        main(["run", "deploy/agents/canonical.py", "--until", "1", "--backend", "old"], out=out)
        == 0
    )
    assert "controller_flow" in out.getvalue()


class Count(Source):
    def step(self, inp: Any) -> int:
        return self.tick


class Sum(Flow):
    def step(self, inp: Any) -> int:
        return sum(inp.ticks)


def test_every_sim_loop_compacts_the_same(
    small_compaction: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    from retriever._sim import SimRunner

    kw: dict[str, Any] = {"until": 30.0, "semantics": "arrival", "events": [(12.5, "teleop_event")]}
    full = canonical.build().run(**kw)
    last = canonical.build().run(keep="last:40", **kw)
    assert [r.trace_key() for r in last.steps()] == full.trace()[-40:]
    assert last.counts == full.counts

    def build() -> Pipeline:  # 997 Hz and 101 Hz: no small calendar, the heap loop runs
        with Pipeline("Heap") as p:
            (Count(name="ticks") @ Rate(hz=997)).then(
                Sum(name="sum") @ Rate(hz=101), sync=Window(size=12)
            )
        return p

    monkeypatch.setattr(SimRunner, "CALENDAR_MAX", 10)
    full = build().run(until=20.0)
    last = build().run(until=20.0, keep="last:25")
    assert [r.trace_key() for r in last.steps()] == full.trace()[-25:]
    assert last.counts == full.counts


class Frames(Source):
    def step(self, inp: Any) -> np.ndarray:
        return np.full(100_000, self.tick % 256, np.uint8)  # 100 KB


class Follow(Flow):
    def step(self, inp: Any) -> int:
        (frame,) = inp
        return 0 if frame is None else int(frame[0])


def _frames_peak(tmp_path: Path, compact_bytes: int, monkeypatch: pytest.MonkeyPatch) -> int:
    monkeypatch.setattr(Engine, "COMPACT_BYTES", compact_bytes)
    with Pipeline("Frames") as pipe:
        (Frames() @ Rate(hz=30)).then(Follow() @ Rate(hz=1000), sync=Latest())
    tracemalloc.start()
    try:
        res = pipe.run(until=20.0, keep="none", log=str(tmp_path / f"f{compact_bytes}.mcap"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert res.counts["frames"]["steps"] == 600
    return peak


def test_large_messages_shorten_the_compaction_window(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """3 MB/s of frames among 1000 records/s: a count-only window (10 000 records) and
    the log writer's queue behind it hold ~10 s of frames; a window sized by the bytes
    it frees (2 MB here) holds well under 2 s."""
    by_bytes = _frames_peak(tmp_path, 2 << 20, monkeypatch)
    by_count = _frames_peak(tmp_path, 1 << 40, monkeypatch)
    # 60 MB of frames in all; the window's 2 MB, the last 1024 records' frames and the
    # writer's queue (waited for once a window behind) stay
    assert by_bytes < 25e6 and 3 * by_bytes < by_count, (by_bytes, by_count)
