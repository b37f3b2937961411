"""Every dora test runs its program in a private network namespace of its own: dora
scouts by UDP multicast, which must never leave this machine (docs/design.md §10)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

import pytest

from retriever import _netns

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
SCENARIOS = os.path.join(HERE, "scenarios.py")

_why = _netns.available()
if _why is None:
    try:
        import dora  # noqa: F401
    except ImportError as e:  # pragma: no cover - the dev install has it
        raise RuntimeError("tests/dora need the dora extra (pip install -e '.[dev]')") from e


def pytest_collection_modifyitems(items: list[Any]) -> None:
    if _why is None:
        return
    skip = pytest.mark.skip(reason=f"private network namespaces unavailable: {_why}")
    for item in items:
        if item.path.parent.name == "dora":
            item.add_marker(skip)


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([ROOT, e.get("PYTHONPATH", "")])
    e.pop("RETRIEVER_DORA_DEPLOY", None)
    e.pop("RETRIEVER_DORA_NETWORK", None)
    return e


def run_private(
    argv: Sequence[str], timeout: float = 100.0, **kw: Any
) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` in a fresh private network namespace (lo only); bounded in time.
    ``unshare`` runs it as a child, so the timeout kills the whole namespace's tree
    (its processes are in one process group of their own)."""
    proc = subprocess.Popen(
        _netns.private_argv(argv),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=kw.pop("env", env()),
        cwd=kw.pop("cwd", ROOT),
        start_new_session=True,
        **kw,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        out, err = proc.communicate()
        raise AssertionError(f"timed out after {timeout} s: {argv}\n{err[-3000:]}") from None
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def scenario(name: str, outdir: str, *args: str, timeout: float = 100.0) -> dict[str, Any]:
    """Run ``tests/dora/scenarios.py NAME`` privately; its JSON report."""
    done = run_private([sys.executable, SCENARIOS, name, outdir, *args], timeout=timeout)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])
