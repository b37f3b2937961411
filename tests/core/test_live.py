"""The trio backend: live runs reproduce the sim trace when inputs arrive in time; late
inputs are marked and replay exactly; slow steps never stall fast clocks; faults latch
and trigger safe actions (docs/design.md §3, §5, §6)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from retriever import (
    ActionChunk,
    ActionChunking,
    Flow,
    Latest,
    Pipeline,
    Queue,
    Rate,
    Source,
    Trigger,
    Window,
    replay,
)


def trace(res: Any) -> list[tuple[Any, ...]]:
    return [
        (r.flow, r.tick, r.tag, r.consumed, r.outputs, r.output_hashes, r.skipped)
        for r in res.steps()
    ]


class Sensor(Source):
    def step(self, inp: Any) -> np.ndarray:
        return self.rng.normal(size=3)


class Work(Flow):
    """Takes 3 ms of (sleeping) work in a worker thread; declared latency 15 ms."""

    emits = ("ready",)

    def step(self, inp: Any) -> float | None:
        time.sleep(0.003)
        if inp.sensor is None:
            return None
        if self.tick % 3 == 0:
            self.emit("ready")
        return float(np.sum(inp.sensor))


class OnReady(Flow):
    def step(self, inp: Any) -> int:
        return len(inp.work)


class Mix(Flow):
    def step(self, inp: Any) -> float:
        work, ready, sensor = inp
        return (work or 0.0) + (ready or 0) + len(sensor)


def build() -> Pipeline:
    sensor = Sensor() @ Rate(hz=50)
    work = Work() @ Rate(hz=20, latency=0.015)
    ready = OnReady() @ Trigger("ready")
    mix = Mix() @ Rate(hz=40, phase=0.002)
    with Pipeline("L") as pipe:
        sensor.then(work, sync=Latest())
        work.then(ready, sync=Window(2))
        work.then(mix, sync=Latest())
        ready.then(mix, sync=Latest())
        sensor.then(mix, sync=Queue())
    return pipe


@pytest.mark.timeout(120)
def test_live_equals_sim_ten_times() -> None:
    pipe = build()
    sim = trace(pipe.run(until=1.0, seed=3))
    assert len(sim) > 100
    for _ in range(10):
        live = pipe.run(backend="trio", until=1.0, seed=3)
        assert trace(live) == sim
        assert all(c["late"] == 0 for c in live.counts.values())


def test_live_log_holds_the_measured_wall_times(tmp_path: Path) -> None:
    """Concurrent tasks interleave their records; each logged record still carries the
    wall start its own step measured, as the RunResult does."""
    from retriever import log

    res = build().run(backend="trio", until=0.5, log=str(tmp_path / "l.mcap"))
    walls = {(r.flow, r.tick): (r.wall_start, r.wall_end) for r in res.steps()}
    logged = {
        (r.flow, r.tick): (r.wall_start, r.wall_end) for r in log.open(tmp_path / "l.mcap").steps()
    }
    assert logged == walls
    assert all(a <= b for a, b in walls.values())
    # the 15 ms worker step really starts before the 3 ms of work it ends after
    assert all(b - a >= 3_000_000 for (f, _), (a, b) in walls.items() if f == "work")


class Slow(Flow):
    """Declares 20 ms latency but takes 60 ms on tick 2."""

    def step(self, inp: Any) -> int:
        if self.tick == 2:
            time.sleep(0.06)
        return self.tick


class Reader(Flow):
    def step(self, inp: Any) -> tuple[int | None, bool]:
        return (inp.slow, inp.meta["slow"].late)


def test_overrun_marks_late_and_replays_exactly() -> None:
    with Pipeline("O") as pipe:
        slow = Slow() @ Rate(hz=10, latency=0.02)
        slow.then(Reader() @ Rate(hz=100), sync=Latest())
    res = pipe.run(backend="trio", until=0.6, max_wait=0.002)
    late = [r for r in res.steps("reader") if r.late]
    assert late, "the overrun must show up as late inputs"
    first = late[0]
    assert first.late == ["slow"]
    # tick 2 is due at 0.2 s + 20 ms; the reader at 0.22 s proceeded without it
    assert first.tag[0] == 220_000_000
    assert first.consumed == {"slow": ["slow.out#1"]}
    assert res.message(first.outputs[0]).value == (1, True)
    assert res.counts["reader"]["late"] == len(late)
    assert res.stats["deadline_misses"]["slow"] >= 1
    rep = replay(res, pipe)
    assert rep.divergences == [] and rep.steps == len(list(res.steps()))


class Model(Flow):
    """A 300 ms blocking model call at 2 Hz."""

    blocking = True

    def step(self, inp: Any) -> int:
        time.sleep(0.3)
        return self.tick


class Fast(Flow):
    def step(self, inp: Any) -> int:
        return 0 if inp.model is None else inp.model


def test_blocking_model_does_not_delay_a_fast_clock() -> None:
    with Pipeline("B") as pipe:
        (Model() @ Rate(hz=2, latency=0.4)).then(Fast() @ Rate(hz=200), sync=Latest())
    res = pipe.run(backend="trio", until=1.5)
    recs = list(res.steps("fast"))
    assert len(recs) == 300
    # lateness of each 200 Hz step's start against its deadline (run start + tick time)
    start = min(r.wall_start for r in res.steps())
    lateness = np.array([(r.wall_start - start) / 1e9 - r.time for r in recs])
    # A 300 ms step blocking the loop would make ticks ~0.3 s late. The bounds are
    # generous for a loaded 2-core CI machine; the benchmark reports tight numbers.
    p50, p99 = np.percentile(lateness, [50, 99])
    assert p50 < 0.01 and p99 < 0.08, (p50, p99)
    assert res.counts["fast"]["late"] == 0


class Policy(Flow):
    """Short chunks (0.09 s) at 2 Hz; stops producing after its first tick."""

    output_types = {"out": ActionChunk}

    def step(self, inp: Any) -> ActionChunk | None:
        if self.tick > 0:
            return None
        return ActionChunk(t0=self.now, dt=0.01, actions=np.zeros((10, 2)))


class Actuator(Flow):
    """An actuator-facing controller that records when its safe action ran."""

    actuator = True

    def reset(self) -> None:
        self.safe_stops: list[int] = []

    def safe_stop(self) -> None:
        self.safe_stops.append(time.time_ns())  # wall clock, like the records

    def step(self, inp: Any) -> int:
        return 0


def _fault_run(sync: Any, until: float, events: Any = None) -> tuple[Any, Actuator]:
    act = Actuator() @ Rate(hz=100)
    with Pipeline("F") as pipe:
        (Policy() @ Rate(hz=2)).then(act, sync=sync)
    res = pipe.run(backend="trio", until=until, events=events)
    origin = min(r.wall_start for r in res.steps())  # the run's first step
    return (res, origin), act  # type: ignore[return-value]


@pytest.mark.parametrize(
    ("sync", "kind", "tag"),
    [
        (ActionChunking(horizon_ms=20, on_underrun="fault"), "underrun", (100_000_000, 0)),
        (Latest(staleness=0.55, on_stale="fault"), "stale", (560_000_000, 0)),
    ],
)
def test_contract_faults_latch_and_stop_actuators(sync: Any, kind: str, tag: Any) -> None:
    (res, t0), act = _fault_run(sync, 0.8)
    (fault,) = res.faults
    assert (fault.kind, fault.source, fault.tag) == (kind, "policy -> actuator", tag)
    assert len(act.safe_stops) == 1
    # safe action within one control period (10 ms) of the faulted tick's deadline
    # (plus scheduling slack for a loaded CI machine)
    assert (act.safe_stops[0] - t0) / 1e9 - tag[0] / 1e9 < 0.010 + 0.03
    recs = {r.tag: r for r in res.steps("actuator")}
    assert recs[tag].skipped.startswith("fault:")
    later = [r for t, r in recs.items() if t > tag]
    assert later and all(r.skipped == "safety_latched" for r in later)


def test_estop_event_live() -> None:
    (res, _), act = _fault_run(Latest(), 0.5, events=[(0.2, "estop"), (0.4, "safety_reset")])
    (fault,) = res.faults
    assert (fault.kind, fault.tag) == ("estop", (200_000_000, 0))
    recs = {r.tag[0]: r for r in res.steps("actuator")}
    assert recs[200_000_000].skipped == "safety_latched"
    assert recs[390_000_000].skipped == "safety_latched"
    assert recs[400_000_000].skipped is None  # the explicit reset
    assert len(act.safe_stops) == 1


class RTController(Actuator):
    realtime = True
    max_missed = 3


class Hog(Flow):
    """A CPU-bound step that holds the GIL for ~0.2 s: one C call (``sum`` over a
    range) never reaches a bytecode boundary, so no switch interval can preempt it."""

    def step(self, inp: Any) -> int:
        return sum(range(8_000_000)) % 7


def test_controller_starvation_in_thread_mode_faults() -> None:
    ctrl = RTController(name="ctrl") @ Rate(hz=500)
    with Pipeline("S") as pipe:
        (Hog() @ Rate(hz=1, phase=0.1)).then(ctrl, sync=Latest())
    res = pipe.run(backend="trio", until=0.8)
    starved = [f for f in res.faults if f.kind == "deadline"]
    assert starved, "GIL starvation of a realtime thread must never be silent"
    assert starved[0].source == "ctrl" and "missed 4 consecutive periods" in starved[0].cause
    assert len(ctrl.safe_stops) == 1


class RTCtrl(Flow):
    realtime = True

    def step(self, inp: Any) -> float:
        w = inp.policy
        return -1.0 if w.underrun else float(w.at(self.now)[0])


class ChunkPolicy(Flow):
    output_types = {"out": ActionChunk}

    def step(self, inp: Any) -> ActionChunk:
        return ActionChunk(t0=self.now, dt=0.05, actions=np.arange(20.0)[:, None] + self.tick)


class RTCtrlProc(RTCtrl):
    realtime = "process"


class Monitor(Flow):
    def step(self, inp: Any) -> float:
        (x,) = inp
        return -2.0 if x is None else float(x)


def build_rt(ctrl_cls: type[Flow]) -> Pipeline:
    with Pipeline("RT") as pipe:
        ctrl = ctrl_cls(name="ctrl") @ Rate(hz=200)
        # latency 12.5 ms: its chunks become visible 2.5 ms before a controller tick
        (ChunkPolicy(name="policy") @ Rate(hz=2, latency=0.0125)).then(
            ctrl, sync=ActionChunking(horizon_ms=50)
        )
        ctrl.then(Monitor(name="monitor") @ Rate(hz=10, phase=0.001), sync=Latest())
    return pipe


def test_both_realtime_modes_give_the_sim_trace(tmp_path: Path) -> None:
    sim = trace(build_rt(RTCtrl).run(until=1.2))
    thread = build_rt(RTCtrl).run(backend="trio", until=1.2)
    assert trace(thread) == sim
    proc = build_rt(RTCtrlProc).run(backend="trio", until=1.2, log=str(tmp_path / "p.mcap"))
    assert trace(proc) == sim
    assert proc.counts["ctrl"]["steps"] == 240
    # the monitor in the parent read the controller's outputs from the child
    assert [r.consumed for r in proc.steps("monitor")][1] == {"ctrl": ["ctrl.out#20"]}
    from retriever import log

    logged = list(log.open(tmp_path / "p.mcap").steps())
    assert [r.trace_key() for r in logged] == [r.trace_key() for r in proc.steps()]
    assert [r.wall_start for r in logged] == [r.wall_start for r in proc.steps()]


class NoSpin(RTCtrlProc):
    spin_us = 0  # sleep to each deadline, no busy-wait


class BadSpin(RTCtrlProc):
    spin_us = -5


def test_process_mode_spin_is_a_checked_option_not_a_semantic() -> None:
    assert trace(build_rt(NoSpin).run(backend="trio", until=0.6)) == trace(
        build_rt(RTCtrl).run(until=0.6)
    )
    from retriever import ConfigError

    with pytest.raises(ConfigError, match="spin_us must be a number >= 0, not -5"):
        build_rt(BadSpin).run(backend="trio", until=0.1)


class ProcActuator(Flow):
    """Writes to a file from the realtime process, so the test can see the child act."""

    realtime = "process"
    actuator = True

    def __init__(self, path: str) -> None:
        self.path = path

    def safe_stop(self) -> None:
        with open(self.path, "a") as f:
            f.write(f"safe_stop {time.time_ns()}\n")

    def step(self, inp: Any) -> int:
        return 0


def test_process_mode_safe_action_on_parent_fault(tmp_path: Path) -> None:
    marks = tmp_path / "marks.txt"
    with Pipeline("P") as pipe:
        (ChunkPolicy(name="policy") @ Rate(hz=2)).then(
            ProcActuator(str(marks), name="arm") @ Rate(hz=100), sync=Latest()
        )
    res = pipe.run(backend="trio", until=0.6, events=[(0.3, "estop")])
    ((_, stamp),) = [line.split() for line in marks.read_text().splitlines()]
    origin = min(r.wall_start for r in res.steps())  # the run's first step, wall clock
    # the child saw the latch within one of its periods (10 ms) of the e-stop's time
    # (plus scheduling slack for a loaded CI machine)
    assert (int(stamp) - origin) / 1e9 - 0.3 < 0.010 + 0.03
    recs = {r.tag[0]: r for r in res.steps("arm")}
    assert recs[290_000_000].skipped is None
    # the e-stop arrives at 0.3 s of wall time, racing the child's own 0.3 s tick (a
    # live event is tagged at its arrival); the next tick is stopped for sure
    assert recs[310_000_000].skipped == "safety_latched"
    assert [f.kind for f in res.faults] == ["estop"]


def test_process_mode_is_not_starved_by_the_gil() -> None:
    class Ctrl(RTCtrlProc):
        max_missed = 3

    with Pipeline("S") as pipe:
        ctrl = Ctrl(name="ctrl") @ Rate(hz=500)
        (ChunkPolicy(name="policy") @ Rate(hz=2)).then(ctrl, sync=ActionChunking(horizon_ms=10))
        (Hog() @ Rate(hz=5, phase=0.05)).then(Monitor(name="monitor") @ Rate(hz=5), sync=Latest())
    res = pipe.run(backend="trio", until=0.8)
    assert not [f for f in res.faults if f.kind == "deadline"]
    assert res.counts["ctrl"]["steps"] == 400


CHILD = """
import sys, time
from retriever import Flow, Source, Pipeline, Rate, Latest

class Cam(Source):
    def step(self, inp):
        return self.tick

class Arm(Flow):
    actuator = True
    realtime = REALTIME
    def step(self, inp):
        if self.tick == 5:
            print("running", flush=True)
        return inp.cam
    def safe_stop(self):
        print("safe_stop", flush=True)

with Pipeline("T") as pipe:
    (Cam() @ Rate(hz=50)).then(Arm() @ Rate(hz=100), sync=Latest())
res = pipe.run(backend="trio", until=30.0)
print("stopped_by", res.stats["stopped_by"], res.counts["arm"]["steps"] > 5, flush=True)
"""


@pytest.mark.parametrize("realtime", [False, "process"])
def test_sigterm_runs_safe_actions_and_stops_cleanly(tmp_path: Path, realtime: Any) -> None:
    prog = tmp_path / "child.py"
    prog.write_text(f"REALTIME = {realtime!r}\n" + textwrap.dedent(CHILD))
    p = subprocess.Popen([sys.executable, str(prog)], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    assert p.stdout.readline().strip() == "running"
    os.kill(p.pid, signal.SIGTERM)
    out, _ = p.communicate(timeout=20)
    assert p.returncode == 0
    assert out.splitlines() == ["safe_stop", "stopped_by SIGTERM True"]


def test_canonical_agent_live_has_no_late_steps() -> None:
    """The planner (trigger-clocked, reading the trigger-clocked belief) used to wait
    max_wait for the belief on every step and be marked late (30 of 30 in 60 s): a
    trigger tick left `pending` only after the inline ticks it caused had run."""
    from retriever._program import load_module

    canonical = load_module("deploy/agents/canonical.py")
    live = canonical.build().run(backend="trio", until=4.0, seed=0)
    sim = canonical.build().run(backend="sim", until=4.0, seed=0)
    assert live.counts["vlm_plan_flow"]["steps"] == 2  # at 1.5 s and 3.5 s
    assert {n: c["late"] for n, c in live.counts.items()} == dict.fromkeys(live.counts, 0)
    assert live.trace() == sim.trace()


def test_a_live_run_keeps_the_cyclic_gc_off_its_program(monkeypatch: pytest.MonkeyPatch) -> None:
    """Everything that exists when a live run starts, and what it makes every
    ``FrozenGc.EVERY`` ticks, is moved out of the cyclic GC's way: a full collection of a
    program's heap (imports, drivers, records) held the GIL for 28-55 ms, and a 500 Hz
    realtime command thread waited that long (tests/drivers/test_ur_live.py)."""
    import gc

    from retriever._engine import FrozenGc

    monkeypatch.setattr(FrozenGc, "EVERY", 50)
    calls: list[str] = []
    freeze, unfreeze = gc.freeze, gc.unfreeze

    def counted(name: str, fn: Any) -> Any:
        def call() -> None:
            calls.append(name)
            fn()

        return call

    monkeypatch.setattr(gc, "freeze", counted("freeze", freeze))
    monkeypatch.setattr(gc, "unfreeze", counted("unfreeze", unfreeze))
    before = gc.get_freeze_count()
    seen: list[tuple[int, int]] = []

    class Probe(Flow):
        def step(self, inp: Any) -> int:
            seen.append((calls.count("freeze"), gc.get_freeze_count()))
            return self.tick

    with Pipeline("gc") as pipe:
        pipe.add(Probe(name="probe") @ Rate(hz=200))
    pipe.run(backend="trio", until=1.0)
    assert len(seen) == 200
    assert seen[0][0] == 1 and seen[0][1] > before  # frozen before the first step
    assert seen[-1][0] == 1 + 199 // 50  # and again every 50 ticks
    assert calls[-1] == "unfreeze" and gc.get_freeze_count() == before  # then released
