"""The lifecycle every wire-level emulator served by one background thread shares.

An emulator subclasses :class:`ServiceThread` and implements three hooks: ``_open()``
acquires its endpoint (a pseudo-terminal, a CAN transport) and returns the service
thread's name, ``_loop()`` serves until ``self._stopping`` is set, and ``_close()``
releases the endpoint. ``_wake()`` interrupts a blocking wait, where the loop has one.
The base class owns start/stop, the context manager, and the rule that a service
thread that died of an exception is re-raised by ``stop()`` (once), so a bug in an
emulator cannot pass for a communication fault.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from types import TracebackType
from typing import ClassVar, Self

__all__ = ["ServiceThread"]


class ServiceThread(ABC):
    #: the emulator's name in errors ("the CAN emulator's service thread failed")
    kind: ClassVar[str]

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._failure: BaseException | None = None

    # -- hooks ----------------------------------------------------------------------

    @abstractmethod
    def _open(self) -> str:
        """Acquire the endpoint; return the service thread's name."""

    @abstractmethod
    def _loop(self) -> None:
        """Serve until ``self._stopping`` (or the emulator's own end condition)."""

    @abstractmethod
    def _close(self) -> None:
        """Release the endpoint (idempotent)."""

    def _wake(self) -> None:  # noqa: B027 - a loop without a blocking wait needs none
        """Interrupt the loop's blocking wait, if it has one."""

    # -- lifecycle ------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> Self:
        if self._thread is not None:
            raise RuntimeError("the emulator was already started")
        name = self._open()
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving and release the endpoint (idempotent). Raises RuntimeError
        (once) if the service thread died of an exception."""
        self._stopping = True
        self._wake()
        self._join(timeout)
        self._close()
        failure, self._failure = self._failure, None
        if failure is not None:
            raise RuntimeError(f"the {self.kind} emulator's service thread failed") from failure

    def serve_forever(self) -> None:
        """Block until the service thread ends (after ``stop()``)."""
        if self._thread is None:
            raise RuntimeError("call start() first")
        self._thread.join()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- service thread -------------------------------------------------------------

    def _join(self, timeout: float) -> None:
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def _serve(self) -> None:
        try:
            self._loop()
        except BaseException as exc:
            self._failure = exc
            raise
