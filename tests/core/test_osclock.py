"""The one OS-clock module: absolute-deadline sleeps, with and without the final spin."""

from __future__ import annotations

import pytest

from retriever._osclock import monotonic_ns, sleep_until_ns


@pytest.mark.parametrize("spin_ns", [0, 200_000, 10**9])
def test_sleep_until_never_returns_before_the_deadline(spin_ns: int) -> None:
    for delay in (0, 50_000, 1_000_000, -1_000_000):
        deadline = monotonic_ns() + delay
        sleep_until_ns(deadline, spin_ns)
        assert monotonic_ns() >= deadline
