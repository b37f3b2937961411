"""Private network namespaces for programs that must not touch the host network
(dora-rs and zenoh scout by UDP multicast; docs/design.md §10, docs/dora.md).

- :func:`private_argv` wraps a command so it runs in a fresh network namespace of its
  own with only ``lo`` up (``unshare -n``): one machine, no packet leaves it.
- :class:`NetnsPair` makes two namespaces joined by a veth pair with addresses from
  a private range that exist only inside them: two "machines" on one host. Commands
  run in one with :meth:`NetnsPair.argv`; :meth:`NetnsPair.close` deletes both (and
  with them the veth pair).

Both need root (CAP_SYS_ADMIN / CAP_NET_ADMIN) and the ``unshare`` and ``ip`` tools;
:func:`available` says whether they work here.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

from ._errors import ConfigError

__all__ = ["NetnsPair", "available", "private_argv"]

_LO_UP = 'ip link set lo up && exec "$@"'


def private_argv(argv: Sequence[str]) -> list[str]:
    """``argv`` run in a new network namespace with only the loopback interface up."""
    return ["unshare", "-n", "sh", "-c", _LO_UP, "sh", *argv]


def available() -> str | None:
    """None when private namespaces can be made here, else why not (one line)."""
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"the {tool!r} tool is not installed"
    try:
        out = subprocess.run(
            private_argv(["true"]), capture_output=True, text=True, timeout=20, check=False
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"unshare -n failed: {e}"
    if out.returncode != 0:
        return f"unshare -n failed: {out.stderr.strip() or out.returncode}"
    return None


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=False)
    if out.returncode != 0:
        raise ConfigError(f"ip {' '.join(args)}: {out.stderr.strip()}")


class NetnsPair:
    """Two network namespaces ``<prefix>a`` and ``<prefix>b`` joined by a veth pair,
    addressed ``<net>.1`` and ``<net>.2`` (/24), each with ``lo`` up. Names carry the
    creating process id so concurrent test runs do not collide."""

    def __init__(self, prefix: str = "rtv", net: str = "10.231.77") -> None:
        tag = f"{prefix}{os.getpid() % 100000}"
        self.names = (f"{tag}a", f"{tag}b")
        self.addrs = (f"{net}.1", f"{net}.2")
        self._veth = (f"{tag}va", f"{tag}vb")
        self._made: list[str] = []
        try:
            for ns in self.names:
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            va, vb = self._veth
            _ip(
                "link",
                "add",
                va,
                "netns",
                self.names[0],
                "type",
                "veth",
                "peer",
                "name",
                vb,
                "netns",
                self.names[1],
            )
            for ns, dev, addr in zip(self.names, self._veth, self.addrs, strict=True):
                _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                _ip("-n", ns, "link", "set", dev, "up")
        except BaseException:
            self.close()
            raise

    def argv(self, which: int, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside namespace ``which`` (0 or 1)."""
        return ["ip", "netns", "exec", self.names[which], *argv]

    def close(self) -> None:
        """Delete the namespaces (the veth pair goes with them). Idempotent."""
        while self._made:
            ns = self._made.pop()
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20, check=False)

    def __enter__(self) -> NetnsPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
