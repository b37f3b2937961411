"""The one realtime loop (thread and process modes) under a virtual clock: ticks on
absolute deadlines, the wall start read at the wake-up, the gap watchdog's count of
consecutive missed periods (docs/live.md, docs/design.md §5)."""

from __future__ import annotations

from typing import Any

from retriever import Rate, VirtualClock
from retriever._realtime import RealtimeLoop
from retriever._records import tag_key
from retriever._safety import SafetySupervisor

PERIOD = 1_000_000  # 1 kHz
ORIGIN = 5_000_000  # the run's start on the clock
EPOCH = 1_700_000_000_000_000_000  # the clock's wall time at 0


def run_loop(stalls: dict[int, int], ticks: int = 12, max_missed: int = 2) -> tuple[Any, ...]:
    """Run ``ticks`` ticks; the step of tick k takes ``stalls.get(k, 0)`` ns."""
    clock = VirtualClock(ORIGIN, epoch_ns=EPOCH)
    sup = SafetySupervisor()
    loop = RealtimeLoop(
        "ctrl",
        Rate(hz=1000),
        clock=clock,
        supervisor=sup,
        until_ns=ticks * PERIOD,
        max_missed=max_missed,
    )
    seen: list[tuple[int, int, int, int]] = []
    origin = clock.now_ns()

    def step(key: int, t: int) -> None:
        seen.append((key, t, loop.wall_start, clock.now_ns() - origin))
        clock.advance(stalls.get(len(seen) - 1, 0))

    loop.run(origin, step, lambda: False)
    return seen, sup.faults, loop.watchdog.missed


def test_ticks_on_absolute_deadlines_with_their_wall_start() -> None:
    seen, faults, missed = run_loop({})
    assert [t for _, t, _, _ in seen] == [k * PERIOD for k in range(12)]
    assert [key for key, _, _, _ in seen] == [tag_key(t, 0) for _, t, _, _ in seen]
    # the wall clock of the wake-up
    assert [w for _, _, w, _ in seen] == [EPOCH + ORIGIN + t for _, t, _, _ in seen]
    assert [now for *_, now in seen] == [t for _, t, _, _ in seen]  # never late
    assert faults == [] and missed == 0


def test_watchdog_counts_consecutive_missed_periods_and_resets_on_time() -> None:
    # tick 2's step takes 3.5 periods: ticks 3 and 4 start more than a period late
    # (2 missed, max_missed=2: no fault), tick 5 less than a period late, so the count
    # resets; tick 7's step takes 4.5 periods: ticks 8, 9, 10 missed, the third faults.
    seen, faults, missed = run_loop({2: 3_500_000, 7: 4_500_000}, ticks=14)
    late = [now - t for _, t, _, now in seen]
    assert [lt > PERIOD for lt in late] == [
        False, False, False, True, True, False, False, False, True, True, True, False,
        False, False,
    ]  # fmt: skip
    assert [f.kind for f in faults] == ["deadline"]
    assert faults[0].source == "ctrl" and faults[0].tag == (seen[10][1], 0)
    assert "missed 3 consecutive periods" in faults[0].cause
    assert missed == 0  # on time again at the end
