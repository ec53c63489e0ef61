"""ArduPilot DataFlash logs (``.bin`` binary, ``.log`` text) into ``TelemetrySample``s.

In: a DataFlash log, read with pymavlink's ``DFReader``. Out: the vehicle's samples in
time order, one per position message, each with the newest attitude, pressure, IMU and
velocity at or before it, what was skipped counted by reason.

Messages (instance 0 where a message has an instance field ``I`` / core ``C``):

- position: ``POS`` (the EKF's Lat, Lng, Alt AMSL) when the log has it, else ``GPS``
  (Lat, Lng, Alt). A GPS position with ``Status < 3`` (no 3-D fix) is ``no_fix``; a POS
  while the GPS's latest Status is below 3 is ``unhealthy_fix``.
- velocity: the EKF's ``XKF1`` / ``NKF1`` VN, VE, VD, else the GPS's Spd along GCrs
  (degrees) and VZ (down), at most ``VELOCITY_MAX_AGE_S`` old.
- attitude: ``ATT`` Roll, Pitch, Yaw in degrees (yaw wrapped to ±180°).
- pressure: ``BARO`` Press (Pa). IMU: ``IMU`` GyrX/Y/Z (rad/s), AccX/Y/Z (m/s²).

Time: ``TimeUS`` is µs since boot. UNIX time comes from the GPS week and milliseconds
(``GWk``, ``GMS``: GPS time, minus the leap seconds of that date), the median of
GPS − boot time over the 3-D fixes. A log with no GPS time is placed at
``FALLBACK_EPOCH_S`` (2000-01-01T00:00:00Z) and ``no_utc_time`` is counted.

Damage: garbage between messages is skipped by DFReader (``bad_record`` counts the
damaged stretches); a file that ends inside a message gives its samples first and then
``LogFormatError`` (ArduPilot logs cut by a power loss end that way).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import sys
import tempfile
import threading
from typing import Any, Iterator

import numpy as np

from ..errors import LogFormatError
from ..messages import TelemetrySample
from .fuse import FALLBACK_EPOCH_S, build_messages, count, fuse, latest_before
from .tidy import tidy

BINARY_MAGIC = b"\xa3\x95\x80"
HEAD_BYTES = (0xA3, 0x95)
GPS_EPOCH_UNIX_S = 315_964_800.0  # 1980-01-06T00:00:00Z
MAX_AGE_S = 1.0
VELOCITY_MAX_AGE_S = 0.5
#: (UNIX time from which, GPS − UTC seconds).
LEAP_SECONDS = ((1_341_100_800, 16), (1_435_708_800, 17), (1_483_228_800, 18))
WANTED = ("GPS", "POS", "ATT", "BARO", "IMU", "XKF1", "NKF1", "PARM")
#: Numeric fields a row must carry to be used (a damaged FMT can rename or drop columns).
REQUIRED = {
    "GPS": ("TimeUS", "Lat", "Lng", "Alt"), "POS": ("TimeUS", "Lat", "Lng", "Alt"),
    "ATT": ("TimeUS", "Roll", "Pitch", "Yaw"), "BARO": ("TimeUS", "Press"),
    "IMU": ("TimeUS", "GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ"),
    "XKF1": ("TimeUS", "VN", "VE", "VD"), "NKF1": ("TimeUS", "VN", "VE", "VD"), "PARM": (),
    "SIM": ("TimeUS", "Lat", "Lng", "Alt"),
}


def _usable(row: dict, required: tuple[str, ...]) -> bool:
    for key in required:
        value = row.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
    return True


def gps_to_unix(week: np.ndarray, ms: np.ndarray) -> np.ndarray:
    """UNIX seconds of GPS week + milliseconds of week (leap seconds applied)."""
    gps = GPS_EPOCH_UNIX_S + np.asarray(week, dtype=float) * 604_800.0 + np.asarray(
        ms, dtype=float) * 1e-3
    leap = np.full(len(gps), 15.0)
    for since, seconds in LEAP_SECONDS:
        leap = np.where(gps - seconds >= since, float(seconds), leap)
    return gps - leap


@contextlib.contextmanager
def quiet_output(sink: io.StringIO):
    """Collect what DFReader prints — from Python and from its C indexer, which writes to
    the process's file descriptors 1 and 2 directly — into ``sink`` instead of the
    terminal. For the replay CLI: another thread's output meanwhile lands in ``sink`` too,
    and two readers at once take turns (``_QUIET_LOCK``) rather than tangle the descriptors."""
    with _QUIET_LOCK:
        yield from _quiet_output(sink)


_QUIET_LOCK = threading.Lock()


def _quiet_output(sink: io.StringIO):
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        os.dup2(tmp.fileno(), 2)
        try:
            with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
                yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            tmp.seek(0)
            sink.write(tmp.read().decode("utf-8", "replace"))


def damaged_stretches(chatter: str) -> int:
    """How many damaged stretches DFReader reported skipping (consecutive bad-header
    offsets are one stretch)."""
    bad = sorted(int(m) for m in re.findall(r"bad header (?:0x[0-9a-fA-F]+ ?)+at (\d+)", chatter))
    return sum(1 for i, at in enumerate(bad) if i == 0 or at != bad[i - 1] + 1)


def _instance0(fields: dict) -> bool:
    for key in ("I", "C", "Instance"):
        if key in fields:
            return int(fields[key]) == 0
    return True


def looks_like_text_log(head: bytes) -> bool:
    return head.lstrip().startswith(b"FMT,")


class DataFlashSource:
    """``LogSource`` of ArduPilot DataFlash logs (entry point ``dataflash``)."""

    name = "dataflash"

    @staticmethod
    def sniff(head: bytes) -> bool:
        return head.startswith(BINARY_MAGIC) or looks_like_text_log(head)

    def read(self, path: str, report: dict[str, int]) -> Iterator[TelemetrySample]:
        path = os.fspath(path)
        rows, vehicle_id, damage = self._rows(path, report)
        yield from self._samples(rows, vehicle_id, report)
        if damage:
            raise LogFormatError(damage)

    # ---- reading

    def sim_truth(self, path: str) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What an ArduPilot SITL log says the simulator really flew: its ``SIM`` rows
        (Lat, Lng, Alt AMSL), on the time base ``read`` gives the positions. (vehicle id,
        UNIX time, latitude, longitude, altitude); empty arrays in a log without them."""
        rows, vehicle_id, _ = self._rows(os.fspath(path), {}, ("GPS", "SIM", "PARM"))
        offset = self._gps_clock([r for r in rows["GPS"] if _instance0(r)], {})[2]
        sim = np.array([(r["TimeUS"] * 1e-6 + offset, r["Lat"], r["Lng"], r["Alt"])
                        for r in rows["SIM"]]).reshape(-1, 4)
        return vehicle_id, sim[:, 0], sim[:, 1], sim[:, 2], sim[:, 3]

    def _rows(self, path: str, report: dict[str, int], wanted: tuple[str, ...] = WANTED):
        from pymavlink import DFReader

        try:
            with open(path, "rb") as fh:
                head = fh.read(64)
        except OSError as e:
            raise LogFormatError(f"{path}: cannot open: {e.strerror}") from e
        text = not head.startswith(BINARY_MAGIC)
        if not self.sniff(head):
            raise LogFormatError(f"{path}: not a DataFlash log")
        rows: dict[str, list[dict]] = {name: [] for name in wanted}
        chatter = io.StringIO()
        try:
            with quiet_output(chatter):
                reader = (DFReader.DFReader_text(path, zero_time_base=False) if text
                          else DFReader.DFReader_binary(path, zero_time_base=False))
                while True:
                    msg = reader.recv_msg()
                    if msg is None:
                        break
                    name = msg.get_type()
                    if name in rows:
                        row = msg.to_dict()
                        if _usable(row, REQUIRED[name]):
                            rows[name].append(row)
                        else:
                            report["bad_format"] = report.get("bad_format", 0) + 1
        except Exception as e:  # noqa: BLE001 - DFReader raises many kinds on a bad file
            detail = " ".join(str(e).split())  # one line, whatever DFReader said
            raise LogFormatError(f"{path}: not a readable DataFlash log "
                                 f"({type(e).__name__}: {detail})") from e
        count(report, "bad_record", damaged_stretches(chatter.getvalue()))
        damage = self._text_damage(path) if text else self._binary_damage(path, reader)
        vehicle_id = 1
        for p in rows.pop("PARM"):
            if p.get("Name") == "SYSID_THISMAV":
                vehicle_id = int(p.get("Value", 1)) or 1
        return rows, vehicle_id, damage

    @staticmethod
    def _binary_damage(path: str, reader: Any) -> str:
        size = reader.data_len
        data = reader.data_map
        # DFReader stops just after the header of a message it cannot complete.
        for start in (reader.offset - 3, reader.offset):
            if 0 <= start and start + 3 <= size and data[start] == HEAD_BYTES[0] \
                    and data[start + 1] == HEAD_BYTES[1]:
                fmt = reader.formats.get(data[start + 2])
                if fmt is not None and start + fmt.len > size:
                    return (f"{path}: truncated DataFlash log: the last {fmt.name} message "
                            f"(byte {start}) is cut after {size - start} of {fmt.len} bytes")
        return ""

    @staticmethod
    def _text_damage(path: str) -> str:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() == 0:
                return ""
            fh.seek(-1, os.SEEK_END)
            if fh.read(1) not in (b"\n", b"\r"):
                return f"{path}: truncated DataFlash text log: the last line is cut"
        return ""

    # ---- converting

    def _samples(self, rows: dict[str, list[dict]], vehicle_id: int,
                 report: dict[str, int]) -> list[TelemetrySample]:
        gps_rows = [r for r in rows["GPS"] if _instance0(r)]
        pos_rows = rows["POS"]
        if not gps_rows and not pos_rows:
            count(report, "no_position_topic")
            return []
        gps_t, gps_status, offset = self._gps_clock(gps_rows, report)

        if pos_rows:
            src_rows = pos_rows
            t = np.array([r["TimeUS"] * 1e-6 for r in pos_rows])
            k = latest_before(t, gps_t, 5.0)
            status = np.where(k >= 0, gps_status[np.clip(k, 0, None)] if len(gps_t) else 3, 3)
            keep = status >= 3
            count(report, "unhealthy_fix", int((~keep).sum()))
        else:
            src_rows = gps_rows
            t = gps_t
            keep = gps_status >= 3
            count(report, "no_fix", int((~keep).sum()))
        src_rows = [r for r, ok in zip(src_rows, keep) if ok]
        t = t[keep]
        vn, ve, vd = self._velocity(t, rows, gps_rows, gps_t)
        positions = []
        for i, r in enumerate(src_rows):
            positions.append({
                "time_boot_ms": r["TimeUS"] * 1e-3, "lat": float(r["Lat"]) * 1e7,
                "lon": float(r["Lng"]) * 1e7, "alt": float(r["Alt"]) * 1e3,
                "vx": None if math.isnan(vn[i]) else vn[i] * 100.0,
                "vy": None if math.isnan(ve[i]) else ve[i] * 100.0,
                "vz": None if math.isnan(vd[i]) else vd[i] * 100.0,
            })
        messages = build_messages(t, positions, self._extras(rows), MAX_AGE_S)
        placed = [(tt + offset, name, fields) for tt, name, fields in messages]
        return tidy(fuse(vehicle_id, placed, report), report)

    @classmethod
    def _gps_clock(cls, gps_rows: list[dict], report: dict[str, int]):
        """The GPS rows' boot times (s), fix status, and the log's UTC − boot-time offset."""
        gps_t = np.array([r["TimeUS"] * 1e-6 for r in gps_rows])
        status = np.array([r.get("Status", 3) for r in gps_rows], dtype=float)
        return gps_t, status, cls._utc_offset(gps_rows, gps_t, status, report)

    @staticmethod
    def _utc_offset(gps_rows: list[dict], gps_t: np.ndarray, status: np.ndarray,
                    report: dict[str, int]) -> float:
        if gps_rows:
            week = np.array([r.get("GWk", 0) for r in gps_rows], dtype=float)
            ms = np.array([r.get("GMS", 0) for r in gps_rows], dtype=float)
            ok = (week > 0) & (status >= 3)
            if ok.any():
                return float(np.median(gps_to_unix(week[ok], ms[ok]) - gps_t[ok]))
        count(report, "no_utc_time")
        return FALLBACK_EPOCH_S

    @staticmethod
    def _velocity(t: np.ndarray, rows: dict, gps_rows: list[dict], gps_t: np.ndarray):
        n = len(t)
        vn, ve, vd = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        ekf = [r for r in (rows["XKF1"] or rows["NKF1"]) if _instance0(r)]
        if ekf:
            et = np.array([r["TimeUS"] * 1e-6 for r in ekf])
            k = latest_before(t, et, VELOCITY_MAX_AGE_S)
            for i in np.nonzero(k >= 0)[0]:
                r = ekf[k[i]]
                vn[i], ve[i], vd[i] = r["VN"], r["VE"], r["VD"]
        if gps_rows:
            k = latest_before(t, gps_t, VELOCITY_MAX_AGE_S)
            for i in np.nonzero((k >= 0) & np.isnan(vn))[0]:
                r = gps_rows[k[i]]
                if "Spd" in r and "GCrs" in r:
                    course = math.radians(float(r["GCrs"]))
                    vn[i] = float(r["Spd"]) * math.cos(course)
                    ve[i] = float(r["Spd"]) * math.sin(course)
                if "VZ" in r:
                    vd[i] = float(r["VZ"])
        return vn, ve, vd

    @staticmethod
    def _extras(rows: dict[str, list[dict]]) -> list:
        extras = []
        att = rows["ATT"]
        if att:
            extras.append(("ATTITUDE", np.array([r["TimeUS"] * 1e-6 for r in att]),
                           lambda k, a=att: {
                               "roll": math.radians(a[k]["Roll"]),
                               "pitch": math.radians(a[k]["Pitch"]),
                               "yaw": math.radians((a[k]["Yaw"] + 180.0) % 360.0 - 180.0)}))
        baro = [r for r in rows["BARO"] if _instance0(r) and "Press" in r]
        if baro:
            extras.append(("SCALED_PRESSURE", np.array([r["TimeUS"] * 1e-6 for r in baro]),
                           lambda k, b=baro: {"press_abs": float(b[k]["Press"]) * 0.01}))
        imu = [r for r in rows["IMU"] if _instance0(r) and "GyrX" in r]
        if imu:
            extras.append(("HIGHRES_IMU", np.array([r["TimeUS"] * 1e-6 for r in imu]),
                           lambda k, m=imu: {
                               "xgyro": m[k]["GyrX"], "ygyro": m[k]["GyrY"],
                               "zgyro": m[k]["GyrZ"], "xacc": m[k]["AccX"],
                               "yacc": m[k]["AccY"], "zacc": m[k]["AccZ"]}))
        return extras
