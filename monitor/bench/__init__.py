"""Benchmarks: they print figures and never fail a build on a timing."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path


def write_rows(path: str, rows: list[dict], **about) -> None:
    """A fleet benchmark's table as JSON at ``path``, with the machine it ran on."""
    machine = {"cpus": os.cpu_count(), "python": platform.python_version(),
               "platform": platform.platform(), "processor": platform.processor() or platform.machine()}
    Path(path).write_text(json.dumps({"machine": machine, **about, "rows": rows}, indent=1))
    print(f"written {path}")
