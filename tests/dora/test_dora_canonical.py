"""The canonical wiring on dora: the sim's trace, an exactly replayable merged log."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from .conftest import ROOT, env, run_private, scenario


def cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    """``retriever ARGS`` in this namespace (reading a log needs no private one)."""
    return subprocess.run(
        [sys.executable, "-m", "retriever._cli", *args],
        capture_output=True, text=True, env=env(), cwd=ROOT, timeout=timeout, check=False,
    )  # fmt: skip


def test_canonical_on_dora_one_node_per_flow_gives_the_sim_trace(tmp_path) -> None:
    r = scenario("canonical", str(tmp_path), "3")
    assert r["nodes"] == sorted(
        [
            "camera_source",
            "vla_skill_flow",
            "controller_flow",
            "belief_memory_flow",
            "vlm_plan_flow",
            "exec_monitor_flow",
            "teleop_flow",
        ]
    )
    assert r["late"] == 0
    assert r["same"], r["diff"]
    assert r["counts_same"] and not r["kept_all"]
    assert r["steps"] > 700
    assert r["divergences"] == 0 and r["replay_steps"] > 600
    assert r["yaml"]  # the dataflow is kept next to the log
    info = cli("log", "info", r["log"])
    assert info.returncode == 0, info.stderr
    assert "backend dora" in info.stdout
    assert "controller_flow     200 Hz                600" in info.stdout
    png = tmp_path / "timeline.png"
    tl = cli("log", "timeline", r["log"], "-o", str(png), timeout=120)
    assert tl.returncode == 0, tl.stderr
    assert "7 lanes, 729 steps" in tl.stdout and png.stat().st_size > 10_000


def test_retriever_run_backend_dora_with_grouped_nodes(tmp_path) -> None:
    log = tmp_path / "run.mcap"
    done = run_private(
        [
            sys.executable,
            "-m",
            "retriever._cli",
            "run",
            "deploy/agents/canonical.py",
            "--backend",
            "dora",
            "--deploy",
            "deploy/dora/canonical.toml",
            "--until",
            "1.5",
            "--log",
            str(log),
        ],
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("Agent: ")
    assert "(backend=dora, seed=0)" in done.stdout.splitlines()[0]
    rep = cli("replay", str(log))
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "0 divergences" in rep.stdout
    nodes = (tmp_path / "run.mcap.dora" / "dataflow.yml").read_text()
    assert "id: perception" in nodes and "id: cognition" in nodes and "id: control" in nodes


def test_dora_refuses_a_namespace_that_routes_off_the_machine(monkeypatch) -> None:
    import pytest

    import retriever
    from retriever import _dora
    from retriever._program import load_module

    monkeypatch.setattr(_dora, "routes_off_machine", lambda: True)
    monkeypatch.delenv("RETRIEVER_DORA_NETWORK", raising=False)
    pipe = load_module(f"{ROOT}/deploy/agents/canonical.py").build()
    with pytest.raises(retriever.ConfigError, match="scouts by UDP multicast"):
        pipe.run(backend="dora", until=0.1)  # refused before any dora process starts


def test_default_routes_are_what_counts_as_off_the_machine(tmp_path) -> None:
    from retriever._dora import routes_off_machine

    head = "Iface\tDestination\tGateway\tFlags\tRefCnt\tUse\tMetric\tMask\tMTU\tWindow\tIRTT\n"
    host = tmp_path / "route"
    host.write_text(head + "eth0\t00000000\t010200C0\t0003\t0\t0\t0\t00000000\t0\t0\t0\n")
    veth = tmp_path / "route_veth"
    veth.write_text(head + "v0\t004DE70A\t00000000\t0001\t0\t0\t0\t00FFFFFF\t0\t0\t0\n")
    lo6 = tmp_path / "ipv6"
    lo6.write_text(
        "00000000000000000000000000000000 00 00000000000000000000000000000000 00 "
        "00000000000000000000000000000000 ffffffff 00000001 00000000 00200200       lo\n"
    )
    eth6 = tmp_path / "ipv6_eth"
    eth6.write_text(
        "00000000000000000000000000000000 00 00000000000000000000000000000000 00 "
        "fd000000000000000000000000000001 00000400 00000003 00000000 00000003     eth0\n"
    )
    assert routes_off_machine(str(host), str(lo6))
    assert not routes_off_machine(str(veth), str(lo6))
    assert routes_off_machine(str(veth), str(eth6))
    assert not routes_off_machine(str(veth), str(tmp_path / "absent"))


def test_the_docs_example_runs_as_written(tmp_path) -> None:
    import re

    text = (Path(ROOT) / "docs" / "dora.md").read_text()
    program = re.findall(r"^```python\n(.*?)^```$", text, re.S | re.M)[0]
    (tmp_path / "agent.py").write_text(program)
    e = env()
    e.pop("PYTHONPATH", None)  # the installed package, as a reader has it
    done = run_private([sys.executable, "agent.py"], cwd=str(tmp_path), env=e)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    assert lines[0] == "field: 300 steps in 2 s (backend=dora, seed=0)"
    assert (tmp_path / "field.mcap").exists()


def test_arrays_travel_through_shared_memory_with_the_sim_trace(tmp_path) -> None:
    r = scenario("frames", str(tmp_path))
    assert r["nodes"] == {"frames": "until", "frame_sum": "until"}
    assert r["steps"] == 80 and r["late"] == 0
    assert r["same"], r["diff"]
    assert r["divergences"] == 0


def test_received_arrays_leave_shared_memory_copied_or_freed_when_unreadable(tmp_path) -> None:
    r = scenario("renders", str(tmp_path))
    assert r["nodes"] == {"renders": "until", "render_check": "until"}
    assert r["late"] == 0 and r["same"], r["diff"]
    assert r["checks"][:2] == [0.0, 2.0]  # the snapshot at 5 ms sees tick 0, at 55 ms tick 2
    # the frames and masks (up to 100 each, one dora message per step with the tick)
    # that arrived, all but the newest freed without a copy (log="ids", read by Latest)
    n = r["received"]["renders.frame"]
    assert n >= 90 and r["received"] == {f"renders.{o}": n for o in ("frame", "mask", "n")}
    assert r["released"] == {"copied": 0, "dropped": 2 * (n - 1)}


def test_a_node_drops_what_it_logged_and_the_run_still_replays(tmp_path) -> None:
    r = scenario("long", str(tmp_path))
    assert r["same"], r["diff"]
    assert r["late"] == 0 and r["divergences"] == 0
    assert r["logged_ticks"] == 3200  # every record logged before it was dropped
    ticks, recent = r["nodes"]["ticks"], r["nodes"]["recent"]
    assert ticks["ended"] == recent["ended"] == "until"
    # the source's node keeps its last Engine.TAIL records (and the writer's queue);
    # its outputs are read in another node only, so each dropped record frees its one
    assert 0 < ticks["records_dropped"] <= 3200 - 1024
    assert ticks["messages_freed"] == ticks["records_dropped"]
    # the reader has 32 records, none dropped, and frees what it received but keeps
    # the last 2 s of it (for the log of a producer that dies: _log_dead_inputs)
    assert recent["records_dropped"] == 0
    assert 0 < recent["messages_freed"] <= 3200 - 2000
    assert ticks["resend_gone"] == 0
    assert 0 < ticks["compact_ms_max"] < 1000
    assert ticks["max_rss_mb"] > 10 and recent["max_rss_mb"] > 10


def test_a_message_dropped_from_memory_is_not_sent_again() -> None:
    from retriever._dora_node import NodeRun
    from retriever._edges import Stream

    node = NodeRun.__new__(NodeRun)  # only the resend bookkeeping, no dora
    out = Stream("cam.out")
    for k in range(4):
        out.append(k << 20, k, float(k))
    out.values[:2], out.keys[:2], out.ts[:2] = [None] * 2, [-1] * 2, [-1] * 2  # compacted
    node.name, node.out_by_id, node.sent = "cam", {"m0": out}, {"m0": 4}
    node.bundle_out, node.resent, node.resend_gone = {"m0": "b0"}, 0, 0
    sent: list[tuple[str, list[int]]] = []
    node._send_bundle = lambda b, msgs, extra: sent.append((b, [q for _, _, q in msgs]))
    node._resend({"p": "cam", "o": "m0", "q": [0, 1, 2, 3, 7]})  # 7: never sent
    assert sent == [("b0", [2, 3])]
    assert node.resent == 2 and node.resend_gone == 2
    node._resend({"p": "other", "o": "m0", "q": [2]})  # a nack for another node
    assert len(sent) == 1


def test_the_merge_keeps_one_copy_of_a_message_two_parts_logged(tmp_path) -> None:
    """A consumer logs what a producer that died had sent it: the merge keeps one copy
    of those, and checks only the streams several parts log (no set of every message)."""
    from retriever import log as rlog
    from retriever._dora import _shared_streams, merge_parts
    from retriever._records import Message

    from .dora_flows import build_long

    ir = build_long().compile()
    parts = [str(tmp_path / f"{n}.mcap") for n in ("ticks", "recent")]
    for path, seqs, own in ((parts[0], range(5), "ticks"), (parts[1], range(3, 6), "recent")):
        with rlog.LogWriter(path, ir_json=ir.to_json()) as w:
            for q in seqs:  # ticks 3 and 4 in both parts; 5 only in the reader's
                w.message(Message("ticks.out", q, q << 20, q, q), q)
            w.message(Message(f"{own}.mine", 0, 0, 0, 7), 0)
    assert _shared_streams(parts) == {"ticks.out"}
    info = merge_parts(parts, str(tmp_path / "merged.mcap"), ir, {}, None)
    assert info["ticks.mcap"]["messages"] == 6 and info["recent.mcap"]["messages"] == 2
    with rlog.open(str(tmp_path / "merged.mcap")) as r:
        assert [(m.seq, m.value) for m in r.messages("ticks.out")] == [(q, q) for q in range(6)]
        assert sorted(r.streams()) == ["recent.mine", "ticks.mine", "ticks.out"]


def test_a_received_array_is_copied_out_once_a_newer_one_arrived() -> None:
    import numpy as np

    from retriever._dora_node import RELEASED, NodeRun
    from retriever._edges import Stream

    backing = np.arange(4096, dtype=np.float64)  # stands in for dora buffers
    node = NodeRun.__new__(NodeRun)  # only the release bookkeeping, no dora
    copy, drop = Stream("cam.out"), Stream("render.frame")
    for k in range(3):
        for s in (copy, drop):
            view = backing[k * 1024 : (k + 1) * 1024]
            view.flags.writeable = False
            s.append(k << 20, k, view)
    copy.append(3 << 20, 3, np.zeros(4))  # small: never on the shared-memory path
    node.inputs = {"m0": copy, "m1": drop}
    node.released = {"m0": 0, "m1": 0}
    node.droppable = {"m1"}
    node.n_freed = {"dropped": 0, "copied": 0}
    node.heap, node.remote_triggered = [(2 << 20, 1, 0, None)], []
    node.cur_key = 1 << 20  # a step at tag 1 still to come: message 1 may be read
    node._release_inputs()
    assert copy.values[0].flags.owndata and not copy.values[0].flags.writeable
    assert np.array_equal(copy.values[0], backing[:1024]) and copy.values[2].flags.owndata
    assert drop.values[0] is RELEASED and drop.values[1].base is backing
    node.cur_key = 1 << 62  # the tag done: the next step is at tag 2, which reads message 2
    node._release_inputs()
    assert drop.values[1] is RELEASED and drop.values[2].base is backing
    assert node.n_freed == {"dropped": 2, "copied": 3}


def test_a_step_within_its_latency_holds_up_no_consumer(tmp_path) -> None:
    r = scenario("let", str(tmp_path))
    assert r["steps"] == {"slow_planner": 4, "follower": 100}
    assert r["late"] == 0  # the planner's watermark ran 0.3 s ahead of its step
    assert r["same"], r["diff"]
    assert r["divergences"] == 0


def test_an_event_counts_once_and_only_without_a_gap_before_it() -> None:
    from retriever._dora_node import NodeRun

    node = NodeRun.__new__(NodeRun)  # only the event bookkeeping, no dora
    node.got_ev, node.ev_ahead = {"cam": 0}, {"cam": set()}
    node.subs, node.heap, node._pending, node._order = {"shot": [object()]}, [], set(), 0
    node._event("cam", 1, 20, "shot")  # came first in a data message; event 0 is not here
    assert node.got_ev["cam"] == 0  # a watermark counting 1 event must still wait
    node._event("cam", 1, 20, "shot")  # its copy on the lossless path
    node._event("cam", 0, 10, "shot")
    assert node.got_ev["cam"] == 2 and not node.ev_ahead["cam"]
    node._event("cam", 0, 10, "shot")
    assert sorted(k for k, *_ in node.heap) == [10, 20]  # each trigger scheduled once


def test_a_message_lost_mid_stream_is_asked_for_again(monkeypatch) -> None:
    """dora's direct path can drop a data message. The watermarks that count it keep
    coming (the stream goes on), so the age of the oldest one still waiting decides
    when to ask again, not that of the newest."""
    import pyarrow as pa

    from retriever import _dora_node
    from retriever._dora_node import NACK_AFTER_NS, NodeRun

    now = [0]
    monkeypatch.setattr(_dora_node, "monotonic_ns", lambda: now[0])
    node = NodeRun.__new__(NodeRun)  # only the repair bookkeeping, no dora
    node.pa, node.dead, node.nacked, node.nacks = pa, set(), {}, 0
    node.got, node.early = {"m0": 5}, {"m0": {}}  # messages 0-4 arrived, 5 was lost
    node.gap_since, node.producer_of = {}, {"m0": "cam"}  # (no gap rule here: see below)
    sent: list[dict] = []
    node._out = lambda output, data, md=None: sent.append({"output": output, **md})
    node.wm_pending, node.heard_at = {"cam": []}, {"cam": [("m0", 2)]}
    period = 5_000_000
    for k in range(10):  # a promise every 5 ms, each counting the messages up to k + 6
        now[0] = k * period
        node.early["m0"][k + 6] = (k, k, None)  # every later message arrives
        # counts: no events, no faults, messages of m0 (the producer's one output)
        node.wm_pending["cam"].append(((k + 6) << 20, [0, 0, k + 6], now[0]))
        node._repair()
        if now[0] < NACK_AFTER_NS:
            assert sent == []
    assert sent == [{"output": "nack", "p": "cam", "o": "m0", "q": [5]}]
    assert node.nacks == 1  # once per NACK_AFTER_NS, not at every poll
    now[0] = 30_000_000 + NACK_AFTER_NS
    node._repair()
    assert len(sent) == 2 and node.nacks == 2  # and again while it does not come


def test_a_watermark_applies_only_once_what_it_counts_has_arrived() -> None:
    """A promise counts the producer's events, faults and messages per output: applied
    at once when all have arrived, else kept until they have (then the newest such)."""
    from retriever._dora_node import NodeRun

    node = NodeRun.__new__(NodeRun)  # only the watermark bookkeeping, no dora
    node.wm, node.wm_pending, node.timed_out, node.lost = {"cam": -1}, {"cam": []}, {}, set()
    node.got_ev, node.got_faults, node.got = {"cam": 1}, {}, {"m0": 3, "m1": 0}
    node.heard_at = {"cam": [("m0", 3)]}  # cam's outputs: another (not heard here), m0
    node._promise("cam", 10, [1, 0, 99, 3])  # all there: applied, nothing kept
    assert node.wm["cam"] == 10 and node.wm_pending["cam"] == []
    node.timed_out["cam"] = 5
    node._promise("cam", 20, [1, 0, 99, 4])  # message 3 of m0 is missing
    node._promise("cam", 30, [2, 0, 99, 4])  # ... and event 1
    node._promise("cam", 40, [1, 1, 99, 4])  # a fault (its events are there)
    assert node.wm["cam"] == 10 and len(node.wm_pending["cam"]) == 3
    node.got["m0"] = 4
    node._apply_wm("cam")
    assert node.wm["cam"] == 20 and [e[0] for e in node.wm_pending["cam"]] == [30, 40]
    assert "cam" not in node.timed_out  # a watermark that moves clears a missed wait
    node.got_ev["cam"], node.got_faults["cam"] = 2, 1
    node._apply_wm("cam")
    assert node.wm["cam"] == 40 and node.wm_pending["cam"] == []


def test_a_broken_daemon_connection_ends_the_node_as_disconnected() -> None:
    """A node waiting in ``next()`` without a timeout learns that its daemon is gone
    from dora's fatal error event (no send has to fail first)."""
    from retriever._dora_node import NodeRun

    node = NodeRun.__new__(NodeRun)  # only the event dispatch, no dora
    node.disconnected, node.dora_errors, node.dora_error_msgs = None, 0, []
    node._handle({"type": "ERROR", "error": "Timeout event stream error: Receiver timed out"})
    assert node.disconnected is None and node.dora_errors == 0  # a timed-out wait
    node._handle({"type": "ERROR", "error": "unrecognized node event: Reload\n..."})
    assert node.disconnected is None  # any other error is counted, not dropped
    assert (node.dora_errors, node.dora_error_msgs) == (1, ["unrecognized node event: Reload"])
    node._handle({"type": "ERROR", "error": "fatal event stream error: daemon channel broken\n..."})
    assert node.disconnected == "fatal event stream error: daemon channel broken"


def test_a_gap_in_a_stream_is_asked_for_after_a_short_grace(monkeypatch) -> None:
    """A message that came after a missing one (one producer's messages keep their
    order on a path) says it is lost sooner than any watermark: asked for
    ``NACK_GAP_NS`` later, and the stream is whole once it comes."""
    import pyarrow as pa

    from retriever import _dora_node
    from retriever._dora_node import NACK_GAP_NS, NodeRun
    from retriever._edges import Stream

    now = [0]
    monkeypatch.setattr(_dora_node, "monotonic_ns", lambda: now[0])
    node = NodeRun.__new__(NodeRun)  # only the repair bookkeeping, no dora
    node.pa, node.dead, node.nacked, node.nacks, node.wm_pending = pa, set(), {}, 0, {}
    stream = Stream("cam.out")
    node.inputs, node.got, node.early = {"m0": stream}, {"m0": 0}, {"m0": {}}
    node.gap_since, node.producer_of = {}, {"m0": "cam"}
    sent: list[dict] = []
    node._out = lambda output, data, md=None: sent.append({"output": output, **md})
    for q in (0, 1, 2, 4, 5):  # 3 is lost
        node._message("m0", q, q << 20, q, float(q))
    assert len(stream) == 3 and node.gap_since == {"m0": 0}
    now[0] = NACK_GAP_NS - 1
    node._repair()
    assert sent == []
    now[0] = NACK_GAP_NS
    node._repair()
    assert sent == [{"output": "nack", "p": "cam", "o": "m0", "q": [3]}]
    node._message("m0", 3, 3 << 20, 3, 3.0)  # the resent copy
    assert stream.values == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0] and node.gap_since == {}
    node._repair()
    assert len(sent) == 1
