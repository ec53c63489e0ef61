"""Placing a vehicle's own clock on a log's UNIX record times (issue 2's time rule).

In: for each clock of a vehicle (a key such as ``(system id, component id, "boot_ms")``),
the sequence, in record order, of ``(record_t, vehicle_t)`` pairs in seconds: when the
ground station recorded a message and the vehicle time the message carries. Out: one
offset per *boot piece* so that ``t = vehicle_t + offset`` is UNIX seconds.

A message cannot be recorded before it was sent, so ``record_t − vehicle_t`` is the true
offset plus a non-negative delay (radio buffering can make it a second or more). The
offset of a piece is the low end — the 1st percentile (``QUANTILE``) — of those
differences: the minimum would follow a single record stamped early by a skewed clock,
a median would follow the buffering.

A new piece starts when the vehicle clock goes back by more than ``BACKSTEP_S`` (a
reboot restarts it) or when ``record_t − vehicle_t`` leaves the band of
±``CLOCK_JUMP_S`` around the piece's lowest so far (the clock jumped, e.g. switched
from boot time to GPS time, or the vehicle rebooted during a gap in the log). A piece
whose vehicle clock does not advance (``vehicle_t`` stuck) is not trusted: its messages
keep their record times. A message with no vehicle time takes its record time.

Pure functions and small state objects: numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Hashable

import numpy as np

QUANTILE = 0.01
BACKSTEP_S = 1.0
CLOCK_JUMP_S = 60.0
#: A piece is "stuck" when its vehicle clock spans less than this share of its record
#: span (checked only over pieces recorded for at least ``STUCK_MIN_SPAN_S``).
STUCK_RATIO = 0.01
STUCK_MIN_SPAN_S = 10.0


@dataclass
class PieceTracker:
    """The boot piece of each ``(record_t, vehicle_t)`` of one clock, fed in record order."""

    backstep_s: float = BACKSTEP_S
    jump_s: float = CLOCK_JUMP_S
    piece: int = -1
    _max_vehicle: float = -math.inf
    _min_offset: float = math.inf

    def assign(self, record_t: float, vehicle_t: float) -> int:
        offset = record_t - vehicle_t
        if (self.piece < 0
                or vehicle_t < self._max_vehicle - self.backstep_s
                or abs(offset - self._min_offset) > self.jump_s):
            self.piece += 1
            self._max_vehicle = vehicle_t
            self._min_offset = offset
        else:
            self._max_vehicle = max(self._max_vehicle, vehicle_t)
            self._min_offset = min(self._min_offset, offset)
        return self.piece


def assign_pieces(record_t: np.ndarray, vehicle_t: np.ndarray,
                  backstep_s: float = BACKSTEP_S, jump_s: float = CLOCK_JUMP_S) -> np.ndarray:
    """Boot-piece index (0, 1, …) of every pair, the pairs given in record order."""
    tracker = PieceTracker(backstep_s, jump_s)
    return np.array([tracker.assign(float(r), float(v)) for r, v in zip(record_t, vehicle_t)],
                    dtype=int)


def piece_offsets(record_t: np.ndarray, vehicle_t: np.ndarray, pieces: np.ndarray,
                  quantile: float = QUANTILE) -> dict[int, float]:
    """Offset of each piece: the ``quantile`` of ``record_t − vehicle_t`` over it; NaN for
    a piece whose vehicle clock is stuck (its messages keep their record times)."""
    record_t = np.asarray(record_t, dtype=float)
    vehicle_t = np.asarray(vehicle_t, dtype=float)
    pieces = np.asarray(pieces)
    out: dict[int, float] = {}
    for piece in np.unique(pieces):
        sel = pieces == piece
        r, v = record_t[sel], vehicle_t[sel]
        record_span = float(r.max() - r.min())
        vehicle_span = float(v.max() - v.min())
        if record_span >= STUCK_MIN_SPAN_S and vehicle_span < STUCK_RATIO * record_span:
            out[int(piece)] = math.nan
            continue
        out[int(piece)] = float(np.quantile(r - v, quantile))
    return out


def align(record_t: np.ndarray, vehicle_t: np.ndarray,
          quantile: float = QUANTILE) -> tuple[np.ndarray, np.ndarray]:
    """The whole rule on one clock at once: (UNIX times, piece index) of every pair.

    ``vehicle_t`` NaN (or ≤ 0: not sent) means no vehicle time: the record time is kept.
    """
    record_t = np.asarray(record_t, dtype=float)
    vehicle_t = np.asarray(vehicle_t, dtype=float)
    has = np.isfinite(vehicle_t) & (vehicle_t > 0)
    t = record_t.copy()
    pieces = np.full(len(record_t), -1, dtype=int)
    if has.any():
        p = assign_pieces(record_t[has], vehicle_t[has])
        offsets = piece_offsets(record_t[has], vehicle_t[has], p, quantile)
        off = np.array([offsets[int(k)] for k in p])
        placed = vehicle_t[has] + off
        t[has] = np.where(np.isfinite(off), placed, record_t[has])
        pieces[has] = p
    return t, pieces


@dataclass
class TimeBase:
    """The two-pass form of ``align`` for a stream of many clocks.

    Pass 1: ``observe(key, record_t, vehicle_t)`` for every message that carries a
    vehicle time, in record order; then ``fit()``. Pass 2: ``place(key, record_t,
    vehicle_t)`` for the same messages in the same order (and for any other message,
    with ``vehicle_t`` NaN) gives ``(t, piece)``.
    """

    quantile: float = QUANTILE
    _obs: dict[Hashable, tuple[list[float], list[float]]] = field(default_factory=dict)
    offsets: dict[Hashable, dict[int, float]] = field(default_factory=dict)
    _trackers: dict[Hashable, PieceTracker] = field(default_factory=dict)
    _fit_trackers: dict[Hashable, PieceTracker] = field(default_factory=dict)
    _pieces: dict[Hashable, list[int]] = field(default_factory=dict)

    @staticmethod
    def usable(vehicle_t: float) -> bool:
        return math.isfinite(vehicle_t) and vehicle_t > 0

    def observe(self, key: Hashable, record_t: float, vehicle_t: float) -> None:
        if not self.usable(vehicle_t):
            return
        records, vehicles = self._obs.setdefault(key, ([], []))
        records.append(record_t)
        vehicles.append(vehicle_t)
        tracker = self._fit_trackers.setdefault(key, PieceTracker())
        self._pieces.setdefault(key, []).append(tracker.assign(record_t, vehicle_t))

    def fit(self) -> dict[Hashable, dict[int, float]]:
        """Offsets per key and piece (also kept in ``offsets``); frees the observations."""
        for key, (records, vehicles) in self._obs.items():
            self.offsets[key] = piece_offsets(np.array(records), np.array(vehicles),
                                              np.array(self._pieces[key]), self.quantile)
        self._obs.clear()
        self._pieces.clear()
        self._fit_trackers.clear()
        self._trackers.clear()
        return self.offsets

    def place(self, key: Hashable, record_t: float, vehicle_t: float) -> tuple[float, int]:
        """UNIX time of one message (pass 2) and its piece (-1 when it kept its record time
        for lack of a vehicle time)."""
        if not self.usable(vehicle_t):
            return record_t, -1
        tracker = self._trackers.setdefault(key, PieceTracker())
        piece = tracker.assign(record_t, vehicle_t)
        offset = self.offsets.get(key, {}).get(piece, math.nan)
        if not math.isfinite(offset):
            return record_t, piece
        return vehicle_t + offset, piece

    def pieces(self) -> dict[Hashable, int]:
        """Number of boot pieces found per key (after ``fit``)."""
        return {key: len(offsets) for key, offsets in self.offsets.items()}
