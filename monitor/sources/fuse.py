"""From decoded log messages to samples, through the one conversion point.

In: one vehicle's messages as ``(t_s, name, fields)`` with MAVLink names and field
dicts (a tlog's own, or ones a ULog / DataFlash source builds from its topics), in
time order. Out: that vehicle's ``TelemetrySample``s (one per position message), made by
``monitor.convert.TelemetryFuser`` so every source checks fields exactly as the live
service does, and rejections counted by reason.

Absent (``None``) or garbage velocity keeps its position with velocity NaN, as live
(``velocity_absent`` / ``velocity_garbage``, counted by the fuser).
"""

from __future__ import annotations

from typing import Callable, Iterable

from ..convert import TelemetryFuser
from ..errors import TelemetryRejected
from ..messages import TelemetrySample

#: Where a log without UNIX time places its clock's zero: 2000-01-01T00:00:00Z.
FALLBACK_EPOCH_S = 946_684_800.0

def count(report: dict[str, int], reason: str, n: int = 1) -> None:
    if n:
        report[reason] = report.get(reason, 0) + n


def fuse(vehicle_id: int, messages: Iterable[tuple[float, str, dict]],
         report: dict[str, int], fuser: TelemetryFuser | None = None) -> list[TelemetrySample]:
    """The samples of one vehicle's time-ordered messages (see the module doc)."""
    fuser = fuser or TelemetryFuser(vehicle_id)
    out: list[TelemetrySample] = []
    for t_s, name, fields in messages:
        try:
            sample = fuser.update(name, fields, t_s)
        except TelemetryRejected as e:
            count(report, e.reason)
            continue
        if sample is not None:
            out.append(sample)
    for reason, n in fuser.counts.items():
        count(report, reason, n)
    return out


def latest_before(query_t, table_t, max_age_s: float):
    """For each time in ``query_t``, the index of the newest ``table_t`` at or before it
    and no older than ``max_age_s``; -1 where there is none. ``table_t`` ascending."""
    import numpy as np

    query_t = np.asarray(query_t, dtype=float)
    table_t = np.asarray(table_t, dtype=float)
    if len(table_t) == 0:
        return np.full(len(query_t), -1, dtype=int)
    order = None
    if np.any(np.diff(table_t) < 0):  # a log's table out of order: search a sorted copy
        order = np.argsort(table_t, kind="stable")
        table_t = table_t[order]
    idx = np.searchsorted(table_t, query_t, side="right") - 1
    ok = idx >= 0
    age = np.where(ok, query_t - table_t[np.clip(idx, 0, None)], np.inf)
    idx = np.where(ok & (age <= max_age_s), idx, -1)
    if order is not None:
        idx = np.where(idx >= 0, order[np.clip(idx, 0, None)], -1)
    return idx


def quaternion_to_euler(w, x, y, z):
    """Roll, pitch, yaw (rad, yaw in [-π, π]) of unit quaternions (Hamilton, body→NED)."""
    import numpy as np

    w, x, y, z = (np.asarray(a, dtype=float) for a in (w, x, y, z))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def build_messages(position_t, positions: list[dict],
                   extras: list[tuple[str, object, Callable[[int], dict]]],
                   max_age_s: float = 1.0) -> list[tuple[float, str, dict]]:
    """MAVLink-like messages for ``fuse``: before each position (GLOBAL_POSITION_INT
    fields at ``position_t``), the newest row of each extra stream — ``(name, its times,
    row index → field dict)`` — at or before it and at most ``max_age_s`` old, so the
    fuser sees the latest attitude, pressure and IMU without every 200 Hz row of a long
    log. A stream with nothing recent enough leaves the fuser's previous value (or NaN)."""
    indexes = [(name, latest_before(position_t, times, max_age_s), make)
               for name, times, make in extras]
    out: list[tuple[float, str, dict]] = []
    for i, t in enumerate(position_t):
        t = float(t)
        for name, idx, make in indexes:
            k = int(idx[i])
            if k >= 0:
                out.append((t, name, make(k)))
        out.append((t, "GLOBAL_POSITION_INT", positions[i]))
    return out
