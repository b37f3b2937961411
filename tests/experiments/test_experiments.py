"""The paper's experiments in their smallest modes, on the backends CI has (no dora).

The commands run as a user runs them (subprocesses, outputs in a temp directory); the
tests check the files' schemas and what the experiments claim: event time gives one
trace on every backend, and the gradient through the realized graph is the gradient
of the real program (finite differences of actual sim runs), with and without torch.
"""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "experiments"))

import hybrid_dynamics as hd  # noqa: E402  (experiments/hybrid_dynamics.py)

LOCAL = ("sim", "trio", "process")


def run(script: str, *args: str, timeout: float = 100) -> str:
    done = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_latency_quick_writes_the_table_and_figure(tmp_path: Path) -> None:
    out = run(
        "latency.py", "--quick", "--trials", "8", "--backends", "channel,trio,process",
        "--out", str(tmp_path),
    )  # fmt: skip
    assert "wrote" in out
    with open(tmp_path / "latency.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == (
            "backend", "payload_bytes", "p50_us", "p99_us", "trials"
        )  # fmt: skip
        rows = list(reader)
    sizes = [8, 1 << 10, 1 << 20, 16 << 20, 64 << 20]
    assert [(r["backend"], int(r["payload_bytes"])) for r in rows] == [
        (b, s) for b in ("channel", "trio", "process") for s in sizes
    ]
    for r in rows:
        n = int(r["trials"])
        if r["backend"] != "process":
            assert n == 8, r  # every message measured once, after the warm-up
        elif int(r["payload_bytes"]) == 8:
            assert 1 <= n <= 8, r  # a periodic consumer may miss one, never count it twice
        if n:
            assert 0 < float(r["p50_us"]) <= float(r["p99_us"]) < 5e6, r
        else:  # no made-up numbers
            assert r["p50_us"] == r["p99_us"] == "", r
    assert (tmp_path / "latency.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_hybrid_event_time_is_one_trace_on_every_backend(tmp_path: Path) -> None:
    run("hybrid_dynamics.py", "--runs", "3", "--backends", ",".join(LOCAL), "--out", str(tmp_path))
    table = json.loads((tmp_path / "hybrid.json").read_text())
    assert set(table) == set(LOCAL)
    for b in LOCAL:
        assert set(table[b]) == {"event", "arrival"}
        for cell in table[b].values():
            assert set(cell) == {"traces", "grad_mean", "grad_std", "runs"}
            assert isinstance(cell["traces"], int) and cell["runs"] == 3
            assert isinstance(cell["grad_mean"], float) and isinstance(cell["grad_std"], float)
    assert table["sim"]["event"]["traces"] == 1
    runs = json.loads((tmp_path / "hybrid_runs.json").read_text())
    # Live, the guarantee holds when every input a step needs is there in time; a run
    # where one was not is recorded as such (late > 0). Every other run, on every
    # backend, has the sim's trace, impacts and gradient.
    # (trio waits up to max_wait for a late input; a realtime process never waits, so
    # under load its run may start with a late port — then it is only counted, here.)
    event = [r for r in runs if r["semantics"] == "event" and r["late"] == 0]
    assert {r["backend"] for r in event} >= {"sim", "trio"}
    for b in LOCAL:
        if not any(r["late"] for r in runs if r["backend"] == b and r["semantics"] == "event"):
            assert table[b]["event"]["traces"] == 1 and table[b]["event"]["grad_std"] == 0.0
    assert len({r["trace"] for r in event}) == 1
    assert len({tuple(r["impact_ticks"]) for r in event}) == 1 and event[0]["impact_ticks"]
    assert len({r["grad"] for r in event}) == 1
    assert (tmp_path / "hybrid.png").read_bytes()[:4] == b"\x89PNG"


def _final_height(v0: float) -> float:
    res = hd.build("sim", v0).run(backend="sim", until=hd.UNTIL, seed=0)
    return float(list(res.messages("physics.out"))[-1].value[0])


def test_realized_graph_gradient_is_the_programs_gradient(monkeypatch: pytest.MonkeyPatch) -> None:
    """The finite-difference gradient of the rebuilt graph equals the finite difference
    of the real program run at v0 +- eps (event time: the same trace either way), so
    the rebuilt graph is the program's computation, impacts included."""
    monkeypatch.setattr(hd, "JITTER", dict.fromkeys(hd.JITTER, 0.0))
    res = hd.build("sim").run(backend="sim", until=hd.UNTIL, seed=0)
    g = hd.Realized(res)
    impacts = g.check()
    assert len(impacts) >= 2  # the guard switched the graph more than once
    eps = 1e-6
    heights = []
    for v0 in (hd.V0 + eps, hd.V0 - eps):
        heights.append(_final_height(v0))
    program_fd = (heights[0] - heights[1]) / (2 * eps)
    assert g.grad_fd(eps) == pytest.approx(program_fd, rel=1e-9, abs=1e-12)
    assert g.grad_fd(eps) != pytest.approx(0.0, abs=1e-3)


def test_rebuilt_graph_refuses_a_log_it_does_not_reproduce() -> None:
    res = hd.build("sim").run(backend="sim", until=0.2, seed=0)
    g = hd.Realized(res)
    g.check()
    mid = "sensor.out#3"
    g.recorded[mid] = g.recorded[mid] + 1e-9
    with pytest.raises(AssertionError, match=re.escape(mid)):
        g.check()


def test_torch_gradient_matches_finite_differences() -> None:
    pytest.importorskip("torch", reason="torch is the optional experiments extra; CI has none")
    res = hd.build("sim").run(backend="sim", until=hd.UNTIL, seed=0)
    g = hd.Realized(res)
    assert g.grad_torch() == pytest.approx(g.grad_fd(), rel=1e-6)


def test_isolated_runs_see_only_loopback_and_leave_no_process() -> None:
    import _netns  # experiments/_netns.py

    why = _netns.available()
    if why is not None:
        pytest.skip(f"no private namespaces here: {why}")
    links = _netns.run_isolated(["ip", "-o", "link"], timeout=30).stdout.splitlines()
    assert [ln.split(":")[1].strip() for ln in links] == ["lo"]
    marker = "3141.5926"  # a sleep only this test starts
    with pytest.raises(subprocess.TimeoutExpired):
        _netns.run_isolated(["sh", "-c", f"sleep {marker} & sleep {marker}"], timeout=1)
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True, check=True)
    assert not [ln for ln in ps.stdout.splitlines() if f"sleep {marker}" in ln]
