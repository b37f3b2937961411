"""``retriever check PROGRAM`` and ``retriever run PROGRAM``: validate a program, or
run it on a backend.

PROGRAM is ``file.py``, ``package.module`` or either with ``:name`` of a Pipeline (or
of a function returning one).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, NoReturn, TextIO

from .._errors import ConfigError
from ._common import EXIT_FAILED, EXIT_FAULTED, EXIT_INTERRUPTED, EXIT_OK, fmt_t, plural, seconds

__all__ = ["add_commands", "cmd_check", "cmd_run"]


def _fmt_age(ns: int | None) -> str:
    return "unbounded" if ns is None else f"{ns / 1e6:.4g} ms"


def cmd_check(args: argparse.Namespace, out: TextIO) -> int:
    from .._ir import build_ir
    from .._program import load_program
    from .._validate import determinism_report, validate

    args.doing = f"while loading the program {args.program}"
    pipe = load_program(args.program)
    args.doing = ""
    ir = build_ir(pipe)
    diags = validate(ir)
    errors = [d for d in diags if d.severity == "error"]
    warnings = [d for d in diags if d.severity == "warning"]
    out.write(f"program {ir.name!r}: {len(ir.flows)} flows, {len(ir.edges)} edges\n")
    for d in errors:
        out.write(f"error   {d}\n")
    for d in warnings:
        out.write(f"warning {d}\n")
    out.write("\ndeterminism report\n")
    rows = determinism_report(ir)
    w = max([4, *(len(r.edge) for r in rows)])
    out.write(f"  {'edge':<{w}}  {'policy':<15} {'deterministic':<13} worst-case age\n")
    for r in rows:
        age = _fmt_age(r.worst_case_age_ns) if r.policy == "latest" else "-"
        det = "yes" if r.deterministic else "no"
        out.write(f"  {r.edge:<{w}}  {r.policy:<15} {det:<13} {age}\n")
    asap = [r for r in rows if not r.deterministic]
    if asap:
        out.write("  edges reading 'asap' producers (nondeterministic live):\n")
        for r in asap:
            out.write(f"    {r.edge}: {r.reason}\n")
    else:
        out.write("  every edge is deterministic: live runs reproduce the sim trace\n")
    out.write(
        f"\n{len(errors)} error{'s' if len(errors) != 1 else ''}, "
        f"{len(warnings)} warning{'s' if len(warnings) != 1 else ''}\n"
    )
    return 1 if errors else 0


def cmd_run(args: argparse.Namespace, out: TextIO) -> int:
    from .._program import load_program

    args.doing = f"while loading the program {args.program}"
    pipe = load_program(args.program)
    args.doing = f"while running {args.program}"
    viewer = None
    if args.foxglove is not None:
        from ..log._foxglove import LiveViewer

        host, port = args.foxglove
        viewer = LiveViewer(host, port)
        print(f"foxglove: serving the run on {viewer.url()}", file=sys.stderr)
    from .._backends import get_backend, takes

    keep = args.keep
    if keep is None:  # the summary needs no records: only the last one, or the log
        keep = "all"
        if takes(get_backend(args.backend), "keep"):
            keep = "none" if args.log is not None else "last:1"
    try:
        res = pipe.run(
            backend=args.backend,
            until=args.until,
            log=args.log,
            seed=args.seed,
            keep=keep,
            viewer=viewer,
            deploy=args.deploy,
            log_split=args.log_split,
        )
    finally:
        if viewer is not None:
            viewer.close()
            if viewer.dropped:
                print(
                    f"foxglove: the viewer fell behind and skipped {viewer.dropped} of "
                    f"{viewer.dropped + viewer.sent} messages (the log has them all)",
                    file=sys.stderr,
                )
    text = res.summary()
    stopped = res.stats.get("stopped_by")
    if stopped:
        last = 0
        for r in res.steps():  # tag order: the last one is the time reached
            last = r.tag[0]
        n = sum(c["steps"] for c in res.counts.values())
        head = (
            f"{res.ir.name}: interrupted at {fmt_t(last)} by {stopped}, {plural(n, 'step')} "
            f"(backend={res.backend}, seed={res.seed})"
        )
        text = head + text[text.find("\n") :] if "\n" in text else head
    out.write(text + "\n")
    if stopped:
        return EXIT_INTERRUPTED
    if res.faults:
        f = res.faults[0]
        print(
            f"retriever: the run ended with {plural(len(res.faults), 'safety fault')} latched "
            f"(first: {f.kind} from {f.source} at t = {fmt_t(f.tag[0])}: {f.cause})",
            file=sys.stderr,
        )
        return EXIT_FAULTED
    return EXIT_OK


#: What each built-in backend is, for ``run --help``.
_BACKEND_TEXT = {
    "sim": "virtual time, deterministic",
    "trio": "live, wall-clock time",
    "dora": "live, one dora-rs node per flow or group, across machines",
}


def _backends_text() -> str:
    """Every backend ``--backend`` takes: the built-in ones (``BACKENDS``) and those
    installed packages register (``retriever.backends`` entry points)."""
    from .._backends import BACKENDS, _all

    found = _all()
    parts = [f"{n} ({_BACKEND_TEXT.get(n, found[n])})" for n in BACKENDS]
    parts += [f"{n} (installed: {found[n]})" for n in sorted(set(found) - set(BACKENDS))]
    return ", ".join(parts)


_RUN_DESCRIPTION = """\
Run PROGRAM until logical time --until on a backend and print per-flow counts.

PROGRAM is a Python file (agent.py), an importable module (my_pkg.agent), or either
with :NAME naming a Pipeline or a function returning one (agent.py:build). Without
:NAME the file or module must hold exactly one Pipeline at module level.

backends: {backends}.
--seed seeds every flow's self.rng (and the latency models), so a sim run with the
same seed gives the same trace.

exit status: 0 the run ended cleanly; 1 an error (the program or an argument is
unusable, or a step raised: your frames and one line naming the flow, tag and tick
are printed; --traceback prints every frame); 3 a safety fault latched during the
run; 130 interrupted (SIGINT or SIGTERM; the summary says "interrupted at T s").
"""


def _host_port(text: str) -> tuple[str, int]:
    """Argument type: ``HOST:PORT``, ``:PORT`` or ``PORT`` (host 127.0.0.1)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    try:
        n = int(port)
    except ValueError:
        n = -1
    if not 0 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (port 0 to 65535), got {text!r}")
    return host.strip("[]") or "127.0.0.1", n


def _keep(text: str) -> str:
    from .._result import parse_keep

    try:
        parse_keep(text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("run: ")) from None
    return text


def _exit_1(parser: argparse.ArgumentParser) -> Any:
    def error(message: str) -> NoReturn:
        parser.print_usage(sys.stderr)
        parser.exit(EXIT_FAILED, f"{parser.prog}: error: {message}\n")

    return error


def add_commands(sub: Any) -> None:
    """Add ``check`` and ``run`` to the CLI's subparsers."""
    p = sub.add_parser(
        "check",
        help="validate a program and report determinism",
        description="Validate PROGRAM (file.py, module, either with :NAME) and print "
        "errors, warnings and the determinism report. Exit 0 with no errors, 1 with "
        "errors, 2 if the program cannot be loaded.",
    )
    p.add_argument("program", help="file.py, package.module, or either with :NAME")
    p.set_defaults(fn=cmd_check)
    p = sub.add_parser(
        "run",
        help="run a program",
        description=_RUN_DESCRIPTION.format(backends=_backends_text()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "program", help="file.py, package.module, or either with :NAME (e.g. agent.py:build)"
    )
    p.add_argument("--until", type=seconds, required=True, help="logical time to run to (s)")
    p.add_argument("--backend", default="sim", help="sim (default), trio, or an installed one")
    p.add_argument("--seed", type=int, default=0, help="seed of every flow's self.rng (default 0)")
    p.add_argument("--log", default=None, help="write an MCAP field log to this path")
    p.add_argument("--deploy", default=None, help="dora only: the deployment TOML (docs/dora.md)")
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=("127.0.0.1", 8765),
        default=None,
        type=_host_port,
        metavar="HOST:PORT",
        help="serve the run live to Foxglove on the WebSocket protocol (default "
        "127.0.0.1:8765; live backends only; docs/foxglove.md)",
    )
    p.add_argument(
        "--keep",
        type=_keep,
        default=None,
        metavar="all|none|last:N",
        help="step records kept in memory during the run (default: none with --log, "
        "else last:1, the summary needs no more; all on a backend without keep)",
    )
    p.add_argument(
        "--log-split",
        default=None,
        metavar="SIZE_OR_TIME",
        help="split the log into parts of this size or log time ('1GB', '1h')",
    )
    p.set_defaults(fn=cmd_run, error_exit=EXIT_FAILED, code_exit=EXIT_FAILED)
    setattr(p, "error", _exit_1(p))  # noqa: B010 - argparse calls self.error
