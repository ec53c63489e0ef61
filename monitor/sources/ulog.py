"""PX4 ULog (``.ulg``) files into ``TelemetrySample``s, with pyulog.

In: a ULog. Out: the vehicle's samples in time order, one per position message, each
with the newest attitude, pressure, IMU and velocity at or before it (at most
``MAX_AGE_S`` old), what was skipped counted by reason.

Topics (instance 0 of each):

- position: ``vehicle_global_position`` (lat, lon in degrees, alt AMSL m; the EKF's
  estimate), else ``vehicle_gps_position`` / ``sensor_gps`` (``lat``/``lon`` int 1e-7 and
  ``alt`` mm in older PX4, ``latitude_deg``/``longitude_deg``/``altitude_msl_m`` in
  newer). A GPS position with ``fix_type < 3`` is ``no_fix``; an EKF position while the
  GPS's latest ``fix_type < 3``, or with ``dead_reckoning`` set, is ``unhealthy_fix``.
  With neither (indoors: motion capture or vision), ``vehicle_local_position`` x, y, z
  where ``xy_valid`` and ``z_valid`` (else ``invalid_local_position``), placed about its
  ``ref_lat``/``ref_lon``/``ref_alt`` when ``xy_global``, else about
  ``convert.LOCAL_ORIGIN``; ``local_position_only`` is counted and ``position_sigma_m`` is 0
  (no receiver bias: ``monitor.envelope``).
- velocity: ``vehicle_local_position`` vx, vy, vz (NED m/s) where ``v_xy_valid`` /
  ``v_z_valid``, else the GPS's ``vel_n/e/d_m_s`` where ``vel_ned_valid``, else NaN.
- attitude: ``vehicle_attitude`` quaternion ``q`` → roll, pitch, yaw.
- pressure: ``vehicle_air_data.baro_pressure_pa``, else ``sensor_baro.pressure`` (Pa in
  newer PX4, hPa in older: values under 2000 are taken as hPa).
- IMU: ``sensor_combined`` ``gyro_rad`` and ``accelerometer_m_s2``.

Time: ULog timestamps are µs since boot. UNIX time comes from the GPS:
``time_utc_usec − (timestamp + timestamp_time_relative)``, the median over the fixes
that carry it. Without it, timestamps that already look like UNIX time (software in the
loop) are used as they are, and otherwise the boot is placed at ``FALLBACK_EPOCH_S``
(2000-01-01T00:00:00Z) and ``no_utc_time`` is counted, so a flight without GPS time is
still in order but visibly not on the calendar.

A file that pyulog cannot parse is a ``LogFormatError``; a file that ends inside a
message gives its samples first and then ``LogFormatError``. A position topic whose format
definition lost one of the fields above to damage is skipped as ``damaged_topic`` (the next
one places the vehicle); a missing velocity field gives no velocity on that axis.
"""

from __future__ import annotations

import contextlib
import io
import math
import mmap
import os
import struct
from typing import Any, Iterator

import numpy as np

from ..convert import LOCAL_ORIGIN
from ..errors import LogFormatError
from ..geo import LocalFrame
from ..messages import TelemetrySample
from .fuse import FALLBACK_EPOCH_S, build_messages, count, fuse, latest_before, quaternion_to_euler
from .tidy import tidy

MAGIC = b"ULog\x01\x12\x35"
HEADER_BYTES = 16
UNIX_LIKE_US = 1e15  # a "boot" timestamp past 2001 is really UNIX time (SITL)
MAX_AGE_S = 1.0
VELOCITY_MAX_AGE_S = 0.5
TOPICS = ("vehicle_global_position", "vehicle_gps_position", "sensor_gps",
          "vehicle_local_position", "vehicle_attitude", "vehicle_air_data", "sensor_baro",
          "sensor_combined", "vehicle_status")
MESSAGE_TYPES = set(b"BFIMPQADRLCSO")


def ulog_damage(path: str) -> tuple[str, int]:
    """Walk a ULog's message framing: ('' or a one-line description of a truncated end,
    the number of places with an unknown message type)."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size <= HEADER_BYTES:
            return (f"{path}: truncated ULog: {size} bytes, no message", 0) if size < HEADER_BYTES \
                else ("", 0)
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            return _walk(path, data, size)


def _walk(path: str, data, size: int) -> tuple[str, int]:
    at = HEADER_BYTES
    unknown = 0
    while at + 3 <= size:
        msg_size, msg_type = struct.unpack_from("<HB", data, at)
        if msg_type not in MESSAGE_TYPES:
            unknown += 1
            # pyulog resynchronises on its own; stop judging the framing here
            return "", unknown
        if at + 3 + msg_size > size:
            return (f"{path}: truncated ULog: the last message (byte {at}) is cut after "
                    f"{size - at} of {3 + msg_size} bytes"), unknown
        at += 3 + msg_size
    if at < size:
        return f"{path}: truncated ULog: {size - at} stray bytes at the end", unknown
    return "", unknown


def _topic(log: Any, name: str) -> dict[str, np.ndarray] | None:
    sets = [d for d in log.data_list if d.name == name and len(d.data.get("timestamp", ()))]
    if not sets:
        return None
    return min(sets, key=lambda d: d.multi_id).data


def _with_fields(data: dict[str, np.ndarray] | None, report: dict[str, int],
                 *names: str) -> dict[str, np.ndarray] | None:
    """``data`` if it has every field of ``names``, else None, counted as ``damaged_topic``:
    a damaged format definition renames a field as easily as it garbles a value."""
    if data is None or all(name in data for name in names):
        return data
    count(report, "damaged_topic")
    return None


def _col(data: dict[str, np.ndarray], *names: str) -> np.ndarray | None:
    for name in names:
        if name in data:
            return np.asarray(data[name])
    return None


def _gps(data: dict[str, np.ndarray], report: dict[str, int]) -> dict[str, np.ndarray] | None:
    """A GPS topic of any PX4 version in one shape: degrees, metres, m/s, µs (None when its
    position fields are missing)."""
    n = len(data["timestamp"])
    nan = np.full(n, np.nan)
    lat = _col(data, "latitude_deg")
    lon = _col(data, "longitude_deg")
    alt = _col(data, "altitude_msl_m")
    if lat is None or lon is None:
        if _with_fields(data, report, "lat", "lon") is None:
            return None
        lat = np.asarray(data["lat"], dtype=float) * 1e-7
        lon = np.asarray(data["lon"], dtype=float) * 1e-7
    if alt is None:
        if _with_fields(data, report, "alt") is None:
            return None
        alt = np.asarray(data["alt"], dtype=float) * 1e-3
    valid = _col(data, "vel_ned_valid")
    rel = _col(data, "timestamp_time_relative")
    return {
        "timestamp": np.asarray(data["timestamp"], dtype=float),
        "lat": np.asarray(lat, dtype=float), "lon": np.asarray(lon, dtype=float),
        "alt": np.asarray(alt, dtype=float),
        "fix_type": np.asarray(_col(data, "fix_type") if "fix_type" in data else np.full(n, 3)),
        "vn": np.asarray(_col(data, "vel_n_m_s") if "vel_n_m_s" in data else nan, dtype=float),
        "ve": np.asarray(_col(data, "vel_e_m_s") if "vel_e_m_s" in data else nan, dtype=float),
        "vd": np.asarray(_col(data, "vel_d_m_s") if "vel_d_m_s" in data else nan, dtype=float),
        "vel_valid": np.asarray(valid if valid is not None else np.ones(n), dtype=bool),
        "time_utc_usec": np.asarray(_col(data, "time_utc_usec") if "time_utc_usec" in data
                                    else np.zeros(n), dtype=float),
        "time_rel": np.asarray(rel if rel is not None else np.zeros(n), dtype=float),
    }


def utc_offset_s(gps: dict[str, np.ndarray] | None, first_timestamp_us: float,
                 report: dict[str, int]) -> float:
    """Seconds to add to boot time (s) for UNIX time (see the module doc)."""
    if gps is not None:
        has = gps["time_utc_usec"] > UNIX_LIKE_US
        if has.any():
            off = gps["time_utc_usec"][has] - (gps["timestamp"][has] + gps["time_rel"][has])
            return float(np.median(off)) * 1e-6
    if first_timestamp_us > UNIX_LIKE_US:
        return 0.0
    count(report, "no_utc_time")
    return FALLBACK_EPOCH_S


class ULogSource:
    """``LogSource`` of PX4 ULog files (entry point ``ulog``)."""

    name = "ulog"

    def __init__(self) -> None:
        self.position_sigma_m: dict[int, float] = {}  # by vehicle: 0 when only local positions

    @staticmethod
    def sniff(head: bytes) -> bool:
        return head.startswith(MAGIC)

    def read(self, path: str, report: dict[str, int]) -> Iterator[TelemetrySample]:
        path = os.fspath(path)
        samples, damage = self._read(path, report)
        yield from samples
        if damage:
            raise LogFormatError(damage)

    def _read(self, path: str, report: dict[str, int]) -> tuple[list[TelemetrySample], str]:
        from pyulog import ULog

        try:
            with open(path, "rb") as fh:
                head = fh.read(HEADER_BYTES)
        except OSError as e:
            raise LogFormatError(f"{path}: cannot open: {e.strerror}") from e
        if not self.sniff(head):
            raise LogFormatError(f"{path}: not a ULog (no ULog header)")
        damage, unknown = ulog_damage(path)
        count(report, "bad_record", unknown)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                log = ULog(path, list(TOPICS))
        except Exception as e:  # noqa: BLE001 - pyulog raises many kinds on a bad file
            raise LogFormatError(f"{path}: not a readable ULog ({type(e).__name__}: {e})") from e
        count(report, "logger_dropout", len(getattr(log, "dropouts", ()) or ()))
        return self._samples(log, report), damage

    def _samples(self, log: Any, report: dict[str, int]) -> list[TelemetrySample]:
        glob = _with_fields(_topic(log, "vehicle_global_position"), report, "lat", "lon", "alt")
        gps_raw = _topic(log, "vehicle_gps_position") or _topic(log, "sensor_gps")
        gps = _gps(gps_raw, report) if gps_raw is not None else None
        local = _topic(log, "vehicle_local_position")
        status = _topic(log, "vehicle_status")
        vehicle_id = 1
        if status is not None and "system_id" in status and len(status["system_id"]):
            vehicle_id = int(np.median(status["system_id"])) or 1
        self.position_sigma_m = {}
        if glob is None and gps is None:
            if local is None or not self._local_usable(local):
                count(report, "no_position_topic")
                return []
            # No GNSS at all (indoors, motion capture or vision): the EKF's local position.
            count(report, "local_position_only")
            self.position_sigma_m = {vehicle_id: 0.0}
        offset = utc_offset_s(gps, float(log.start_timestamp), report)

        # Positions, with their fix checks.
        if glob is None and gps is None:
            t_us, lat, lon, alt, keep = self._local_positions(local)
            count(report, "invalid_local_position", int((~keep).sum()))
        elif glob is not None:
            t_us = np.asarray(glob["timestamp"], dtype=float)
            lat = np.asarray(glob["lat"], dtype=float)
            lon = np.asarray(glob["lon"], dtype=float)
            alt = np.asarray(glob["alt"], dtype=float)
            keep = np.ones(len(t_us), dtype=bool)
            if "dead_reckoning" in glob:
                keep &= ~np.asarray(glob["dead_reckoning"], dtype=bool)
            if gps is not None:
                k = latest_before(t_us, gps["timestamp"], 5e6)
                fix = np.where(k >= 0, gps["fix_type"][np.clip(k, 0, None)], 3)
                keep &= fix >= 3
            count(report, "unhealthy_fix", int((~keep).sum()))
        else:
            t_us, lat, lon, alt = gps["timestamp"], gps["lat"], gps["lon"], gps["alt"]
            keep = gps["fix_type"] >= 3
            count(report, "no_fix", int((~keep).sum()))
        t_us, lat, lon, alt = t_us[keep], lat[keep], lon[keep], alt[keep]

        vn, ve, vd = self._velocity(t_us, local, gps)
        positions = []
        for i in range(len(t_us)):
            positions.append({
                "time_boot_ms": t_us[i] * 1e-3, "lat": lat[i] * 1e7, "lon": lon[i] * 1e7,
                "alt": alt[i] * 1e3,
                "vx": None if math.isnan(vn[i]) else vn[i] * 100.0,
                "vy": None if math.isnan(ve[i]) else ve[i] * 100.0,
                "vz": None if math.isnan(vd[i]) else vd[i] * 100.0,
            })
        messages = build_messages(t_us * 1e-6, positions, self._extras(log), MAX_AGE_S)
        placed = [(t + offset, name, fields) for t, name, fields in messages]
        return tidy(fuse(vehicle_id, placed, report), report)

    @staticmethod
    def _local_usable(local: dict) -> bool:
        return all(k in local for k in ("x", "y", "z")) and bool(
            np.asarray(local.get("xy_valid", np.ones(1)), dtype=bool).any())

    @staticmethod
    def _local_positions(local: dict):
        """``vehicle_local_position`` x, y, z (NED m) as geodetic positions: about its
        reference point where ``xy_global`` says it has one, else about ``LOCAL_ORIGIN``."""
        n = len(local["timestamp"])
        ones = np.ones(n, dtype=bool)
        keep = (np.asarray(local.get("xy_valid", ones), dtype=bool)
                & np.asarray(local.get("z_valid", ones), dtype=bool))
        origin = LOCAL_ORIGIN
        if "xy_global" in local and "ref_lat" in local and "ref_lon" in local:
            has_ref = np.asarray(local["xy_global"], dtype=bool) & keep
            if has_ref.any():
                k = int(np.argmax(has_ref))
                ref = (float(local["ref_lat"][k]), float(local["ref_lon"][k]),
                       float(local["ref_alt"][k]) if "ref_alt" in local else LOCAL_ORIGIN[2])
                if all(math.isfinite(v) for v in ref) and abs(ref[0]) <= 90 and abs(ref[1]) <= 180:
                    origin = ref
        x, y, z = (np.asarray(local[k], dtype=float) for k in ("x", "y", "z"))
        keep &= np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
        lat, lon, alt = LocalFrame(*origin).to_geodetic(y, x, -z)
        return np.asarray(local["timestamp"], dtype=float), lat, lon, alt, keep

    @staticmethod
    def _velocity(t_us: np.ndarray, local: dict | None, gps: dict | None):
        n = len(t_us)
        vn, ve, vd = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        if local is not None and len(local["timestamp"]):
            k = latest_before(t_us * 1e-6, np.asarray(local["timestamp"]) * 1e-6,
                              VELOCITY_MAX_AGE_S)
            ok = k >= 0
            kk = np.clip(k, 0, None)
            if "vx" in local and "vy" in local:
                xy_ok = ok & (np.asarray(local["v_xy_valid"], dtype=bool)[kk]
                              if "v_xy_valid" in local else ok)
                vn = np.where(xy_ok, np.asarray(local["vx"], dtype=float)[kk], np.nan)
                ve = np.where(xy_ok, np.asarray(local["vy"], dtype=float)[kk], np.nan)
            if "vz" in local:
                z_ok = ok & (np.asarray(local["v_z_valid"], dtype=bool)[kk]
                             if "v_z_valid" in local else ok)
                vd = np.where(z_ok, np.asarray(local["vz"], dtype=float)[kk], np.nan)
        if gps is not None:
            k = latest_before(t_us * 1e-6, gps["timestamp"] * 1e-6, VELOCITY_MAX_AGE_S)
            kk = np.clip(k, 0, None)
            ok = (k >= 0) & gps["vel_valid"][kk]
            for arr, key in ((vn, "vn"), (ve, "ve"), (vd, "vd")):
                fill = np.isnan(arr) & ok
                arr[fill] = gps[key][kk][fill]
        return vn, ve, vd

    @staticmethod
    def _extras(log: Any) -> list:
        extras = []
        att = _topic(log, "vehicle_attitude")
        if att is not None and "q[0]" in att:
            roll, pitch, yaw = quaternion_to_euler(att["q[0]"], att["q[1]"], att["q[2]"],
                                                   att["q[3]"])
            extras.append(("ATTITUDE", np.asarray(att["timestamp"]) * 1e-6,
                           lambda k, r=roll, p=pitch, y=yaw: {
                               "roll": float(r[k]), "pitch": float(p[k]), "yaw": float(y[k])}))
        air = _topic(log, "vehicle_air_data")
        baro = _topic(log, "sensor_baro")
        if air is not None and "baro_pressure_pa" in air:
            pa = np.asarray(air["baro_pressure_pa"], dtype=float)
            extras.append(("SCALED_PRESSURE", np.asarray(air["timestamp"]) * 1e-6,
                           lambda k, v=pa: {"press_abs": float(v[k]) * 0.01}))
        elif baro is not None and "pressure" in baro:
            raw = np.asarray(baro["pressure"], dtype=float)
            hpa = np.where(raw < 2000.0, raw, raw * 0.01)
            extras.append(("SCALED_PRESSURE", np.asarray(baro["timestamp"]) * 1e-6,
                           lambda k, v=hpa: {"press_abs": float(v[k])}))
        imu = _topic(log, "sensor_combined")
        if imu is not None and "gyro_rad[0]" in imu:
            cols = [np.asarray(imu[c], dtype=float) for c in (
                "gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]",
                "accelerometer_m_s2[0]", "accelerometer_m_s2[1]", "accelerometer_m_s2[2]")]
            keys = ("xgyro", "ygyro", "zgyro", "xacc", "yacc", "zacc")
            extras.append(("HIGHRES_IMU", np.asarray(imu["timestamp"]) * 1e-6,
                           lambda k, c=cols: {key: float(col[k]) for key, col in zip(keys, c)}))
        return extras
