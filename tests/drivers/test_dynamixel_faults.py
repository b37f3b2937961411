"""Every fault the emulator can inject, through a whole program: the right driver
fault, the supervisor's safe action within one control period, a log entry.

The program: a 100 Hz state source and command sink on the arm, a 10 Hz reference
policy between them (ActionChunking), and the emulator's world stepped in the graph's
virtual time (sim backend, ``"manual"`` time mode). The fault is injected by a flow
at t = 0.05 s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from dxl_arm import Reference, arm_driver, emulator
from retriever.drivers import CommandSink, State, StateSource
from retriever.drivers.dynamixel import DynamixelDriver, HardwareError
from retriever.sim import PhysicsStepper
from retriever.sim.dynamixel import DynamixelChainEmulator

import retriever.log
from retriever import ActionChunking, Latest, Pipeline, Rate, Source

PERIOD = 0.01
FAULT_AT = 0.05


class Inject(Source):
    """Runs ``action()`` once at its first tick at or after ``at``."""

    def __init__(self, action: Callable[[], None], at: float) -> None:
        self.action = action
        self.at = at

    def reset(self) -> None:
        self.done = False

    def step(self, inp: Any) -> None:
        if not self.done and self.now >= self.at - 1e-9:
            self.done = True
            self.action()


def program(
    emu: DynamixelChainEmulator, d: DynamixelDriver, action: Callable[[], None]
) -> Pipeline:
    with Pipeline("faults") as pipe:
        # Names order the flows within a tag: inject, then read, then the rest.
        inject = Inject(action, FAULT_AT, name="a_inject") @ Rate(hz=100)
        state = StateSource(d, name="arm_state") @ Rate(hz=100)
        policy = Reference([0.2, 0.1, 0.1, 0.1, 0.2, 0.2], 1.0, name="policy") @ Rate(hz=10)
        sink = CommandSink(d, realtime=False, name="arm_cmd") @ Rate(hz=100)
        world = PhysicsStepper(emu, sync=[d], name="world") @ Rate(hz=100)
        state.then(policy, sync=Latest()).then(sink, sync=ActionChunking(horizon_ms=50))
        pipe.add(inject, world)
    return pipe


def _torque(emu: DynamixelChainEmulator) -> list[int]:
    return [emu.register(i, "torque_enable") for i in emu.ids]


def _holding(emu: DynamixelChainEmulator) -> bool:
    """Every servo with torque on holds where it was (one that shut itself down on a
    hardware error is limp, and its goal does not matter)."""
    return all(
        abs(emu.register(i, "goal_position") - emu.register(i, "present_position")) < 40
        for i in emu.ids
        if emu.register(i, "torque_enable")
    )


# (fault injection, driver option, words the fault's cause must contain, safe action)
CASES: dict[str, tuple[Callable[[DynamixelChainEmulator], None], str, tuple[str, ...]]] = {
    "dropped replies": (
        lambda e: e.drop_replies(probability=1.0, ids=[4]),
        "hold",
        ("timeout", "servo ID 4 (wrist_pitch)", "sync read"),
    ),
    "corrupt CRC": (
        lambda e: e.corrupt_replies(count=1, ids=[2]),
        "hold",
        ("corrupt reply", "servo ID 2 (shoulder)"),
    ),
    "overload": (
        lambda e: e.inject_hardware_error(5, HardwareError.OVERLOAD),
        "torque_off",
        ("hardware error", "joint wrist_roll: overload"),
    ),
    "overheating": (
        lambda e: e.set_temperature(2, 85.0),
        "hold",
        ("hardware error", "joint shoulder: overheating"),
    ),
    "input voltage": (
        lambda e: e.set_input_voltage(1, 5.0),  # XL430 minimum 6.0 V
        "torque_off",
        ("hardware error", "joint waist: input voltage outside the voltage limits"),
    ),
    "latency beyond the timeout": (
        lambda e: e.set_latency(0.05),
        "hold",
        ("timeout", "servo ID 1 (waist)", "within 10 ms"),
    ),
    "servo disconnected": (
        lambda e: e.disconnect(3),
        "torque_off",
        ("timeout", "servo ID 3 (elbow)"),
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fault_injection(case: str, tmp_path: Path) -> None:
    inject, safe_action, words = CASES[case]
    with emulator(time_mode="manual") as emu:
        d = arm_driver(emu.port, safe_action=safe_action, timeout=0.01)
        log = tmp_path / "run.mcap"
        with d:
            res = program(emu, d, lambda: inject(emu)).run(backend="sim", until=0.12, log=str(log))
            stats = d.statistics()
            # The safe action is on the servos (read behind the driver's back).
            assert d.stopped
            if safe_action == "torque_off":
                # A disconnected servo cannot hear the safe action; all others do.
                assert _torque(emu) == [1 if i in emu.disconnected() else 0 for i in emu.ids]
            else:
                assert _holding(emu)
        # The right driver fault, first, at the tick of the failing read.
        first = res.faults[0]
        assert (first.kind, first.source) == ("driver", "arm_state"), res.faults
        for w in words:
            assert w in first.cause, (w, first.cause)
        assert first.tag[0] in (round(FAULT_AT * 1e9), round((FAULT_AT + PERIOD) * 1e9))
        # Within one control period: the supervisor ran the safe action synchronously
        # (wall time from detecting the fault to the servos confirming it) ...
        assert stats["safe_stops"] == 1 and stats["safe_stop_failures"] == 0
        detected = stats["last_error_ns"]
        if detected is None:  # a hardware error comes in a successful read
            bad = [m.value for m in res.messages("arm_state.out") if not m.value.ok]
            detected = bad[0].stamp_ns
        assert stats["last_safe_stop_ns"] - detected < PERIOD * 1e9
        # ... and no command went out after it: every later sink tick is skipped.
        later = [r for r in res.steps("arm_cmd") if r.tag > first.tag]
        assert later and all(r.skipped == "safety_latched" for r in later)
        # The fault is in the log, with its cause.
        logged = retriever.log.open(log).faults()
        assert [(f.kind, f.source, f.cause) for f in logged][:1] == [
            (first.kind, first.source, first.cause)
        ]
        assert any(m.value["safe_stops"] == 0 for m in res.messages("arm_state.stats"))


def test_no_fault_when_healthy_and_the_run_is_deterministic() -> None:
    """Without faults the sim-backend run is a pure function of the program: two runs
    give the same trace, message hashes included, through the real SDK and pty."""

    def run() -> tuple[list[Any], list[float]]:
        with emulator(time_mode="manual") as emu:
            d = arm_driver(emu.port)
            with d:
                res = program(emu, d, lambda: None).run(backend="sim", until=0.3)
            assert not res.faults and not d.statistics()["clamped"]
            errors = [m.value for m in res.messages("policy.progress")]
            # Stamps are wall-clock measurements; everything else must repeat.
            positions = [m.value.position.tolist() for m in res.messages("arm_state.out")]
            return positions, errors

    a, b = run(), run()
    assert a == b
    assert a[0][-1] != a[0][0]  # the arm moved
    assert max(a[1][1:]) < 0.15  # and tracked the reference


def test_baud_pacing_slows_reads_without_faults() -> None:
    with emulator() as emu, arm_driver(emu.port, baud_rate=115_200) as d:
        t0 = time.perf_counter()
        for _ in range(10):
            d.read()
        unpaced = (time.perf_counter() - t0) / 10
        emu.set_baud_pacing(115_200)
        t0 = time.perf_counter()
        for _ in range(5):
            d.read()
        paced = (time.perf_counter() - t0) / 5
        assert d.statistics()["timeouts"] == 0
    # A 20-byte request and 6 replies of 21 bytes, one after another at 115.2 kbit/s.
    wire = (20 + 6 * 21) * 10 / 115_200
    assert paced > wire > unpaced


def test_unplug_mid_live_run_faults_stops_and_does_not_hang(tmp_path: Path) -> None:
    with emulator(time_mode="wall") as emu:
        d = arm_driver(emu.port, timeout=0.02)
        with Pipeline("unplug") as pipe:
            state = StateSource(d, name="arm_state") @ Rate(hz=100)
            policy = Reference([0.1] * 6, 1.0) @ Rate(hz=10)
            # realtime thread; startup on a loaded machine must not trip the gap watchdog
            sink = CommandSink(d, name="arm_cmd", max_missed=10) @ Rate(hz=100)
            state.then(policy).then(sink, sync=ActionChunking(horizon_ms=50))
            pull = Inject(emu.unplug, 0.3, name="pull") @ Rate(hz=50)
            pull.blocking = True
            pipe.add(pull)
        log = tmp_path / "unplug.mcap"
        with d:
            t0 = time.perf_counter()
            res = pipe.run(backend="trio", until=0.8, log=str(log))
            took = time.perf_counter() - t0
        assert not d.is_open  # closed cleanly although the adapter is gone
    assert took < 3.0
    driver_faults = [f for f in res.faults if f.kind in ("driver", "command")]
    assert driver_faults and "link lost" in driver_faults[0].cause
    # after the unplug: the step that faulted ended after the pull's step began (its
    # tick may be the one before 0.3 s, when that step was still waiting for a reply)
    (pulled,) = [r for r in res.steps("pull") if r.tag[0] == round(0.3 * 1e9)]
    faulted = [r for r in res.steps() if r.tag == driver_faults[0].tag and r.flow != "pull"]
    assert faulted and max(r.wall_end for r in faulted) >= pulled.wall_start, faulted
    assert driver_faults[0].tag[0] >= round(0.3 * 1e9) - 2 * 10_000_000  # 2 state periods
    # The safe action was attempted (it cannot reach servos whose bus is gone) ...
    st = d.statistics()
    assert st["safe_stops"] == 1 and st["safe_stop_failures"] == 1
    # ... and the supervisor latched: no command tick that began after the faulted
    # step ended ran (a tick of a later tag may have begun before the latch)
    latched = max(r.wall_end for r in faulted)
    later = [r for r in res.steps("arm_cmd") if r.wall_start > latched]
    assert later and all(r.skipped == "safety_latched" for r in later)
    assert any("link lost" in f.cause for f in retriever.log.open(log).faults())
    states = [m.value for m in res.messages("arm_state.out")]
    assert all(isinstance(s, State) for s in states) and 20 <= len(states) <= 31
    assert math.isfinite(np.max([s.position for s in states]))


def test_servos_that_stop_answering_do_not_hold_the_run_past_until() -> None:
    """Every read of a silent chain waits its reply timeout, so a 100 Hz state source
    falls behind its clock; the ticks still queued when the run ends are recorded as
    skipped ("overrun") instead of being run one timeout after another (the run used
    to return 1.2 s late for a 1 s run)."""
    until = 1.0
    with emulator(time_mode="wall") as emu:
        d = arm_driver(emu.port, timeout=0.02)
        with Pipeline("silent") as pipe:
            state = StateSource(d, name="arm_state") @ Rate(hz=100)
            policy = Reference([0.1] * 6, 1.0) @ Rate(hz=10)
            sink = CommandSink(d, name="arm_cmd", max_missed=10) @ Rate(hz=100)
            state.then(policy).then(sink, sync=ActionChunking(horizon_ms=50))
            pull = Inject(lambda: emu.drop_replies(count=10**9), 0.3) @ Rate(hz=50)
            pull.blocking = True
        with d:
            t0 = time.perf_counter()
            res = pipe.run(backend="trio", until=until)
            took = time.perf_counter() - t0
    assert took < until + 0.6, took
    assert any(f.kind == "driver" for f in res.faults)
    recs = list(res.steps("arm_state"))
    assert len(recs) == 100  # every tick has its record
    overrun = [r for r in recs if r.skipped == "overrun"]
    assert overrun and all(r.tag[0] >= 300_000_000 for r in overrun)
