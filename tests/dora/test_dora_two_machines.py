"""Two machines for real: two network namespaces joined by a veth pair, one dora
coordinator, two daemons with distinct machine IDs, one dataflow spanning both."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from retriever._dora import DoraCluster
from retriever._netns import NetnsPair

from .conftest import ROOT, SCENARIOS, env


@pytest.fixture
def machines(tmp_path) -> Iterator[tuple[NetnsPair, DoraCluster]]:
    with NetnsPair() as pair:
        cluster = DoraCluster(pair.argv, pair.addrs, ("robot", "gpu"), str(tmp_path / "dora-home"))
        try:
            yield pair, cluster
        finally:
            cluster.close()


def _scenario(pair: NetnsPair, name: str, out: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        pair.argv(0, [sys.executable, SCENARIOS, name, out, pair.addrs[0]]),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), cwd=ROOT,
        start_new_session=True,
    )  # fmt: skip


def _report(proc: subprocess.Popen[str], timeout: float = 100) -> dict:
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, err[-4000:]
    return json.loads(out.strip().splitlines()[-1])


def test_canonical_across_two_machines_gives_the_sim_trace(machines, tmp_path) -> None:
    pair, _ = machines
    r = _report(_scenario(pair, "two_canonical", str(tmp_path)))
    assert r["nodes"] == ["gpu", "robot"]
    assert r["late"] == 0
    assert r["same"], r["diff"]
    assert r["divergences"] == 0
    yml = (tmp_path / "canonical.mcap.dora" / "dataflow.yml").read_text()
    assert 'machine: "gpu"' in yml and 'machine: "robot"' in yml


def test_killing_the_second_machines_daemon_faults_the_arm_and_the_run_ends(
    machines, tmp_path
) -> None:
    pair, cluster = machines
    proc = _scenario(pair, "two_kill", str(tmp_path))
    marker = tmp_path / "arm.marks"
    end = time.monotonic() + 60
    while time.monotonic() < end and not (marker.exists() and marker.read_text()):
        time.sleep(0.05)
    assert marker.exists(), "the arm never started"
    time.sleep(0.5)
    cluster.kill_daemon(1)
    t_kill = time.time_ns()
    r = _report(proc)
    assert r["nodes"]["control"]["ended"] == "until"
    faults = [f for f in r["faults"] if f["source"] == "counter -> arm"]
    assert faults and faults[0]["kind"] == "stale"
    stops = [m for m in r["marks"] if "safe_stop" in m]
    assert stops and stops[0]["safe_stop"] > t_kill
    assert all(why == "safety_latched" for t, why in r["arm_skips"] if t > faults[0]["tag"][0])
    assert r["arm_steps"] == 400  # the arm ran to until
    assert r["logged_steps"] >= 400  # the merged log is readable
    assert r["divergences"] == 0
