"""Generated hot-path step functions.

For a flow whose inputs are all plain ``Latest()`` edges (no staleness contract), the
engine runs a step function generated here with the input loop unrolled and every
stream column bound as a local — the same technique ``collections.namedtuple`` and
``dataclasses`` use. Its publish is inlined too: for the single output ``"out"``, and
unrolled over the declared outputs of a flow with several (as ``Engine.publish``, the
generic path's, does it). The semantics are those of ``_edges.LatestPort`` and
``_engine.Engine.run_step``; the property tests check the result against an
independent reference evaluator.
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Callable
from string import Template
from typing import Any

import numpy as np

__all__ = ["make_plain_step"]

# Publish-and-record of a flow whose one output is "out", defined once: inlined into
# the generated plain steps (a call costs ~9 % of such a step, measured with callgrind)
# and compiled as the engine's publisher for every other step of such a flow
# (make_out_publisher). Inputs: tick, key, t_ns, sels, ret (None: no output), evs
# (None or the events), detail, late, out_key (None: the declared latency decides).
# The $-fields are what the publisher decides at run time (_PUBLISHER_FIELDS) and a
# generated step knows when it is made: there they are literals, so the compiler drops
# the branches they decide. $unset: out_key is None (a generated step always computes
# it). $order: check that the output tag does not go back; only a tag the backend
# measured can (a computed one is monotone: ticks increase, the latency is fixed, and
# "asap" is never before the previous output). Only a checked output can be dropped.
_PUBLISH = Template("""\
    out_rec = None
    if ret is not None or evs:
        if $unset:
            out_key = key + 1 if $zero_lat else out_key_of(rt, key, t_ns)
        if ret is not None:
            if $checks or type(ret) not in plain:
                if type(ret) is ndarray and not $checks:
                    ret.setflags(write=False)  # outputs are immutable
                else:
                    ret = checked(rt, "out", ret, key, tick)  # containers, NaN, chunk edges
            if not $checks or ret is not dropped:
                if $order and okeys and out_key < okeys[-1]:
                    raise AssertionError(f"stream {out.name}: tags must not decrease")
                out_rec = len(okeys)
                ovals.append(ret)
                ots.append(t_ns)
                okeys.append(out_key)  # last: a reader finds a message by its key
                if taps:
                    runner.tap(out, out_rec)
        for ev in evs or ():
            emit(out_key, ev)
    rec = (index, tick, key, None, sels, out_rec, evs, detail, time_ns(), late)  # RawStep
    raw_append(rec)
    w = runner.writer  # read each time: a live backend attaches it late
    if w is not None and not (
        w is runner.log_next and (out_rec is None or type(ret) in log_scalar) and w.record_next(rec)
    ):
        runner._log_step(rec)
""")

_BIND = """\
    out = rt.out_stream
    okeys, ots, ovals = out.keys, out.ts, out.values
    raw_append = runner.raw.append
    emit, checked, out_key_of = runner.emit_event, runner.checked, runner.out_key
    taps = runner.taps  # filled in place by realtime processes (see _rtproc)
    index = rt.index
"""

_PUBLISHER_FIELDS = {
    "unset": "out_key is None",
    "zero_lat": "zero_lat",
    "checks": "checks",
    "order": "True",
}

_PUBLISHER = (
    "def make(rt, runner):\n"
    + _BIND
    + "    zero_lat, checks = rt.zero_latency, rt.checks\n"
    + "    def publish_out(tick, key, t_ns, sels, ret, evs, detail=None, late=None,"
    + " out_key=None):\n"
    + "".join("    " + line + "\n" for line in _PUBLISH.substitute(_PUBLISHER_FIELDS).splitlines())
    + "    return publish_out\n"
)

_TEMPLATE = (
    """
def make(rt, runner, inputs, LazyMeta):
    flow = rt.flow
    ctx = rt.ctx
    user_step = flow.step
    inputs_cls = rt.inputs_cls
    sup = runner.supervisor
    events = []
    ctx.plain_meta = lambda sels, t_ns: LazyMeta(rt, sels, t_ns, None)
"""
    + "{bind_out}"
    + """{bind}
    def step(key, t_ns):
        tick = rt.ticks
        rt.ticks = tick + 1
        if {actuator} and sup.stop_key <= key:
            runner._skip(rt, tick, key, "safety_latched", {nones}, None)
            return
{select}
        sels = ({sels})
        inp = inputs_cls(({vals}))
        ctx.meta_inp = inp  # inp.meta: ctx.plain_meta(sels, t_ns), built if read
        ctx.meta_src = None
        ctx.meta_sels = sels
        ctx.t_ns = t_ns  # self.now: divided when read
        ctx.tick = tick
        ctx.events = events  # reused: copied into the record only when not empty
        try:
            ret = user_step(inp){outputs}
        except Exception as e:
            events.clear()  # a failed step emits nothing
            runner.step_failed(rt, tick, key, e, sels, None)
            return
        finally:
            ctx.events = None
        evs = None
        if events:
            evs = events[:]
            events.clear()
        detail = late = None
{publish}
    return step
"""
)

# Input i at tag ``key``: the newest message with tag <= key (Latest), or none. Usually
# that is the last one, or the one before it when the producer already ran at this tag.
_SELECT = """\
        n{i} = len(k{i}) - 1
        if n{i} >= 0 and k{i}[n{i}] <= key:
            v{i} = vs{i}[n{i}]
        else:
            if n{i} > 0 and k{i}[n{i} - 1] <= key:
                n{i} -= 1
            else:
                n{i} = bisect_right(k{i}, key) - 1
            if n{i} >= 0:
                v{i} = vs{i}[n{i}]
            else:
                n{i} = None
                v{i} = d{i}
"""

# A flow with several outputs, unrolled over its declared outputs: they are read
# (their names checked against the declared ones, as ``step_outputs`` does: it raises
# the contract error) inside the step's try, and published as ``Engine.publish`` does
# (the one multi-output path of every other step): in declared order, an output whose
# value is None not published, the output tag computed only when something is.
_OUTPUTS_MULTI = """
            if ret is not None and (type(ret) is not dict or not ret.keys() <= outset):
                step_outputs(ctx, ret)  # the contract error (or a dict subclass: fine)"""

_BIND_MULTI = """\
    outset = frozenset(ctx.outputs)
    raw_append = runner.raw.append
    emit, checked, out_key_of = runner.emit_event, runner.checked, runner.out_key
    taps = runner.taps
    index = rt.index
"""
_BIND_OUT = """\
    o{j} = ctx.outputs[{j}]
    s{j} = rt.out_streams[o{j}]
    ok{j}, ot{j}, ov{j} = s{j}.keys, s{j}.ts, s{j}.values
"""
_PUBLISH_MULTI = Template("""\
    out_rec = None
    if ret is not None:
$gets
        have = $have
    else:
        $nones = None
        have = False
    if have or evs:
        out_key = key + 1 if $zero_lat else out_key_of(rt, key, t_ns)
        pairs = []
$appends
        if pairs:
            out_rec = tuple(pairs)
        for ev in evs or ():
            emit(out_key, ev)
    rec = (index, tick, key, None, sels, out_rec, evs, detail, time_ns(), late)  # RawStep
    raw_append(rec)
    if runner.writer is not None:
        runner._log_step(rec)
""")
_APPEND_OUT = """\
        if v{j} is not None:
            if {checks} or type(v{j}) not in plain:
                if type(v{j}) is ndarray and not {checks}:
                    v{j}.setflags(write=False)  # outputs are immutable
                else:
                    v{j} = checked(rt, o{j}, v{j}, key, tick)
            if not {checks} or v{j} is not dropped:
                r = len(ok{j})
                ov{j}.append(v{j})
                ot{j}.append(t_ns)
                ok{j}.append(out_key)  # last: a reader finds a message by its key
                pairs.append((s{j}, r))
                if taps:
                    runner.tap(s{j}, r)
"""


def _publish_multi(nouts: int, checks: bool, zero_lat: bool) -> tuple[str, str]:
    """The bindings and the publish code of a flow with ``nouts`` declared outputs."""
    js = range(nouts)
    bind = _BIND_MULTI + "".join(_BIND_OUT.format(j=j) for j in js)
    publish = _PUBLISH_MULTI.substitute(
        gets="".join(f"        v{j} = ret.get(o{j})\n" for j in js).rstrip("\n") or "        pass",
        have=" or ".join(f"v{j} is not None" for j in js) or "False",
        nones=" = ".join(f"v{j}" for j in js) or "_",
        zero_lat=repr(zero_lat),
        appends="".join(_APPEND_OUT.format(j=j, checks=checks) for j in js).rstrip("\n")
        or "        pass",
    )
    return bind, publish


_FACTORIES: dict[
    tuple[int, bool, bool, bool, int | None], Callable[..., Callable[[int, int], None]]
] = {}


def _factory(
    nports: int, actuator: bool, checks: bool, zero_lat: bool, nouts: int | None
) -> Callable[..., Callable[[int, int], None]]:
    """The maker of the step function of a flow with ``nports`` inputs and ``nouts``
    declared outputs (None: the one output ``"out"``)."""
    spec = (nports, actuator, checks, zero_lat, nouts)
    fn = _FACTORIES.get(spec)
    if fn is None:
        bind = "".join(f"    k{i}, vs{i}, d{i} = inputs[{i}]\n" for i in range(nports))
        select = "".join(_SELECT.format(i=i) for i in range(nports))
        tup = lambda name: "".join(f"{name}{i}, " for i in range(nports))  # noqa: E731
        if nouts is not None:
            bind_out, publish = _publish_multi(nouts, checks, zero_lat)
        else:
            bind_out = _BIND
            publish = _PUBLISH.substitute(
                unset="True", zero_lat=repr(zero_lat), checks=repr(checks), order="False"
            )
        src = _TEMPLATE.format(
            bind_out=bind_out,
            outputs="" if nouts is None else _OUTPUTS_MULTI,
            actuator=repr(actuator),
            bind=bind,
            select=select,
            sels=tup("n"),
            vals=tup("v"),
            nones="(" + "None, " * nports + ")",
            publish="".join("    " + line + "\n" for line in publish.splitlines()),
        )
        ns = _namespace()
        name = (
            f"<retriever plain step, {nports} inputs, {actuator=} {checks=} {zero_lat=} {nouts=}>"
        )
        exec(compile(src, name, "exec"), ns)
        fn = _FACTORIES[spec] = ns["make"]
    return fn


def _namespace() -> dict[str, Any]:
    from ._engine import _DROPPED, _PLAIN, _SCALAR_PACK
    from ._osclock import wall_ns
    from ._runtime import step_outputs

    return {
        "step_outputs": step_outputs,
        "bisect_right": bisect_right,
        "ndarray": np.ndarray,
        "plain": _PLAIN,
        "log_scalar": _SCALAR_PACK,
        "dropped": _DROPPED,
        "time_ns": wall_ns,
    }


_MAKE_PUBLISHER: list[Callable[..., Callable[..., None]]] = []


def make_out_publisher(rt: Any, runner: Any) -> Callable[..., None]:
    """The publish-and-record function of a flow whose one output is ``"out"`` (the
    same code the generated steps inline; see ``_PUBLISH``)."""
    if not _MAKE_PUBLISHER:
        ns = _namespace()
        exec(compile(_PUBLISHER, "<retriever publish_out>", "exec"), ns)
        _MAKE_PUBLISHER.append(ns["make"])
    return _MAKE_PUBLISHER[0](rt, runner)


def make_plain_step(rt: Any, runner: Any, lazy_meta: type) -> Callable[[int, int], None]:
    """A step function for ``rt`` (see module docstring)."""
    inputs = tuple((s.keys, s.values, d) for s, d in rt.plain_inputs)
    nouts = len(rt.ctx.outputs) if rt.ctx.multi else None
    make = _factory(len(inputs), rt.actuator, rt.checks, rt.zero_latency, nouts)
    return make(rt, runner, inputs, lazy_meta)
