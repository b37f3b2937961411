"""Calling a flow's step: the one place that sets the step context and checks what a
step returned. Used by every backend and by replay, so they cannot disagree."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._clocks import Rate
from ._errors import FlowError
from ._flow import Flow, Inputs, StepState, flow_seed

__all__ = ["StepContext", "call_step", "seed_flow", "step_outputs"]


def seed_flow(flow: Flow, seed: int) -> np.random.Generator:
    """Give ``flow`` its generator for a run; returns the separate latency-model
    generator (so modelling ``"asap"`` durations never shifts the flow's own draws)."""
    flow._ctx.rng = np.random.default_rng(flow_seed(seed, flow.name))
    return np.random.default_rng(flow_seed(seed, flow.name, "latency"))


class StepContext(StepState):
    """A flow's step context for one run (or replay): the :class:`StepState` its step
    reads, bound to the flow as ``flow._ctx``, and the per-flow facts the step call
    needs, computed once."""

    __slots__ = ("flow", "inputs_cls", "multi", "name", "outputs", "rate")

    def __init__(self, flow: Flow, ports: list[str]) -> None:
        super().__init__(flow._ctx.rng)
        flow._ctx = self
        self.flow = flow
        self.name = flow.name
        self.outputs = tuple(flow.outputs)
        self.multi = self.outputs != ("out",)
        self.inputs_cls = Inputs.for_ports(flow, ports)
        self.rate = isinstance(flow.clock, Rate)


def call_step(
    ctx: StepContext,
    values: list[Any],
    meta: Any,
    t_ns: int,
    tick: int,
) -> tuple[list[tuple[str, Any]], list[str]]:
    """Run one step; return its outputs ``[(output, value)]`` in declared order and
    the events it emitted (in emission order)."""
    flow = ctx.flow
    inp = ctx.inputs_cls(values)
    if isinstance(meta, dict):
        inp.meta = meta
    else:
        ctx.meta_inp, ctx.meta_src = inp, meta  # built into PortMeta when inp.meta is read
    ctx.t_ns = t_ns
    ctx.tick = tick
    events: list[str] = []
    ctx.events = events
    try:
        ret = flow.step(inp)
    finally:
        ctx.events = None
    return step_outputs(ctx, ret), events


def step_outputs(ctx: StepContext, ret: Any) -> list[tuple[str, Any]]:
    """The outputs ``[(output, value)]`` of a step that returned ``ret``, in declared
    order (an output whose value is None is not published); a :class:`FlowError` for a
    return that breaks the flow's contract."""
    if ret is None:
        return []
    if not ctx.multi:
        return [("out", ret)]
    if not isinstance(ret, dict):
        raise FlowError(
            f"flow {ctx.name}: declares outputs {ctx.outputs}, so step must return a dict "
            f"{{output: value}} (or None), got {type(ret).__name__}"
        )
    for k in ret:
        if k not in ctx.outputs:
            raise FlowError(
                f"flow {ctx.name}: step returned output key {k!r}, which is not declared; "
                f"declared outputs: {', '.join(ctx.outputs)}. Add it to `outputs = (...)` "
                f"on {type(ctx.flow).__name__}"
            )
    return [(o, ret[o]) for o in ctx.outputs if o in ret and ret[o] is not None]
