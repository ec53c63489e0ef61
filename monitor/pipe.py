"""Frames between the service and the child process it starts (the history writer,
``monitor.store.StoreWriter``): a 4-byte little-endian length, then a pickle.

The pipes are the children's stdin and stdout, private to the two processes; nothing from
outside the service reaches them, so pickles of the project's own messages are safe here
(model and config files, which do come from outside, are never pickles).
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
from typing import Any

HEADER = struct.Struct("<I")


def write_frame(fd: int, obj: Any) -> None:
    """One frame, written whole (blocking)."""
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(HEADER.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


def _read_exact(fd: int, n: int) -> bytes | None:
    parts, got = [], 0
    while got < n:
        chunk = os.read(fd, n - got)
        if not chunk:
            return None
        parts.append(chunk)
        got += len(chunk)
    return b"".join(parts)


def read_frame(fd: int) -> Any:
    """The next frame's object (blocking), or None at the end of the stream."""
    head = _read_exact(fd, HEADER.size)
    if head is None:
        return None
    body = _read_exact(fd, HEADER.unpack(head)[0])
    return None if body is None else pickle.loads(body)


def spawn(entry: str) -> subprocess.Popen:
    """``python -c "from monitor.X import Y; Y()"`` with stdin and stdout as pipes, stderr
    shared, and this checkout of the package importable."""
    module, _, function = entry.rpartition(".")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (root, os.environ.get("PYTHONPATH", "")) if p))
    return subprocess.Popen([sys.executable, "-c", f"from {module} import {function}; {function}()"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, close_fds=True)


def close(proc: subprocess.Popen, timeout: float) -> None:
    """Close a ``spawn``ed child's pipes and wait for it to exit (killed after ``timeout``)."""
    for f in (proc.stdin, proc.stdout):
        try:
            f.close()
        except OSError:
            pass
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def child_streams() -> tuple[int, int]:
    """In a ``spawn``ed child: ignore SIGINT and SIGTERM (its parent stops it), and return
    the descriptors of the parent's frames (stdin) and of its own (a copy of stdout, which
    then points at stderr, so that a stray print cannot corrupt the stream)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    out = os.dup(1)
    os.dup2(2, 1)
    return 0, out
