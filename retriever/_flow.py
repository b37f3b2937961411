"""Flows: stateful stream functions with a run clock. docs/design.md §2.

Subclass :class:`Flow` and implement ``step(self, inp)``; optionally ``reset(self)``.
During a step, ``self.now``, ``self.tick``, ``self.rng``, ``self.emit(event)``,
``self.fault(kind, cause)`` and ``inp.meta`` read the flow's :class:`StepState` — the
one object through which the runtime talks to a flow (it binds it once per run, as
``flow._ctx``, and writes nothing else onto the user's object). ``name=`` and ``log=``
are keyword arguments every flow constructor accepts (handled here, never passed to
your ``__init__``).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ._clocks import Rate, Trigger
from ._errors import ConfigError, Diagnostic, FlowError, GraphError
from ._sync import Latest, PortMeta, SyncPolicy

if TYPE_CHECKING:
    from ._pipeline import Pipeline

__all__ = ["Flow", "Inputs", "OutputRef", "Source", "StepState", "flow_seed", "snake_case"]

LOG_POLICIES = ("full", "ids")


def snake_case(name: str) -> str:
    """``VLMPlanFlow`` -> ``vlm_plan_flow``; ``CameraSource`` -> ``camera_source``."""
    s = re.sub(r"([A-Z]+)([A-Z][a-z])", r"\1_\2", name)
    s = re.sub(r"([a-z0-9])([A-Z])", r"\1_\2", s)
    return s.lower()


def flow_seed(seed: int, name: str, purpose: str = "rng") -> np.random.SeedSequence:
    """Seed for a flow's generator: the run seed and a stable hash of the flow name
    (blake2b — never Python's salted ``hash()``)."""
    digest = hashlib.blake2b(f"{purpose}:{name}".encode(), digest_size=8).digest()
    return np.random.SeedSequence(
        [int(seed) & 0xFFFFFFFFFFFFFFFF, int.from_bytes(digest, "little")]
    )


class StepState:
    """What the runtime provides to a flow's step: the tick's logical time (s) and
    index, the flow's generator, the events emitted so far (None outside a step), the
    source of ``inp.meta`` and the fault reporter. Backends and replay write these
    fields; flows read them through their properties."""

    __slots__ = (
        "events",
        "meta_inp",
        "meta_sels",
        "meta_src",
        "meta_t",
        "now",
        "plain_meta",
        "report",
        "rng",
        "tick",
    )

    def __init__(self, rng: np.random.Generator | None = None) -> None:
        self.now = 0.0
        self.tick = 0
        self.rng = np.random.default_rng(0) if rng is None else rng
        self.events: list[str] | None = None
        # inp.meta of the step that got ``meta_inp``: built by ``meta_src`` = (builder,
        # *args) when set, else by ``plain_meta(meta_sels, meta_t)`` (the generated
        # steps set only these, allocating nothing).
        self.meta_inp: Any = None
        self.meta_src: tuple[Any, ...] | None = None
        self.meta_sels: Any = None
        self.meta_t = 0
        self.plain_meta: Callable[[Any, int], Any] | None = None
        self.report: Callable[[str, str], None] | None = None


class _FlowMeta(type):
    """Takes ``name=``/``log=`` off the constructor call and records the arguments."""

    def __call__(cls, *args: Any, name: str | None = None, log: str = "full", **kwargs: Any) -> Any:
        self: Any = cls.__new__(cls)  # type: ignore[call-overload]
        Flow._init_runtime(self, name, log, args, kwargs)
        self.__init__(*args, **kwargs)
        from ._pipeline import current_pipeline

        pipe = current_pipeline()
        if pipe is not None:  # made inside `with Pipeline(...)`: a member, wired or not
            pipe.add(self)
        return self


class Inputs(tuple[Any, ...]):
    """What ``step`` receives: one entry per incoming edge, in declaration order.

    Readable by position and by port name (``inp.cam``, ``inp["cam"]``); ``inp.meta``
    maps port name -> :class:`PortMeta`.
    """

    _ports: ClassVar[dict[str, int]] = {}
    _owner: ClassVar[Flow | None] = None

    @property
    def meta(self) -> dict[str, PortMeta]:
        """{port: PortMeta} for this step (consumed IDs, ages, stale/late/missing).

        Built on first access, from what the runtime left on the flow for the step
        that received these inputs: read it during that step (it stays readable
        until the flow's next step)."""
        d = self.__dict__
        m: dict[str, PortMeta] | None = d.get("_meta")
        if m is None:
            owner = type(self)._owner
            ctx = owner._ctx if owner is not None else None
            if ctx is None or ctx.meta_inp is not self:
                raise FlowError(
                    "inp.meta is available only during the step that received these inputs"
                )
            src = ctx.meta_src  # (builder, *args): the backend says how to build it
            if src is not None:
                m = src[0](*src[1:])
            else:
                assert ctx.plain_meta is not None
                m = ctx.plain_meta(ctx.meta_sels, ctx.meta_t)
            d["_meta"] = m
        return m

    @meta.setter
    def meta(self, value: dict[str, PortMeta]) -> None:
        self.__dict__["_meta"] = value

    def __getattr__(self, name: str) -> Any:
        i = type(self)._ports.get(name)
        if i is None:
            raise AttributeError(
                f"no input port {name!r}; ports: {', '.join(type(self)._ports) or '(none)'}"
            )
        return self[i]

    def __getitem__(self, key: Any) -> Any:
        if isinstance(key, str):
            i = type(self)._ports.get(key)
            if i is None:
                raise KeyError(f"no input port {key!r}; ports: {', '.join(type(self)._ports)}")
            return tuple.__getitem__(self, i)
        return tuple.__getitem__(self, key)

    @property
    def ports(self) -> tuple[str, ...]:
        return tuple(type(self)._ports)

    @classmethod
    def for_ports(cls, flow: Flow, ports: list[str]) -> type[Inputs]:
        ns = {"_ports": {p: i for i, p in enumerate(ports)}, "_owner": flow}
        return type(f"Inputs_{flow.name}", (cls,), ns)


class _Producer:
    """Something that can be the start of an edge: a flow or one of its outputs."""

    _endpoint: Callable[[], tuple[Flow, str]]

    def then(
        self, consumer: Flow, sync: SyncPolicy | None = None, *, port: str | None = None
    ) -> Flow:
        """Add an edge from this output to ``consumer`` in the enclosing ``Pipeline``.

        ``sync`` defaults to ``Latest()``; ``port`` (the input's name) defaults to the
        producer's name. Returns ``consumer`` so chains read left to right.
        """
        from ._pipeline import current_pipeline

        producer, output = self._endpoint()
        pipe = current_pipeline()
        cname = consumer.name if isinstance(consumer, Flow) else repr(consumer)
        where = f"{producer.name} -> {cname}"
        if pipe is None:
            raise GraphError(
                [
                    Diagnostic(
                        where,
                        "`then` called outside a Pipeline; wrap the wiring in "
                        "`with Pipeline('name') as pipe:`",
                    )
                ]
            )
        if not isinstance(consumer, Flow):
            raise GraphError(
                [Diagnostic(where, f"consumer must be a Flow, got {type(consumer).__name__}")]
            )
        if sync is None:
            sync = Latest()
        if not isinstance(sync, SyncPolicy):
            raise GraphError(
                [
                    Diagnostic(
                        where,
                        f"sync must be Latest, Window, Queue or ActionChunking, got {sync!r}",
                    )
                ]
            )
        if port is not None and (not isinstance(port, str) or not port.isidentifier()):
            raise GraphError([Diagnostic(where, f"port must be an identifier, got {port!r}")])
        pipe._add_edge(producer, output, consumer, sync, port)
        return consumer


class OutputRef(_Producer):
    """``flow["progress"]``: a named output stream of a flow."""

    __slots__ = ("flow", "output")

    def __init__(self, flow: Flow, output: str) -> None:
        self.flow = flow
        self.output = output

    def _endpoint(self) -> tuple[Flow, str]:
        return self.flow, self.output

    def __repr__(self) -> str:
        return f"{self.flow._display_name()}[{self.output!r}]"


class Flow(_Producer, metaclass=_FlowMeta):
    """A stateful stream function on a run clock.

    Class attributes a subclass may declare:
      ``outputs`` — output names (default ``("out",)``); a multi-output ``step`` returns
      a dict; ``emits`` — events ``step`` may ``emit``; ``external_events`` — events this
      flow's device delivers from outside (declared on the pipeline when it joins);
      ``output_types`` / ``input_types`` — {name: type} checked at compile time;
      ``actuator`` — stops stepping while a safety fault is latched; ``realtime``,
      ``blocking`` — live-backend placement; ``max_rate_hz`` — fastest rate the
      flow's device supports (validated against its clock); ``replays`` — False for a
      flow that talks to hardware: replay then takes its outputs from the log unless
      asked by name to re-execute it.
    """

    outputs: ClassVar[tuple[str, ...]] = ("out",)
    emits: ClassVar[tuple[str, ...]] = ()
    external_events: ClassVar[tuple[str, ...]] = ()
    output_types: ClassVar[dict[str, type]] = {}
    input_types: ClassVar[dict[str, type]] = {}
    actuator: ClassVar[bool] = False
    realtime: ClassVar[bool | str] = False
    blocking: ClassVar[bool] = False
    max_rate_hz: ClassVar[float | None] = None
    is_source: ClassVar[bool] = False
    replays: ClassVar[bool] = True

    clock: Rate | Trigger | None
    _name: str | None
    _log: str
    _init_args: tuple[tuple[Any, ...], dict[str, Any]]
    _pipeline: Pipeline | None
    _ctx: StepState

    @staticmethod
    def _init_runtime(
        self: Flow, name: str | None, log: str, args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> None:
        if name is not None and (not isinstance(name, str) or not name.isidentifier()):
            raise ConfigError(
                f"{type(self).__name__}: name must be an identifier (letters, digits, _), "
                f"got {name!r}"
            )
        if log not in LOG_POLICIES:
            raise ConfigError(
                f"{type(self).__name__}: log must be one of {', '.join(LOG_POLICIES)}, got {log!r}"
            )
        for attr in ("outputs", "emits"):
            names = getattr(type(self), attr, ())
            if (
                not isinstance(names, tuple)
                or not all(isinstance(n, str) and n.isidentifier() for n in names)
                or len(set(names)) != len(names)
            ):
                raise ConfigError(
                    f"{type(self).__name__}: `{attr}` must be a tuple of distinct identifiers, "
                    f"got {names!r}"
                )
        if not type(self).outputs:
            raise ConfigError(f"{type(self).__name__}: `outputs` must name at least one output")
        self._name = name
        self._log = log
        self._init_args = (args, kwargs)
        self._pipeline = None
        self._ctx = StepState()
        self.clock = None

    # -- runtime-provided during step -------------------------------------------------
    @property
    def now(self) -> float:
        """Logical time of this tick, in seconds (the runtime's clock, never the OS's)."""
        return self._ctx.now

    @property
    def tick(self) -> int:
        """Index of this tick of this flow (0, 1, ...), skipped ticks included."""
        return self._ctx.tick

    @property
    def rng(self) -> np.random.Generator:
        """This flow's generator, seeded from the run seed and the flow's name."""
        return self._ctx.rng

    # -- naming ---------------------------------------------------------------------
    @property
    def name(self) -> str:
        """The flow's name: ``name=`` or ``snake_case(ClassName)`` (with a numeric
        suffix when that clashes inside its pipeline)."""
        return self._name if self._name is not None else snake_case(type(self).__name__)

    def _display_name(self) -> str:
        return self.name

    @property
    def log_policy(self) -> str:
        return self._log

    # -- wiring ---------------------------------------------------------------------
    def __matmul__(self, clock: Rate | Trigger) -> Flow:
        if not isinstance(clock, (Rate, Trigger)):
            raise ConfigError(
                f"flow {self.name}: `@` takes Rate(hz=...) or Trigger('event'), got {clock!r}"
            )
        self.clock = clock
        return self

    def __getitem__(self, output: str) -> OutputRef:
        if not isinstance(output, str):
            raise TypeError(f"flow {self.name}: output name must be a string, got {output!r}")
        return OutputRef(self, output)

    def _endpoint(self) -> tuple[Flow, str]:
        return self, "out"

    # -- step API -------------------------------------------------------------------
    def reset(self) -> None:
        """Restore the initial state exactly (called before the first step)."""

    def step(self, inp: Inputs) -> Any:
        """Compute this tick's outputs from ``inp``; return the ``"out"`` value, a dict
        for several outputs, or None for no output."""
        raise FlowError(f"flow {self.name}: {type(self).__name__} does not implement step(inp)")

    def emit(self, event: str) -> None:
        """Emit ``event`` (declared in ``emits``) at this step's output tag."""
        if event not in self.emits:
            declared = ", ".join(self.emits) or "none"
            raise FlowError(
                f"flow {self.name}: emit({event!r}) of an undeclared event; declared: "
                f"{declared}. Add it to `emits = (...)` on {type(self).__name__}"
            )
        events = self._ctx.events
        if events is None:
            raise FlowError(f"flow {self.name}: emit() may only be called during step()")
        if event not in events:
            events.append(event)

    def fault(self, kind: str, cause: str) -> None:
        """Report a safety fault from inside ``step`` (e.g. a refused command, a
        device error). The supervisor latches it at this step's tag."""
        ctx = self._ctx
        if ctx.events is None or ctx.report is None:
            raise FlowError(f"flow {self.name}: fault() may only be called during step()")
        ctx.report(kind, cause)

    def latency_model(self, rng: np.random.Generator) -> float:
        """Modelled duration (s) of one ``latency="asap"`` step in the sim backend.

        Override to model your flow; the default is 10 ms ± 2 ms (uniform), drawn from
        a generator seeded from the run seed and the flow name.
        """
        return float(rng.uniform(0.008, 0.012))

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name} @ {self.clock}>"


class Source(Flow):
    """A flow with no inputs (camera, robot state, teleop device). Its outputs are the
    run's external data and are always logged in full."""

    is_source: ClassVar[bool] = True
