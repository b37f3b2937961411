"""``retriever replay LOG``: re-execute a field log and report the first divergence
(docs/replay.md §4-5; which code it imports: "Which code replay runs")."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any, TextIO

from .._errors import ConfigError, RetrieverError
from .._logview import ns
from ._common import EXIT_CODE_RAISED, check_flows, fmt_t, names, open_log, seconds

if TYPE_CHECKING:
    from .._logprogram import LogCode

__all__ = ["add_command", "cmd_replay"]


class _Progress:
    """A plain-text progress bar on a terminal stream, redrawn in place."""

    WIDTH = 30

    def __init__(self, total: int, stream: TextIO) -> None:
        self.total = max(total, 1)
        self.stream = stream
        self.shown = False

    def __call__(self, done: int) -> None:
        frac = min(done / self.total, 1.0)
        fill = round(frac * self.WIDTH)
        bar = "#" * fill + "-" * (self.WIDTH - fill)
        self.stream.write(f"\rreplay [{bar}] {frac:4.0%} {done}/{self.total} records")
        self.stream.flush()
        self.shown = True

    def close(self, done: int) -> None:
        if self.shown:
            self(done)
            self.stream.write("\n")
            self.stream.flush()


def _parse_swaps(items: list[str] | None) -> dict[str, str]:
    swaps: dict[str, str] = {}
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ConfigError(
                f"--swap {item!r}: expected FLOW=pkg.mod:Class or FLOW=file.py:Class, "
                "e.g. --swap vla=my_pkg.policies:NewVLA"
            )
        swaps[name.strip()] = path.strip()
    return swaps


def _swap_class(name: str, path: str) -> Any:
    """The Flow class (or instance) a ``--swap`` names; nothing else is ever called."""
    from .._flow import Flow
    from .._program import import_object

    obj = import_object(path)
    if isinstance(obj, Flow) or (isinstance(obj, type) and issubclass(obj, Flow)):
        return obj
    raise ConfigError(f"--swap {name}={path}: {path} is not a Flow class")


def _note_flow(e: BaseException) -> None:
    """Name the flow whose class raised while replay built it: rebuilding the program
    from the log (its constructor, say, changed since the recording; the rebuild's
    frame holds the flow's IR as ``f``) or building a ``--swap`` class with the
    recorded arguments (the frame holds the flow it replaces as ``original``)."""
    tb = e.__traceback__
    while tb is not None:
        frame, tb = tb.tb_frame, tb.tb_next
        local = frame.f_locals
        if frame.f_code.co_name == "pipeline_from_ir":
            f = local.get("f")
            name, path = getattr(f, "name", None), getattr(f, "class_path", None)
            if isinstance(name, str) and isinstance(path, str):
                e.add_note(
                    f"while rebuilding flow {name!r} ({path}) from the arguments the log "
                    "recorded (has its class changed since?)"
                )
                return
        if frame.f_code.co_name == "_swap_in":
            name = getattr(local.get("original"), "name", None)
            if isinstance(name, str):
                e.add_note(
                    f"while building the --swap class for flow {name!r} with the "
                    "arguments the log recorded for it"
                )
                return


def _announce(out: TextIO, codes: list[LogCode]) -> None:
    """What ``--trust-log`` is about to import, before it does."""
    out.write("--trust-log: importing what the log names:\n")
    for c in codes:
        out.write(f"  {c.describe()}  ({c.needs()})\n")
    if not codes:
        out.write("  nothing (every module it names is imported already)\n")
    out.flush()


def _fmt_ids(consumed: dict[str, list[str]]) -> str:
    if not consumed:
        return "nothing"
    return "; ".join(f"{port}: {', '.join(ids) if ids else '-'}" for port, ids in consumed.items())


_KIND_TEXT = {
    "hash": "same output IDs, different values",
    "outputs": "different outputs",
    "events": "different events",
    "missing_input": "a consumed message is not in the log",
    "error": "the step raised",
}


def _write_divergence(out: TextIO, d: Any) -> None:
    out.write(
        f"first divergence: {d.flow} tick {d.tick} at t = {fmt_t(d.tag[0])}, "
        f"tag ({d.tag[0]}, {d.tag[1]})\n"
    )
    out.write(f"  kind:     {d.kind} ({_KIND_TEXT.get(d.kind, d.kind)})\n")
    out.write(f"  consumed: {_fmt_ids(d.consumed)}\n")
    if d.kind == "missing_input":
        out.write(
            f"  missing:  {d.expected} (logged as IDs only, or cut off with the log); "
            "re-execute its producer too (--flows) or log it in full\n"
        )
        return
    if d.kind == "hash":
        out.write(f"  expected: hash {', '.join(d.expected)}\n")
        out.write(f"  got:      hash {', '.join(d.got)}\n")
        return
    out.write(f"  expected: {d.expected}\n")
    out.write(f"  got:      {d.got}\n")


def cmd_replay(args: argparse.Namespace, out: TextIO) -> int:
    from .._logprogram import pipeline_from_log
    from .._program import load_program
    from .._replay import FromLog, replay, replays

    reader = open_log(args.log)
    ir = reader.ir
    swaps = _parse_swaps(args.swap)
    flows = args.flows
    if flows is not None:
        check_flows(ir, flows)
    check_flows(ir, swaps)
    args.doing = (
        f"while loading the program {args.program}"
        if args.program
        else "while rebuilding the program from the log"
    )
    try:
        if args.program:
            pipeline = load_program(args.program)
        else:
            pipeline = pipeline_from_log(
                ir, args.log, trust=args.trust_log, announce=lambda codes: _announce(out, codes)
            )
        swap_flows = {name: _swap_class(name, path) for name, path in swaps.items()}
    except RetrieverError:
        raise
    except Exception as e:
        _note_flow(e)
        raise
    args.doing = f"while replaying {args.log}"
    until_ns = ns(args.until)
    # What replay() will read: the records of the flows it re-executes.
    recorded = {f.name for f in ir.flows}
    chosen = (
        set(flows)
        if flows is not None
        else {f.name for f in pipeline.flows if replays(f) and f.name in recorded}
    )
    total = reader.step_count(chosen | set(swaps), end_ns=until_ns)
    err = sys.stderr
    show = args.progress or (err.isatty() and total >= 10_000)
    bar = _Progress(total, err) if show else None

    n_records = reader.step_count(end_ns=until_ns)
    out.write(f"replay {args.log}: program {ir.name!r}, {n_records} step records")
    if args.until is not None:
        out.write(f" before t = {args.until:g} s")
    out.write("\n")
    if reader.truncated:
        out.write("note: the log was cut short; replaying up to its last complete chunk\n")
    for name, path in swaps.items():
        out.write(f"swap: {name} -> {path} (counterfactual replay)\n")
    try:
        rep = replay(
            reader,
            pipeline,
            flows=flows,
            swap=dict(swap_flows) or None,
            until=args.until,
            progress=bar,
        )
    except RetrieverError:
        raise
    except Exception as e:
        _note_flow(e)
        raise
    if bar is not None:
        bar.close(total)
    out.write(f"re-executed flows: {', '.join(rep.flows) or 'none'}\n")
    for f in pipeline.flows:
        if isinstance(f, FromLog) and f.name not in rep.flows:
            out.write(f"from the log: {f.name} ({f.why})\n")
    if rep.steps == 0:
        out.write("note: the log holds no steps of these flows; nothing was compared\n")
    out.write(f"{rep.steps} steps, {len(rep.divergences)} divergences\n")
    if rep.divergences:
        _write_divergence(out, rep.divergences[0])
        rest = rep.divergences[1:]
        for d in rest[:5]:
            out.write(f"  then: {d.flow} tick {d.tick} at t = {fmt_t(d.tag[0])} ({d.kind})\n")
        if len(rest) > 5:
            out.write(f"  ... and {len(rest) - 5} more\n")
        return 1
    return 0


def add_command(sub: Any) -> None:
    """Add ``replay`` to the CLI's subparsers."""
    p = sub.add_parser(
        "replay",
        help="re-execute a field log in virtual time and compare every output",
        description="Re-execute the recorded flows of LOG on exactly the messages each "
        "step consumed and compare output hashes. Exit 0 with no divergence, 1 with "
        "divergences, 2 if the log or an argument is unusable, 4 if the log names code "
        "outside the log's directory and the current one (see --trust-log) or a class "
        "that is not a Flow, 5 if the code it runs raised (e.g. a class whose constructor "
        "changed since the recording: the flow is named), 130 if interrupted.",
    )
    p.add_argument("log", metavar="LOG")
    p.add_argument(
        "--flows", type=names, default=None, help="flows to re-execute (default: all but sources)"
    )
    p.add_argument(
        "--swap",
        action="append",
        metavar="FLOW=pkg.mod:Class",
        help="run another class for FLOW on the recorded inputs (counterfactual; repeatable)",
    )
    p.add_argument("--until", type=seconds, default=None, help="stop at this tag time (s)")
    p.add_argument(
        "--program",
        default=None,
        help="the program (file.py, module, with :name); default: rebuilt from the log's IR",
    )
    p.add_argument(
        "--trust-log",
        action="store_true",
        help="import the files and modules the log names even outside the log's directory "
        "and the current one (prints them first)",
    )
    p.add_argument(
        "--progress", action="store_true", help="show the progress bar even off a terminal"
    )
    p.set_defaults(fn=cmd_replay, code_exit=EXIT_CODE_RAISED)
