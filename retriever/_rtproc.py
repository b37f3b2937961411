"""``realtime = "process"``: a realtime flow (and the drivers it holds) in its own process.

Measured on this machine: a step that holds the GIL (a long C call, a pure-Python
policy on another thread) starves a realtime *thread* for milliseconds to seconds;
no priority can fix that. A process has its own interpreter and GIL.

How it works (Linux, ``fork`` before trio or the log writer start any thread):

- **Input slots.** Each input edge of the flow gets a ring of 4 seqlocked slots in an
  anonymous shared mapping. When the producer publishes a message on that stream, the
  parent encodes it (the log codec: msgpack, numpy as raw bytes) into the next slot
  with its tag key, event time and seq. Before a tick the child takes, without
  locks, the newest slot whose tag <= the tick's tag — the snapshot rule — and decodes
  it only when it changed. Supported inputs: ``Latest`` and ``ActionChunking`` from
  ``Rate``-clocked producers.
- **Shared counters.** Every flow's completed-tick count (the producers' watermarks:
  an input not final at the tick is marked ``late``, never waited for), the safety
  supervisor's stop key and the run's time origin live in one shared int64 array.
- **Back to the parent.** The child runs the same engine code as every backend
  (prepare / execute / the same out tags) and sends each step's record, output values
  and events, and any fault it raises, as length-prefixed msgpack frames on a pipe; a
  trio task in the parent wakes on it (``wait_readable``), publishes the outputs to the
  graph and logs them. Same semantics, same step records, same log as thread mode.
- **Safety.** The child checks the shared stop key every tick: when a fault latches
  anywhere, it calls its flow's ``safe_stop()`` within one period and stops stepping
  the actuator-facing flow; faults it raises (gap watchdog, refused commands) latch in
  the child at once and are reported to the parent's supervisor.

Memory ordering: the seqlock relies on x86-64 store/load ordering (TSO).
"""

from __future__ import annotations

import contextlib
import gc
import mmap
import os
import signal
import struct
from typing import Any

import msgpack
import numpy as np

from ._clocks import Rate
from ._codec import decode, encode
from ._engine import Engine, FlowRT
from ._errors import ConfigError
from ._osclock import wall_ns
from ._realtime import DEFAULT_SPIN_US, RealtimeLoop
from ._records import MICRO_BITS, MICRO_MAX, Fault, RawStep, key_tag, tag_key
from ._rtsched import elevate, max_missed_of
from ._safety import NEVER

__all__ = ["ProcessFlow", "SharedCounters", "SlotRing"]

SLOTS = 4
_HDR = struct.Struct("<QqqqQ")  # seq (odd while writing), key, t_ns, index, length
_SEQ = struct.Struct("<Q")
DEFAULT_SLOT_BYTES = 1 << 20


class SlotRing:
    """A ring of seqlocked message slots in shared memory (one writer, one reader)."""

    def __init__(self, name: str, capacity: int) -> None:
        self.name = name
        self.cap = capacity
        self.stride = _HDR.size + capacity
        self.mm = mmap.mmap(-1, SLOTS * self.stride)

    def write(self, index: int, key: int, t_ns: int, value: Any) -> None:
        payload = encode(value)
        if len(payload) > self.cap:
            raise ConfigError(
                f"stream {self.name}: a {len(payload)} B message does not fit the "
                f"{self.cap} B shared-memory slot of a realtime='process' flow; set "
                "`slot_bytes` on the consuming flow"
            )
        mm, off = self.mm, (index % SLOTS) * self.stride
        (seq,) = _SEQ.unpack_from(mm, off)
        _SEQ.pack_into(mm, off, seq + 1)
        mm[off + _HDR.size : off + _HDR.size + len(payload)] = payload
        _HDR.pack_into(mm, off, seq + 1, key, t_ns, index, len(payload))
        _SEQ.pack_into(mm, off, seq + 2)

    def newest(self, key: int) -> tuple[int, int, int] | None:
        """(index, key, t_ns) of the newest message with tag key <= ``key``.

        A slot the parent is writing right now is passed over, never waited for: the
        writer may be a thread that just lost the GIL, and waiting for it here would
        hand a realtime process a millisecond stall. What is being written is a newer
        message (not yet final: its producer's watermark has not moved, so the port is
        already ``late``) overwriting the ring's oldest slot.
        """
        best = None
        mm = self.mm
        for s in range(SLOTS):
            off = s * self.stride
            seq, mkey, t_ns, idx, _n = _HDR.unpack_from(mm, off)
            if seq & 1 or _SEQ.unpack_from(mm, off)[0] != seq:
                continue  # being written (or was, during the read)
            if seq and mkey <= key and (best is None or idx > best[0]):
                best = (idx, mkey, t_ns)
        return best

    def payload(self, index: int) -> bytes | None:
        """The payload of message ``index`` if its slot still holds it (None once it
        is being overwritten)."""
        mm, off = self.mm, (index % SLOTS) * self.stride
        seq, _k, _t, idx, n = _HDR.unpack_from(mm, off)
        if seq & 1 or idx != index:
            return None
        data = bytes(mm[off + _HDR.size : off + _HDR.size + n])
        return data if _SEQ.unpack_from(mm, off)[0] == seq else None


class _SlotStream:
    """What the sync-policy code reads, backed by a slot ring (child side)."""

    def __init__(self, name: str, ring: SlotRing) -> None:
        self.name, self.ring = name, ring
        self.prefix = name + "#"
        self.msg_ids = None
        self._cache: dict[int, tuple[int, Any]] = {}
        self.values = _Col(self, 1)
        self.ts = _Col(self, 0)

    def visible(self, key: int) -> int:
        hit = self.ring.newest(key)
        if hit is None:
            return 0
        idx, _k, t_ns = hit
        if idx not in self._cache:
            data = self.ring.payload(idx)
            if data is None:  # overwritten meanwhile: a newer one is there now
                return self.visible(key)
            self._cache = {i: v for i, v in self._cache.items() if i > idx - SLOTS}
            self._cache[idx] = (t_ns, decode(data))
        return idx + 1

    def id(self, i: int) -> str:
        return f"{self.prefix}{i}"

    def ids(self, sel: Any) -> list[str]:
        from ._edges import sel_indices

        return [f"{self.prefix}{i}" for i in sel_indices(sel)]


class _Col:
    def __init__(self, s: _SlotStream, field: int) -> None:
        self.s, self.field = s, field

    def __getitem__(self, i: int) -> Any:
        return self.s._cache[i][self.field]


class SharedCounters:
    """int64 counters shared with forked children: completed ticks per flow, the
    supervisor's stop key (as its time and microstep: a tag key outgrows int64 after
    2.4 h of run time), the run's time origin on its clock, a quit flag."""

    def __init__(self, n_flows: int) -> None:
        self.n = n_flows
        self.mm = mmap.mmap(-1, 8 * (n_flows + 4))
        # int64 slots; a memoryview reads one as a Python int in ~30 ns (numpy: ~100 ns
        # plus the int()), which the realtime child does every tick
        self.a = memoryview(self.mm).cast("q")
        self.STOP_T, self.STOP_M = n_flows, n_flows + 1
        self.ORIGIN, self.QUIT = n_flows + 2, n_flows + 3
        self.set_stop(NEVER)

    def set_stop(self, stop_key: int) -> None:
        """Publish the supervisor's stop key (:data:`~._safety.NEVER`: not latched)."""
        a = self.a
        if stop_key >= NEVER:
            a[self.STOP_T] = -1
        else:
            # microstep first: a reader that sees the new time sees its microstep
            a[self.STOP_M] = stop_key & MICRO_MAX
            a[self.STOP_T] = stop_key >> MICRO_BITS

    def stop_key(self) -> int:
        t = self.a[self.STOP_T]
        return NEVER if t < 0 else tag_key(t, self.a[self.STOP_M])


class ProcessFlow:
    """Parent-side handle of one ``realtime="process"`` flow."""

    def __init__(self, live: Any, rt: FlowRT) -> None:
        self.live, self.rt = live, rt
        eng: Engine = live.engine
        for port, prod in zip(rt.ports, live.producers[rt.index], strict=True):
            if not port.process_ok:
                raise ConfigError(
                    f"edge {port.where}: realtime='process' flows take Latest or "
                    f"ActionChunking inputs, not {type(port.policy).__name__}"
                )
            if not isinstance(prod.flow.clock, Rate) or prod.latency_ns is None:
                raise ConfigError(
                    f"edge {port.where}: realtime='process' flows read Rate-clocked "
                    "producers with a fixed latency"
                )
        cap = int(getattr(rt.flow, "slot_bytes", DEFAULT_SLOT_BYTES))
        # The spin: the child sleeps until ``spin_us`` before each deadline and
        # busy-waits the rest, so the kernel's wake-up latency (~50-400 µs on a VM) is
        # paid early; it costs ``spin_us / period`` of one core.
        spin_us = getattr(rt.flow, "spin_us", DEFAULT_SPIN_US)
        if isinstance(spin_us, bool) or not isinstance(spin_us, (int, float)) or spin_us < 0:
            raise ConfigError(f"flow {rt.name}: spin_us must be a number >= 0, not {spin_us!r}")
        assert isinstance(rt.flow.clock, Rate)
        self.spin_ns = min(round(spin_us * 1e3), round(rt.flow.clock.period * 1e9) // 2)
        self.rings = [SlotRing(s.name, cap) for s in rt.in_streams]
        for ring, stream in zip(self.rings, rt.in_streams, strict=True):
            eng.taps.setdefault(stream.name, []).append(ring)
        # The parent's copy of the flow holds no open device: never call its safe_stop.
        eng.supervisor.unregister_actuator(rt.flow)  # type: ignore[arg-type]
        self.pid = 0
        self.r = self.w = -1

    # -- parent ---------------------------------------------------------------------
    def fork(self) -> None:
        self.r, self.w = os.pipe()
        pid = os.fork()
        if pid == 0:  # child
            code = 1
            try:
                os.close(self.r)
                self._child()
                code = 0
            except BaseException as e:  # report, then leave without running parent code
                self._send(["error", f"{type(e).__name__}: {e}"])
            finally:
                os._exit(code)
        self.pid = pid
        os.close(self.w)
        os.set_blocking(self.r, False)

    async def pump(self) -> None:
        """Ingest the child's frames until it closes the pipe."""
        import trio

        unp = msgpack.Unpacker(raw=False, strict_map_key=False)
        while True:
            await trio.lowlevel.wait_readable(self.r)
            try:
                data = os.read(self.r, 1 << 20)
            except BlockingIOError:
                continue
            if not data:
                break
            unp.feed(data)
            for frame in unp:
                self._ingest(frame)
        os.close(self.r)
        _pid, status = await trio.to_thread.run_sync(os.waitpid, self.pid, 0)
        if status != 0 and self.live.stopped_by is None:
            self.error = self.error or f"exit status {status}"
        if self.error:
            raise RuntimeError(f"realtime process of flow {self.rt.name} failed: {self.error}")

    error: str | None = None

    def join(self) -> None:
        """Wait for the child to exit (after a stop request)."""
        if self.pid:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(self.pid, 0)

    def _ingest(self, f: list[Any]) -> None:
        live, rt = self.live, self.rt
        eng: Engine = live.engine
        kind = f[0]
        if kind == "fault":
            eng.supervisor.report(Fault.from_dict(f[1]), from_step=f[2])
            return
        if kind == "error":
            self.error = f[1]
            return
        _, w0, outs, fields = f
        r = RawStep(*fields)
        tick, key, skipped, events = r.tick, r.key, r.skipped, r.events
        out_rec: Any = None
        if outs:
            out_key = outs[0]
            pairs = []
            for name, data in outs[1]:
                stream = rt.out_streams[name]
                value = decode(data)
                if type(value) is np.ndarray:
                    value.flags.writeable = False
                pairs.append((stream, stream.append(out_key, key >> MICRO_BITS, value)))
                eng.tap(stream, pairs[-1][1])
            out_rec = pairs[0][1] if rt.out_stream is not None else tuple(pairs)
            for ev in events or ():
                live.on_event(out_key, ev)
            if eng.writer is not None:
                for s, i in pairs:  # a write failure: the run's log fault (and no log)
                    eng.log_message(s, i, wall_ns(), full=rt.log_full)
        rt.ticks = tick + 1
        if skipped is not None:
            rt.skipped += 1
        rec = tuple(
            r._replace(
                flow=rt.index,
                sels=tuple(tuple(s) if isinstance(s, list) else s for s in r.sels),
                outs=out_rec,
                late=tuple(r.late) if r.late else None,
            )
        )
        eng.raw.append(rec)
        live.wall0[(rt.index, tick)] = w0
        if eng.writer is not None:
            eng.write_step(rec)
        live.tick_done(rt)
        live._progress()

    # -- child ----------------------------------------------------------------------
    def _send(self, frame: list[Any]) -> None:
        data = msgpack.packb(frame, use_bin_type=True)
        view = memoryview(data)
        while view:
            n = os.write(self.w, view)
            view = view[n:]

    def _child(self) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        live, rt = self.live, self.rt
        eng: Engine = live.engine
        shared: SharedCounters = live.shared
        flow = rt.flow
        slots: list[Any] = [
            _SlotStream(s.name, ring) for s, ring in zip(rt.in_streams, self.rings, strict=True)
        ]
        rt.in_streams = slots
        sup = eng.supervisor
        # In this process the safe action is this flow's own (the parent's list was
        # filtered before the fork); faults go to the parent.
        sup.rewire(
            [flow] if callable(getattr(flow, "safe_stop", None)) else [],  # type: ignore[list-item]
            [lambda f: self._send(["fault", f.to_dict(), True])],
        )
        clk = flow.clock
        assert isinstance(clk, Rate)
        elevate(rt.name)
        # Everything inherited from the parent moves to the permanent generation, so a
        # collection here scans only the child's own objects (else a full collection
        # walks the parent's whole heap and a tick is late by milliseconds).
        gc.freeze()
        clock = live.clock
        while shared.a[shared.ORIGIN] == 0:  # wait for the parent's time origin
            clock.sleep_until_ns(clock.now_ns() + 200_000)
        origin = int(shared.a[shared.ORIGIN])
        loop = RealtimeLoop(
            rt.name,
            clk,
            clock=clock,
            supervisor=sup,
            until_ns=live.until_ns,
            max_missed=max_missed_of(flow),
            spin_ns=self.spin_ns,
        )
        producers = live.producers[rt.index]

        def step(key: int, t: int) -> None:
            w0 = loop.wall_start  # read at the wake-up
            stop = shared.stop_key()
            if stop != NEVER and not sup.latched:  # latched elsewhere: stop here, now
                sup.mirror(Fault("remote", "supervisor", key_tag(stop), "latched elsewhere"), stop)
            elif stop == NEVER and sup.latched:
                sup.reset(key_tag(key))
            late = frozenset(
                p.name
                for p, prod in zip(rt.ports, producers, strict=True)
                if _watermark(prod, shared) < key
            )
            n_raw = len(eng.raw)
            done = eng.run_step(rt, key, t, late)
            out = None
            if done is not None:
                prep, outs, events = done
                if outs or events:
                    out = [eng.out_key(rt, key, t), [(o, encode(v)) for o, v in outs]]
                rec = (
                    rt.index,
                    prep.tick,
                    key,
                    None,
                    tuple(prep.sels),
                    None,
                    list(events) or None,
                    prep.detail,
                    clock.wall_ns(),
                    tuple(sorted(late)) or None,
                )
            else:  # a skipped or failed step: the engine made its record
                rec = eng.raw[n_raw]
            del eng.raw[n_raw:]  # the parent keeps the records
            self._send(["step", w0, out, list(rec)])

        loop.run(origin, step, lambda: bool(shared.a[shared.QUIT]))
        stop_fn = getattr(flow, "safe_stop", None)
        if shared.a[shared.QUIT] and callable(stop_fn):
            stop_fn()  # stopped by a signal: the safe action first
        os.close(self.w)


def _watermark(prod: FlowRT, shared: SharedCounters) -> int:
    clk = prod.flow.clock
    assert isinstance(clk, Rate) and prod.latency_ns is not None
    t_next = clk.tick_ns(shared.a[prod.index])
    lat = prod.latency_ns
    return tag_key(t_next + lat, 0) - 1 if lat > 0 else tag_key(t_next, 0)
