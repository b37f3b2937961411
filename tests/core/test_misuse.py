"""Misuse raises a clear error that names the flow or edge."""

from __future__ import annotations

from typing import Any

import pytest

from retriever import (
    ConfigError,
    Flow,
    FlowError,
    GraphError,
    Latest,
    OutputTypeError,
    Pipeline,
    Rate,
    Source,
)


class Src(Source):
    def step(self, inp: Any) -> int:
        return 1


class Multi(Flow):
    outputs = ("out", "progress")

    def step(self, inp: Any) -> dict[str, Any]:
        return {"out": 1, "progres": 0.5}


class Emitter(Flow):
    emits = ("done",)

    def step(self, inp: Any) -> None:
        self.emit("finished")


def test_then_outside_a_pipeline() -> None:
    a, b = Src(name="a") @ Rate(hz=1), Src(name="b") @ Rate(hz=1)
    with pytest.raises(GraphError) as ei:
        a.then(b)
    (d,) = ei.value.diagnostics
    assert d.where == "a -> b"
    assert d.message == (
        "`then` called outside a Pipeline; wrap the wiring in `with Pipeline('name') as pipe:`"
    )


def test_a_flow_in_two_pipelines() -> None:
    src = Src(name="cam") @ Rate(hz=1)
    with Pipeline("one"):
        src.then(Multi() @ Rate(hz=1))
    with Pipeline("two"), pytest.raises(GraphError) as ei:
        src.then(Multi() @ Rate(hz=1))
    (d,) = ei.value.diagnostics
    assert d.where == "cam"
    assert d.message == (
        "flow already belongs to pipeline 'one'; a flow belongs to one pipeline — make a new "
        "Src(...) for pipeline 'two'"
    )


def test_undeclared_output_key() -> None:
    with Pipeline("P") as p:
        (Src() @ Rate(hz=1)).then(Multi(name="vla") @ Rate(hz=1))
    with pytest.raises(FlowError) as ei:
        p.run(until=2.0)
    assert str(ei.value) == (
        "flow vla: step returned output key 'progres', which is not declared; declared "
        "outputs: out, progress. Add it to `outputs = (...)` on Multi"
    )


def test_multi_output_flow_must_return_a_dict() -> None:
    class Bad(Multi):
        def step(self, inp: Any) -> Any:
            return 3

    with Pipeline("P") as p:
        p.add(Bad(name="b") @ Rate(hz=1))
    with pytest.raises(FlowError, match=r"flow b: declares outputs \('out', 'progress'\)"):
        p.run(until=1.0)


def test_emit_of_an_undeclared_event() -> None:
    with Pipeline("P") as p:
        p.add(Emitter(name="e") @ Rate(hz=1))
    with pytest.raises(FlowError) as ei:
        p.run(until=1.0)
    assert str(ei.value) == (
        "flow e: emit('finished') of an undeclared event; declared: done. Add it to "
        "`emits = (...)` on Emitter"
    )


def test_emit_outside_step() -> None:
    e = Emitter(name="e")
    with pytest.raises(FlowError, match="emit\\(\\) may only be called during step\\(\\)"):
        e.emit("done")


@pytest.mark.parametrize("hz", [float("nan"), float("inf"), 0, -5.0])
def test_non_finite_or_non_positive_rates(hz: float) -> None:
    with pytest.raises(ConfigError, match="Rate: hz must be"):
        Src() @ Rate(hz=hz)


def test_binding_something_that_is_not_a_clock() -> None:
    with pytest.raises(ConfigError, match=r"flow src: `@` takes Rate\(hz=...\) or Trigger"):
        Src() @ 30  # type: ignore[operator]


def test_bad_sync_argument_names_the_edge() -> None:
    with Pipeline("P"), pytest.raises(GraphError) as ei:
        (Src(name="a") @ Rate(hz=1)).then(Multi(name="b") @ Rate(hz=1), sync="latest")  # type: ignore[arg-type]
    assert ei.value.diagnostics[0].where == "a -> b"


def test_bad_flow_name() -> None:
    with pytest.raises(ConfigError, match="Src: name must be an identifier"):
        Src(name="my cam")


def test_bad_run_arguments() -> None:
    with Pipeline("P") as p:
        p.add(Src() @ Rate(hz=1))
    with pytest.raises(ConfigError, match="unknown backend 'simulated'; available: dora, sim"):
        p.run(backend="simulated", until=1.0)
    with pytest.raises(ConfigError, match="run: until must be finite seconds"):
        p.run(until=float("inf"))
    with pytest.raises(ConfigError, match=r"run: event 'poke' at t=0\.5 is not an external event"):
        p.run(until=1.0, events=[(0.5, "poke")])
    with pytest.raises(ConfigError, match="run: semantics must be one of snapshot, arrival"):
        p.run(until=1.0, semantics="eventual")


def test_unknown_input_port_name() -> None:
    class Reader(Flow):
        def step(self, inp: Any) -> Any:
            return inp.camera

    with Pipeline("P") as p:
        (Src(name="cam") @ Rate(hz=1)).then(Reader() @ Rate(hz=1), sync=Latest())
    with pytest.raises(AttributeError, match="no input port 'camera'; ports: cam"):
        p.run(until=1.0)


def test_flow_exception_is_raised_with_its_tag_or_becomes_a_fault() -> None:
    class Boom(Flow):
        actuator = True

        def step(self, inp: Any) -> int:
            if self.tick == 2:
                raise RuntimeError("sensor glitch")
            return self.tick

    with Pipeline("P") as p:
        p.add(Boom(name="boom") @ Rate(hz=10))
    with pytest.raises(RuntimeError, match="sensor glitch") as ei:
        p.run(until=1.0)
    assert "in step of flow 'boom' at tag (200000000, 0) (tick 2)" in ei.value.__notes__
    res = p.run(until=1.0, on_error="fault")
    (f,) = res.faults
    assert (f.kind, f.source, f.tag) == ("flow_error", "boom", (200_000_000, 0))
    recs = list(res.steps("boom"))
    assert recs[2].skipped == "error"
    assert all(r.skipped == "safety_latched" for r in recs[3:])


# -- the same outcome on every backend ------------------------------------------------
# A step that raises, breaks its contract or returns what cannot be logged, under each
# `on_error`: the sim and trio backends agree (the exception, its note, the fault and
# the records). Runs are short (0.35 s of a 10 Hz clock: ticks 0-3).

BACKENDS = ["sim", "trio"]


class Raises(Flow):
    actuator = True

    def step(self, inp: Any) -> int:
        if self.tick == 2:
            raise ZeroDivisionError("division by zero in the policy")
        return self.tick


class BadKey(Flow):
    outputs = ("out", "progress")

    def step(self, inp: Any) -> Any:
        return {"out": 1, "progres": 0.5} if self.tick == 1 else {"out": 1}


class Unloggable(Flow):
    def step(self, inp: Any) -> Any:
        return object() if self.tick == 1 else self.tick


def _run(flow: Flow, backend: str, **kw: Any) -> Any:
    with Pipeline("P") as p:
        p.add(flow @ Rate(hz=10))
    return p.run(backend=backend, until=0.35, **kw)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_raising_step_raises_the_same_exception_with_its_tag(backend: str) -> None:
    with pytest.raises(ZeroDivisionError, match="in the policy") as ei:
        _run(Raises(name="boom"), backend)
    assert "in step of flow 'boom' at tag (200000000, 0) (tick 2)" in ei.value.__notes__


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_raising_step_under_on_error_fault_is_one_fault(backend: str) -> None:
    res = _run(Raises(name="boom"), backend, on_error="fault")
    (f,) = res.faults
    assert (f.kind, f.source, f.tag) == ("flow_error", "boom", (200_000_000, 0))
    assert f.cause == "ZeroDivisionError: division by zero in the policy"
    assert [r.skipped for r in res.steps("boom")] == [None, None, "error", "safety_latched"]


@pytest.mark.parametrize("on_error", ["raise", "fault"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_a_broken_contract_raises_under_every_on_error(backend: str, on_error: str) -> None:
    with pytest.raises(FlowError, match="step returned output key 'progres'") as ei:
        _run(BadKey(name="vla"), backend, on_error=on_error)
    assert "in step of flow 'vla' at tag (100000000, 0) (tick 1)" in ei.value.__notes__


@pytest.mark.parametrize("log", [False, True])
@pytest.mark.parametrize("on_error", ["raise", "fault"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_an_unserializable_output_is_refused_at_its_step(
    backend: str, on_error: str, log: bool, tmp_path: Any
) -> None:
    # Refused when returned (a set, an arbitrary object), with or without a log, so it
    # never breaks trace() or replay() later.
    with pytest.raises(
        OutputTypeError, match=r"flow unloggable: output 'out': cannot serial"
    ) as ei:
        _run(
            Unloggable(name="unloggable"),
            backend,
            on_error=on_error,
            log=tmp_path / "x.mcap" if log else None,
        )
    assert "in step of flow 'unloggable' at tag (100000000, 0) (tick 1)" in ei.value.__notes__
