"""Backend registry: names -> lazy ``"module:function"`` strings (docs/design.md §5).

Backends are imported only when chosen, so ``import retriever`` stays light; more can
be added through the ``retriever.backends`` entry-point group.
"""

from __future__ import annotations

import importlib
import inspect
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, Protocol

from ._errors import ConfigError

if TYPE_CHECKING:
    from ._ir import GraphIR
    from ._pipeline import Pipeline
    from ._result import RunResult
    from ._time import Clock

__all__ = ["BACKENDS", "OPTIONAL", "Backend", "get_backend", "optional_options", "takes"]


class Backend(Protocol):
    """What a backend implements: one function that runs a compiled pipeline.

    It receives the pipeline (the user's flow objects), its validated IR and the run's
    options, and returns a :class:`~retriever.RunResult` whose trace obeys the time
    semantics (docs/design.md §3). Backends build on the step engine
    (``retriever._engine.Engine``: ``prepare`` / ``execute`` / ``finish`` /
    ``run_step``, ``step_failed`` for a step's exception, the supervisor, the
    ``RawStep`` records and ``open_log`` for the log) and schedule its steps; they do
    not re-implement selection, resolution, publishing or recording. An option that
    has no meaning for a backend is refused with a ``ConfigError`` naming it, never
    silently ignored — except ``max_wait`` on the sim, where it is vacuous. ``keep``
    ("all", "none", "last:N"): the records kept in memory; the engine's ``keep=`` and
    ``compact()``, called when ``len(raw)`` reaches ``compact_at``, implement it.
    """

    def __call__(
        self,
        pipe: Pipeline,
        ir: GraphIR,
        *,
        until: float,
        log: str | None,
        seed: int,
        events: list[tuple[float, str]] | None,
        semantics: str,
        on_error: str,
        log_options: dict[str, Any] | None,
        max_wait: float | None = None,
        clock: Clock | None = None,
        keep: str = "all",
    ) -> RunResult: ...


BACKENDS: dict[str, str] = {
    "sim": "retriever._sim:run_sim",
    "trio": "retriever._live:run_trio",
    "dora": "retriever._dora:run_dora",
}


def _all() -> dict[str, str]:
    found = dict(BACKENDS)
    for ep in entry_points(group="retriever.backends"):
        found.setdefault(ep.name, ep.value)
    return found


#: Run options a backend may leave out of its entry point, each with the value that
#: asks for nothing (``keep="all"``: every record, what a backend without it does).
OPTIONAL: dict[str, Any] = {"keep": "all", "viewer": None}


def takes(runner: Backend, option: str) -> bool:
    """Whether a backend's entry point takes the optional run ``option``."""
    return option in inspect.signature(runner).parameters


def optional_options(runner: Backend, name: str, **given: Any) -> dict[str, Any]:
    """The optional run options (:data:`OPTIONAL`) to pass to backend ``name``: those
    its entry point takes. One it does not take is refused by name unless it has the
    value that asks for nothing."""
    out: dict[str, Any] = {}
    for option, value in given.items():
        if takes(runner, option):
            out[option] = value
        elif value is not OPTIONAL[option] and value != OPTIONAL[option]:
            shown = repr(value) if isinstance(value, str) else f"a {type(value).__name__}"
            raise ConfigError(f"run: the {name!r} backend takes no {option}= (given {shown})")
    return out


def get_backend(name: str) -> Backend:
    table = _all()
    target = table.get(name)
    if target is None:
        raise ConfigError(f"unknown backend {name!r}; available: {', '.join(sorted(table))}")
    mod, _, attr = target.partition(":")
    fn: Backend = getattr(importlib.import_module(mod), attr)
    return fn
