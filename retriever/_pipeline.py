"""``Pipeline``: the context in which flows are wired, compiled and run. docs/design.md §2."""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ._errors import ConfigError, Diagnostic, GraphError
from ._flow import Flow, snake_case
from ._sync import SyncPolicy

if TYPE_CHECKING:
    from ._ir import GraphIR
    from ._result import RunResult
    from ._time import Clock

__all__ = ["BUILTIN_EVENTS", "Edge", "Pipeline", "current_pipeline"]

#: Events every pipeline declares: an external e-stop (a safety fault) and the
#: explicit reset that clears latched faults.
BUILTIN_EVENTS = ("estop", "safety_reset")

_local = threading.local()


def _stack() -> list[Pipeline]:
    st: list[Pipeline] | None = getattr(_local, "stack", None)
    if st is None:
        st = []
        _local.stack = st
    return st


def current_pipeline() -> Pipeline | None:
    st = _stack()
    return st[-1] if st else None


@dataclass(frozen=True)
class Edge:
    producer: Flow
    output: str
    consumer: Flow
    sync: SyncPolicy
    port: str

    @property
    def stream(self) -> str:
        return f"{self.producer.name}.{self.output}"

    @property
    def where(self) -> str:
        return f"{self.producer.name} -> {self.consumer.name}"


class Pipeline:
    """A program graph. Wire flows inside ``with Pipeline("name") as pipe:``.

    ``compile()`` validates and returns the :class:`GraphIR`; ``run()`` compiles first,
    so an invalid graph never reaches a backend.
    """

    def __init__(self, name: str) -> None:
        if not isinstance(name, str) or not name:
            raise ConfigError(f"Pipeline: name must be a non-empty string, got {name!r}")
        self.name = name
        self._flows: list[Flow] = []
        self._edges: list[Edge] = []
        self._external: list[str] = list(BUILTIN_EVENTS)
        self._taken: set[str] = set()

    # -- context --------------------------------------------------------------------
    def __enter__(self) -> Pipeline:
        _stack().append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        st = _stack()
        if st and st[-1] is self:
            st.pop()

    # -- membership -----------------------------------------------------------------
    def add(self, *flows: Flow) -> Pipeline:
        """Add flows that have no edges (e.g. a source whose data is only logged)."""
        for f in flows:
            self._join(f)
        return self

    def _join(self, flow: Flow) -> None:
        if not isinstance(flow, Flow):
            raise GraphError(
                [Diagnostic(repr(flow), f"pipeline {self.name!r} takes Flow objects only")]
            )
        if flow._pipeline is self:
            return
        if flow._pipeline is not None:
            raise GraphError(
                [
                    Diagnostic(
                        flow.name,
                        f"flow already belongs to pipeline {flow._pipeline.name!r}; a flow "
                        f"belongs to one pipeline — make a new {type(flow).__name__}(...) "
                        f"for pipeline {self.name!r}",
                    )
                ]
            )
        if flow._name is None:
            base = snake_case(type(flow).__name__)
            name, n = base, 1
            while name in self._taken:
                n += 1
                name = f"{base}_{n}"
            flow._name = name
        self._taken.add(flow.name)
        flow._pipeline = self
        self._flows.append(flow)
        for ev in flow.external_events:
            self.external_event(ev)

    def _add_edge(
        self, producer: Flow, output: str, consumer: Flow, sync: SyncPolicy, port: str | None
    ) -> None:
        self._join(producer)
        self._join(consumer)
        self._edges.append(
            Edge(producer, output, consumer, sync, port if port is not None else producer.name)
        )

    def external_event(self, name: str) -> str:
        """Declare an event that arrives from outside the graph (a button, an e-stop)."""
        if not isinstance(name, str) or not name.isidentifier():
            raise ConfigError(f"external_event: name must be an identifier, got {name!r}")
        if name not in self._external:
            self._external.append(name)
        return name

    @property
    def flows(self) -> tuple[Flow, ...]:
        return tuple(self._flows)

    @property
    def edges(self) -> tuple[Edge, ...]:
        return tuple(self._edges)

    @property
    def external_events(self) -> tuple[str, ...]:
        return tuple(self._external)

    def flow(self, name: str) -> Flow:
        for f in self._flows:
            if f.name == name:
                return f
        raise KeyError(f"pipeline {self.name!r} has no flow {name!r}")

    # -- compile / run --------------------------------------------------------------
    def compile(self) -> GraphIR:
        """Validate the graph; return its IR (raises :class:`GraphError` listing every
        problem). Warnings are on ``ir.warnings``."""
        from ._ir import build_ir
        from ._validate import validate

        ir = build_ir(self)
        diags = validate(ir, types=_declared_types(self))
        errors = [d for d in diags if d.severity == "error"]
        if errors:
            raise GraphError(errors)
        return ir.with_warnings(tuple(d for d in diags if d.severity == "warning"))

    def reset(self) -> None:
        """Call every flow's ``reset()`` (restores each flow's initial state)."""
        for f in self._flows:
            f.reset()

    def run(
        self,
        backend: str = "sim",
        *,
        until: float,
        log: str | None = None,
        seed: int = 0,
        events: list[tuple[float, str]] | None = None,
        semantics: str = "snapshot",
        on_error: str = "raise",
        log_options: dict[str, Any] | None = None,
        max_wait: float | None = None,
        clock: Clock | None = None,
        log_split: str | None = None,
        keep: str = "all",
        viewer: Any = None,
        deploy: Any = None,
    ) -> RunResult:
        """Run the program until logical time ``until`` (s, half-open: every tick with
        time < until runs). See docs/design.md §5 for the backends.

        ``events``: external events [(t_seconds, name)]; ``on_error``: "raise" or
        "fault" (a step exception becomes a safety fault); ``max_wait`` (live only):
        how long past its deadline a step waits for unfinished inputs before it runs
        with them marked late (default: half the consumer's period, at most 50 ms);
        ``clock`` (live only): the time source, :data:`~retriever.OS_CLOCK` by default — a
        :class:`~retriever.VirtualClock` runs a live backend in virtual time (tests).
        The sim backend is virtual time by construction and takes no clock.
        ``log_split``: ``"1GB"`` or ``"1h"`` splits the log into parts of that size or
        log time (docs/log-format.md, "Split logs").
        ``keep``: the records a run keeps in memory — ``"all"`` (default), ``"none"`` or
        ``"last:N"``; with a log the others are read back from it (docs/design.md §7,
        :class:`~retriever.RunResult`). ``viewer`` (live only): a
        :class:`retriever.log.LiveViewer` serving the run to Foxglove (docs/foxglove.md).
        ``deploy`` (dora only): the deployment, a TOML path or a dict (docs/dora.md)."""
        from ._backends import get_backend, optional_options
        from ._result import parse_keep

        parse_keep(keep)
        if log_split is not None:
            log_options = {**(log_options or {}), "split": log_split}
        runner = get_backend(backend)
        extra = optional_options(runner, backend, keep=keep, viewer=viewer, deploy=deploy)
        ir = self.compile()
        if log is not None:  # replay finds program files relative to the log, too
            ir = ir.with_log_dir(os.path.dirname(os.path.abspath(log)))
        return runner(
            self,
            ir,
            until=until,
            log=log,
            seed=seed,
            events=events,
            semantics=semantics,
            on_error=on_error,
            log_options=log_options,
            max_wait=max_wait,
            clock=clock,
            **extra,
        )

    def __repr__(self) -> str:
        return f"<Pipeline {self.name!r}: {len(self._flows)} flows, {len(self._edges)} edges>"


def _declared_types(pipe: Pipeline) -> dict[str, type]:
    from ._ir import type_path

    out: dict[str, type] = {}
    for f in pipe._flows:
        for t in (*f.output_types.values(), *f.input_types.values()):
            out[type_path(t)] = t
    return out
