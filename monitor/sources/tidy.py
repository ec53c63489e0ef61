"""The last step of every log source: one vehicle's samples put in order and checked.

In: the ``TelemetrySample``s of one vehicle as a source decoded them (UNIX times already
placed), and the source's ``report`` counters. Out: the samples in time order with
duplicates removed and impossible velocities blanked, each fix counted by reason:

``out_of_order``  a sample earlier than one before it in the log (the samples are sorted)
``duplicate``     a second sample at the same time (the first one is kept)
``velocity_zero_while_moving``  a reported velocity of exactly zero while the positions
                  move faster than ``ZERO_MOVING_SPEED_M_S`` over the last ≥ 1 s: the
                  velocity becomes NaN (not known), the position is kept

``merge`` then interleaves several vehicles in time order. Pure: numpy only.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from typing import Iterable, Iterator

import numpy as np

from ..messages import NAN, TelemetrySample

DUPLICATE_S = 1e-6
ZERO_MOVING_SPEED_M_S = 2.0
SPEED_WINDOW_S = (1.0, 5.0)  # positions compared across at least 1 s, at most 5 s
EARTH_RADIUS_M = 6_371_000.0


def _count(report: dict[str, int], reason: str, n: int = 1) -> None:
    if n:
        report[reason] = report.get(reason, 0) + n


def sort_and_dedupe(samples: list[TelemetrySample],
                    report: dict[str, int]) -> list[TelemetrySample]:
    """Samples in time order (stable), the first of each set at the same time kept."""
    running = -math.inf
    late = 0
    for s in samples:
        if s.t_s < running - DUPLICATE_S:
            late += 1
        running = max(running, s.t_s)
    _count(report, "out_of_order", late)
    ordered = sorted(samples, key=lambda s: s.t_s) if late else list(samples)
    out: list[TelemetrySample] = []
    for s in ordered:
        if out and abs(s.t_s - out[-1].t_s) <= DUPLICATE_S:
            _count(report, "duplicate")
            continue
        out.append(s)
    return out


def position_speeds(t_s: np.ndarray, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """Horizontal ground speed (m/s) of each sample from the positions 1–5 s before it;
    NaN where there is no such earlier sample."""
    t_s = np.asarray(t_s, dtype=float)
    speeds = np.full(len(t_s), np.nan)
    if len(t_s) < 2:
        return speeds
    j = np.searchsorted(t_s, t_s - SPEED_WINDOW_S[0], side="right") - 1
    ok = j >= 0
    idx = np.nonzero(ok)[0]
    jj = j[ok]
    dt = t_s[idx] - t_s[jj]
    good = (dt >= SPEED_WINDOW_S[0]) & (dt <= SPEED_WINDOW_S[1])
    idx, jj, dt = idx[good], jj[good], dt[good]
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    dn = (lat[idx] - lat[jj]) * EARTH_RADIUS_M
    dlon = (lon[idx] - lon[jj] + math.pi) % (2 * math.pi) - math.pi
    de = dlon * EARTH_RADIUS_M * np.cos(0.5 * (lat[idx] + lat[jj]))
    speeds[idx] = np.hypot(dn, de) / dt
    return speeds


def blank_zero_velocity(samples: list[TelemetrySample],
                        report: dict[str, int]) -> list[TelemetrySample]:
    """NaN velocity where it is exactly zero while the positions move (time-ordered input)."""
    if len(samples) < 2:
        return samples
    speeds = position_speeds(np.array([s.t_s for s in samples]),
                             np.array([s.lat_deg for s in samples]),
                             np.array([s.lon_deg for s in samples]))
    out = list(samples)
    for i, s in enumerate(samples):
        if s.vn_m_s == 0.0 and s.ve_m_s == 0.0 and speeds[i] > ZERO_MOVING_SPEED_M_S:
            out[i] = dataclasses.replace(s, vn_m_s=NAN, ve_m_s=NAN, vd_m_s=NAN)
            _count(report, "velocity_zero_while_moving")
    return out


def tidy(samples: list[TelemetrySample], report: dict[str, int]) -> list[TelemetrySample]:
    """``sort_and_dedupe`` then ``blank_zero_velocity`` for one vehicle."""
    return blank_zero_velocity(sort_and_dedupe(samples, report), report)


def merge(per_vehicle: Iterable[list[TelemetrySample]]) -> Iterator[TelemetrySample]:
    """Several vehicles' time-ordered samples interleaved in time order."""
    return heapq.merge(*per_vehicle, key=lambda s: (s.t_s, s.vehicle_id))
