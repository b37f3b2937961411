"""Run a command inside a private network namespace of its own (docs/experiments.md).

dora-rs and zenoh scout by UDP multicast: here they run only inside a namespace made
for the run, where ``lo`` is the only interface, so no packet can leave the machine.
The command also gets its own PID namespace: it is process 1 there, so when it ends
(or is killed on timeout) the kernel ends every process it started — dora daemons,
coordinators, nodes — and nothing outlives the experiment (retriever's own
``_netns.private_argv`` makes the network namespace only; an experiment that starts
dora daemons wants them gone with it). Needs root (as CI runs).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import tempfile
from collections.abc import Sequence

from retriever._netns import available  # can private namespaces be made here? (None: yes)

__all__ = ["available", "run_isolated"]

_INNER = 'ip link set lo up && exec "$0" "$@"'


def run_isolated(
    argv: Sequence[str], *, timeout: float, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` in fresh network + PID namespaces (``lo`` up), HOME in a temporary
    directory; output captured. On timeout every process of the namespace is killed
    and ``subprocess.TimeoutExpired`` raised."""
    why = available()
    if why is not None:
        raise RuntimeError(f"cannot isolate {argv[0]}: {why}")
    with tempfile.TemporaryDirectory(prefix="retriever-netns-") as home:
        full_env = {**os.environ, **(env or {}), "HOME": home}
        cmd = [
            "unshare", "--net", "--pid", "--fork", "--mount-proc", "--kill-child",
            "sh", "-c", _INNER, *argv,
        ]  # fmt: skip
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=full_env,
            cwd=os.getcwd(),
            start_new_session=True,
        )
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # unshare dies; --kill-child ends the rest
            proc.communicate()
            raise
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def backend_list(ap: argparse.ArgumentParser, text: str, known: Sequence[str]) -> list[str]:
    """``--backends a,b``: the names, or a usage error naming the first unknown one."""
    backends = [b for b in text.split(",") if b]
    bad = [b for b in backends if b not in known]
    if bad:
        ap.error(f"unknown backend {bad[0]!r}; expected some of {', '.join(known)}")
    return backends
