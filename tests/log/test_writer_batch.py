"""LogWriter.record_next (the sim's hot path): the writer thread takes its records a run
at a time and writes their columns from list slices of the streams; the file must be
the one LogWriter.record writes record by record."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest

import retriever
import retriever.log as rlog
from retriever import Flow, Latest, Pipeline, Rate, Source
from retriever._codec import encode, hash_value
from retriever._edges import Stream

_SCALARS = (int, float, str, bool, type(None))


def _script(n: int, big: int | None = None) -> list[tuple[int, Any]]:
    """(flow, output) per step: flow 0 outputs scalars of every kind (the ints up to
    msgpack's bounds; now and then a list, which goes through record()), flow 1 nothing,
    flow 2 (logged as IDs) ints, flow 3 skips a message now and then (a gap in its seqs).
    ``big``: step ``big`` outputs an int past 64 bits, which cannot be logged."""
    out: list[tuple[int, Any]] = []
    edges = (-(1 << 63), (1 << 64) - 1, 1 << 63)
    for k in range(n):
        f = k % 4
        if f == 0:
            j = k // 4
            v: Any = (j, j * 0.5, f"s{j}", j % 2 == 0, None, edges[j % 3])[j % 6]
            if j % 131 == 7:
                v = [j, j]
            if k == big:
                v = 1 << 70
            out.append((0, v))
        elif f == 1:
            out.append((1, None))
        else:
            out.append((f, k))
    return out


def _write(n: int, *, fast: bool, big: int | None = None) -> tuple[bytes, list[Any]]:
    streams = [Stream(f"f{i}.out") for i in (0, 2, 3)]
    outs: dict[int, Stream | None] = {0: streams[0], 1: None, 2: streams[1], 3: streams[2]}
    buf = io.BytesIO()
    w = rlog.LogWriter(buf, ir_json="{}", compression="lz4", flush_interval=60.0)
    w.bind(
        streams,
        [
            (f"f{f}", (), [], outs[f], f != 2)  # flow 2 logs IDs only
            for f in range(4)
        ],
    )
    ticks = [0] * 4
    wall_end = 1000
    recs = []
    for k, (f, v) in enumerate(_script(n, big)):
        key = (k * 1000) << 20
        st = outs[f]
        out = None
        if st is not None:
            if f == 3 and k % 7 == 3:
                st.append(key | 1, k * 1000, -1)  # a message no logged record output
            out = st.append(key | 1, k * 1000, v)
        ws = wall_end
        wall_end += 10 + k % 3
        rec = (f, ticks[f], key, None, (), out, None, None, wall_end, None)
        ticks[f] += 1
        recs.append(rec)
        scalar = out is None or type(st.values[out]) in _SCALARS  # type: ignore[union-attr]
        if fast and k and scalar and w.record_next(rec):
            continue
        if out is None:
            values: Any = ()
        elif scalar:
            values = w.SCALAR
        else:
            values = (encode(st.values[out]),)  # type: ignore[union-attr]
        try:
            w.record(rec, ws, values)
        except retriever.LogError:
            break  # the unloggable int (big=): what reached the file stays
    if big is None:
        w.close()
        assert w.statistics()["dropped"] == 0
    else:
        with pytest.raises(retriever.LogError, match=rf"cannot log f0.out#{big // 4}: integer"):
            w.close()
        assert w.statistics()["dropped"] >= 1
    return buf.getvalue(), recs


@pytest.mark.parametrize("n", [1, 3, 255, 256, 257, 3001])
def test_record_next_writes_the_file_record_writes(n):
    fast, recs = _write(n, fast=True)
    slow, _ = _write(n, fast=False)
    assert fast == slow
    r = rlog.open(io.BytesIO(fast))
    steps = list(r.steps())
    assert [(s.flow, s.tick, s.tag[0]) for s in steps] == [
        (f"f{rec[0]}", rec[1], rec[2] >> 20) for rec in recs
    ]
    assert [s.wall_end for s in steps] == [rec[8] for rec in recs]
    assert [s.wall_start for s in steps] == [1000] + [rec[8] for rec in recs[:-1]]
    script = _script(n)
    for s, (f, v) in zip(steps, script, strict=True):
        if f == 1:
            assert s.outputs == []
            continue
        (mid,) = s.outputs
        assert s.output_hashes == [hash_value(v)]
        if f != 2:
            assert r.message(mid).value == v


def test_record_next_declines_what_it_cannot_take():
    st = Stream("a.out")
    for background in (False, True):
        w = rlog.LogWriter(io.BytesIO(), ir_json="{}", background=background)
        w.bind([st], [("a", (), [], st, True)])
        rec = (0, 0, 0, None, (), None, None, None, 5, None)
        w.record(rec, 1, ())
        # Without a writer thread every record goes through record().
        assert w.record_next(rec) is background
        w.close()
        assert w.record_next(rec) is False


def test_an_int_past_64_bits_stops_both_the_same_way():
    fast, _ = _write(6000, fast=True, big=4004)
    slow, _ = _write(6000, fast=False, big=4004)
    assert fast == slow
    steps = list(rlog.open(io.BytesIO(fast)).steps())
    assert len(steps) == 4004  # every record before the bad one


class _Mixed(Source):
    """Outputs of every kind the sim logs: scalars (record_next), now and then a list or
    an array (record), and sometimes nothing."""

    def step(self, inp: Any) -> Any:
        k = self.tick
        if k % 11 == 5:
            return [k, "x"]
        if k % 13 == 6:
            return np.full(3, k, np.int64)
        return (k, k * 0.25, f"v{k}", k % 2 == 0, None)[k % 5]


class _Sum(Flow):
    def step(self, inp: Any) -> int:
        (x,) = inp
        return x if type(x) is int else -1


def test_a_sim_log_of_mixed_outputs_reads_back_as_the_run(tmp_path, monkeypatch):
    taken = []
    record_next = rlog.LogWriter.record_next

    def counting(self: Any, rec: Any) -> bool:
        ok = record_next(self, rec)
        taken.append(ok)
        return ok

    monkeypatch.setattr(rlog.LogWriter, "record_next", counting)
    with Pipeline("Mixed") as pipe:
        (_Mixed(name="src") @ Rate(hz=500)).then(_Sum(name="sum") @ Rate(hz=300), sync=Latest())
    path = tmp_path / "mixed.mcap"
    res = pipe.run(until=4.0, log=str(path))
    assert res.faults == []
    n = sum(c["steps"] for c in res.counts.values())
    assert taken.count(True) > n * 0.8  # the sim's hot path took most records
    r = rlog.open(path)
    assert list(r.steps()) == list(res.steps())
    outputs = 0
    for s in r.steps("src"):
        if not s.outputs:  # a step that returned None output nothing
            continue
        (mid,) = s.outputs
        outputs += 1
        got, want = r.message(mid).value, res.message(mid).value
        if isinstance(want, np.ndarray):
            assert np.array_equal(got, want)
        else:
            assert got == want and type(got) is type(want)
    assert outputs > 1500
