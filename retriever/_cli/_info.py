"""``retriever log info LOG``: the header facts, per-flow counts and rates, streams
and the first faults of a field log (docs/replay.md §2). Runs no code the log names."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from fractions import Fraction
from typing import TYPE_CHECKING, Any, TextIO

from .._logview import NS, clock_text, fault_flow, hz
from ._common import fmt_rate, fmt_t, open_log, plural

if TYPE_CHECKING:
    from .._ir import GraphIR
    from .._records import Drop, Fault
    from ..log import LogReader

__all__ = ["add_command", "cmd_info"]


@dataclass
class _FlowCount:
    steps: int = 0
    skipped: int = 0
    late: int = 0
    faults: int = 0
    drops: int = 0
    first: int | None = None
    last: int | None = None


def _span(ir: GraphIR, counts: dict[str, _FlowCount]) -> tuple[int, int] | None:
    """Logical time the log covers: the first step's tag to one period of the fastest
    periodic flow past the last step's tag (a run to ``until`` gives exactly
    ``[0, until)``)."""
    firsts = [c.first for c in counts.values() if c.first is not None]
    lasts = [c.last for c in counts.values() if c.last is not None]
    if not firsts or not lasts:
        return None
    periods = [
        NS / rate
        for f in ir.flows
        if (rate := hz(f.clock)) is not None and counts[f.name].steps > 0
    ]
    tail = min(periods) if periods else Fraction(0)
    return min(firsts), round(max(lasts) + tail)


@dataclass
class _Counts:
    """What ``log info`` counts in one pass over each kind of record."""

    flows: dict[str, _FlowCount]
    faults: list[Fault]
    drops: list[Drop]
    other_faults: int  # raised outside any flow
    streams: list[str]
    per_stream: dict[str, list[int]]  # stream -> [messages, logged in full]

    @property
    def steps(self) -> int:
        return sum(c.steps for c in self.flows.values())

    @property
    def messages(self) -> int:
        return sum(v[0] for v in self.per_stream.values())


def _count(reader: LogReader, ir: GraphIR) -> _Counts:
    flows = {f.name: _FlowCount() for f in ir.flows}
    for rec in reader.steps():
        c = flows.setdefault(rec.flow, _FlowCount())
        c.steps += 1
        c.skipped += rec.skipped is not None
        c.late += bool(rec.late)
        t = rec.tag[0]
        c.first = t if c.first is None else c.first
        c.last = t
    faults, drops = reader.faults(), reader.drops()
    other_faults = 0
    for fault in faults:
        name = fault_flow(fault.source)
        if name in flows:
            flows[name].faults += 1
        else:
            other_faults += 1
    for d in drops:
        name = fault_flow(d.edge)
        if name in flows:
            flows[name].drops += d.count
    streams = reader.streams()
    per_stream: dict[str, list[int]] = {s: [0, 0] for s in streams}
    for m in reader.messages(values=False):
        per_stream[m.stream][0] += 1
        per_stream[m.stream][1] += m.logged
    return _Counts(flows, faults, drops, other_faults, streams, per_stream)


def _facts(
    path: str, reader: LogReader, ir: GraphIR, counts: _Counts, span: tuple[int, int] | None
) -> list[tuple[str, str]]:
    """The header lines: file, format, program, run, writer, span, record counts."""
    md = reader.metadata
    files = reader.parts or [path]
    size = sum(os.path.getsize(f) for f in files)
    state = (
        "truncated (cut short; read up to its last complete chunk)"
        if reader.truncated
        else ("complete")
    )
    facts = [
        (
            "log",
            f"{path} ({size / 1e6:.3g} MB"
            + (f" in {len(files)} parts)" if len(files) > 1 else ")"),
        ),
        ("format", f"version {reader.version}, {state}"),
        ("program", f"{ir.name!r}: {len(ir.flows)} flows, {len(ir.edges)} edges"),
        (
            "run",
            f"backend {md.get('backend', '?')}, seed {md.get('seed', '?')}, "
            f"semantics {md.get('semantics', '?')}",
        ),
        (
            "written by",
            f"retriever {md.get('retriever_version', '?')}, python "
            f"{md.get('python_version', '?')}, mcap {md.get('mcap_version', '?')}",
        ),
    ]
    if span is None:
        facts.append(("span", "no step records"))
    else:
        duration = (span[1] - span[0]) / NS
        facts.append(("span", f"{span[0] / NS:g} s .. {span[1] / NS:g} s ({duration:g} s)"))
    facts.append(
        (
            "records",
            f"{plural(counts.steps, 'step')}, {plural(counts.messages, 'message')} on "
            f"{plural(len(counts.streams), 'stream')}, {plural(len(counts.faults), 'fault')}, "
            f"{plural(sum(d.count for d in counts.drops), 'drop')}",
        )
    )
    return facts


def _flow_rows(ir: GraphIR, counts: _Counts, duration: float) -> list[list[str]]:
    """One row per flow: its clock, counts, and achieved rate against its clock's."""
    clocks = {f.name: f.clock for f in ir.flows}
    rows = [
        ["flow", "clock", "steps", "skipped", "late", "faults", "drops", "achieved", "of clock"]
    ]
    for name in sorted(counts.flows):
        c = counts.flows[name]
        clock = clocks.get(name)
        achieved = c.steps / duration if duration > 0 else None
        rate = hz(clock)
        ratio = "-"
        if rate is not None and achieved is not None:
            ratio = f"{achieved / float(rate):.1%}"
        rows.append(
            [
                name,
                clock_text(clock),
                str(c.steps),
                str(c.skipped),
                str(c.late),
                str(c.faults),
                str(c.drops),
                "-" if achieved is None else fmt_rate(achieved),
                ratio,
            ]
        )
    return rows


def _stream_rows(counts: _Counts) -> list[list[str]]:
    rows = [["stream", "messages", "logged"]]
    for s in counts.streams:
        n, full = counts.per_stream[s]
        rows.append([s, str(n), "full" if full == n else f"ids ({full} with values)"])
    return rows


def _write_faults(out: TextIO, counts: _Counts) -> None:
    """The first ten faults, and how many were raised outside any flow."""
    faults = counts.faults
    out.write(f"\nfaults ({len(faults)}):\n")
    for fault in faults[:10]:
        out.write(f"  t = {fmt_t(fault.tag[0])}  {fault.kind} at {fault.source}: {fault.cause}\n")
    if len(faults) > 10:
        out.write(f"  ... and {len(faults) - 10} more\n")
    if counts.other_faults:
        out.write(
            f"  ({counts.other_faults} raised outside any flow, e.g. by an e-stop or a driver)\n"
        )


def cmd_info(args: argparse.Namespace, out: TextIO) -> int:
    reader = open_log(args.log)
    ir = reader.ir
    counts = _count(reader, ir)
    span = _span(ir, counts.flows)
    duration = 0.0 if span is None else (span[1] - span[0]) / NS
    facts = _facts(args.log, reader, ir, counts, span)
    kw = max(len(k) for k, _ in facts)
    for k, v in facts:
        out.write(f"{k:<{kw}}  {v}\n")
    out.write("\n")
    _table(out, _flow_rows(ir, counts, duration), left=2)
    if counts.streams:
        out.write("\n")
        _table(out, _stream_rows(counts), left=1)
    if counts.faults:
        _write_faults(out, counts)
    return 0


def _table(out: TextIO, rows: list[list[str]], left: int) -> None:
    """Columns padded to width; the first ``left`` columns left-aligned, others right."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        cells = [
            c.ljust(w) if i < left else c.rjust(w)
            for i, (c, w) in enumerate(zip(r, widths, strict=True))
        ]
        out.write("  ".join(cells).rstrip() + "\n")


def add_command(lsub: Any) -> None:
    """Add ``info`` to the ``log`` subcommands."""
    p = lsub.add_parser("info", help="header facts and per-flow counts and rates")
    p.add_argument("log", metavar="LOG")
    p.set_defaults(fn=cmd_info)
