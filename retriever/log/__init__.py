"""Field logs: versioned, self-describing MCAP files of a run (docs/design.md §7).

A log holds the graph IR and package/SDK versions in its header, every message
(topic = stream, log time = tag time, publish time = wall time), one step record per
step, and faults, queue drops and statistics. Payloads are msgpack with numpy arrays
as raw bytes + dtype + shape; reading a log never executes code from it.

- :func:`open` reads a log (a path or a binary file object) into a :class:`LogReader`.
- :func:`recover` rewrites a crashed or damaged log as a complete one;
  :func:`export_foxglove` and :class:`LiveViewer` show a log or a live run in Foxglove
  (``pip install 'retriever[foxglove]'``).
- :class:`LogWriter` writes one, flushing complete chunks at least every second so a
  crashed run reads back up to its last flush.

Both need the ``mcap`` package (``pip install 'retriever[log]'``); importing this module
does not, so a missing ``mcap`` shows up as :class:`LogUnavailableError` (an
``ImportError``) when a log is opened.
"""

from ._deps import LogUnavailableError
from ._format import FORMAT_VERSION
from ._foxglove import LiveViewer, export_foxglove
from ._reader import DamagedRange, LoggedMessage, LogReader
from ._reader import open as open  # shadows the builtin on purpose: retriever.log.open(path)
from ._recover import Recovery, recover
from ._writer import LogWriter

__all__ = [
    "FORMAT_VERSION",
    "DamagedRange",
    "LiveViewer",
    "LogReader",
    "LogUnavailableError",
    "LogWriter",
    "LoggedMessage",
    "Recovery",
    "export_foxglove",
    "open",
    "recover",
]
