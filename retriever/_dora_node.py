"""The program of one dora node of a ``dora`` run: ``python -m retriever._dora_node RUNDIR NODE``.

It rebuilds the whole program from the run's IR (class paths and recorded arguments,
as replay does: never unpickling), builds the step engine over it, and schedules only
its own flows, in tag order, on the OS clock from the run's common start time. The
other nodes' flows exist here only as streams their messages are appended to.

Time (docs/dora.md "Time"): before a step at tag τ reads a remote producer, the node
waits until that producer's node's *watermark* says nothing with tag ≤ τ can still
arrive, at most ``max_wait`` past the tick's deadline (then the port is ``late``, as on
the trio backend). A node's watermark is the smallest tag at which one of its flows can
still step — its next tick, or the smallest tag at which a remote event could still
trigger one — because every output is published at a later tag than its step. It is
sent on output ``wm`` after every tag, whether the steps there produced anything or were
skipped, with the number of messages sent on each output so far, so a receiver applies
it only once it has every message it covers.

Values travel as Arrow arrays: numeric numpy arrays as themselves (zero-copy), every
other value as its codec bytes (msgpack, never pickle). Tag, event time and sequence
number travel in dora metadata.
"""

from __future__ import annotations

import heapq
import json
import os
import signal
import sys
import traceback
from typing import Any

import numpy as np

from ._clocks import Rate
from ._codec import decode, encode
from ._engine import Engine, FlowRT, builtin_event
from ._ir import GraphIR
from ._logprogram import pipeline_from_log
from ._osclock import monotonic_ns, wall_ns
from ._pipeline import BUILTIN_EVENTS
from ._records import MICRO_BITS, Fault, tag_key

__all__ = ["NodeRun", "main"]

INF = 1 << 62
DEFAULT_MAX_WAIT_NS = 50_000_000
_POLL_S = 0.005
START_MARGIN_NS = 300_000_000  # from the last node up to t = 0
START_TIMEOUT_NS = 60_000_000_000


class _Stop(Exception):
    """The dataflow was stopped (dora STOP, SIGINT, SIGTERM)."""


class NodeRun:
    """One dora node's share of a run."""

    def __init__(self, rundir: str, name: str) -> None:
        import pyarrow as pa

        self.pa = pa
        self.rundir, self.name = rundir, name
        with open(os.path.join(rundir, "run.json")) as f:
            run = json.load(f)
        with open(os.path.join(rundir, "ir.json")) as f:
            ir = GraphIR.from_json(f.read())
        self.run_cfg = run
        wired = run["wiring"]
        me = wired["nodes"][name]
        self.me = me
        self.until_ns = round(run["until"] * 1e9)
        self.arrival = run["semantics"] == "arrival"
        self.start_wall = int(run["start_wall_ns"])
        self.lost_after_ns = round(float(run["lost_after"]) * 1e9)
        pipe = pipeline_from_log(ir, run["log"], trust=True)  # the launcher wrote this IR
        from .log import LogWriter

        opts = {"flush_interval": 0.2, **run.get("log_options", {})}
        self.writer = LogWriter(
            os.path.join(rundir, f"{name}.mcap"),
            ir_json=ir.to_json(),
            metadata={
                "seed": str(run["seed"]),
                "semantics": run["semantics"],
                "backend": "dora",
                "until": repr(float(run["until"])),
                "dora_node": name,
            },
            **opts,
        )
        self._step_wall = wall_ns()
        self.engine = eng = Engine(
            pipe,
            ir,
            until=run["until"],
            seed=run["seed"],
            semantics=run["semantics"],
            on_error=run["on_error"],
            writer=self.writer,
            on_event=self._on_event,
            wall_start=self._wall_start,
        )
        local = set(me["flows"])
        self.local = [rt for rt in eng.rt_list if rt.name in local]
        self.actuators: list[Any] = [
            rt.flow for rt in self.local if callable(getattr(rt.flow, "safe_stop", None))
        ]
        eng.supervisor.rewire(self.actuators, [self.writer.fault, self._send_fault])
        node_of = {f: n for n, d in wired["nodes"].items() for f in d["flows"]}
        sid: dict[str, str] = wired["streams"]
        # Streams this node sends, and receives.
        by_id = {i: s for s, i in sid.items()}
        self.out: list[tuple[Any, str]] = [(eng.streams[by_id[i]], i) for i in me["outputs"]]
        self.sent = {i: 0 for _, i in self.out}
        self.inputs = {i: eng.streams[s] for s, i in sid.items() if i in set(me["inputs"])}
        self.early: dict[str, dict[int, tuple[int, int, Any]]] = {i: {} for i in self.inputs}
        # The remote ports of each local flow: (port, producer node); "asap" producers
        # are never waited for (docs/design.md §3.9).
        self.remote_ports: dict[int, list[tuple[str, str]]] = {}
        for rt in self.local:
            ports = []
            for port, stream in zip(rt.port_names, rt.in_streams, strict=True):
                producer = stream.name.rpartition(".")[0]
                if producer not in local and eng.rts[producer].latency_ns is not None:
                    ports.append((port, node_of[producer]))
            self.remote_ports[rt.index] = ports
        # Watermarks heard: node -> effective tag key; pending ones wait for their messages.
        self.wm_from: list[str] = list(me["wm_from"])
        self.wm = {p: -1 for p in self.wm_from}
        self.wm_pending: dict[str, list[tuple[int, int, dict[str, int]]]] = {
            p: [] for p in self.wm_from
        }
        self.got: dict[str, int] = dict.fromkeys(self.inputs, 0)
        self.got_ev: dict[str, int] = dict.fromkeys(me["events_from"], 0)
        self.events_from = list(me["events_from"])
        self.outputs_of = {n: d["outputs"] for n, d in wired["nodes"].items()}
        self.dead: set[str] = set()  # input closed before its final watermark
        self.timed_out: dict[str, int] = {}  # node -> first missed wait (monotonic ns)
        self.lost: set[str] = set()
        self.n_ev_sent = 0
        self.events_to: dict[str, list[str]] = me["events_to"]
        self.subs = {ev: [rt for rt in rts if rt.name in local] for ev, rts in eng.subs.items()}
        self.announced = -2
        self.cur_key = INF
        self.stop_reason: str | None = None
        self.late_steps = 0
        # The schedule: (key, prio, order, payload) as in the sim (events before Rate ticks).
        self.heap: list[tuple[int, int, int, Any]] = []
        self._order = 0
        self._pending: set[tuple[int, str]] = set()
        groups: dict[tuple[Any, ...], list[FlowRT]] = {}
        for rt in self.local:
            clk = rt.flow.clock
            if isinstance(clk, Rate):
                groups.setdefault((clk.hz_exact, clk.phase_ns), []).append(rt)
        for (hz, phase), rts in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            g = [0, phase, 1_000_000_000 * hz.denominator, hz.numerator, rts]
            self._push_rate(g)
        for t_ns, ev in run["events"]:
            if self.subs.get(ev) or ev in BUILTIN_EVENTS:
                self._push_event(tag_key(int(t_ns), 0), ev)
        self.max_wait_ns = {rt.index: self._max_wait(rt, run["max_wait"]) for rt in self.local}

    # -- schedule --------------------------------------------------------------------
    def _push_rate(self, g: list[Any]) -> None:
        t = g[1] + g[0] * g[2] // g[3]
        if t < self.until_ns:
            self._order += 1
            heapq.heappush(self.heap, (t << MICRO_BITS, 1, self._order, g))

    def _push_event(self, key: int, name: str) -> None:
        if (key, name) in self._pending:
            return
        self._pending.add((key, name))
        self._order += 1
        heapq.heappush(self.heap, (key, 0, self._order, name))

    @staticmethod
    def _max_wait(rt: FlowRT, given: float | None) -> int:
        if rt.flow.realtime:
            return 0  # realtime flows never wait (docs/design.md §3.9)
        if given is not None:
            return round(given * 1e9)
        clk = rt.flow.clock
        if isinstance(clk, Rate):
            return min(DEFAULT_MAX_WAIT_NS, round(clk.period * 1e9) // 2)
        return DEFAULT_MAX_WAIT_NS

    def _wall_start(self, r: Any) -> int:
        return self._step_wall

    # -- engine hooks ------------------------------------------------------------------
    def _on_event(self, key: int, name: str) -> None:
        if self.subs.get(name) or name in BUILTIN_EVENTS:
            self._push_event(key, name)
        if name in self.events_to:
            self.n_ev_sent += 1
            self.node.send_output("ev", self.pa.array([key], type=self.pa.int64()), {"n": name})

    def _send_fault(self, fault: Fault) -> None:
        self.node.send_output(
            "fault", self.pa.array([0], type=self.pa.int64()), {"f": json.dumps(fault.to_dict())}
        )

    # -- messages ------------------------------------------------------------------------
    def _send_outputs(self) -> None:
        for stream, i in self.out:
            n = len(stream)
            while self.sent[i] < n:
                self._send(stream, i, self.sent[i])
                self.sent[i] += 1

    def _send(self, stream: Any, out_id: str, i: int) -> None:
        pa = self.pa
        v = stream.values[i]
        md: dict[str, Any] = {"k": stream.keys[i], "t": stream.ts[i], "q": i}
        if type(v) is np.ndarray and v.dtype.kind in "biuf" and v.dtype.isnative:
            md["c"] = "a"
            md["dt"] = v.dtype.str
            md["sh"] = ",".join(str(d) for d in v.shape)
            data = pa.array(np.ascontiguousarray(v).reshape(-1))
        else:
            md["c"] = "b"
            data = pa.array(np.frombuffer(encode(v), dtype=np.uint8))
        self.node.send_output(out_id, data, md)

    @staticmethod
    def _value(value: Any, md: dict[str, Any]) -> Any:
        if md["c"] == "a":
            arr = value.to_numpy(zero_copy_only=False)
            dt = np.dtype(md["dt"])
            if arr.dtype != dt:
                arr = arr.astype(dt)
            shape = tuple(int(d) for d in md["sh"].split(",")) if md["sh"] else ()
            arr = arr.reshape(shape)
            arr.flags.writeable = False
            return arr
        return decode(value.to_numpy(zero_copy_only=False).tobytes())

    def _announce(self, force: bool = False) -> None:
        """Send this node's watermark if it moved: the smallest tag key at which a
        local flow can still step (outputs are later, so every tag up to it is final)."""
        nxt = self.heap[0][0] if self.heap else INF
        wm = min(nxt, self.cur_key, self._events_bound())
        if self.arrival:
            wm -= 1  # outputs are visible at their step's own tag
        if wm > self.announced or force:
            self.announced = wm
            self._send_wm(wm)

    def _send_wm(self, wm: int) -> None:
        counts = [self.n_ev_sent, *(self.sent[i] for _, i in self.out)]
        self.node.send_output("wm", self.pa.array([wm, *counts], type=self.pa.int64()))

    def _events_bound(self) -> int:
        """The smallest tag key at which a remote event could still arrive."""
        b = INF
        for p in self.events_from:
            if p in self.dead or p in self.lost:
                continue
            w = self.wm[p]
            b = min(b, INF if w >= INF else w + 1)
        return b

    def _apply_wm(self, p: str) -> None:
        pend = self.wm_pending[p]
        outs = self.outputs_of[p]
        moved = False
        while pend:
            wm, n_ev, counts = pend[0]
            if p in self.got_ev and self.got_ev[p] < n_ev:
                break
            if any(self.got[i] < counts[i] for i in outs if i in self.got):
                break
            pend.pop(0)
            if wm > self.wm[p]:
                self.wm[p] = wm
                moved = True
        if moved:
            self.timed_out.pop(p, None)
            self.lost.discard(p)

    def _handle(self, ev: dict[str, Any]) -> None:
        kind = ev["type"]
        if kind == "INPUT":
            iid: str = ev["id"]
            md = ev.get("metadata") or {}
            if iid in self.inputs:
                self._message(iid, ev["value"], md)
            elif iid.startswith("w_"):
                p = iid[2:]
                vals = ev["value"].to_pylist()
                outs = self.outputs_of[p]
                self.wm_pending[p].append(
                    (vals[0], vals[1], dict(zip(outs, vals[2:], strict=True)))
                )
                self._apply_wm(p)
            elif iid.startswith("e_"):
                p = iid[2:]
                key = int(ev["value"].to_pylist()[0])
                name = md["n"]
                self.got_ev[p] += 1
                if self.subs.get(name) or name in BUILTIN_EVENTS:
                    self._push_event(key, name)
                self._apply_wm(p)
            elif iid.startswith("f_"):
                f = Fault.from_dict(json.loads(md["f"]))
                # Latched in another node: safe actions here, recorded where raised.
                self.engine.supervisor.mirror(f, tag_key(*f.tag) + 1)
        elif kind == "INPUT_CLOSED":
            iid = ev["id"]
            if iid.startswith("w_"):
                p = iid[2:]
                if self.wm[p] < INF:
                    self.dead.add(p)
        elif kind == "STOP" and self.stop_reason is None:
            self.stop_reason = "dora stop"

    def _message(self, iid: str, value: Any, md: dict[str, Any]) -> None:
        stream = self.inputs[iid]
        q = int(md["q"])
        early = self.early[iid]
        early[q] = (int(md["k"]), int(md["t"]), self._value(value, md))
        while len(stream) in early:  # append in sequence order (IDs are positions)
            k, t, v = early.pop(len(stream))
            stream.append(k, t, v)
            self.got[iid] += 1
        p = next((n for n, outs in self.outputs_of.items() if iid in outs), None)
        if p is not None and p in self.wm_pending:
            self._apply_wm(p)

    def _poll(self, timeout_s: float) -> None:
        ev = self.node.next(timeout=timeout_s) if timeout_s > 0 else None
        batch = [ev] if ev is not None else []
        batch.extend(self.node.drain() or [])
        for e in batch:
            if e is not None:
                self._handle(e)
        if self.stop_reason is not None:
            raise _Stop
        self._announce()

    def _poll_until(self, deadline_ns: int) -> None:
        left = deadline_ns - monotonic_ns()
        self._poll(min(max(left, 0) / 1e9, _POLL_S) if left > 0 else 0)

    # -- the loop --------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        from dora import Node

        self.node: Any = Node()
        self.engine.start(self.local)
        for rt in self.local:
            rt.fast = self.engine.step_fn(rt)
        status: dict[str, Any] = {"node": self.name, "flows": [rt.name for rt in self.local]}
        try:
            self.start_wall = self._common_start()
            self.mono0 = monotonic_ns() + (self.start_wall - wall_ns())
            status["ready_before_start_ms"] = (self.mono0 - monotonic_ns()) / 1e6
            self._announce(force=True)
            self._loop()
            status["ended"] = "until"
        except _Stop:
            status["ended"] = "stopped"
            status["stopped_by"] = self.stop_reason
            stopped = []
            for act in self.actuators:  # safe actions first, then the log
                try:
                    act.safe_stop()
                    stopped.append(getattr(act, "name", type(act).__name__))
                except Exception as e:  # one broken actuator must not stop the others
                    status.setdefault("safe_stop_errors", []).append(f"{type(e).__name__}: {e}")
            status["safe_stop"] = stopped
            self.writer.stats(
                {"dora_node": self.name, "stopped_by": self.stop_reason, "safe_stop": stopped}, 0
            )
        except Exception as e:
            status["ended"] = "error"
            notes = "; ".join(getattr(e, "__notes__", []))
            status["error"] = f"{type(e).__name__}: {e}" + (f" ({notes})" if notes else "")
            status["traceback"] = traceback.format_exc()
            return status
        self.cur_key = INF
        self._send_outputs()
        self._send_wm(INF)
        status["late_steps"] = self.late_steps
        status["dead_inputs"] = sorted(self.dead)
        status["lost_inputs"] = sorted(self.lost | set(self.timed_out))
        return status

    def _common_start(self) -> int:
        """The run's t = 0 (wall ns): the launcher's, unless the nodes came up after
        it; then the first node (by name) names a later one, START_MARGIN after all
        were up (dora returns from ``Node()`` once every node of the dataflow has)."""
        names = sorted(self.run_cfg["wiring"]["nodes"])
        if self.name == names[0]:
            t0 = max(self.start_wall, wall_ns() + START_MARGIN_NS)
            if len(names) > 1:
                self.node.send_output("t0", self.pa.array([t0], type=self.pa.int64()))
            return t0
        end = monotonic_ns() + START_TIMEOUT_NS
        while monotonic_ns() < end:
            ev = self.node.next(timeout=0.05)
            if ev is None:
                if self.stop_reason is not None:
                    raise _Stop
                continue
            if ev["type"] == "INPUT" and ev["id"] == "t0":
                return int(ev["value"].to_pylist()[0])
            self._handle(ev)
        raise RuntimeError(f"node {self.name}: no start time from node {names[0]} in 60 s")

    def _loop(self) -> None:
        until_key = self.until_ns << MICRO_BITS
        heap = self.heap
        while True:
            self._poll(0)
            key = heap[0][0] if heap else INF
            ebound = self._events_bound()
            if key >= until_key:
                if ebound >= until_key:
                    return
                # A remote event before until may still come: wait for it, bounded.
                end = self.mono0 + self.until_ns + DEFAULT_MAX_WAIT_NS
                if monotonic_ns() >= end:
                    self._mark_lost_events()
                    if self._events_bound() >= until_key:
                        return
                    continue
                self._poll_until(end)
                continue
            t_ns = key >> MICRO_BITS
            deadline = self.mono0 + t_ns
            if monotonic_ns() < deadline:
                self._poll_until(deadline)
                continue
            if ebound <= key and not self.arrival:
                if monotonic_ns() < deadline + DEFAULT_MAX_WAIT_NS:
                    self._poll_until(deadline + DEFAULT_MAX_WAIT_NS)
                    continue
                self._mark_lost_events()
                if self._events_bound() <= key:
                    continue
            self._run_tag(key, t_ns, deadline)

    def _mark_lost_events(self) -> None:
        now = monotonic_ns()
        for p in self.events_from:
            if p not in self.dead and p not in self.lost:
                first = self.timed_out.setdefault(p, now)
                if now - first >= self.lost_after_ns:
                    self.lost.add(p)

    def _run_tag(self, key: int, t_ns: int, deadline: int) -> None:
        heap = self.heap
        due: list[FlowRT] = []
        self.cur_key = key
        while heap and heap[0][0] == key:
            _, prio, _, payload = heapq.heappop(heap)
            if prio:
                payload[0] += 1
                self._push_rate(payload)
                due.extend(rt for rt in payload[4] if rt not in due)
            else:
                self._pending.discard((key, payload))
                builtin_event(self.engine.supervisor, key, payload)
                due.extend(rt for rt in self.subs.get(payload, ()) if rt not in due)
        due.sort(key=lambda rt: rt.index)
        for rt in due:
            self._step(rt, key, t_ns, deadline)
        self.cur_key = INF
        self._announce()

    def _step(self, rt: FlowRT, key: int, t_ns: int, deadline: int) -> None:
        late: list[str] = []
        if not self.arrival:
            end = deadline + self.max_wait_ns[rt.index]
            for port, p in self.remote_ports[rt.index]:
                while self.wm[p] < key:
                    if p in self.dead or p in self.lost:
                        late.append(port)
                        break
                    now = monotonic_ns()
                    if now >= end:
                        late.append(port)
                        first = self.timed_out.setdefault(p, now)
                        if now - first >= self.lost_after_ns:
                            self.lost.add(p)
                        break
                    self._poll_until(end)
        self._step_wall = wall_ns()
        if not late:
            rt.fast(key, t_ns)
        else:
            self.late_steps += 1
            eng = self.engine
            done = eng.run_step(rt, key, t_ns, frozenset(late))
            if done is not None:
                eng.finish(*done)
        self._send_outputs()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        sys.stderr.write("usage: python -m retriever._dora_node RUNDIR NODE\n")
        return 2
    rundir, name = args
    cwd = os.environ.get("RETRIEVER_DORA_CWD")
    if cwd:
        os.chdir(cwd)
    status_path = os.path.join(rundir, f"{name}.status.json")
    node: NodeRun | None = None
    try:
        node = NodeRun(rundir, name)

        def on_signal(signum: int, frame: Any) -> None:
            assert node is not None
            if node.stop_reason is None:
                node.stop_reason = signal.Signals(signum).name

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
        status = node.run()
    except Exception as e:
        status = {
            "node": name,
            "ended": "error",
            "error": f"{type(e).__name__}: {e}",
            "traceback": traceback.format_exc(),
        }
    finally:
        if node is not None:
            node.writer.close()
    with open(status_path + ".tmp", "w") as f:
        json.dump(status, f)
    os.replace(status_path + ".tmp", status_path)
    return 1 if status.get("ended") == "error" else 0


if __name__ == "__main__":
    raise SystemExit(main())
