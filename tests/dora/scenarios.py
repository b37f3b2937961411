"""Programs the dora tests run in a private network namespace (never in the host's):
``python tests/dora/scenarios.py NAME OUTDIR [ARGS...]`` prints one JSON line.

Each scenario runs a real dora dataflow through ``pipe.run(backend="dora")`` and
reports what the test asserts on; the flows used are in ``dora_flows.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from itertools import pairwise
from typing import Any

from retriever import replay
from retriever._program import load_module

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
canonical = load_module(os.path.join(ROOT, "deploy/agents/canonical.py"))
flows = load_module(os.path.join(HERE, "dora_flows.py"))


def _trace(res: Any) -> list[Any]:
    return [r.trace_key() for r in res.steps()]


def _first_diff(a: list[Any], b: list[Any]) -> Any:
    for x, y in zip(a, b, strict=False):
        if x != y:
            return [repr(x), repr(y)]
    return None if len(a) == len(b) else f"lengths {len(a)} != {len(b)}"


def _against(res: Any, sim: Any) -> dict[str, Any]:
    """A dora run's trace against the sim's: equal, the first difference, steps, late steps."""
    a, b = _trace(res), _trace(sim)
    return {
        "same": a == b,
        "diff": _first_diff(a, b),
        "steps": len(a),
        "late": sum(1 for r in res.steps() if r.late),
    }


def canonical_run(out: str, until: str = "3", deploy: str = "") -> dict[str, Any]:
    log = os.path.join(out, "canonical.mcap")
    events = [(1.2, "teleop_event")]
    kw: dict[str, Any] = {"until": float(until), "seed": 4, "events": events}
    # keep="last:5": the result holds 5 records; steps() reads the merged log back
    res = _run_dora(canonical.build(), log, deploy, keep="last:5", **kw)
    sim = canonical.build().run(**kw)
    rep = replay(log, canonical.build())
    return {
        "kept_all": res.kept_all,
        "counts_same": res.counts == sim.counts,
        **_against(res, sim),
        "replay_steps": rep.steps,
        "divergences": len(rep.divergences),
        "log": log,
        "nodes": sorted(res.stats["nodes"]),
        "yaml": os.path.exists(log + ".dora/dataflow.yml"),
    }


def _run_dora(pipe: Any, log: str, deploy: str, **kw: Any) -> Any:
    return pipe.run(backend="dora", log=log, max_wait=1.0, deploy=deploy or None, **kw)


def _marks(path: str) -> list[dict[str, Any]]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _safety(out: str, until: float, deploy: str | None = None, **kw: Any) -> dict[str, Any]:
    marker = os.path.join(out, "arm.marks")
    log = os.path.join(out, "safety.mcap")
    res = flows.build(marker, **kw).run(
        backend="dora", until=until, log=log, max_wait=1.0, deploy=deploy
    )
    # The sim reference runs in this process: without the crash.
    ref = {k: v for k, v in kw.items() if k not in ("die_at", "stall_at")}
    sim = flows.build(os.path.join(out, "sim.marks"), **ref).run(until=until)
    arm = list(res.steps("arm"))
    from retriever.log import open as open_log

    with open_log(log) as r:
        logged_faults = [f.to_dict() for f in r.faults()]
        logged_steps = r.step_count()
    return {
        "faults": [f.to_dict() for f in res.faults],
        "logged_faults": logged_faults,
        "logged_steps": logged_steps,
        "sim_faults": [f.to_dict() for f in sim.faults],
        "marks": _marks(marker),
        "arm_skips": [[r.tag[0], r.skipped] for r in arm if r.skipped],
        "arm_steps": len(arm),
        # each record's own wall start (records are logged in batches, after the step)
        "arm_walls_in_order": all(a.wall_start < b.wall_start for a, b in pairwise(arm))
        and all(r.wall_start <= r.wall_end for r in arm),
        "arm_late": sum(1 for r in arm if r.late),
        "counter_steps": len(list(res.steps("counter"))),
        "nodes": res.stats["nodes"],
        **_against(res, sim),
        "divergences": len(replay(log, flows.build(marker, **kw)).divergences),
    }


def fault_run(out: str) -> dict[str, Any]:
    return _safety(out, 2.0, fault_at=1.0)


def death_run(out: str) -> dict[str, Any]:
    return _safety(out, 2.5, die_at=1.0)


def realtime_run(out: str) -> dict[str, Any]:
    return _safety(out, 2.0, realtime=True, arm_hz=200, staleness=None)


def starved_run(out: str) -> dict[str, Any]:
    """The realtime arm (200 Hz) shares a node with the counter, whose step at t = 1 s
    takes 80 ms: the arm's ticks after it start 16 periods late and more."""
    deploy = os.path.join(out, "one_node.toml")
    with open(deploy, "w") as f:
        f.write('[[dora.nodes]]\nname = "robot"\nflows = ["counter", "arm"]\n')
    return _safety(out, 2.0, deploy=deploy, realtime=True, arm_hz=200, staleness=None, stall_at=1.0)


def _deploy(out: str, coordinator: str, nodes: list[tuple[str, list[str], str]]) -> str:
    path = os.path.join(out, "deploy.toml")
    with open(path, "w") as f:
        f.write(f"[dora]\ncoordinator = {json.dumps(coordinator)}\ngrace = 8.0\n")
        for name, group, machine in nodes:
            f.write(f"\n[[dora.nodes]]\nname = {json.dumps(name)}\n")
            f.write(f"flows = {json.dumps(group)}\nmachine = {json.dumps(machine)}\n")
    return path


def two_canonical(out: str, coordinator: str) -> dict[str, Any]:
    """The canonical agent on two machines: the robot PC runs the camera and the
    controller, the GPU host the rest."""
    deploy = _deploy(out, coordinator, [
        ("robot", ["camera_source", "controller_flow"], "robot"),
        ("gpu", ["belief_memory_flow", "vlm_plan_flow", "exec_monitor_flow", "teleop_flow",
                 "vla_skill_flow"], "gpu"),
    ])  # fmt: skip
    return canonical_run(out, "3", deploy)


def two_kill(out: str, coordinator: str) -> dict[str, Any]:
    """The sensor on the second machine, the arm here; the test kills the second
    machine's daemon mid-run."""
    os.environ["RETRIEVER_DORA_DEPLOY"] = _deploy(out, coordinator, [
        ("sensor", ["counter"], "gpu"), ("control", ["arm"], "robot"),
    ])  # fmt: skip
    return _safety(out, 4.0)


FRAME = 32768  # float64 values: 256 KB, on dora's shared-memory path


def frames_run(out: str) -> dict[str, Any]:
    """256 KB arrays at 20 Hz, zero-copy through dora's shared memory."""
    log = os.path.join(out, "frames.mcap")
    res = flows.build_frames(FRAME).run(backend="dora", until=2.0, log=log, max_wait=1.0)
    sim = flows.build_frames(FRAME).run(until=2.0)
    return {
        **_against(res, sim),
        "nodes": {n: s["ended"] for n, s in res.stats["nodes"].items()},
        "divergences": len(replay(log, flows.build_frames(FRAME)).divergences),
    }


def renders_run(out: str) -> dict[str, Any]:
    """256 KB arrays logged as IDs at 50 Hz, read at 20 Hz: the consumer's node frees
    the arrays it can no longer read instead of copying them."""
    log = os.path.join(out, "renders.mcap")
    res = flows.build_renders(FRAME).run(backend="dora", until=2.0, log=log, max_wait=1.0)
    sim = flows.build_renders(FRAME).run(until=2.0)
    return {
        **_against(res, sim),
        "checks": [m.value for m in res.messages("render_check.out")][:3],
        "nodes": {n: s["ended"] for n, s in res.stats["nodes"].items()},
        "released": res.stats["nodes"]["render_check"]["shm_released"],
        "received": {s: n for s, (n, _) in res.stats["nodes"]["render_check"]["received"].items()},
    }


def long_run(out: str) -> dict[str, Any]:
    """A node drops what it has logged once a second: 3,200 records of a 1 kHz source,
    its reader's 3,200 messages (docs/dora.md, "Memory")."""
    log = os.path.join(out, "long.mcap")
    res = flows.build_long().run(backend="dora", until=3.2, log=log, max_wait=1.0)
    sim = flows.build_long().run(until=3.2)
    from retriever.log import open as open_log

    with open_log(log) as r:
        logged = sum(1 for rec in r.steps() if rec.flow == "ticks")
    keys = ("ended", "records_dropped", "messages_freed", "max_rss_mb", "resend_gone")
    keys += ("compact_ms_max",)
    return {
        **_against(res, sim),
        "logged_ticks": logged,
        "nodes": {n: {k: s[k] for k in keys} for n, s in res.stats["nodes"].items()},
        "divergences": len(replay(log, flows.build_long()).divergences),
    }


def modes_run(out: str) -> dict[str, Any]:
    """semantics="arrival" runs; a step that raises ends the run with DoraNodeError;
    with on_error="fault" it is a fault that stops the arm in the other node."""
    from retriever._dora import DoraNodeError

    marker = os.path.join(out, "arm.marks")
    arr = flows.build(marker, staleness=None).run(
        backend="dora", until=1.0, semantics="arrival", log=os.path.join(out, "arrival.mcap")
    )
    kept = False
    try:
        flows.build(marker, raise_at=0.5).run(backend="dora", until=1.0)
        raised = None
    except DoraNodeError as e:
        raised = str(e)
        # a run without a log keeps its temporary run directory for the message's
        # pointers into it; the test removes it
        rundir = os.path.dirname(raised.rsplit("dora output: ", 1)[-1].rstrip(")"))
        kept = os.path.isdir(rundir) and os.path.basename(rundir).startswith("retriever-dora-")
        if kept:
            shutil.rmtree(rundir)
    faulted = flows.build(marker, raise_at=0.5).run(backend="dora", until=1.0, on_error="fault")
    return {
        "arrival_semantics": arr.semantics,
        "arrival_steps": {n: c["steps"] for n, c in arr.counts.items()},
        "raised": raised,
        "kept_run_dir": kept,
        "fault_faults": [f.to_dict() for f in faulted.faults],
        "fault_arm_skips": [r.skipped for r in faulted.steps("arm") if r.tag[0] > 510_000_000],
    }


def let_run(out: str) -> dict[str, Any]:
    """A planner with latency 0.3 s that computes 0.15 s, a 50 Hz follower with the
    default max_wait (10 ms): the follower never waits for the planner's step."""
    log = os.path.join(out, "let.mcap")
    res = flows.build_let().run(backend="dora", until=2.0, log=log)
    sim = flows.build_let().run(until=2.0)
    return {
        **_against(res, sim),
        "steps": {n: c["steps"] for n, c in res.counts.items()},
        "divergences": len(replay(log, flows.build_let()).divergences),
    }


SCENARIOS = {
    "let": let_run,
    "modes": modes_run,
    "frames": frames_run,
    "renders": renders_run,
    "long": long_run,
    "two_canonical": two_canonical,
    "two_kill": two_kill,
    "canonical": canonical_run,
    "fault": fault_run,
    "death": death_run,
    "realtime": realtime_run,
    "starved": starved_run,
}

if __name__ == "__main__":
    name, outdir, *rest = sys.argv[1:]
    print(json.dumps(SCENARIOS[name](outdir, *rest)))
