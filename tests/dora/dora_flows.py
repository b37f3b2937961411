"""Small flows for the dora tests: a counting sensor that can fault or die at a
given time, and an arm (an actuator with a driver) whose safe action leaves a mark
in a file the test reads — the node processes are not the test's own."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from retriever import Flow, Latest, Pipeline, Rate, Source, Window
from retriever._osclock import wall_ns
from retriever.testing import InMemoryActuator


class Counter(Source):
    """Counts its ticks. ``fault_at`` (s): latch a "sensor" fault at that tick time;
    ``die_at`` (s): the node process exits at once there (a crash: no clean shutdown);
    ``raise_at`` (s): the step raises there; ``stall_at`` (s): the step takes
    ``STALL_S`` of wall time there (changing no value)."""

    STALL_S = 0.08

    def __init__(
        self,
        fault_at: float = -1.0,
        die_at: float = -1.0,
        raise_at: float = -1.0,
        stall_at: float = -1.0,
    ) -> None:
        self.fault_at, self.die_at, self.raise_at = fault_at, die_at, raise_at
        self.stall_at = stall_at

    def step(self, inp: Any) -> float:
        if self.stall_at >= 0 and abs(self.now - self.stall_at) < 1e-6:
            import time

            time.sleep(self.STALL_S)
        if self.raise_at >= 0 and self.now >= self.raise_at:
            raise ValueError(f"sensor broke at t={self.now}")
        if self.die_at >= 0 and self.now >= self.die_at:
            os._exit(17)
        if self.fault_at >= 0 and abs(self.now - self.fault_at) < 1e-6:
            self.fault("sensor", f"injected at t={self.now}")
        return float(self.tick)


class Arm(Flow):
    """Follows the counter through an :class:`InMemoryActuator`. ``marker``: a file
    the arm appends JSON lines to — ``{"started": ...}`` at its first called step and
    ``{"safe_stop": wall_ns, "tick": n}`` at each safe action."""

    actuator = True

    def __init__(self, marker: str) -> None:
        self.marker = marker
        self.driver = InMemoryActuator(dof=1)

    def _mark(self, **what: Any) -> None:
        with open(self.marker, "a") as f:
            f.write(json.dumps(what) + "\n")

    def reset(self) -> None:
        self.started = False

    def step(self, inp: Any) -> np.ndarray:
        if not self.started:
            self.started = True
            self._mark(started=wall_ns(), tick=self.tick)
        value = inp.counter if inp.counter is not None else 0.0
        return self.driver.write(np.array([value]))

    def safe_stop(self) -> None:
        self.driver.safe_stop()
        self._mark(safe_stop=wall_ns(), tick=self.tick, writes=len(self.driver.writes))


class RealtimeArm(Arm):
    """The arm as a realtime flow: it never waits for its input (docs/design.md §3.9)."""

    realtime = True


def build(
    marker: str,
    fault_at: float = -1.0,
    die_at: float = -1.0,
    raise_at: float = -1.0,
    arm_hz: float = 100,
    realtime: bool = False,
    staleness: float | None = 0.1,
    stall_at: float = -1.0,
) -> Pipeline:
    sense = Counter(
        fault_at=fault_at, die_at=die_at, raise_at=raise_at, stall_at=stall_at, name="counter"
    ) @ Rate(hz=50)
    arm = (RealtimeArm if realtime else Arm)(marker, name="arm") @ Rate(hz=arm_hz)
    with Pipeline("DoraSafety") as pipe:
        sense.then(arm, sync=Latest(staleness=staleness))
    return pipe


def from_env() -> Pipeline:
    """The program ``retriever run`` loads in the SIGINT test."""
    return build(os.environ["DORA_TEST_MARKER"], staleness=None)


class Frames(Source):
    """``n`` float64 values per tick: an array on dora's shared-memory path (>= 4 KB)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def step(self, inp: Any) -> np.ndarray:
        return np.full(self.n, float(self.tick)) + self.rng.normal(0, 1, self.n)


class FrameSum(Flow):
    def step(self, inp: Any) -> float:
        return 0.0 if inp.frames is None else float(inp.frames.sum())


def build_frames(n: int = 32768) -> Pipeline:
    src = Frames(n, name="frames") @ Rate(hz=20)
    dst = FrameSum(name="frame_sum") @ Rate(hz=20, phase=0.025)
    with Pipeline("DoraFrames") as pipe:
        src.then(dst, sync=Latest())
    return pipe


class Renders(Flow):
    """Two arrays and the tick per step, logged as IDs only (``log="ids"``): a
    consumer's dora node may free each array once a newer one is visible. The three
    travel in one dora message (two large values and a small one)."""

    outputs = ("frame", "mask", "n")

    def __init__(self, n: int) -> None:
        self.n = n

    def step(self, inp: Any) -> dict[str, Any]:
        mask = np.zeros((64, self.n // 256), dtype=bool)
        mask[self.tick % 64] = True
        return {"frame": np.full(self.n, float(self.tick)), "mask": mask, "n": self.tick}


class RenderCheck(Flow):
    """The frame's sum against the tick it came with: both from one step of the
    producer (one snapshot holds both), so a value freed too early shows here."""

    def step(self, inp: Any) -> float:
        if inp.frame is None or inp.mask is None or inp.n is None:
            return -1.0
        assert float(inp.frame.sum()) == float(inp.n) * len(inp.frame), "a wrong frame"
        assert inp.mask.shape == (64, len(inp.frame) // 256), "a wrong mask shape"
        assert np.flatnonzero(inp.mask.any(axis=1)).tolist() == [inp.n % 64], "a wrong mask"
        return float(inp.n)


def build_renders(n: int = 32768) -> Pipeline:
    src = Renders(n, name="renders", log="ids") @ Rate(hz=50)
    dst = RenderCheck(name="render_check") @ Rate(hz=20, phase=0.005)
    with Pipeline("DoraRenders") as pipe:
        src["frame"].then(dst, sync=Latest(), port="frame")
        src["mask"].then(dst, sync=Latest(), port="mask")
        src["n"].then(dst, sync=Latest(), port="n")
    return pipe


class SlowPlanner(Source):
    """Takes 0.15 s of wall time per step (a model call) within its 0.3 s latency."""

    def step(self, inp: Any) -> float:
        import time

        time.sleep(0.15)  # changes no value: only when the output is ready
        return float(self.tick)


class Follower(Flow):
    def step(self, inp: Any) -> float:
        return -1.0 if inp.slow_planner is None else inp.slow_planner


def build_let() -> Pipeline:
    planner = SlowPlanner(name="slow_planner") @ Rate(hz=2, latency=0.3)
    follower = Follower(name="follower") @ Rate(hz=50)
    with Pipeline("DoraLET") as pipe:
        planner.then(follower, sync=Latest())
    return pipe


class Ticks(Source):
    def step(self, inp: Any) -> int:
        return self.tick


class Recent(Flow):
    """The newest tick and the sum of the last 50 ms of them."""

    def step(self, inp: Any) -> list[int]:
        return [-1 if inp.ticks is None else inp.ticks, sum(inp.window)]


def build_long() -> Pipeline:
    """A 1 kHz source read at 10 Hz from another node: in a few seconds its node has
    records to drop, and the reader's node messages to free (docs/dora.md, "Memory")."""
    src = Ticks(name="ticks") @ Rate(hz=1000)
    dst = Recent(name="recent") @ Rate(hz=10, phase=0.0005)
    with Pipeline("DoraLong") as pipe:
        src.then(dst, sync=Latest())
        src.then(dst, sync=Window(duration=0.05), port="window")
    return pipe
