"""MAVLink messages (as field dicts) into ``TelemetrySample``: the one conversion point.

In: ``(message name, fields, t_s)`` for one vehicle, where ``fields`` uses the MAVLink
field names (what MAVSDK's MavlinkDirect JSON and pymavlink's ``to_dict()`` both give).
Out: a ``TelemetrySample`` on each position update, fused with the latest attitude,
pressure and IMU; ``None`` for messages that only update that latest state.

Every field is checked here: NaN or infinite values, coordinates out of range, no fix
(``lat = lon = 0`` in GLOBAL_POSITION_INT, ``fix_type < 3`` in GPS_RAW_INT) raise
``TelemetryRejected`` with a short reason that the caller counts. Velocity is the
exception: absent or garbage components become NaN (counted in ``counts``) and the
position is kept.

Position comes from GLOBAL_POSITION_INT; GPS_RAW_INT stands in only while a vehicle
sends no GLOBAL_POSITION_INT (``RAW_GPS_FALLBACK_S``), as some telemetry radios strip it.
A vehicle with neither (indoors: motion capture, vision) is read from LOCAL_POSITION_NED
(x, y, z NED m about its GPS_GLOBAL_ORIGIN, else about ``LOCAL_ORIGIN``; counted as
``local_position``), under the same fallback rule; a vehicle with a GPS receiver (a global
position once, or a GPS_RAW_INT without a fix) only about the origin it sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .errors import TelemetryRejected
from .geo import LocalFrame
from .messages import NAN, TelemetrySample

RAW_GPS_FALLBACK_S = 3.0
MAX_SPEED_M_S = 150.0
ALT_RANGE_M = (-500.0, 20000.0)
PRESSURE_RANGE_HPA = (100.0, 1200.0)
MAX_GYRO_RAD_S = 35.0
MAX_ACC_M_S2 = 160.0

#: Messages this converter reads; the ingest subscribes to these for every vehicle, and to
#: ``LOCAL_MESSAGES`` only for one that sends no global position (they cost a callback each,
#: so nothing unread is subscribed: not VFR_HUD, which vehicles send too).
MESSAGES = (
    "HEARTBEAT", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "ATTITUDE", "SCALED_PRESSURE",
    "SCALED_IMU", "HIGHRES_IMU", "GPS_GLOBAL_ORIGIN",
)
LOCAL_MESSAGES = ("LOCAL_POSITION_NED",)
#: Where positions in a local frame with no known origin are placed (latitude, longitude,
#: AMSL altitude): PX4's default SITL home. Only shapes and times matter to the pipeline.
LOCAL_ORIGIN = (47.397742, 8.545594, 488.0)
_LOCAL_ORIGIN_FRAME = LocalFrame(*LOCAL_ORIGIN)
#: Largest local coordinate (m) taken from LOCAL_POSITION_NED.
MAX_LOCAL_M = 100_000.0


def _num(fields: dict, key: str, scale: float = 1.0) -> float:
    try:
        value = float(fields[key]) * scale
    except KeyError:
        raise TelemetryRejected("missing_field", key) from None
    except (TypeError, ValueError):
        raise TelemetryRejected("bad_field", f"{key}={fields[key]!r}") from None
    if not math.isfinite(value):
        raise TelemetryRejected("non_finite", f"{key}={value}")
    return value


def _checked(name: str, value: float, low: float, high: float) -> float:
    if not low <= value <= high:
        raise TelemetryRejected("out_of_range", f"{name}={value:g}")
    return value


@dataclass
class TelemetryFuser:
    """Per-vehicle state of the conversion: the latest non-position fields."""

    vehicle_id: int
    attitude: tuple[float, float, float] = (NAN, NAN, NAN)
    press_hpa: float = NAN
    gyro: tuple[float, float, float] = (NAN, NAN, NAN)
    acc: tuple[float, float, float] = (NAN, NAN, NAN)
    last_gpi_t_s: float = -math.inf
    last_global_t_s: float = -math.inf  # of the newest GLOBAL_POSITION_INT or GPS fix
    gps_receiver: bool = False  # a GPS_RAW_INT said one is connected (fix or not)
    origin: LocalFrame | None = None  # from GPS_GLOBAL_ORIGIN
    counts: dict[str, int] = field(default_factory=dict)

    def update(self, name: str, fields: dict, t_s: float) -> TelemetrySample | None:
        """Fold one message in; return a sample when it carries a position."""
        if name == "GLOBAL_POSITION_INT":
            self.last_gpi_t_s = t_s
            sample = self._global_position(fields, t_s)
            self.last_global_t_s = t_s
            return sample
        if name == "GPS_RAW_INT":
            self.gps_receiver = self.gps_receiver or fields.get("fix_type", 1) != 0  # 0: no GPS
            if t_s - self.last_gpi_t_s < RAW_GPS_FALLBACK_S:
                return None
            sample = self._raw_gps(fields, t_s)
            self.last_global_t_s = t_s
            return sample
        if name == "LOCAL_POSITION_NED":
            if t_s - self.last_global_t_s < RAW_GPS_FALLBACK_S:
                return None
            if not self.local_position_usable():
                raise TelemetryRejected("local_without_origin", "no GPS_GLOBAL_ORIGIN")
            return self._local_position(fields, t_s)
        if name == "GPS_GLOBAL_ORIGIN":
            self.origin = self._origin(fields)
            return None
        if name == "ATTITUDE":
            roll = _checked("roll", _num(fields, "roll"), -math.pi - 0.01, math.pi + 0.01)
            pitch = _checked("pitch", _num(fields, "pitch"), -math.pi - 0.01, math.pi + 0.01)
            yaw = _checked("yaw", _num(fields, "yaw"), -2 * math.pi - 0.01, 2 * math.pi + 0.01)
            self.attitude = (roll, pitch, yaw)
        elif name == "SCALED_PRESSURE":
            self.press_hpa = _checked("press_abs", _num(fields, "press_abs"), *PRESSURE_RANGE_HPA)
        elif name == "SCALED_IMU":
            self.gyro = tuple(  # type: ignore[assignment]
                _checked(k, _num(fields, k, 1e-3), -MAX_GYRO_RAD_S, MAX_GYRO_RAD_S)
                for k in ("xgyro", "ygyro", "zgyro"))
            self.acc = tuple(  # type: ignore[assignment]
                _checked(k, _num(fields, k, 9.80665e-3), -MAX_ACC_M_S2, MAX_ACC_M_S2)
                for k in ("xacc", "yacc", "zacc"))
        elif name == "HIGHRES_IMU":
            self.gyro = tuple(  # type: ignore[assignment]
                _checked(k, _num(fields, k), -MAX_GYRO_RAD_S, MAX_GYRO_RAD_S)
                for k in ("xgyro", "ygyro", "zgyro"))
            self.acc = tuple(  # type: ignore[assignment]
                _checked(k, _num(fields, k), -MAX_ACC_M_S2, MAX_ACC_M_S2)
                for k in ("xacc", "yacc", "zacc"))
            if "abs_pressure" in fields and not self._pressure_from_scaled():
                self.press_hpa = _checked("abs_pressure", _num(fields, "abs_pressure"),
                                          *PRESSURE_RANGE_HPA)
        return None

    def local_position_usable(self) -> bool:
        """Whether LOCAL_POSITION_NED can stand for the position: about the origin the
        vehicle sent, or, for one with no GPS receiver at all (indoors), about
        ``LOCAL_ORIGIN``. A GNSS vehicle waiting for or having lost its fix has no place
        without its origin: at ``LOCAL_ORIGIN`` it, and its fence checks, would be elsewhere."""
        return self.origin is not None or (self.last_global_t_s == -math.inf and not self.gps_receiver)

    def _pressure_from_scaled(self) -> bool:
        return math.isfinite(self.press_hpa)

    def _sample(self, t_s: float, lat: float, lon: float, alt: float,
                vn: float, ve: float, vd: float, time_boot_s: float) -> TelemetrySample:
        return TelemetrySample(
            vehicle_id=self.vehicle_id, t_s=t_s, lat_deg=lat, lon_deg=lon, alt_m=alt,
            vn_m_s=vn, ve_m_s=ve, vd_m_s=vd,
            roll_rad=self.attitude[0], pitch_rad=self.attitude[1], yaw_rad=self.attitude[2],
            press_hpa=self.press_hpa,
            gyro_x_rad_s=self.gyro[0], gyro_y_rad_s=self.gyro[1], gyro_z_rad_s=self.gyro[2],
            acc_x_m_s2=self.acc[0], acc_y_m_s2=self.acc[1], acc_z_m_s2=self.acc[2],
            time_boot_s=time_boot_s,
        )

    def _position(self, fields: dict) -> tuple[float, float, float]:
        lat_e7, lon_e7 = _num(fields, "lat"), _num(fields, "lon")
        if lat_e7 == 0 and lon_e7 == 0:
            raise TelemetryRejected("no_fix", "lat = lon = 0")
        lat = _checked("lat", lat_e7 * 1e-7, -90.0, 90.0)
        lon = _checked("lon", lon_e7 * 1e-7, -180.0, 180.0)
        alt = _checked("alt", _num(fields, "alt", 1e-3), *ALT_RANGE_M)
        return lat, lon, alt

    def _count(self, reason: str) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1

    def _velocity(self, fields: dict, keys: tuple[str, ...], scale: float) -> list[float]:
        """Velocity components, NaN where absent or garbage: a bad velocity never costs
        a good position (the preprocessor then estimates velocity from positions)."""
        out, bad = [], None
        for key in keys:
            if fields.get(key) is None:
                out.append(NAN)
                bad = bad or "velocity_absent"
                continue
            try:
                v = float(fields[key]) * scale
            except (TypeError, ValueError):
                v = NAN
            if not (math.isfinite(v) and abs(v) <= MAX_SPEED_M_S):
                v, bad = NAN, "velocity_garbage"
            out.append(v)
        if bad:
            self._count(bad)
        return out

    def _global_position(self, fields: dict, t_s: float) -> TelemetrySample:
        lat, lon, alt = self._position(fields)
        vn, ve, vd = self._velocity(fields, ("vx", "vy", "vz"), 0.01)
        boot = _num(fields, "time_boot_ms", 1e-3) if "time_boot_ms" in fields else NAN
        return self._sample(t_s, lat, lon, alt, vn, ve, vd, boot)

    def _origin(self, fields: dict) -> LocalFrame:
        lat = _checked("latitude", _num(fields, "latitude", 1e-7), -90.0, 90.0)
        lon = _checked("longitude", _num(fields, "longitude", 1e-7), -180.0, 180.0)
        alt = _checked("altitude", _num(fields, "altitude", 1e-3), *ALT_RANGE_M)
        if lat == 0 and lon == 0:
            raise TelemetryRejected("no_fix", "origin lat = lon = 0")
        return LocalFrame(lat, lon, alt)

    def _local_position(self, fields: dict, t_s: float) -> TelemetrySample:
        north, east, down = (_checked(k, _num(fields, k), -MAX_LOCAL_M, MAX_LOCAL_M) for k in ("x", "y", "z"))
        frame = self.origin or _LOCAL_ORIGIN_FRAME
        lat, lon, alt = frame.point_to_geodetic(east, north, -down)
        vn, ve, vd = self._velocity(fields, ("vx", "vy", "vz"), 1.0)
        boot = _num(fields, "time_boot_ms", 1e-3) if "time_boot_ms" in fields else NAN
        self._count("local_position")
        return self._sample(t_s, lat, lon, alt, vn, ve, vd, boot)

    def _raw_gps(self, fields: dict, t_s: float) -> TelemetrySample:
        if "fix_type" in fields and _num(fields, "fix_type") < 3:
            raise TelemetryRejected("no_fix", f"fix_type={fields['fix_type']}")
        lat, lon, alt = self._position(fields)
        vn = ve = NAN
        if fields.get("vel", 65535) != 65535 and fields.get("cog", 65535) != 65535:
            (speed,) = self._velocity(fields, ("vel",), 0.01)
            try:
                course = math.radians(float(fields["cog"]) * 0.01)
            except (TypeError, ValueError):
                course = NAN
            if speed >= 0 and math.isfinite(course):
                vn, ve = speed * math.cos(course), speed * math.sin(course)
        boot = _num(fields, "time_usec", 1e-6) if "time_usec" in fields else NAN
        return self._sample(t_s, lat, lon, alt, vn, ve, NAN, boot)


def samples_from_mavlink(stream, counts: dict[str, int] | None = None):
    """TelemetrySamples of ``(t_s, system_id, packed MAVLink bytes)`` items (the simulator's
    output, or a tlog's records): parsed with pymavlink, fused per system id, rejections
    counted by reason into ``counts``. Only autopilot components (id 1) are vehicles."""
    from pymavlink.dialects.v20 import common as mavlink2

    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    fusers: dict[int, TelemetryFuser] = {}
    counts = {} if counts is None else counts
    for t_s, _sysid, data in stream:
        try:
            msgs = parser.parse_buffer(data) or []
        except mavlink2.MAVError:
            counts["bad_frame"] = counts.get("bad_frame", 0) + 1
            continue
        for msg in msgs:
            name = msg.get_type()
            if (name not in MESSAGES and name not in LOCAL_MESSAGES) or msg.get_srcComponent() != 1:
                continue
            sid = msg.get_srcSystem()
            fuser = fusers.get(sid)
            if fuser is None:
                fuser = fusers[sid] = TelemetryFuser(sid)
            try:
                sample = fuser.update(name, msg.to_dict(), t_s)
            except TelemetryRejected as e:
                counts[e.reason] = counts.get(e.reason, 0) + 1
                continue
            if sample is not None:
                yield sample
