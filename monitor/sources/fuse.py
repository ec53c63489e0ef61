"""From decoded log messages to samples, through the one conversion point.

In: one vehicle's messages as ``(t_s, name, fields)`` with MAVLink names and field
dicts (a tlog's own, or ones a ULog / DataFlash source builds from its topics), in
time order. Out: that vehicle's ``TelemetrySample``s (one per position message), made by
``monitor.convert.TelemetryFuser`` so every source checks fields exactly as the live
service does, and rejections counted by reason.

Velocity is the one field handled before the fuser: the fuser rejects a whole position
when its velocity is out of range, but a log's position is worth keeping when only its
velocity is garbage (``velocity_garbage``: not finite or faster than
``convert.MAX_SPEED_M_S``) or absent (a ULog/DataFlash source passes ``None``): the
sample keeps its position with velocity NaN.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Iterable

from ..convert import MAX_SPEED_M_S, TelemetryFuser
from ..errors import TelemetryRejected
from ..messages import NAN, TelemetrySample

VELOCITY_KEYS = ("vx", "vy", "vz")


def count(report: dict[str, int], reason: str, n: int = 1) -> None:
    if n:
        report[reason] = report.get(reason, 0) + n


def clean_velocity(name: str, fields: dict, report: dict[str, int]) -> tuple[bool, bool, bool]:
    """Make absent or garbage velocity fields harmless for the fuser (in place); which of
    the (north, east, down) components must become NaN afterwards."""
    if name == "GLOBAL_POSITION_INT":
        blank = []
        garbage = False
        for key in VELOCITY_KEYS:
            value = fields.get(key)
            if value is None:
                blank.append(True)
                fields[key] = 0
                continue
            try:
                v = float(value) * 0.01
            except (TypeError, ValueError):
                v = math.nan
            if not math.isfinite(v) or abs(v) > MAX_SPEED_M_S:
                garbage = True
                blank.append(True)
                fields[key] = 0
            else:
                blank.append(False)
        if garbage:
            count(report, "velocity_garbage")
        return blank[0], blank[1], blank[2]
    if name == "GPS_RAW_INT":
        vel = fields.get("vel", 65535)
        try:
            v = float(vel)
        except (TypeError, ValueError):
            v = math.nan
        if vel != 65535 and (not math.isfinite(v) or v * 0.01 > MAX_SPEED_M_S):
            fields["vel"] = 65535
            count(report, "velocity_garbage")
    return False, False, False


def fuse(vehicle_id: int, messages: Iterable[tuple[float, str, dict]],
         report: dict[str, int], fuser: TelemetryFuser | None = None) -> list[TelemetrySample]:
    """The samples of one vehicle's time-ordered messages (see the module doc)."""
    fuser = fuser or TelemetryFuser(vehicle_id)
    out: list[TelemetrySample] = []
    for t_s, name, fields in messages:
        blank = clean_velocity(name, fields, report)
        try:
            sample = fuser.update(name, fields, t_s)
        except TelemetryRejected as e:
            count(report, e.reason)
            continue
        if sample is None:
            continue
        if any(blank):
            sample = dataclasses.replace(
                sample, vn_m_s=NAN if blank[0] else sample.vn_m_s,
                ve_m_s=NAN if blank[1] else sample.ve_m_s,
                vd_m_s=NAN if blank[2] else sample.vd_m_s)
        out.append(sample)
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
