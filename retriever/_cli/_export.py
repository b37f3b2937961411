"""``retriever log export LOG --stream S``: one stream, or the step, fault or drop
records, as csv or jsonl (docs/replay.md §6); ``--format foxglove -o VIEW.mcap``: the
whole log as an MCAP Foxglove shows (docs/foxglove.md). Runs no code the log names."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from .._errors import ConfigError
from .._logview import NS, ns
from ._common import open_log, seconds

if TYPE_CHECKING:
    from .._records import StepRecord
    from ..log import LogReader

__all__ = ["add_command", "cmd_export"]


_SMALL = 32  # arrays up to this many elements get one CSV column per element
_BIG = 4096  # larger arrays are summarized in CSV (export jsonl for the values)


_MESSAGE_COLUMNS = ("id", "seq", "tag_ns", "tag_m", "t", "logged")
_BASE_COLUMNS = {
    "steps": (
        "flow",
        "tick",
        "tag_ns",
        "tag_m",
        "t",
        "skipped",
        "late",
        "consumed",
        "outputs",
        "output_hashes",
        "events",
        "wall_start",
        "wall_end",
        "detail",
    ),
    "faults": ("tag_ns", "tag_m", "t", "kind", "source", "cause", "wall_ns"),
    "drops": ("tag_ns", "tag_m", "t", "edge", "count", "policy", "ids"),
}


def _jsonable(v: Any) -> Any:
    """Plain JSON data: arrays as nested lists, tuples as lists, registered message
    dataclasses as objects with a ``"__type__"`` key, bytes as ``{"__bytes__": hex}``."""
    if isinstance(v, np.ndarray | np.generic):
        return v.tolist()
    if isinstance(v, dict):
        return {k if isinstance(k, str) else str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, bytes | bytearray | memoryview):
        return {"__bytes__": bytes(v).hex()}
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        from .._codec import _NAMES

        d: dict[str, Any] = {"__type__": _NAMES.get(type(v), type(v).__qualname__)}
        for f in dataclasses.fields(v):
            d[f.name] = _jsonable(getattr(v, f.name))
        return d
    return v


def _flatten(v: Any, key: str, row: dict[str, Any]) -> None:
    """One CSV row: scalars as they are, small arrays one column per element
    (``value[i]``, ``value[i,j]``), dicts and dataclasses one column per field
    (``value.name``), anything else as JSON text."""
    if isinstance(v, np.generic):
        v = v.item()
    if v is None or isinstance(v, bool | int | float | str):
        row[key] = v
    elif isinstance(v, np.ndarray):
        if v.ndim == 0:
            row[key] = v.item()
        elif v.size <= _SMALL:
            for idx in np.ndindex(v.shape):
                row[f"{key}[{','.join(map(str, idx))}]"] = v[idx].item()
        elif v.size <= _BIG:
            row[key] = json.dumps(v.tolist())
        else:
            row[key] = f"<ndarray {v.dtype} {'x'.join(map(str, v.shape))}>"
    elif isinstance(v, dict) and all(isinstance(k, str) for k in v):
        for k, x in v.items():
            _flatten(x, f"{key}.{k}", row)
    elif dataclasses.is_dataclass(v) and not isinstance(v, type):
        for f in dataclasses.fields(v):
            _flatten(getattr(v, f.name), f"{key}.{f.name}", row)
    else:
        row[key] = json.dumps(_jsonable(v))


def _step_row(r: StepRecord) -> dict[str, Any]:
    d = r.to_dict()
    d["t"] = r.tag[0] / NS
    return d


def _step_csv(r: StepRecord) -> dict[str, Any]:
    return {
        "flow": r.flow,
        "tick": r.tick,
        "tag_ns": r.tag[0],
        "tag_m": r.tag[1],
        "t": r.tag[0] / NS,
        "skipped": r.skipped if r.skipped is not None else "",
        "late": ";".join(r.late),
        "consumed": json.dumps(r.consumed),
        "outputs": ";".join(r.outputs),
        "output_hashes": ";".join(r.output_hashes),
        "events": ";".join(r.events),
        "wall_start": r.wall_start,
        "wall_end": r.wall_end,
        "detail": "" if r.detail is None else json.dumps(_jsonable(r.detail)),
    }


def _records(
    reader: LogReader, stream: str, start_ns: int | None, end_ns: int | None
) -> tuple[Callable[[], Iterator[dict[str, Any]]], Callable[[], Iterator[dict[str, Any]]]]:
    """(jsonl rows, csv rows) factories for one stream or one of the record kinds."""

    def within(t: int) -> bool:
        return (start_ns is None or t >= start_ns) and (end_ns is None or t < end_ns)

    if stream == "steps":
        return (
            lambda: (_step_row(r) for r in reader.steps(start_ns=start_ns, end_ns=end_ns)),
            lambda: (_step_csv(r) for r in reader.steps(start_ns=start_ns, end_ns=end_ns)),
        )
    if stream in ("faults", "drops"):
        items = reader.faults() if stream == "faults" else reader.drops()

        def plain() -> Iterator[dict[str, Any]]:
            for x in items:
                if within(x.tag[0]):
                    d = x.to_dict()
                    d["t"] = x.tag[0] / NS
                    yield d

        def flat() -> Iterator[dict[str, Any]]:
            for d in plain():
                t, m = d.pop("tag")
                row = {"tag_ns": t, "tag_m": m, **d}
                if "ids" in row:
                    row["ids"] = ";".join(row["ids"])
                yield row

        return plain, flat
    if stream not in reader.streams():
        try:
            next(reader.messages(stream, values=False), None)
        except KeyError as e:  # names the streams, with a suggestion
            raise ConfigError(
                f"{e.args[0]}; or one of the record kinds: steps, faults, drops"
            ) from None

    def msgs() -> Iterator[Any]:
        for m in reader.messages(stream):
            if within(m.tag[0]):
                yield m

    def jrows() -> Iterator[dict[str, Any]]:
        for m in msgs():
            yield {
                "id": m.id,
                "seq": m.seq,
                "tag": list(m.tag),
                "t": m.t_ns / NS,
                "value": _jsonable(m.value) if m.logged else None,
                "logged": m.logged,
            }

    def crows() -> Iterator[dict[str, Any]]:
        for m in msgs():
            row: dict[str, Any] = {
                "id": m.id,
                "seq": m.seq,
                "tag_ns": m.tag[0],
                "tag_m": m.tag[1],
                "t": m.t_ns / NS,
                "logged": int(m.logged),
            }
            if m.logged:
                _flatten(m.value, "value", row)
            yield row

    return jrows, crows


def _export_foxglove(args: argparse.Namespace, out: TextIO) -> int:
    from ..log._foxglove import export_foxglove

    if args.stream is not None or args.start is not None or args.end is not None:
        raise ConfigError("--format foxglove exports the whole log: drop --stream/--from/--to")
    if args.output in (None, "-"):
        raise ConfigError("--format foxglove writes an MCAP file: give it with -o VIEW.mcap")
    if os.path.exists(args.output) and os.path.samefile(args.output, args.log):
        raise ConfigError(f"-o {args.output} is the log being exported; write elsewhere")
    reader = open_log(args.log)
    err = sys.stderr
    total = reader.step_count() + sum(1 for _ in reader.messages(values=False))

    def progress(n: int) -> None:
        if err.isatty():
            err.write(f"\rexport {n}/{total} records")
            err.flush()

    counts = export_foxglove(reader, args.output, progress=progress)
    if err.isatty():
        err.write("\n")
    out.write(f"wrote {sum(counts.values())} messages on {len(counts)} topics to {args.output}\n")
    for topic, n in counts.items():
        out.write(f"  {topic}: {n}\n")
    return 0


def cmd_export(args: argparse.Namespace, out: TextIO) -> int:
    if args.format == "foxglove":
        return _export_foxglove(args, out)
    if args.stream is None:
        raise ConfigError(
            "--stream is required for csv and jsonl (a stream, or steps, faults, drops)"
        )
    reader = open_log(args.log)
    jrows, crows = _records(reader, args.stream, ns(args.start), ns(args.end))
    dest: TextIO
    if args.output in (None, "-"):
        dest, close = out, False
    else:
        try:
            dest = open(args.output, "w", newline="", encoding="utf-8")  # noqa: SIM115
        except OSError as e:
            raise ConfigError(f"cannot write {args.output}: {e.strerror or e}") from e
        close = True
    n = 0
    try:
        if args.format == "jsonl":
            for row in jrows():
                dest.write(json.dumps(row) + "\n")
                n += 1
        else:
            # Two passes: the header is the union of every row's columns.
            cols: dict[str, None] = dict.fromkeys(_BASE_COLUMNS.get(args.stream, _MESSAGE_COLUMNS))
            for row in crows():
                cols.update(dict.fromkeys(row))
            w = csv.DictWriter(dest, fieldnames=list(cols), restval="", lineterminator="\n")
            w.writeheader()
            for row in crows():
                w.writerow(row)
                n += 1
    except BrokenPipeError:
        if close:
            raise
        # The reader of stdout went away (`| head`): stop quietly, like other tools do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    finally:
        if close:
            dest.close()
    if close:
        out.write(f"wrote {n} {args.stream} records to {args.output}\n")
    return 0


def add_command(lsub: Any) -> None:
    """Add ``export`` to the ``log`` subcommands."""
    p = lsub.add_parser(
        "export",
        help="write one stream (or the step records) as csv/jsonl, or the log for Foxglove",
    )
    p.add_argument("log", metavar="LOG")
    p.add_argument(
        "--stream", default=None, help="a stream ('flow.output'), or steps, faults, drops"
    )
    p.add_argument(
        "--format",
        choices=("csv", "jsonl", "foxglove"),
        default="jsonl",
        help="csv, jsonl (one --stream), or foxglove (the whole log as an MCAP Foxglove "
        "shows: images, plots, step records, faults; needs -o)",
    )
    p.add_argument("-o", "--output", default=None, help="output file (default: stdout)")
    p.add_argument(
        "--from", dest="start", type=seconds, default=None, metavar="T", help="from tag time (s)"
    )
    p.add_argument(
        "--to", dest="end", type=seconds, default=None, metavar="T", help="before tag time (s)"
    )
    p.set_defaults(fn=cmd_export)
