"""MAVLink 2 framing: one vehicle's ``Streams`` in, time-ordered packed messages out.

In: the vehicle's system id, ``VehicleParams``, ``Streams`` and the UNIX time of the
flight start. Out: a ``Schedule`` per vehicle and ``pack``, an iterator of ``(send time
UNIX s, system id, bytes)`` over all vehicles: MAVLink 2 frames of
``pymavlink.dialects.v20.common`` (component 1 = autopilot; 68 = the companion radio),
built by ``Framer`` byte for byte as pymavlink's ``pack`` would.

Each component numbers its messages with the MAVLink sequence byte, counting the ones the
link loses, so a receiver sees gaps as a real radio would produce them. A message leaves
0.5–3 ms after it is measured. Messages flagged bad carry one out-of-range or NaN field
(``BAD_FIELDS``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterator

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

try:  # pymavlink's own fast CRC backend
    from fastcrc.crc16 import mcrf4xx
except ImportError:  # pragma: no cover - pure-Python fallback, same CRC
    def mcrf4xx(data: bytes, crc: int) -> int:
        return mavlink2.x25crc(data).crc

from .sensors import Streams
from .spec import VehicleParams

COMPANION_COMPONENT = mavlink2.MAV_COMP_ID_TELEMETRY_RADIO  # 68

#: What each corruption variant of a message type does (variant k = entry k - 1).
BAD_FIELDS = {
    "GLOBAL_POSITION_INT": ("lat=95°", "lon=200°", "vx=320 m/s", "alt=-2000 km"),
    "GPS_RAW_INT": ("lat=95°",),
    "ATTITUDE": ("roll=NaN", "pitch=NaN", "yaw=inf", "roll=10 rad"),
    "SCALED_PRESSURE": ("press_abs=NaN", "press_abs=5000 hPa"),
    "SCALED_IMU": ("xacc=32767 mG",),
    "VFR_HUD": ("airspeed=NaN",),
}

_BASE_MODE = (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
              | mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
              | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED)
_NAN = float("nan")


def _heartbeat_args(params: VehicleParams) -> tuple:
    fixed_wing = params.vehicle_type == "fixed_wing"
    mav_type = mavlink2.MAV_TYPE_FIXED_WING if fixed_wing else mavlink2.MAV_TYPE_QUADROTOR
    if params.autopilot == "px4":
        autopilot = mavlink2.MAV_AUTOPILOT_PX4
        custom = (4 << 16) | (4 << 24)        # AUTO.MISSION
    else:
        autopilot = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
        custom = 10 if fixed_wing else 3      # Plane AUTO / Copter AUTO
    return (mav_type, autopilot, _BASE_MODE, custom, mavlink2.MAV_STATE_ACTIVE, 3)


_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


class Framer:
    """MAVLink 2 frames of one message type, byte-identical to pymavlink's ``pack``.

    pymavlink builds a message object per frame; this packs the payload with the
    message's own struct in wire order, truncates trailing zeros as MAVLink 2 does and
    appends the CRC-16/MCRF4XX with the type's CRC extra — about three times faster.
    """

    def __init__(self, name: str):
        cls = mavlink2.mavlink_map[getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")]
        self.msgid = cls.id
        self.crc_extra = bytes([cls.crc_extra])
        self.payload = cls.unpacker.pack
        self.wire_order = [cls.fieldnames.index(f) for f in cls.ordered_fieldnames]
        self.identity = self.wire_order == list(range(len(self.wire_order)))

    def frame(self, row: list, seq: int, sysid: int, compid: int) -> bytes:
        if not self.identity:
            row = [row[j] for j in self.wire_order]
        payload = self.payload(*row).rstrip(b"\x00") or b"\x00"
        header = _HEADER.pack(0xFD, len(payload), 0, 0, seq, sysid, compid,
                              self.msgid & 0xFFFF, self.msgid >> 16)
        body = header[1:] + payload
        return header + payload + _CRC.pack(mcrf4xx(body + self.crc_extra, 0xFFFF))


def _encoder(name: str, fields: dict[str, np.ndarray], bad: np.ndarray, params: VehicleParams,
             component: int):
    """A function (i, seq, sysid, compid) -> bytes framing message i of the stream."""
    col = {k: v.tolist() for k, v in fields.items()}
    bad_l = bad.tolist()
    framer = Framer(name)
    frame = framer.frame
    if name == "HEARTBEAT":
        if component == 1:
            args = list(_heartbeat_args(params))
        else:
            args = [mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink2.MAV_STATE_ACTIVE, 3]
        return lambda i, seq, sid, cid: frame(args, seq, sid, cid)
    if name == "GLOBAL_POSITION_INT":
        c = [col[k] for k in ("time_boot_ms", "lat", "lon", "alt", "relative_alt",
                              "vx", "vy", "vz", "hdg")]

        def gpi(i, seq, sid, cid):
            row = [x[i] for x in c]
            row[0] &= 0xFFFFFFFF
            b = bad_l[i]
            if b == 1:
                row[1] = 950000000
            elif b == 2:
                row[2] = 2000000000
            elif b == 3:
                row[5] = 32000
            elif b == 4:
                row[3] = -2000000000
            return frame(row, seq, sid, cid)
        return gpi
    if name == "GPS_RAW_INT":
        keys = ("time_usec", "fix_type", "lat", "lon", "alt", "eph", "epv", "vel", "cog",
                "satellites_visible", "alt_ellipsoid", "h_acc", "v_acc", "vel_acc")
        c = [col[k] for k in keys]

        def gps(i, seq, sid, cid):
            row = [x[i] for x in c] + [0, 0]  # hdg_acc, yaw
            if bad_l[i]:
                row[2] = 950000000
            return frame(row, seq, sid, cid)
        return gps
    if name == "ATTITUDE":
        c = [col[k] for k in ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed",
                              "pitchspeed", "yawspeed")]

        def att(i, seq, sid, cid):
            row = [x[i] for x in c]
            row[0] &= 0xFFFFFFFF
            b = bad_l[i]
            if b == 1:
                row[1] = _NAN
            elif b == 2:
                row[2] = _NAN
            elif b == 3:
                row[3] = float("inf")
            elif b == 4:
                row[1] = 10.0
            return frame(row, seq, sid, cid)
        return att
    if name == "SCALED_PRESSURE":
        c = [col[k] for k in ("time_boot_ms", "press_abs", "press_diff", "temperature",
                              "temperature_press_diff")]

        def press(i, seq, sid, cid):
            row = [x[i] for x in c]
            row[0] &= 0xFFFFFFFF
            b = bad_l[i]
            if b == 1:
                row[1] = _NAN
            elif b == 2:
                row[1] = 5000.0
            return frame(row, seq, sid, cid)
        return press
    if name == "SCALED_IMU":
        c = [col[k] for k in ("time_boot_ms", "xacc", "yacc", "zacc", "xgyro", "ygyro",
                              "zgyro", "xmag", "ymag", "zmag", "temperature")]

        def imu(i, seq, sid, cid):
            row = [x[i] for x in c]
            row[0] &= 0xFFFFFFFF
            if bad_l[i]:
                row[1] = 32767
            return frame(row, seq, sid, cid)
        return imu
    if name == "VFR_HUD":
        c = [col[k] for k in ("airspeed", "groundspeed", "heading", "throttle", "alt", "climb")]

        def hud(i, seq, sid, cid):
            row = [x[i] for x in c]
            if bad_l[i]:
                row[0] = _NAN
            return frame(row, seq, sid, cid)
        return hud
    raise ValueError(name)


@dataclass
class Schedule:
    """When each message of one vehicle leaves, in order: which stream, which sample,
    which sequence number. Packing happens later (``pack``)."""

    sysid: int
    send_s: np.ndarray        # since flight start, increasing
    stream: np.ndarray        # index into ``encoders``
    sample: np.ndarray
    seq: np.ndarray
    component: np.ndarray
    encoders: list
    damage: np.ndarray | None = None   # 0 intact, 1 bad CRC, 2 cut short, 3 garbage
    damage_seed: int = 0


def vehicle_schedule(sysid: int, params: VehicleParams, streams: Streams,
                     jitter_rng: np.random.Generator, link_delay_s: float = 0.0,
                     damage_rng: np.random.Generator | None = None,
                     damage_rate: float = 0.0, duplicate_rate: float = 0.0) -> Schedule:
    """The vehicle's messages in send-time order (only those the link delivers).

    With ``link_delay_s`` > 0 the radio buffers now and then (about twice a minute, for
    2–8 s, the delay growing to up to ``link_delay_s`` and then flushing), first in first
    out, so record times lag the measurement by up to that much while staying in order.
    ``damage_rate`` of the frames arrive damaged (bad CRC, cut short, or replaced by
    garbage bytes) and ``duplicate_rate`` arrive twice (1 ms apart).
    """
    parts = []
    for component in sorted({s.component for s in streams.streams}):
        ks = [k for k, s in enumerate(streams.streams) if s.component == component]
        send = np.concatenate([streams.streams[k].t_s
                               + jitter_rng.uniform(0.0005, 0.003, len(streams.streams[k].t_s))
                               for k in ks])
        which = np.concatenate([np.full(len(streams.streams[k].t_s), k, np.int32) for k in ks])
        index = np.concatenate([np.arange(len(streams.streams[k].t_s), dtype=np.int64)
                                for k in ks])
        sent = np.concatenate([streams.streams[k].sent for k in ks])
        order = np.argsort(send, kind="stable")
        # Sequence numbers count every message, lost or not, as the autopilot sends them.
        seq = np.empty(len(order), np.int64)
        seq[order] = np.arange(len(order)) % 256
        keep = sent
        parts.append((send[keep], which[keep], index[keep], seq[keep],
                      np.full(int(keep.sum()), component, np.int32)))
    send, which, index, seq, comp = (np.concatenate(x) for x in zip(*parts))
    order = np.argsort(send, kind="stable")
    send, which, index, seq, comp = send[order], which[order], index[order], seq[order], comp[order]
    send = _buffered(send, link_delay_s, jitter_rng)
    encoders = [_encoder(s.name, s.fields, s.bad, params, s.component) for s in streams.streams]
    damage = None
    damage_seed = 0
    if damage_rng is not None:
        damage_seed = int(damage_rng.integers(2 ** 31))
        hit = damage_rng.random(len(send)) < damage_rate
        kind = damage_rng.integers(1, 4, len(send))
        twice = damage_rng.random(len(send)) < duplicate_rate
        if twice.any():
            rep = np.where(twice, 2, 1)
            send, which, index, seq, comp, hit, kind = (
                np.repeat(a, rep) for a in (send, which, index, seq, comp, hit, kind))
            first = np.zeros(int(rep.sum()), dtype=bool)
            first[np.cumsum(rep) - rep] = True
            send = send + np.where(first, 0.0, 0.001)
            hit = hit & first
        if hit.any():
            damage = np.where(hit, kind, 0).astype(np.int8)
    return Schedule(sysid, send, which, index, seq, comp, encoders, damage, damage_seed)


def _buffered(send: np.ndarray, link_delay_s: float, rng: np.random.Generator) -> np.ndarray:
    """FIFO arrival times of messages sent at ``send`` through a buffering radio."""
    end = float(send[-1]) if len(send) else 0.0
    count = int(rng.poisson(2.0 * end / 60.0))
    starts = rng.uniform(0.0, end, count)
    lengths = rng.uniform(2.0, 8.0, count)
    peaks = rng.uniform(0.3, 1.0, count)
    if link_delay_s <= 0.0 or not len(send):
        return send
    delay = np.zeros(len(send))
    for s0, length, peak in zip(starts, lengths, peaks):
        m = (send >= s0) & (send < s0 + length)
        delay[m] = np.maximum(delay[m], peak * link_delay_s * (send[m] - s0) / length)
    return np.maximum.accumulate(send + delay)


def pack(schedules: list[Schedule], start_unix_s: float) -> Iterator[tuple[float, int, bytes]]:
    """All vehicles' messages merged in send-time order, packed one by one (lazily)."""
    if not schedules:
        return iter(())
    send = np.concatenate([s.send_s for s in schedules])
    vehicle = np.concatenate([np.full(len(s.send_s), k, np.int32)
                              for k, s in enumerate(schedules)])
    row = np.concatenate([np.arange(len(s.send_s), dtype=np.int64) for s in schedules])
    order = np.argsort(send, kind="stable")
    return _packer(schedules, (send[order] + start_unix_s).tolist(), vehicle[order].tolist(),
                   row[order].tolist())


def _damaged(frame: bytes, kind: int, rng: np.random.Generator) -> bytes:
    if kind == 1:    # one payload or CRC byte flipped: the CRC no longer matches
        i = int(rng.integers(10, len(frame)))
        return frame[:i] + bytes([frame[i] ^ 0x5A]) + frame[i + 1:]
    if kind == 2:    # cut short
        return frame[:int(rng.integers(1, len(frame)))]
    garbage = rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes()
    return garbage.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x01")


def _packer(schedules, times, vehicles, rows):
    tables = [(s.sysid, s.stream.tolist(), s.sample.tolist(), s.seq.tolist(),
               s.component.tolist(), s.encoders,
               None if s.damage is None else s.damage.tolist(),
               np.random.default_rng(s.damage_seed)) for s in schedules]
    for t, v, r in zip(times, vehicles, rows):
        sysid, stream, sample, seq, comp, encoders, damage, rng = tables[v]
        data = encoders[stream[r]](sample[r], seq[r], sysid, comp[r])
        if damage is not None and damage[r]:
            data = _damaged(data, damage[r], rng)
        yield t, sysid, data
