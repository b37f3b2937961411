"""A sim run logged to MCAP reads back with the in-memory run's records (docs/design.md §7).

The logging path builds its rows straight from the sim's raw records (and encodes each
output once for its hash and the log), not through ``StepRecord``: every field must
still come out the same, for every kind of step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import retriever.log as rlog
from retriever import Flow, Latest, Pipeline, Queue, Rate, Source, Trigger
from retriever._codec import encode, hash_value
from retriever._program import load_program


class Cam(Source):
    def step(self, inp: Any) -> np.ndarray:
        return self.rng.integers(0, 255, (3, 4), dtype=np.uint8)


class Split(Flow):
    """Two outputs (one of them sometimes absent) and an event."""

    outputs = ("out", "stats")
    emits = ("seen",)

    def step(self, inp: Any) -> dict[str, Any]:
        frames = inp.cam
        if self.tick % 4 == 0:
            self.emit("seen")
        out: dict[str, Any] = {"out": {"n": len(frames), "t": self.now, "k": (self.tick, "x")}}
        if self.tick % 2:
            out["stats"] = np.float32(self.tick)
        return out


class OnSeen(Flow):
    def step(self, inp: Any) -> list[int] | None:
        return None if self.tick % 3 == 2 else [self.tick, 1]


class Flaky(Flow):
    """Fails every fifth step (on_error="fault": a skipped record and a fault)."""

    def step(self, inp: Any) -> float:
        if self.tick % 5 == 4:
            raise RuntimeError("flaky")
        return float(self.tick)


class Act(Flow):
    actuator = True

    def step(self, inp: Any) -> np.ndarray:
        return np.array([inp.split["n"] if inp.split else 0, inp.flaky or 0.0])

    def safe_stop(self) -> None:
        pass


def program() -> Pipeline:
    cam = Cam() @ Rate(hz=40)
    split = Split() @ Rate(hz=10, latency=0.02)
    on_seen = OnSeen(log="ids") @ Trigger("seen")
    flaky = Flaky() @ Rate(hz=20)
    act = Act() @ Rate(hz=50)
    with Pipeline("LogTest") as pipe:
        cam.then(split, sync=Queue(3))  # 4 frames per tick: drops, detail["dropped"]
        split.then(on_seen, sync=Latest())
        cam.then(flaky, sync=Latest())
        split.then(act, sync=Latest())
        flaky.then(act, sync=Latest())
        pipe.external_event("estop")
        pipe.external_event("safety_reset")
    return pipe


def same_as_logged(res: Any, path: Path) -> rlog.LogReader:
    r = rlog.open(path)
    got, want = list(r.steps()), list(res.steps())
    assert got == want  # the trace key: everything but wall times and detail
    assert [(s.wall_start, s.wall_end, s.detail) for s in got] == [
        (s.wall_start, s.wall_end, s.detail) for s in want
    ]
    assert r.faults() == res.faults
    assert r.drops() == res.drops
    return r


def test_a_logged_sim_run_reads_back_with_the_in_memory_records(tmp_path):
    path = tmp_path / "run.mcap"
    events = [(0.5, "estop"), (0.8, "safety_reset")]
    res = program().run(until=2.0, seed=1, log=str(path), events=events, on_error="fault")
    r = same_as_logged(res, path)
    steps = list(res.steps())
    skipped = {s.skipped.split(":")[0] for s in steps if s.skipped}
    assert {"error", "safety_latched"} <= skipped
    assert any(s.events for s in steps)
    assert any(s.detail and "dropped" in s.detail for s in steps)
    assert any(len(s.outputs) == 2 for s in steps) and any(len(s.outputs) == 1 for s in steps)
    assert {f.kind for f in res.faults} >= {"flow_error", "estop"}
    assert res.drops

    # Messages: values as in memory (ID only for log="ids"), publish time = wall end.
    logged = {m.id: m for m in r.messages()}
    memory = {m.id: m for m in res.messages()}
    assert logged.keys() == memory.keys()
    ends = {oid: s.wall_end for s in steps for oid in s.outputs}
    for mid, m in memory.items():
        lm = logged[mid]
        assert (lm.tag, lm.t_ns, lm.wall_ns) == (m.tag, m.t_ns, ends[mid])
        if mid.startswith("on_seen."):
            assert not lm.logged and lm.value is None
        else:
            assert lm.logged and encode(lm.value) == encode(m.value)


@pytest.mark.parametrize("options", [{"step_batch": 1}, {"background": False, "step_batch": 7}])
def test_every_writer_layout_gives_the_same_records(tmp_path, options):
    path = tmp_path / "run.mcap"
    res = program().run(until=1.0, seed=2, log=str(path), on_error="fault", log_options=options)
    same_as_logged(res, path)


def test_the_canonical_agent_with_action_chunks_reads_back_the_same(tmp_path):
    path = tmp_path / "agent.mcap"
    pipe = load_program("deploy/agents/canonical.py:build")
    res = pipe.run(until=3.0, seed=0, log=str(path), events=[(1.5, "teleop_event")])
    same_as_logged(res, path)
    assert any(s.detail and "chunk_index" in s.detail for s in res.steps())


VALUES = [
    0,
    -7,
    2**63 - 1,
    2**64 - 1,
    -(2**63),
    1.5,
    float("nan"),
    "é",
    b"\x00",
    None,
    True,
    [1, (2, 3)],
    {"b": 1, "a": [None]},
    np.arange(6, dtype=np.int16).reshape(2, 3),
    np.arange(6.0)[::2],
    np.float32(2.5),
    np.bool_(True),
    "x" * 5000,
]


class Values(Source):
    def step(self, inp: Any) -> Any:
        return VALUES[self.tick % len(VALUES)]


class Echo(Flow):
    def step(self, inp: Any) -> Any:
        return inp.values


@pytest.mark.parametrize("ids", [False, True], ids=["full", "ids-only"])
def test_every_kind_of_output_value_logs_its_hash_and_value(tmp_path, ids):
    """Version-2 rows leave a value's hash to the value when the log holds its codec
    bytes (scalars go as themselves into a batch's values array); the reader's hashes
    must be ``hash_value``'s, and ID-only streams carry theirs."""
    values = Values() @ Rate(hz=100)
    echo = Echo(log="ids" if ids else "full") @ Rate(hz=100)
    with Pipeline("Values") as pipe:
        values.then(echo, sync=Latest())
    path = tmp_path / "values.mcap"
    res = pipe.run(until=len(VALUES) * 2 / 100, log=str(path))
    r = same_as_logged(res, path)
    want = {m.id: m.value for m in res.messages()}
    for m in r.messages():
        if m.stream == "echo.out" and ids:
            assert not m.logged
            continue
        assert encode(m.value) == encode(want[m.id])
    for s in r.steps():
        assert s.output_hashes == [hash_value(want[i]) for i in s.outputs]
