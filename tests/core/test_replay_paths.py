"""Replay's input paths: what a step sees (values and ``inp.meta``) and every kind of
divergence are the same whether the trace is a RunResult or a log, and whatever layout
the log stores its step records in."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import retriever.log as rlog
from retriever import Flow, Latest, LogError, Pipeline, Queue, Rate, Source, Window, replay
from retriever._records import StepRecord


class Fast(Source):
    def step(self, inp: Any) -> np.ndarray:
        return self.rng.normal(size=2) + self.now


class Slow(Source):
    """4 Hz with every third sample missing, so a 0.3 s staleness limit is exceeded."""

    def step(self, inp: Any) -> float | None:
        return None if self.tick % 3 == 2 else self.now


def _facts(inp: Any) -> dict[str, list[Any]]:
    return {
        name: [len(m.ids), sum(m.ages), m.stale, m.missing, m.dropped, m.late, *m.ids]
        for name, m in inp.meta.items()
    }


class Mixed(Flow):
    """Every policy's value and metadata go into the output."""

    def step(self, inp: Any) -> dict[str, Any]:
        fast, held, batch, recent = inp
        vals = [0.0 if held is None else held, len(batch), len(recent), float(np.sum(fast))]
        return {"vals": vals, "meta": _facts(inp)}


class PlainMeta(Flow):
    """Plain Latest inputs only (replay's inline path), reading ``inp.meta``."""

    def step(self, inp: Any) -> dict[str, Any]:
        mixed, slow = inp
        total = (0.0 if mixed is None else mixed["vals"][0]) + (0.0 if slow is None else slow)
        return {"total": total, "meta": _facts(inp)}


class Plain(Flow):
    """Plain Latest inputs, values only."""

    def step(self, inp: Any) -> float:
        (mixed,) = inp
        return 0.0 if mixed is None else mixed["vals"][3]


def build() -> Pipeline:
    fast = Fast() @ Rate(hz=100)
    slow = Slow() @ Rate(hz=4)
    mixed = Mixed() @ Rate(hz=20, latency=0.01)
    plain_meta = PlainMeta() @ Rate(hz=50)
    plain = Plain() @ Rate(hz=200)
    with Pipeline("Paths") as pipe:
        fast.then(mixed, sync=Latest(), port="fast")
        slow.then(mixed, sync=Latest(staleness=0.3, on_stale="hold"), port="held")
        fast.then(mixed, sync=Queue(maxlen=3), port="batch")
        fast.then(mixed, sync=Window(size=4), port="recent")
        mixed.then(plain_meta, sync=Latest(), port="mixed")
        slow.then(plain_meta, sync=Latest(), port="slow")
        mixed.then(plain, sync=Latest(), port="mixed")
    return pipe


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    path = tmp_path_factory.mktemp("paths") / "paths.mcap"
    res = build().run(until=3.0, seed=5, log=str(path))
    return res, path


def test_values_and_meta_replay_exactly_from_a_result_and_from_a_log(recorded):
    res, path = recorded
    mixed = [m.value["meta"] for m in res.messages("mixed.out")]
    plain_meta = [m.value["meta"] for m in res.messages("plain_meta.out")]
    # The metadata the outputs carry is not trivial: held stale, dropped and missing.
    assert any(m["held"][2] for m in mixed) and not all(m["held"][2] for m in mixed)
    assert any(m["batch"][4] for m in mixed) and all(m["recent"][0] == 4 for m in mixed)
    assert any(m["mixed"][3] for m in plain_meta) and not all(m["mixed"][3] for m in plain_meta)
    for source in (res, path, rlog.open(path)):
        rep = replay(source, build())
        assert rep.ok, rep.summary()
        assert rep.flows == ("mixed", "plain", "plain_meta")
        assert rep.executed == sum(
            c["steps"] - c["skipped"] for n, c in res.counts.items() if n in rep.flows
        )


class MixedOff(Mixed):
    """Mixed, except that it emits, changes its outputs, returns nothing and fails at
    given ticks."""

    emits = ("odd",)

    def step(self, inp: Any) -> Any:
        if self.tick == 5:
            self.emit("odd")
        if self.tick == 20:
            return None  # the record lists an output: from here on the IDs are off by one
        if self.tick == 40:
            raise RuntimeError("tick 40")
        out = super().step(inp)
        if 10 <= self.tick < 13:
            out["vals"][0] += 1.0
        return out


def _divergences(source: Any, **kw: Any) -> list[Any]:
    return replay(source, build(), swap={"mixed": MixedOff}, **kw).divergences


def test_every_divergence_kind_is_reported_the_same_from_a_result_and_from_a_log(recorded):
    res, path = recorded
    got = _divergences(res)
    assert got == _divergences(path) == _divergences(rlog.open(path))
    mixed = {d.tick: d for d in got if d.flow == "mixed"}
    recs = {r.tick: r for r in res.steps("mixed") if r.skipped is None}
    assert min(recs) < 5 and max(recs) > 40
    kinds = {t: d.kind for t, d in mixed.items()}
    assert kinds == {5: "events", 10: "hash", 11: "hash", 12: "hash"} | {
        t: "error" if t == 40 else "outputs" for t in recs if t >= 20
    }
    for tick, d in mixed.items():
        rec = recs[tick]
        assert (d.tag, d.consumed) == (rec.tag, rec.consumed)
        assert type(d.tag) is tuple and all(type(ids) is list for ids in d.consumed.values())
    assert (mixed[5].expected, mixed[5].got) == ([], ["odd"])
    assert mixed[10].expected == recs[10].output_hashes != mixed[10].got
    assert (mixed[20].expected, mixed[20].got) == (recs[20].outputs, [])
    (want,) = mixed[21].expected
    assert mixed[21].expected == recs[21].outputs
    assert mixed[21].got == [f"mixed.out#{int(want.split('#')[1]) - 1}"]
    assert (mixed[40].expected, mixed[40].got) == (recs[40].outputs, "RuntimeError('tick 40')")
    # Downstream flows consumed the recomputed outputs.
    assert {d.flow for d in got} == {"mixed", "plain", "plain_meta"}
    assert any(d.kind == "missing_input" for d in got)


def test_divergences_do_not_share_state_with_the_reader(recorded):
    _, path = recorded
    r = rlog.open(path)
    first = _divergences(r)
    for d in first:
        for ids in d.consumed.values():
            ids.append("changed")
        d.consumed["extra"] = []
    assert _divergences(r) == _divergences(path)
    assert all("extra" not in d.consumed for d in _divergences(r))


def _rewrite(src: Path, dst: Path, step: Any = None, **options: Any) -> None:
    r = rlog.open(src)
    with rlog.LogWriter(dst, ir_json=r.ir_json, metadata={"seed": "5"}, **options) as w:
        for m in r.messages():
            w.message(m, m.wall_ns, full=m.logged)
        for rec in r.steps():
            w.step(step(rec) if step is not None else rec)


def test_step_records_in_any_layout_replay_the_same(recorded, tmp_path):
    res, path = recorded
    want = _divergences(res)

    def loose(rec: StepRecord) -> StepRecord:
        # Types StepRecord.from_dict accepts but the writer never writes.
        if rec.tick % 3 == 0:
            rec.late = rec.events = None  # type: ignore[assignment]
        return rec

    for name, step, options in [
        ("unbatched", None, {"step_batch": 1}),
        ("loose", loose, {}),
        ("loose-small-batches", loose, {"step_batch": 5}),
    ]:
        dst = tmp_path / f"{name}.mcap"
        _rewrite(path, dst, step, **options)
        r = rlog.open(dst)
        # What takes the fast path: no batch; no batch; some batches.
        batches = {(seg, a) for _, _, seg, a, _, row in r._steps if row >= 0}
        assert bool(batches) is (name != "unbatched"), name
        assert r._exact_batches < batches or not batches, name
        assert bool(r._exact_batches) is (name == "loose-small-batches"), name
        assert list(r.steps()) == list(res.steps()), name
        assert _divergences(r) == want, name
        assert replay(r, build()).ok, name


def test_a_malformed_step_record_is_a_log_error_for_steps_and_replay(recorded, tmp_path):
    _, path = recorded
    dst = tmp_path / "malformed.mcap"

    def bad(rec: StepRecord) -> StepRecord:
        if rec.flow == "plain" and rec.tick == 40:
            rec.consumed = "mixed.out#3"  # type: ignore[assignment]
        return rec

    _rewrite(path, dst, bad)
    r = rlog.open(dst)
    with pytest.raises(LogError, match="malformed step record"):
        list(r.steps())
    with pytest.raises(LogError, match="malformed step record"):
        replay(r, build())
    assert replay(r, build(), until=0.19).ok  # the records before it replay
