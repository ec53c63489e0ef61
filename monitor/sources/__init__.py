"""Flight-log sources: each a ``LogSource`` plugin (entry-point group ``uavmon.sources``).

In: a log file path. Out: ``open_log(path) -> (name, source)``, the source that reads
it, chosen by the file's content (its first bytes), never by its extension alone:

==========  =======================================  ==============================
name        recognised by                            module
==========  =======================================  ==============================
ulog        ``ULog\\x01\\x12\\x35``                     ``monitor.sources.ulog``
dataflash   ``\\xa3\\x95\\x80`` (a binary FMT), or a    ``monitor.sources.dataflash``
            text log starting ``FMT,``
tlog        an 8-byte big-endian UNIX µs time, then  ``monitor.sources.tlog``
            a MAVLink magic 0xFE / 0xFD
csv         a text header naming a time column and   ``monitor.sources.csvtrack``
            x, y, z or lat, lon, alt columns
==========  =======================================  ==============================

A plugin class may offer ``sniff(head: bytes) -> bool``; third-party sources registered
in the same group are asked after the built-in ones. A file nothing recognises is a
``LogFormatError`` with one line.
"""

from __future__ import annotations

import os
from typing import Any

from ..errors import LogFormatError
from ..protocols import LogSource

SNIFF_BYTES = 4096
BUILTIN_ORDER = ("ulog", "dataflash", "tlog", "csv")


def _factories() -> list[tuple[str, Any]]:
    from .. import registry

    found = []
    eps = registry.available("uavmon.sources")
    names = [n for n in BUILTIN_ORDER if n in eps] + sorted(n for n in eps if n not in BUILTIN_ORDER)
    for name in names:
        try:
            found.append((name, eps[name].load()))
        except Exception:  # noqa: BLE001 - a broken third-party plugin must not stop replay
            continue
    if not any(name == "tlog" for name, _ in found):  # not installed: the built-ins directly
        from .csvtrack import CsvTrackSource
        from .dataflash import DataFlashSource
        from .tlog import TlogSource
        from .ulog import ULogSource

        found = [("ulog", ULogSource), ("dataflash", DataFlashSource), ("tlog", TlogSource),
                 ("csv", CsvTrackSource)]
    return found


def sniff(head: bytes) -> str:
    """The name of the source that recognises a file starting with ``head`` ('' if none)."""
    for name, factory in _factories():
        test = getattr(factory, "sniff", None)
        if test is not None and test(head):
            return name
    return ""


def open_log(path: str) -> tuple[str, LogSource]:
    """``(name, source)`` for a log file, chosen by its content."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(SNIFF_BYTES)
    except IsADirectoryError as e:
        raise LogFormatError(f"{path}: is a directory, not a flight log") from e
    except OSError as e:
        raise LogFormatError(f"{path}: cannot open: {e.strerror}") from e
    if not head:
        raise LogFormatError(f"{path}: empty file, not a flight log")
    for name, factory in _factories():
        test = getattr(factory, "sniff", None)
        if test is not None and test(head):
            return name, factory()
    raise LogFormatError(f"{path}: not a flight log (neither a tlog, a ULog, a DataFlash log "
                         f"nor a CSV track)")
