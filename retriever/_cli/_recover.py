"""``retriever log recover LOG -o FIXED``: rewrite a crashed or damaged log as a
complete MCAP file (docs/log-format.md, "Recovering crashed and damaged logs").

Exit status: 0 every complete record was kept (a crashed log's unfinished tail aside);
1 damaged ranges were skipped (FIXED is still written; the report says what was lost);
2 LOG is not a readable Retriever log (e.g. its header is damaged) or FIXED cannot be
written."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, TextIO

from .._errors import LogError
from ._common import EXIT_FAILED, EXIT_OK

__all__ = ["add_command", "cmd_recover"]


class _Bar:
    """Bytes copied, as a bar redrawn in place on stderr."""

    WIDTH = 30

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.shown = -1

    def __call__(self, done: int, total: int) -> None:
        frac = min(done / max(total, 1), 1.0)
        if round(frac * 100) == self.shown:
            return
        self.shown = round(frac * 100)
        fill = round(frac * self.WIDTH)
        bar = "#" * fill + "-" * (self.WIDTH - fill)
        self.stream.write(f"\rrecover [{bar}] {frac:4.0%} {done / 1e6:.1f}/{total / 1e6:.1f} MB")
        self.stream.flush()

    def close(self) -> None:
        if self.shown >= 0:
            self.stream.write("\n")
            self.stream.flush()


def cmd_recover(args: argparse.Namespace, out: TextIO) -> int:
    from ..log._recover import recover

    if not os.path.exists(args.log):
        raise LogError(f"{args.log}: no such file")
    if os.path.isdir(args.log):
        raise LogError(f"{args.log}: is a directory, not a log file")
    err = sys.stderr
    bar = (
        _Bar(err)
        if args.progress or (err.isatty() and os.path.getsize(args.log) >= 64 << 20)
        else None
    )
    try:
        rec = recover(args.log, args.output, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    for line in rec.lines():
        out.write(line + "\n")
    return EXIT_FAILED if rec.lost else EXIT_OK


def add_command(lsub: Any) -> None:
    """Add ``recover`` to the ``log`` subcommands."""
    p = lsub.add_parser(
        "recover",
        help="rewrite a crashed or damaged log as a complete MCAP file",
        description="Write every intact chunk of LOG to FIXED with a summary, indexes and "
        "CRCs; report what was lost. Exit 0: nothing lost but a crash's unfinished tail; "
        "1: damaged chunks were skipped; 2: LOG is unreadable.",
    )
    p.add_argument("log", metavar="LOG")
    p.add_argument("-o", "--output", required=True, metavar="FIXED", help="the fixed log")
    p.add_argument("--progress", action="store_true", help="show progress even off a terminal")
    p.set_defaults(fn=cmd_recover)
