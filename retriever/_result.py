"""``RunResult``: what a run returns — counts, step records, messages, faults."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from ._errors import ConfigError
from ._ir import GraphIR
from ._records import Drop, Fault, Message, StepRecord

__all__ = ["KEEP_DEFAULT", "RunResult", "parse_keep"]

#: ``run(keep=...)`` default: every record and message stays in memory (see docs/design.md §7).
KEEP_DEFAULT = "all"


def parse_keep(keep: object) -> int | None:
    """Check a ``run(keep=...)`` value: ``"all"`` (None: keep everything), ``"none"``
    (0) or ``"last:N"`` (N >= 1). Raises a one-line :class:`ConfigError` naming the value."""
    if keep == "all" and isinstance(keep, str):
        return None
    if keep == "none" and isinstance(keep, str):
        return 0
    if isinstance(keep, str) and keep.startswith("last:"):
        n = keep[5:]
        if n.isascii() and n.isdigit() and int(n) >= 1:
            return int(n)
    raise ConfigError(
        f"run: keep must be 'all', 'none' or 'last:N' with N >= 1 records, got {keep!r}"
    )


class RunResult:
    """The outcome of ``Pipeline.run``.

    ``counts``: {flow: {"steps", "skipped", "late", "faults"}} where ``steps`` counts
    every tick (executed or skipped) and ``skipped`` the ticks whose step was not
    called. ``steps()`` yields the step records in tag order; ``messages()`` every
    message the run produced (the in-memory result keeps them all, so it replays);
    ``faults`` and ``drops`` list safety faults and Queue drops; ``log_path`` is the
    MCAP file written, if any.

    ``keep`` is the run's ``keep=`` option. With ``"all"`` everything is in memory.
    Otherwise the run kept at most the last N records (``"last:N"``) or none
    (``"none"``) and freed the messages no step still read; ``counts``, ``faults``,
    ``drops`` and ``stats`` stay exact. Then ``steps()``, ``trace()`` and ``messages()``
    read the log back (the same records in the same order as a kept run); without a
    log ``steps()`` gives the last N records (``"last:N"``) and the rest raises
    :class:`~retriever.ConfigError` saying what was not kept.
    """

    def __init__(
        self,
        *,
        ir: GraphIR,
        seed: int,
        backend: str,
        semantics: str,
        until: float,
        records: list[StepRecord] | Callable[[], list[StepRecord]],
        streams: dict[str, list[Message]] | Callable[[], dict[str, list[Message]]],
        faults: list[Fault],
        drops: list[Drop],
        counts: dict[str, dict[str, int]] | None = None,
        log_path: str | None = None,
        stats: dict[str, Any] | None = None,
        keep: str = KEEP_DEFAULT,
    ) -> None:
        self.ir = ir
        self.seed = seed
        self.backend = backend
        self.semantics = semantics
        self.until = until
        # Records and messages may be built lazily (the sim backend keeps raw tuples).
        self._records_src = records
        self._records_list: list[StepRecord] | None = records if isinstance(records, list) else None
        self._streams_src = streams
        self._streams_dict = streams if isinstance(streams, dict) else None
        self._index: dict[str, Message] | None = None
        self._reader: Any = None  # the log, opened once for message() and streams
        self.faults = faults
        self.drops = drops
        self.log_path = log_path
        self.stats = stats or {}
        self.keep = keep
        self._keep_n = parse_keep(keep)
        if counts is None:
            counts = {f.name: {"steps": 0, "skipped": 0, "late": 0, "faults": 0} for f in ir.flows}
            for r in self._records:
                c = counts[r.flow]
                c["steps"] += 1
                if r.skipped is not None:
                    c["skipped"] += 1
                if r.late:
                    c["late"] += 1
        for f in faults:
            name = f.source.split(" -> ")[-1]
            if name in counts:
                counts[name]["faults"] += 1
        self.counts = counts

    @property
    def _records(self) -> list[StepRecord]:
        if self._records_list is None:
            src = self._records_src
            assert callable(src)
            self._records_list = src()
        return self._records_list

    @property
    def _streams(self) -> dict[str, list[Message]]:
        if self._streams_dict is None:
            src = self._streams_src
            assert callable(src)
            self._streams_dict = src()
        return self._streams_dict

    @property
    def kept_all(self) -> bool:
        """Whether every record and message of the run is in memory (``keep="all"``)."""
        return self._keep_n is None

    def _from_log(self, what: str) -> str:
        """The log to read ``what`` back from when the run did not keep it."""
        if self.log_path is None:
            raise ConfigError(
                f"RunResult.{what}: the run kept {'no' if self._keep_n == 0 else 'not all'} "
                f"step records (keep={self.keep!r}) and wrote no log; run with log=PATH "
                "to read them back, or keep='all'"
            )
        return self.log_path

    def steps(self, flow: str | None = None) -> Iterator[StepRecord]:
        """Step records in tag order (ties by flow name), optionally of one flow; read
        back from the log when the run did not keep them all (``keep``)."""
        if self._keep_n is not None and (self._keep_n == 0 or self.log_path is not None):
            return _logged_steps(self._from_log("steps()"), flow)
        if flow is None:
            return iter(self._records)
        return (r for r in self._records if r.flow == flow)

    def messages(self, stream: str | None = None) -> Iterator[Message]:
        """Messages of one stream (``"flow.output"``) in order, or of every stream
        (read back from the log when the run did not keep them: a message logged as
        its ID only has ``value`` None and ``logged`` False)."""
        if self._keep_n is not None:
            return _logged_messages(self._from_log("messages()"), stream)
        if stream is not None:
            return iter(self._streams.get(stream, ()))
        return (m for name in sorted(self._streams) for m in self._streams[name])

    def _log_reader(self, what: str) -> Any:
        """The run's log, opened (and checked) once: a lookup is then one chunk read (the
        reader holds its per-chunk index and at most 64 MB of recently read chunks)."""
        if self._reader is None:
            from . import log as _log

            self._reader = _log.open(self._from_log(what))
        return self._reader

    def message(self, msg_id: str) -> Message:
        """One message by ID (read back from the log when the run did not keep it)."""
        if self._keep_n is not None:
            return self._log_reader("message()").message(msg_id)
        if self._index is None:
            self._index = {m.id: m for ms in self._streams.values() for m in ms}
        return self._index[msg_id]

    @property
    def streams(self) -> tuple[str, ...]:
        if self._keep_n is not None:
            return tuple(self._log_reader("streams").streams())
        return tuple(sorted(self._streams))

    def trace(self) -> list[tuple[Any, ...]]:
        """The deterministic part of every step record (what the guarantee covers)."""
        return [r.trace_key() for r in self.steps()]

    def summary(self) -> str:
        """A table of per-flow counts, as a person would want to read it."""
        w = max([len("flow"), *(len(n) for n in self.counts)])
        lines = [
            f"{self.ir.name}: {sum(c['steps'] for c in self.counts.values())} steps in "
            f"{self.until:g} s "
            f"(backend={self.backend}, seed={self.seed})",
            f"{'flow':<{w}}  {'steps':>7} {'skipped':>7} {'late':>5} {'faults':>6}",
        ]
        for name in sorted(self.counts):
            c = self.counts[name]
            lines.append(
                f"{name:<{w}}  {c['steps']:>7} {c['skipped']:>7} {c['late']:>5} {c['faults']:>6}"
            )
        if self.faults:
            lines.append(f"faults: {len(self.faults)} (first: {self.faults[0].cause})")
        if self.drops:
            lines.append(f"queue drops: {sum(d.count for d in self.drops)}")
        if self.log_path:
            lines.append(f"log: {self.log_path}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        n = sum(c["steps"] for c in self.counts.values())
        return f"<RunResult {self.ir.name}: {n} steps, {len(self.faults)} faults>"


def _logged_steps(path: str, flow: str | None) -> Iterator[StepRecord]:
    from . import log as _log

    with _log.open(path) as r:
        yield from r.steps(flow)


def _logged_messages(path: str, stream: str | None) -> Iterator[Message]:
    from . import log as _log

    with _log.open(path) as r:
        names = r.streams()
        for name in names if stream is None else [stream]:
            if name in names:
                yield from r.messages(name)
