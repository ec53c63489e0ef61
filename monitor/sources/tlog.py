"""Ground-station ``.tlog`` files into ``TelemetrySample``s.

In: a tlog — records of an 8-byte big-endian UNIX time in microseconds followed by one
MAVLink v1 (0xFE) or v2 (0xFD) frame. Out: the samples of every vehicle in the log, in
time order (``TlogSource.read``), with what was skipped counted by reason.

How it reads:

1. **Framing.** Records are cut by the MAVLink length byte; a record that does not start
   with a plausible time and a MAVLink magic is garbage, skipped up to the next one that
   does (``bad_record``); a frame whose checksum fails is ``bad_crc``. A log that ends
   inside a record is truncated: everything before is used, then ``LogFormatError``.
2. **Vehicles.** Only autopilot components are vehicles: a component whose HEARTBEAT
   names an autopilot (``autopilot != MAV_AUTOPILOT_INVALID``), or component 1 when it
   sends no HEARTBEAT. Radios, gimbals, cameras, companion computers and the ground
   station itself are not (their messages: ``other_component``). One vehicle per system
   id (component 1 first); its ``vehicle_id`` is the system id.
3. **Time** (``timebase``): each message's own clock (``time_boot_ms`` or ``time_usec``)
   is placed on the record times by the 1st percentile of record − vehicle time, per
   vehicle, message type and boot piece; a reboot starts a new piece (``reboot`` counts
   them). That needs a first pass over the log; the second converts.
4. **Conversion** through ``monitor.convert.TelemetryFuser`` per vehicle (its rejections
   — ``no_fix``, ``out_of_range``, … — are counted). A velocity that is not finite or
   faster than ``convert.MAX_SPEED_M_S`` is garbage: the position is kept with its
   velocity NaN (``velocity_garbage``) rather than the whole sample lost.
5. ``tidy``: sorted per vehicle, duplicates dropped, zero velocity while moving blanked.

A vehicle with no GLOBAL_POSITION_INT or GPS_RAW_INT at all (indoors: motion capture or
vision) is read from LOCAL_POSITION_NED instead, placed about its GPS_GLOBAL_ORIGIN if it
sent one, else about ``convert.LOCAL_ORIGIN``; ``local_position_only`` is counted and its
``position_sigma_m`` is 0 (no receiver bias: ``monitor.envelope``).
"""

from __future__ import annotations

import mmap
import os
import struct
from dataclasses import dataclass, field
from typing import Iterator

from ..errors import LogFormatError
from ..messages import NAN, TelemetrySample
from .fuse import count as _count, fuse
from .timebase import TimeBase
from .tidy import merge, tidy

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
MAV_AUTOPILOT_INVALID = 8
SIGNED_FLAG = 0x01
RECORD_TIME_BYTES = 8
#: Record times a resynchronisation accepts: 2000-01-01 … 2100-01-01 UNIX µs, and within
#: a day of the last good record.
PLAUSIBLE_US = (946_684_800_000_000, 4_102_444_800_000_000)
RESYNC_WINDOW_US = 86_400_000_000

#: Message id → (name, vehicle-time field, scale to seconds); None: no vehicle time.
MESSAGES: dict[int, tuple[str, str | None, float]] = {
    0: ("HEARTBEAT", None, 0.0),
    33: ("GLOBAL_POSITION_INT", "time_boot_ms", 1e-3),
    24: ("GPS_RAW_INT", "time_usec", 1e-6),
    30: ("ATTITUDE", "time_boot_ms", 1e-3),
    29: ("SCALED_PRESSURE", "time_boot_ms", 1e-3),
    26: ("SCALED_IMU", "time_boot_ms", 1e-3),
    105: ("HIGHRES_IMU", "time_usec", 1e-6),
    32: ("LOCAL_POSITION_NED", "time_boot_ms", 1e-3),
    49: ("GPS_GLOBAL_ORIGIN", None, 0.0),
}
GLOBAL_POSITION_MESSAGES = ("GLOBAL_POSITION_INT", "GPS_RAW_INT")
POSITION_MESSAGES = GLOBAL_POSITION_MESSAGES + ("LOCAL_POSITION_NED",)
LOCAL_MESSAGES = ("LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN")


def frame_length(buf, at: int) -> int:
    """Length of the MAVLink frame starting at ``buf[at]`` (0 if no magic there; may run
    past the end of ``buf``)."""
    magic = buf[at]
    if magic == MAGIC_V1:
        return buf[at + 1] + 8 if at + 1 < len(buf) else 8
    if magic == MAGIC_V2:
        if at + 2 >= len(buf):
            return 12
        return buf[at + 1] + 12 + (13 if buf[at + 2] & SIGNED_FLAG else 0)
    return 0


def looks_like_tlog(head: bytes) -> bool:
    """Whether a file starting with ``head`` is a tlog: a plausible record time, a MAVLink
    magic, and (when ``head`` is long enough) a second record right after the first."""
    if len(head) < RECORD_TIME_BYTES + 1 or head[RECORD_TIME_BYTES] not in (MAGIC_V1, MAGIC_V2):
        return False
    (usec,) = struct.unpack(">Q", head[:RECORD_TIME_BYTES])
    if not PLAUSIBLE_US[0] <= usec <= PLAUSIBLE_US[1]:
        return False
    n = frame_length(head, RECORD_TIME_BYTES)
    nxt = RECORD_TIME_BYTES + n + RECORD_TIME_BYTES
    if nxt < len(head):
        return head[nxt] in (MAGIC_V1, MAGIC_V2)
    return True


@dataclass(slots=True)
class Record:
    """One relevant, checksum-valid record of a tlog (pass 1)."""

    record_t: float
    system_id: int
    component_id: int
    name: str
    vehicle_t: float
    start: int
    end: int


@dataclass
class Scan:
    """What pass 1 learned of a tlog."""

    records: list[Record] = field(default_factory=list)
    #: (system, component) → set of (MAV_TYPE, MAV_AUTOPILOT) seen in its HEARTBEATs.
    heartbeats: dict[tuple[int, int], set[tuple[int, int]]] = field(default_factory=dict)
    damage: str = ""
    frames: int = 0


def _parser():
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    return mav, dialect.MAVError


def scan(buf, path: str, report: dict[str, int]) -> Scan:
    """Pass 1: frame every record, decode the relevant ones, note heartbeats and clocks."""
    mav, mav_error = _parser()
    out = Scan()
    size = len(buf)
    at = 0
    last_us = None
    while at < size:
        if size - at < RECORD_TIME_BYTES + 1:
            out.damage = f"{path}: truncated tlog: {size - at} stray bytes at the end"
            break
        (usec,) = struct.unpack_from(">Q", buf, at)
        start = at + RECORD_TIME_BYTES
        n = frame_length(buf, start)
        plausible = n > 0 and (PLAUSIBLE_US[0] <= usec <= PLAUSIBLE_US[1]) and (
            last_us is None or abs(usec - last_us) <= RESYNC_WINDOW_US)
        if not plausible:
            nxt = _resync(buf, at + 1, last_us)
            _count(report, "bad_record")
            if nxt < 0:
                if out.frames == 0:
                    out.damage = f"{path}: not a tlog (no MAVLink record found)"
                else:
                    out.damage = f"{path}: damaged tlog: no valid record after byte {at}"
                break
            at = nxt
            continue
        end = start + n
        if end > size:
            out.damage = (f"{path}: truncated tlog: the last record (byte {at}) ends "
                          f"{end - size} bytes past the end of the file")
            break
        out.frames += 1
        last_us = usec
        at = end
        if buf[start] == MAGIC_V1:
            system_id, component_id, msg_id = buf[start + 3], buf[start + 4], buf[start + 5]
        else:
            system_id, component_id = buf[start + 5], buf[start + 6]
            msg_id = buf[start + 7] | (buf[start + 8] << 8) | (buf[start + 9] << 16)
        spec = MESSAGES.get(msg_id)
        if spec is None:
            continue
        name, time_field, scale = spec
        try:
            msg = mav.decode(bytearray(buf[start:end]))
        except mav_error:
            _count(report, "bad_crc")
            continue
        if name == "HEARTBEAT":
            out.heartbeats.setdefault((system_id, component_id), set()).add(
                (int(msg.type), int(msg.autopilot)))
            continue
        vehicle_t = float(getattr(msg, time_field)) * scale if time_field else NAN
        out.records.append(Record(usec * 1e-6, system_id, component_id, name, vehicle_t,
                                  start, end))
    if out.frames == 0 and not out.damage:
        out.damage = f"{path}: not a tlog (no MAVLink record found)"
    return out


def _resync(buf, at: int, last_us: int | None) -> int:
    """Offset of the next plausible record (time, magic, and a magic after it), or -1."""
    size = len(buf)
    low, high = PLAUSIBLE_US
    if last_us is not None:
        low, high = max(low, last_us - RESYNC_WINDOW_US), min(high, last_us + RESYNC_WINDOW_US)
    i = at
    while i + RECORD_TIME_BYTES < size:
        j1 = buf.find(bytes([MAGIC_V1]), i + RECORD_TIME_BYTES)
        j2 = buf.find(bytes([MAGIC_V2]), i + RECORD_TIME_BYTES)
        cands = [j for j in (j1, j2) if j >= 0]
        if not cands:
            return -1
        j = min(cands)
        rec = j - RECORD_TIME_BYTES
        (usec,) = struct.unpack_from(">Q", buf, rec)
        if low <= usec <= high:
            n = frame_length(buf, j)
            nxt = j + n
            if nxt + RECORD_TIME_BYTES >= size or buf[nxt + RECORD_TIME_BYTES] in (MAGIC_V1,
                                                                                   MAGIC_V2):
                return rec
        i = rec + 1
    return -1


def vehicle_components(found: Scan) -> dict[int, int]:
    """System id → the component that is that system's autopilot (see the module doc)."""
    senders = {(r.system_id, r.component_id) for r in found.records}
    senders |= set(found.heartbeats)
    chosen: dict[int, int] = {}
    for system_id, component_id in sorted(senders):
        beats = found.heartbeats.get((system_id, component_id))
        if beats:
            autopilot = any(ap != MAV_AUTOPILOT_INVALID for _type, ap in beats)
        else:
            autopilot = component_id == 1
        if not autopilot:
            continue
        if system_id not in chosen or component_id == 1:
            chosen[system_id] = component_id
    return chosen


class TlogSource:
    """``LogSource`` of ground-station ``.tlog`` files (entry point ``tlog``)."""

    name = "tlog"

    def __init__(self) -> None:
        self.position_sigma_m: dict[int, float] = {}  # by vehicle: 0 where only local positions

    @staticmethod
    def sniff(head: bytes) -> bool:
        return looks_like_tlog(head)

    def read(self, path: str, report: dict[str, int]) -> Iterator[TelemetrySample]:
        path = os.fspath(path)
        try:
            fh = open(path, "rb")
        except OSError as e:
            raise LogFormatError(f"{path}: cannot open: {e.strerror}") from e
        with fh:
            size = os.fstat(fh.fileno()).st_size
            if size == 0:
                raise LogFormatError(f"{path}: empty file, not a tlog")
            buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                found = scan(buf, path, report)
                samples = self._convert(buf, found, report)
            finally:
                buf.close()
        yield from samples
        if found.damage:
            raise LogFormatError(found.damage)

    def _convert(self, buf, found: Scan, report: dict[str, int]) -> list[TelemetrySample]:
        vehicles = vehicle_components(found)
        timebase = TimeBase()
        mine = []
        for r in found.records:
            if vehicles.get(r.system_id) != r.component_id:
                _count(report, "other_component")
                continue
            mine.append(r)
            timebase.observe((r.system_id, r.name), r.record_t, r.vehicle_t)
        timebase.fit()
        reboots: dict[int, int] = {}  # per vehicle: the most any of its position clocks saw
        for (system_id, name), pieces in timebase.offsets.items():
            if name in POSITION_MESSAGES:
                reboots[system_id] = max(reboots.get(system_id, 0), len(pieces) - 1)
        _count(report, "reboot", sum(reboots.values()))
        mav, mav_error = _parser()
        messages: dict[int, list[tuple[float, str, dict]]] = {}
        with_global = {r.system_id for r in mine if r.name in GLOBAL_POSITION_MESSAGES}
        for r in mine:
            if r.name in LOCAL_MESSAGES and r.system_id in with_global:
                continue  # a GNSS vehicle's local frame is not read: not decoded either
            t, _piece = timebase.place((r.system_id, r.name), r.record_t, r.vehicle_t)
            try:
                fields = mav.decode(bytearray(buf[r.start:r.end])).to_dict()
            except mav_error:  # counted in pass 1; cannot happen twice
                continue
            messages.setdefault(r.system_id, []).append((t, r.name, fields))
        self.position_sigma_m = {}
        for vid, msgs in messages.items():
            if vid not in with_global and any(name == "LOCAL_POSITION_NED" for _, name, _ in msgs):
                messages[vid] = origin_first(msgs)
                self.position_sigma_m[vid] = 0.0
                _count(report, "local_position_only")
        per_vehicle = {vid: fuse(vid, msgs, report) for vid, msgs in messages.items()}
        return list(merge(tidy(samples, report) for _, samples in sorted(per_vehicle.items())))


def origin_first(messages: list[tuple[float, str, dict]]) -> list[tuple[float, str, dict]]:
    """A local-only vehicle's messages with its first GPS_GLOBAL_ORIGIN also in front, so
    that the fuser places every LOCAL_POSITION_NED about it (a log often records the origin
    after the first local positions; without one, about ``convert.LOCAL_ORIGIN``)."""
    first = next((m for m in messages if m[1] == "GPS_GLOBAL_ORIGIN"), None)
    return messages if first is None else [(messages[0][0], first[1], first[2])] + messages
