"""MAVLink 2 framing: one vehicle's ``Streams`` in, time-ordered packed messages out.

In: the vehicle's system id, ``VehicleParams``, ``Streams`` and the UNIX time of the
flight start. Out: an iterator of ``(send time UNIX s, system id, bytes)`` packed with
``pymavlink.dialects.v20.common`` (component 1 = autopilot; 68 = the companion radio).

Each component numbers its messages with the MAVLink sequence byte, counting the ones the
link loses, so a receiver sees gaps as a real radio would produce them. A message leaves
0.5–3 ms after it is measured. Messages flagged bad carry one out-of-range or NaN field
(``BAD_FIELDS``).
"""

from __future__ import annotations

import heapq
from typing import Iterator

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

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


def _encoder(name: str, fields: dict[str, np.ndarray], bad: np.ndarray, params: VehicleParams,
             component: int):
    """A function (mav, i) -> bytes packing message i of the stream."""
    col = {k: v.tolist() for k, v in fields.items()}
    bad_l = bad.tolist()
    if name == "HEARTBEAT":
        if component == 1:
            args = _heartbeat_args(params)
        else:
            args = (mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink2.MAV_STATE_ACTIVE, 3)
        return lambda mav, i: mav.heartbeat_encode(*args).pack(mav)
    if name == "GLOBAL_POSITION_INT":
        c = [col[k] for k in ("time_boot_ms", "lat", "lon", "alt", "relative_alt",
                              "vx", "vy", "vz", "hdg")]

        def gpi(mav, i):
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
            return mav.global_position_int_encode(*row).pack(mav)
        return gpi
    if name == "GPS_RAW_INT":
        keys = ("time_usec", "fix_type", "lat", "lon", "alt", "eph", "epv", "vel", "cog",
                "satellites_visible", "alt_ellipsoid", "h_acc", "v_acc", "vel_acc")
        c = [col[k] for k in keys]

        def gps(mav, i):
            row = [x[i] for x in c]
            if bad_l[i]:
                row[2] = 950000000
            return mav.gps_raw_int_encode(*row).pack(mav)
        return gps
    if name == "ATTITUDE":
        c = [col[k] for k in ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed",
                              "pitchspeed", "yawspeed")]

        def att(mav, i):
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
            return mav.attitude_encode(*row).pack(mav)
        return att
    if name == "SCALED_PRESSURE":
        c = [col[k] for k in ("time_boot_ms", "press_abs", "press_diff", "temperature",
                              "temperature_press_diff")]

        def press(mav, i):
            row = [x[i] for x in c]
            row[0] &= 0xFFFFFFFF
            b = bad_l[i]
            if b == 1:
                row[1] = _NAN
            elif b == 2:
                row[1] = 5000.0
            return mav.scaled_pressure_encode(*row).pack(mav)
        return press
    if name == "SCALED_IMU":
        c = [col[k] for k in ("time_boot_ms", "xacc", "yacc", "zacc", "xgyro", "ygyro",
                              "zgyro", "xmag", "ymag", "zmag", "temperature")]

        def imu(mav, i):
            row = [x[i] for x in c]
            row[0] &= 0xFFFFFFFF
            if bad_l[i]:
                row[1] = 32767
            return mav.scaled_imu_encode(*row).pack(mav)
        return imu
    if name == "VFR_HUD":
        c = [col[k] for k in ("airspeed", "groundspeed", "heading", "throttle", "alt", "climb")]

        def hud(mav, i):
            row = [x[i] for x in c]
            if bad_l[i]:
                row[0] = _NAN
            return mav.vfr_hud_encode(*row).pack(mav)
        return hud
    raise ValueError(name)


def vehicle_messages(sysid: int, params: VehicleParams, streams: Streams, start_unix_s: float,
                     jitter_rng: np.random.Generator) -> Iterator[tuple[float, int, bytes]]:
    """The vehicle's messages in send-time order (lazy: packing happens on iteration)."""
    per_component: dict[int, list] = {}
    for k, s in enumerate(streams.streams):
        send = s.t_s + jitter_rng.uniform(0.0005, 0.003, len(s.t_s))
        per_component.setdefault(s.component, []).append((k, send))
    orders = []
    for component, items in per_component.items():
        send = np.concatenate([x[1] for x in items])
        which = np.concatenate([np.full(len(x[1]), x[0], np.int32) for x in items])
        index = np.concatenate([np.arange(len(x[1]), dtype=np.int64) for x in items])
        order = np.argsort(send, kind="stable")
        send, which, index = send[order], which[order], index[order]
        seq = np.arange(len(send), dtype=np.int64) % 256
        sent = np.concatenate([streams.streams[x[0]].sent for x in items])[order]
        orders.append((component, send[sent], which[sent], index[sent], seq[sent]))
    return _pack_all(sysid, params, streams, start_unix_s, orders)


def _pack_all(sysid, params, streams, start_unix_s, orders):
    encoders = [_encoder(s.name, s.fields, s.bad, params, s.component) for s in streams.streams]
    mavs = {}
    for component, *_ in orders:
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=component)
        mavs[component] = mav

    def one(component, send, which, index, seq):
        mav = mavs[component]
        for ts, k, i, sq in zip(send.tolist(), which.tolist(), index.tolist(), seq.tolist()):
            mav.seq = sq
            yield start_unix_s + ts, sysid, encoders[k](mav, i)

    gens = [one(*o) for o in orders]
    if len(gens) == 1:
        return gens[0]
    return heapq.merge(*gens, key=lambda x: x[0])
