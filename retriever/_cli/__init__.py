"""The ``retriever`` command line: one module per command group.

    retriever check PROGRAM                 validate a program; print diagnostics and the
                                            determinism report (exit 1 on errors)
    retriever run PROGRAM --until T         run a program on a backend, print counts
    retriever replay LOG [--flows a,b] [--swap flow=pkg.mod:Class] [--until T]
                         [--program PROGRAM] [--trust-log] [--progress]
    retriever log info|timeline|export LOG  inspect a field log
    retriever log recover LOG -o FIXED      rewrite a crashed/damaged log as a complete one

PROGRAM is ``file.py``, ``package.module`` or either with ``:name`` of a Pipeline (or
of a function returning one).

Exit status (the ``EXIT_*`` constants): 0 success; 1 ``check`` found errors, ``replay``
found divergences, ``run`` failed (a bad program or argument, a step raised), or
``log recover`` skipped damaged chunks; 2 the
program, the log or an argument is unusable (``check``, ``replay``, ``log``; also a
usage error argparse reports, and ``retriever`` with no command, which prints the
help); 3 ``run`` ended with a latched safety fault; 4 ``replay`` refused code the log
names (docs/replay.md, "Which code replay runs"); 5 ``replay``: the code it runs
raised (e.g. a class whose constructor changed since the recording); 130 interrupted
(SIGINT or SIGTERM). A Retriever error is one line ``retriever: <why>`` on stderr; an
exception from the user's code prints the user's frames and one line naming the flow,
tag and tick (``--traceback``: every frame). Nothing here imports ``mcap`` or
``matplotlib`` at import time.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import Any, TextIO

from .. import __version__
from .._errors import ConfigError, GraphError, RetrieverError
from .._logprogram import LogCodeRefused
from . import _export, _info, _program, _recover, _replay, _timeline
from ._common import (
    EXIT_CODE_RAISED,
    EXIT_FAILED,
    EXIT_FAULTED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_UNUSABLE,
)
from ._report import leaf, write_user_error

__all__ = [
    "EXIT_CODE_RAISED",
    "EXIT_FAILED",
    "EXIT_FAULTED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_UNUSABLE",
    "add_log_commands",
    "build_parser",
    "main",
]


def add_log_commands(sub: Any) -> None:
    """Add ``replay`` and ``log {info,timeline,export}`` to the CLI's subparsers."""
    _replay.add_command(sub)
    log = sub.add_parser("log", help="inspect a field log: info, timeline, export, recover")
    lsub = log.add_subparsers(
        dest="log_cmd", required=True, metavar="{info,timeline,export,recover}"
    )
    for module in (_info, _timeline, _export, _recover):
        module.add_command(lsub)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="retriever",
        description="Retriever robot-agent runtime",
        epilog="exit status: 0 success, 1 check errors / replay divergences / run failed / "
        "recover skipped damaged chunks, "
        "2 unusable input or usage, 3 run ended faulted, 4 replay refused code, "
        "5 replayed code raised, 130 interrupted. 'retriever CMD --help' for a command.",
    )
    ap.add_argument("--version", action="version", version=f"retriever {__version__}")
    ap.add_argument(
        "--traceback",
        action="store_true",
        help="on an error in your code, show every frame (default: yours only)",
    )
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")
    _program.add_commands(sub)
    add_log_commands(sub)
    # More commands (e.g. `bringup` from retriever.robots) register through entry
    # points, so the core never imports the packages that provide them.
    for ep in sorted(entry_points(group="retriever.cli"), key=lambda e: e.name):
        ep.load()(sub)
    _add_traceback_flag(sub)
    return ap


def _add_traceback_flag(sub: Any) -> None:
    """``--traceback`` after the command, too (``retriever run x.py --traceback``)."""
    for p in set(sub.choices.values()):
        p.add_argument(
            "--traceback",
            action="store_true",
            default=argparse.SUPPRESS,
            help="on an error in your code, show every frame (default: yours only)",
        )
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                _add_traceback_flag(action)


def _quiet_stdout() -> None:
    """The reader of stdout went away (``| head``): send what is left to /dev/null,
    so the interpreter's last flush does not complain either."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a file (tests)
        pass


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    """The ``retriever`` command; returns the exit status (the module docstring)."""
    out = out or sys.stdout
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.cmd is None:
        ap.print_help(out)
        return EXIT_UNUSABLE
    failed: int = getattr(args, "error_exit", EXIT_UNUSABLE)
    old_term = None
    if threading_main():
        # SIGTERM stops a run like Ctrl-C does (a live backend handles both itself).
        old_term = signal.signal(signal.SIGTERM, _interrupt)
    try:
        code: int = args.fn(args, out)
    except KeyboardInterrupt:
        print("retriever: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_OK
    except GraphError as e:
        out.write(f"error: {e}\n")
        return EXIT_FAILED
    except LogCodeRefused as e:
        print(f"retriever: {e}", file=sys.stderr)
        return EXIT_REFUSED
    except (ConfigError, RetrieverError, OSError) as e:
        if args.traceback or getattr(e, "__notes__", None):
            # Raised in a step (the engine's note names it): the user's frames, too.
            write_user_error(e, sys.stderr, full=args.traceback)
        else:
            print(f"retriever: {e}", file=sys.stderr)
        return failed
    except BaseExceptionGroup as e:
        inner = leaf(e)
        if isinstance(inner, KeyboardInterrupt):
            print("retriever: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        write_user_error(inner, sys.stderr, full=args.traceback, what=_doing(args))
        return getattr(args, "code_exit", failed)
    except Exception as e:
        write_user_error(e, sys.stderr, full=args.traceback, what=_doing(args))
        return getattr(args, "code_exit", failed)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return code


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _doing(args: argparse.Namespace) -> str:
    """What the command was doing, for an exception that does not say."""
    doing: str | None = getattr(args, "doing", None)
    return doing or ""
