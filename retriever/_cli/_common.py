"""What the ``retriever`` commands share: opening a log with a one-line error,
argument types, and number formats."""

from __future__ import annotations

import argparse
import difflib
import math
import os
from collections.abc import Iterable
from typing import TYPE_CHECKING

from .._errors import ConfigError, LogError
from .._logview import NS

if TYPE_CHECKING:
    from .._ir import GraphIR
    from ..log import LogReader

__all__ = [
    "EXIT_CODE_RAISED",
    "EXIT_FAILED",
    "EXIT_FAULTED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_UNUSABLE",
    "check_flows",
    "fmt_rate",
    "fmt_t",
    "names",
    "open_log",
    "pixels",
    "plural",
    "seconds",
]

#: Exit statuses of the ``retriever`` commands (the package docstring says which
#: command gives which).
EXIT_OK = 0
#: ``check`` found errors; ``replay`` found divergences; ``run`` failed (a bad
#: program or argument, or a step raised).
EXIT_FAILED = 1
#: The program, the log or an argument is unusable; a usage error; no command.
EXIT_UNUSABLE = 2
#: ``run``: a safety fault latched during the run.
EXIT_FAULTED = 3
#: ``replay``: the log names code that replay does not import or call without the
#: user's say-so (docs/replay.md, "Which code replay runs").
EXIT_REFUSED = 4
#: ``replay``: the code it runs raised an exception that is not a Retriever error
#: (e.g. a class whose constructor changed since the log was recorded).
EXIT_CODE_RAISED = 5
#: Interrupted by SIGINT (Ctrl-C) or SIGTERM (128 + SIGINT, as shells report it).
EXIT_INTERRUPTED = 130


def open_log(path: str) -> LogReader:
    """Open a log (a file, or a split log's first part or directory), turning OS
    errors into a one-line :class:`LogError`."""
    from .. import log as rlog

    if not os.path.exists(path):
        raise LogError(f"{path}: no such file")
    try:
        return rlog.open(path)
    except OSError as e:
        raise LogError(f"{path}: cannot read it: {e.strerror or e}") from e


def seconds(text: str) -> float:
    """Argument type: seconds, finite and >= 0."""
    try:
        t = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not math.isfinite(t) or t < 0:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return t


def pixels(text: str) -> int:
    """Argument type: an image width of 200 to 20 000 pixels."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 200 <= n <= 20_000:
        raise argparse.ArgumentTypeError(f"expected a width of 200 to 20000 pixels, got {text!r}")
    return n


def names(text: str) -> list[str]:
    """Argument type: flow names separated by commas."""
    found = [n.strip() for n in text.split(",") if n.strip()]
    if not found:
        raise argparse.ArgumentTypeError("expected flow names separated by commas")
    return found


def check_flows(ir: GraphIR, wanted: Iterable[str]) -> None:
    """Every name in ``wanted`` is a flow of the log (else one line listing them)."""
    known = [f.name for f in ir.flows]
    for n in wanted:
        if n not in known:
            close = difflib.get_close_matches(n, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"the log has no flow {n!r}{hint}; its flows: {', '.join(known)}")


def fmt_t(t_ns: int) -> str:
    return f"{t_ns / NS:.9g} s"


def fmt_rate(hz: float) -> str:
    return f"{hz:.2f} Hz" if hz >= 1 else f"{hz:.3g} Hz"


def plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"
