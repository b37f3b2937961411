"""Safety across dora nodes: a fault in one node stops the actuator in another; a node
that dies becomes a staleness fault with a safe action; SIGINT stops every node, safe
actions first; a realtime actuator flow with its driver in a node of its own."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from retriever import _netns
from retriever.log import open as open_log

from .conftest import ROOT, env, scenario


def test_a_fault_in_the_sensor_node_stops_the_arm_node(tmp_path) -> None:
    r = scenario("fault", str(tmp_path))
    (fault,) = r["faults"]
    assert (fault["kind"], fault["source"], fault["tag"]) == ("sensor", "counter", [10**9, 0])
    assert r["logged_faults"] == r["faults"]  # one copy in the merged log
    (stop,) = [m for m in r["marks"] if "safe_stop" in m]
    assert stop["writes"] <= 101  # the arm's driver was stopped right after t = 1 s
    skips = dict((t, why) for t, why in r["arm_skips"])
    assert skips[1_010_000_000] == "safety_latched"
    assert all(why == "safety_latched" for t, why in r["arm_skips"] if t > 10**9)
    # The fault arrived before the arm's next tick: the sim's trace, exactly.
    assert r["same"], r["diff"]
    assert r["divergences"] == 0


def test_a_dead_node_is_a_staleness_fault_and_a_safe_action_downstream(tmp_path) -> None:
    r = scenario("death", str(tmp_path))
    assert r["nodes"]["counter"] == {"ended": "died"}
    assert r["nodes"]["arm"]["ended"] == "until"  # the run still ended at until
    assert r["nodes"]["arm"]["dead_inputs"] == ["counter"]
    (fault,) = r["faults"]
    assert fault["kind"] == "stale" and fault["source"] == "counter -> arm"
    # The counter's last message was at 0.98 s (or a little before, if one in flight
    # when it died was lost with it); its 0.1 s staleness bound ran out.
    assert 1_000_000_000 < fault["tag"][0] <= 1_100_000_000
    (stop,) = [m for m in r["marks"] if "safe_stop" in m]
    # At the faulting tick (self.tick still names the arm's previous step there).
    assert stop["tick"] == fault["tag"][0] // 10_000_000 - 1
    assert r["arm_steps"] == 250
    assert all(why == "safety_latched" for t, why in r["arm_skips"] if t > fault["tag"][0])
    # The dead node's log lost its unflushed tail, the consumer's log holds what it
    # received from it: the merged log replays exactly.
    assert r["counter_steps"] <= 50
    assert r["divergences"] == 0


def test_a_realtime_actuator_flow_with_its_driver_in_its_own_node(tmp_path) -> None:
    r = scenario("realtime", str(tmp_path))
    assert r["nodes"]["arm"]["flows"] == ["arm"]
    assert r["arm_steps"] == 400 and r["counter_steps"] == 100
    # on time: the gap watchdog, which runs in dora nodes too, saw no starved periods
    assert not r["faults"] and [m for m in r["marks"] if "safe_stop" in m] == []
    assert r["arm_walls_in_order"]
    # Realtime flows never wait for inputs: what was not there in time (the counter's
    # watermark more than one arm period late, if ever) is "late", and the record says
    # what was consumed, so the merged log still replays exactly; without a late
    # input the trace is the sim's.
    assert r["arm_late"] < 100
    assert r["same"] or r["arm_late"] > 0, r["diff"]
    assert r["divergences"] == 0


def test_a_starved_realtime_flow_in_a_dora_node_faults_and_stops_its_arm(tmp_path) -> None:
    """The gap watchdog (docs/design.md §5) runs in dora nodes too: a flow sharing the
    node stalls it 80 ms, the realtime arm misses more than ``max_missed`` (3)
    consecutive 5 ms periods, and that is a "deadline" fault: latched, the arm's safe
    action, its later ticks skipped, the fault in the merged log."""
    r = scenario("starved", str(tmp_path))
    assert r["nodes"]["robot"]["flows"] == ["arm", "counter"]
    deadline = [f for f in r["faults"] if f["kind"] == "deadline"]
    assert [f["source"] for f in deadline] == ["arm"], r["faults"]
    assert "missed 4 consecutive periods" in deadline[0]["cause"]
    t_fault = deadline[0]["tag"][0]
    assert 1_000_000_000 < t_fault < 1_200_000_000  # the ticks after the stall
    assert deadline[0] in r["logged_faults"]
    stops = [m for m in r["marks"] if "safe_stop" in m]
    assert stops, r["marks"]
    skipped = [t for t, why in r["arm_skips"] if why == "safety_latched"]
    assert skipped and min(skipped) >= t_fault and len(skipped) >= 150  # to the end
    assert r["divergences"] == 0


def test_sigint_stops_every_node_safe_actions_first_and_the_log_is_readable(tmp_path) -> None:
    marker = tmp_path / "arm.marks"
    log = tmp_path / "run.mcap"
    e = env()
    e["DORA_TEST_MARKER"] = str(marker)
    argv = [
        sys.executable, "-m", "retriever._cli", "run", "tests/dora/dora_flows.py:from_env",
        "--backend", "dora", "--until", "60", "--log", str(log),
    ]  # fmt: skip
    proc = subprocess.Popen(
        _netns.private_argv(argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=e, cwd=ROOT, start_new_session=True,
    )  # fmt: skip
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not (marker.exists() and marker.read_text()):
            time.sleep(0.1)
        assert marker.exists(), "the arm never started"
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted at" in out.splitlines()[0]
    marks = [json.loads(line) for line in marker.read_text().splitlines()]
    assert "started" in marks[0] and "safe_stop" in marks[-1]
    with open_log(str(log)) as r:
        assert r.metadata["backend"] == "dora"
        assert r.step_count("arm") >= marks[-1]["tick"] > 0
        assert r.faults() == []  # stopped by the signal, not by a fault
        stats = r.stats()
    assert {"dora_node": "arm", "stopped_by": stats[0]["stopped_by"], "safe_stop": ["arm"]} in stats


def test_arrival_semantics_a_raising_step_and_on_error_fault(tmp_path) -> None:
    r = scenario("modes", str(tmp_path))
    assert r["arrival_semantics"] == "arrival"
    assert r["arrival_steps"] == {"counter": 50, "arm": 100}
    # on_error="raise": the node's exception, with the flow, tag and tick, raised here.
    assert r["raised"].startswith(
        "dora node counter: ValueError: sensor broke at t=0.5 (in step of flow 'counter' "
        "at tag (500000000, 0) (tick 25))"
    )
    assert r["kept_run_dir"]  # the run directory the message points into was kept
    # on_error="fault": a flow_error fault there stops the arm here.
    first = r["fault_faults"][0]
    assert (first["kind"], first["source"], first["tag"]) == ("flow_error", "counter", [5e8, 0])
    assert r["fault_arm_skips"] and set(r["fault_arm_skips"]) == {"safety_latched"}
