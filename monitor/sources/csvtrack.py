"""Position tracks as CSV (motion capture, ground-station exports) into ``TelemetrySample``s.

In: a text table whose header row (the first of its first ``HEADER_LINES`` lines that names
a time column and three position columns: a preamble is skipped; a leading ``#`` or ``%`` is
ignored) says what each column is; comma, semicolon, tab or blank separated. Out: one vehicle's
samples (or several, with an id column) in time order, each row's position through the same
conversion and checks as live telemetry.

Columns, matched case-insensitively after dropping a unit in brackets (``p_x [m]``) and the
prefixes ``pos_``, ``p_``, ``position_``, ``position.``, ``pose.position.``, ``field.``,
``p_rs_r_`` (EuRoC ground truth):

==========  ==================================================================
time        ``t``, ``time``, ``timestamp``, ``stamp``, ``header.stamp``, ``%time``,
            ``time_boot_ms``, ``time_usec``, ``t_s`` … Unit from the name (``_ns``,
            ``[ns]``, ``_us``/``usec``, ``_ms``/``msec``, else seconds unless the
            values are UNIX times in ms, µs or ns); ISO dates (``2026-05-01 12:00:00.5``,
            QGroundControl's CSV) are read too.
geodetic    ``lat``/``latitude``, ``lon``/``lng``/``longitude`` (degrees; ``lat_e7``
            style 1e-7 integers when the name ends in ``e7``), ``alt``/``altitude``/
            ``alt_msl``/``alt_amsl``/``altitude_amsl`` (metres)
local       ``x``, ``y``, ``z`` (or ``tx``…, ``px``…): east, north, up metres (motion
            capture with z up; ``[mm]`` or ``[cm]`` after the names scale), or
            ``n``/``north``, ``e``/``east``, ``d``/``down`` (NED). A local track is placed
            at ``convert.LOCAL_ORIGIN``.
velocity    optional, in the position's frame: ``vx vy vz`` (local ENU), ``vn ve vd``
            (NED or geodetic), m/s. Without it, velocity is estimated from the positions.
vehicle     optional: ``sysid``, ``system_id``, ``vehicle_id``, ``id``, ``body``,
            ``rigid_body``, ``name``: whole numbers ≥ 1 are the vehicle ids, other
            values are numbered 1, 2, … in order of appearance.
==========  ==================================================================

Two motion-capture exports with several header rows are recognised by their first line
and turned into such a table first (``_normalise``): OptiTrack Motive's (``Format
Version``…; each rigid body's Position columns, y-up as Motive's default, in its ``Length
Units``) and Vicon's object export (``Objects``/``Segments``, the frame rate, names,
``Frame,Sub Frame,…,TX,TY,TZ`` and a units row; time from the frame numbers). A frame
without a position (an occluded body) is a ``bad_record``.

A local track's positions are taken as motion capture's: no hidden error
(``position_sigma_m = 0``), so the envelope has no GNSS floor and its online factor may
narrow the radius (``monitor.envelope``); a geodetic one is a receiver's.

Attitude columns (quaternions) are not read: motion-capture body frames follow no one
convention, and the predictors fall back to the course when attitude is missing.

Times that are not UNIX times (a capture's seconds since start) are placed at
``FALLBACK_EPOCH_S`` (``no_utc_time`` counted). A row with an empty or non-numeric time or
position is skipped (``bad_record``); a last row cut short is the end of a truncated file:
its samples first, then ``LogFormatError``. ``tidy`` then sorts, removes duplicates and
counts both.
"""

from __future__ import annotations

import csv
import math
import os
import re
from datetime import datetime, timezone
from typing import Iterator

import numpy as np

from ..convert import LOCAL_ORIGIN
from ..errors import LogFormatError
from ..geo import LocalFrame
from ..messages import TelemetrySample
from .fuse import FALLBACK_EPOCH_S, build_messages, count, fuse
from .tidy import merge, tidy

UNIX_S_MIN = FALLBACK_EPOCH_S  # 2000-01-01: a time at or past this is UNIX time
MAX_ROWS = 5_000_000
DELIMITERS = ",;\t"
HEADER_LINES = 20

_PREFIXES = ("field.", "pose.position.", "position.", "position_", "pos_", "p_rs_r_", "p_")
_TIME = {"t", "time", "timestamp", "stamp", "header.stamp", "time_boot_ms", "time_usec",
         "t_s", "time_s", "time_ms", "time_us", "time_ns", "timestamp_s", "timestamp_ms",
         "timestamp_us", "timestamp_ns", "%time", "time_unix", "unix_time", "datetime", "date_time"}
_GEO = {"lat": ("lat", "latitude", "lat_deg", "latitude_deg", "lat_e7", "late7"),
        "lon": ("lon", "lng", "longitude", "lon_deg", "longitude_deg", "lon_e7", "lone7"),
        "alt": ("alt", "altitude", "alt_m", "alt_msl", "alt_amsl", "altitude_amsl",
                "altitude_msl", "altitudeamsl", "height", "alt_msl_m")}
_ENU = {"e": ("x", "tx", "px", "x_m"), "n": ("y", "ty", "py", "y_m"), "u": ("z", "tz", "pz", "z_m")}
_NED = {"n": ("n", "north"), "e": ("e", "east"), "d": ("d", "down")}
_VEL_ENU = {"e": ("vx", "v_x", "vel_x", "velocity_x"), "n": ("vy", "v_y", "vel_y", "velocity_y"),
            "u": ("vz", "v_z", "vel_z", "velocity_z")}
_VEL_NED = {"n": ("vn", "v_n", "vel_n", "vel_n_m_s", "vnorth"), "e": ("ve", "v_e", "vel_e", "vel_e_m_s", "veast"),
            "d": ("vd", "v_d", "vel_d", "vel_d_m_s", "vdown")}
_ID = ("sysid", "system_id", "vehicle_id", "vehicle", "id", "body", "rigid_body", "name", "object")
_UNIT_SCALE = {"ns": 1e-9, "us": 1e-6, "usec": 1e-6, "µs": 1e-6, "ms": 1e-3, "msec": 1e-3, "s": 1.0}


def _clean(name: str) -> tuple[str, str]:
    """(normalised column name, unit found in brackets or '')."""
    name = name.strip().strip('"').lower()
    unit = ""
    m = re.search(r"\s*[\[(]([^\])]*)[\])]\s*$", name)
    if m:
        unit, name = m.group(1).strip(), name[:m.start()]
    name = name.lstrip("#").strip().replace(" ", "_")
    stripped = True
    while stripped:
        stripped = False
        for prefix in _PREFIXES:
            if name.startswith(prefix) and len(name) > len(prefix):
                name, stripped = name[len(prefix):], True
                break
    if name.startswith("v_rs_r_"):  # EuRoC velocity
        name = "v" + name[len("v_rs_r_"):]
    return name, unit


def _find(names: list[str], options) -> int:
    for opt in options:
        if opt in names:
            return names.index(opt)
    return -1


class _Layout:
    """Which column is what, from the header row."""

    def __init__(self, header: list[str]):
        cleaned = [_clean(h) for h in header]
        names = [n for n, _ in cleaned]
        self.width = len(header)
        self.time = next((i for i, n in enumerate(names) if n in _TIME), -1)
        self.time_unit = cleaned[self.time][1] if self.time >= 0 else ""
        self.time_name = names[self.time] if self.time >= 0 else ""
        geo = {k: _find(names, v) for k, v in _GEO.items()}
        enu = {k: _find(names, v) for k, v in _ENU.items()}
        ned = {k: _find(names, v) for k, v in _NED.items()}
        if min(geo.values()) >= 0:
            self.frame, self.pos = "geodetic", geo
            self.e7 = {k: names[i].endswith("e7") for k, i in geo.items()}
        elif min(enu.values()) >= 0:
            self.frame, self.pos, self.e7 = "enu", enu, {}
        elif min(ned.values()) >= 0:
            self.frame, self.pos, self.e7 = "ned", ned, {}
        else:
            self.frame, self.pos, self.e7 = "", {}, {}
        vel_enu = {k: _find(names, v) for k, v in _VEL_ENU.items()}
        vel_ned = {k: _find(names, v) for k, v in _VEL_NED.items()}
        if self.frame == "enu" and min(vel_enu.values()) >= 0:
            self.vel, self.vel_frame = vel_enu, "enu"
        elif min(vel_ned.values()) >= 0:
            self.vel, self.vel_frame = vel_ned, "ned"
        else:
            self.vel, self.vel_frame = {}, ""
        self.id = _find(names, _ID)
        units = {cleaned[i][1] for i in self.pos.values()} if self.frame in ("enu", "ned") else set()
        self.length_scale = _unit_scale(units.pop()) if len(units) == 1 else 1.0

    @property
    def usable(self) -> bool:
        return self.time >= 0 and bool(self.frame)


def _cells(line: str) -> list[str]:
    try:
        return [c.strip() for c in next(csv.reader([line]), [])]
    except csv.Error:
        return []


def _unit_scale(unit: str) -> float:
    unit = unit.strip().lower()
    return {"millimeters": 1e-3, "millimetres": 1e-3, "mm": 1e-3, "centimeters": 1e-2,
            "centimetres": 1e-2, "cm": 1e-2}.get(unit, 1.0)


def _table(rows: list[str], last: str, width: int) -> list[str]:
    """A normalised ``body,time_s,x,y,z`` table. A last source line with fewer than
    ``width`` cells was cut short: it ends the table as a one-cell row, which ``_rows``
    reports as the truncation it is (when the file does not end with a newline)."""
    out = ["body,time_s,x,y,z", *rows]
    if len(_cells(last)) < width:
        out.append(_cells(last)[0] if _cells(last) else "")
    return out


def _motive(lines: list[str]) -> list[str] | None:
    """OptiTrack Motive's CSV export (``Format Version`` first; rows for type, name, id,
    Rotation/Position, then ``Frame,Time (Seconds),X,Y,Z,…``) as ``body,time_s,x,y,z``: each
    rigid body's position, y-up (Motive's default) turned to east = X, north = −Z, up = Y,
    in metres by the ``Length Units`` of the first line."""
    first = _cells(lines[0])
    meta = {first[i].lower(): first[i + 1] for i in range(0, len(first) - 1, 2)}
    head = next((i for i, line in enumerate(lines[:HEADER_LINES]) if line.lower().startswith("frame,")), -1)
    if head < 2:
        return None
    cols, group = _cells(lines[head]), [c.lower() for c in _cells(lines[head - 1])]
    type_row = next((i for i in range(1, head) if "Rigid Body" in lines[i]), -1)
    kinds = [c.lower() for c in _cells(lines[type_row])] if type_row > 0 else []
    names = _cells(lines[type_row + 1]) if type_row > 0 else []
    bodies: dict[str, dict[str, int]] = {}
    for j, col in enumerate(cols):
        if j < len(group) and group[j] == "position" and j < len(kinds) and kinds[j] == "rigid body":
            bodies.setdefault(names[j] if j < len(names) else "1", {})[col.lower()] = j
    bodies = {b: c for b, c in bodies.items() if {"x", "y", "z"} <= set(c)}
    if not bodies or len(cols) < 2:
        return None
    scale = _unit_scale(meta.get("length units", "meters"))
    rows = []
    for line in lines[head + 1:]:
        cells = _cells(line)
        if len(cells) < len(cols):
            continue
        for body, c in bodies.items():
            try:
                x, y, z = (float(cells[c[k]]) * scale for k in ("x", "y", "z"))
            except ValueError:
                rows.append(f"{body},{cells[1]},,,")  # an untracked frame: counted as bad
                continue
            rows.append(f"{body},{cells[1]},{x:.6f},{-z:.6f},{y:.6f}")
    return _table(rows, lines[-1], len(cols))


def _vicon(lines: list[str]) -> list[str] | None:
    """Vicon's CSV export of objects (``Objects``/``Segments`` first, then the frame rate,
    the object names, ``Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ…`` and a units row) as
    ``body,time_s,x,y,z``: time from frame numbers and rate, TX/TY/TZ z-up, in metres."""
    if len(lines) < 5:
        return None
    try:
        rate = float(_cells(lines[1])[0])
    except (IndexError, ValueError):
        return None
    names, cols = _cells(lines[2]), [c.lower() for c in _cells(lines[3])]
    units = _cells(lines[4])
    if not cols or cols[0] != "frame" or rate <= 0:
        return None
    bodies: dict[str, dict[str, int]] = {}
    current = ""
    for j, col in enumerate(cols):
        if j < len(names) and names[j]:
            current = names[j]
        if col in ("tx", "ty", "tz") and current:
            bodies.setdefault(current, {})[col] = j
    bodies = {b: c for b, c in bodies.items() if len(c) == 3}
    if not bodies:
        return None
    rows = []
    for line in lines[5:]:
        cells = _cells(line)
        if len(cells) < len(cols):
            continue
        try:
            t = (float(cells[0]) + (float(cells[1]) if cells[1] else 0.0)) / rate
        except ValueError:
            continue
        for body, c in bodies.items():
            try:
                x, y, z = (float(cells[c[k]]) * _unit_scale(units[c[k]] if c[k] < len(units) else "")
                           for k in ("tx", "ty", "tz"))
            except ValueError:
                rows.append(f"{body},{t:.6f},,,")  # an occluded frame: counted as bad
                continue
            rows.append(f"{body},{t:.6f},{x:.6f},{y:.6f},{z:.6f}")
    return _table(rows, lines[-1], len(cols))


def _normalise(lines: list[str]) -> tuple[list[str], str]:
    """Motion-capture exports with several header rows as a one-header table, and which
    export it was ('' for any other table, returned as it is)."""
    first = lines[0].strip().lower() if lines else ""
    table = None
    if first.startswith("format version"):
        table, kind = _motive(lines), "Motive"
    elif first.rstrip(",") in ("objects", "segments"):
        table, kind = _vicon(lines), "Vicon"
    return (table, kind) if table is not None else (lines, "")


def _find_header(lines: list[str]) -> tuple[int, "_Layout", str] | None:
    """(line index, layout, delimiter) of the first of the first ``HEADER_LINES`` lines that
    names a track's columns (a preamble of metadata lines is skipped); None if none does."""
    for i, line in enumerate(lines[:HEADER_LINES]):
        line = line.strip()
        if line[:1] in "#%" and not line.startswith("%time"):
            line = line.lstrip("#%").strip()
        delim = max(DELIMITERS, key=line.count)
        if line.count(delim) < 3:
            if len(line.split()) < 4:
                continue
            delim = " "  # whitespace-separated (TUM and UZH-FPV ground truth)
        try:
            layout = _Layout(_split(line, delim))
        except csv.Error:
            continue
        if layout.usable:
            return i, layout, delim
    return None


def _split(line: str, delim: str) -> list[str]:
    """The fields of one line: ``csv`` quoting for a delimiter, runs of blanks for " "."""
    if delim == " ":
        return line.split()
    return next(csv.reader([line], delimiter=delim), [])


def _time_value(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        pass
    text = text.strip().strip('"')
    dt = datetime.fromisoformat(text.replace("Z", "+00:00"))  # ValueError if not a date
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def _time_scale(layout: _Layout, t: np.ndarray) -> float:
    """Seconds per unit of the time column (see the module doc)."""
    if layout.time_unit in _UNIT_SCALE:
        return _UNIT_SCALE[layout.time_unit]
    for suffix, scale in (("_ns", 1e-9), ("_us", 1e-6), ("usec", 1e-6), ("_ms", 1e-3), ("msec", 1e-3)):
        if layout.time_name.endswith(suffix):
            return scale
    if layout.time_name == "%time":  # rostopic echo -p: ns
        return 1e-9
    big = float(np.nanmedian(np.abs(t))) if len(t) else 0.0
    for scale in (1e-9, 1e-6, 1e-3):  # UNIX time in ns, µs or ms
        if UNIX_S_MIN <= big * scale < 4e9:
            return scale
    return 1.0


class CsvTrackSource:
    """``LogSource`` of CSV position tracks (entry point ``csv``)."""

    name = "csv"

    def __init__(self) -> None:
        self.position_sigma_m: dict[int, float] = {}  # by vehicle (read): 0 for a local track

    @staticmethod
    def sniff(head: bytes) -> bool:
        try:
            text = head.decode("utf-8-sig")
        except UnicodeDecodeError:
            try:  # the sniffed head may end inside a multi-byte character
                text = head[:-3].decode("utf-8-sig")
            except UnicodeDecodeError:
                return False
        return _find_header(_normalise(text.splitlines())[0]) is not None

    def read(self, path: str, report: dict[str, int]) -> Iterator[TelemetrySample]:
        path = os.fspath(path)
        rows, layout, damage = self._rows(path, report)
        per_vehicle: dict[int, list] = {}
        for vid, fields in rows:
            per_vehicle.setdefault(vid, []).append(fields)
        self.position_sigma_m = {} if layout.frame == "geodetic" else dict.fromkeys(per_vehicle, 0.0)
        yield from merge(self._vehicle(vid, layout, np.array(v, dtype=float), report)
                         for vid, v in sorted(per_vehicle.items()))
        if damage:
            raise LogFormatError(damage)

    def _rows(self, path: str, report: dict[str, int]):
        try:
            with open(path, "rb") as fh:
                data = fh.read()
        except OSError as e:
            raise LogFormatError(f"{path}: cannot open: {e.strerror}") from e
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise LogFormatError(f"{path}: not a text CSV track (byte {e.start} is not UTF-8)") from e
        lines, export = _normalise(text.splitlines())
        found = _find_header(lines)
        if found is None:
            raise LogFormatError(f"{path}: not a CSV track (no header naming a time and x, y, z "
                                 f"or lat, lon, alt columns in its first {HEADER_LINES} lines)")
        start, layout, delim = found
        start += 1
        ended_cleanly = text.endswith(("\n", "\r"))
        cols = [layout.time, *layout.pos.values(), *layout.vel.values()]
        ids: dict[str, int] = {}
        rows, damage = [], ""
        for k, line in enumerate(lines[start:]):
            try:
                row = _split(line, delim)
            except csv.Error:  # a NUL byte, an unclosed quote
                count(report, "bad_record")
                continue
            if not row or row[0].lstrip().startswith("#"):
                continue
            last = start + k + 1 == len(lines)
            if len(row) < layout.width:
                if last and not ended_cleanly:
                    damage = (f"{path}: truncated {export} export: its last row is cut short" if export else
                              f"{path}: truncated CSV track: the last row (line {start + k + 1}) "
                              f"has {len(row)} of {layout.width} fields")
                    break
                count(report, "bad_record")
                continue
            try:
                values = [_time_value(row[layout.time])] + [float(row[i]) for i in cols[1:]]
            except ValueError:
                count(report, "bad_record")
                continue
            if not all(math.isfinite(v) for v in values[:4]):
                count(report, "bad_record")
                continue
            vid = 1
            if layout.id >= 0:
                key = row[layout.id].strip()
                try:
                    vid = int(float(key)) if float(key) == int(float(key)) >= 1 else 0
                except (ValueError, OverflowError):
                    vid = 0
                if not vid:
                    vid = ids.setdefault(key, len(ids) + 1)
            rows.append((vid, values))
            if len(rows) > MAX_ROWS:
                raise LogFormatError(f"{path}: CSV track longer than {MAX_ROWS} rows")
        if not rows and not damage:
            raise LogFormatError(f"{path}: CSV track without a readable row")
        return rows, layout, damage

    def _vehicle(self, vid: int, layout: _Layout, v: np.ndarray,
                 report: dict[str, int]) -> list[TelemetrySample]:
        with np.errstate(over="ignore", invalid="ignore"):  # absurd values: the fuser refuses them
            return self._samples(vid, layout, v, report)

    def _samples(self, vid: int, layout: _Layout, v: np.ndarray,
                 report: dict[str, int]) -> list[TelemetrySample]:
        t = v[:, 0] * _time_scale(layout, v[:, 0])
        offset = 0.0
        if np.nanmedian(t) < UNIX_S_MIN:
            count(report, "no_utc_time")
            offset = FALLBACK_EPOCH_S - float(np.nanmin(t))
        a, b, c = v[:, 1], v[:, 2], v[:, 3]
        if layout.frame == "geodetic":
            lat = a * 1e-7 if layout.e7.get("lat") else a
            lon = b * 1e-7 if layout.e7.get("lon") else b
            alt = c
        else:
            pos = dict(zip(layout.pos, (a * layout.length_scale, b * layout.length_scale,
                                        c * layout.length_scale)))
            u = pos["u"] if "u" in pos else -pos["d"]
            lat, lon, alt = LocalFrame(*LOCAL_ORIGIN).to_geodetic(pos["e"], pos["n"], u)
        nan = np.full(len(t), np.nan)
        vn = ve = vd = nan
        if layout.vel:
            vel = dict(zip(layout.vel, (v[:, 4], v[:, 5], v[:, 6])))
            if layout.vel_frame == "enu":
                vn, ve, vd = vel["n"], vel["e"], -vel["u"]
            else:
                vn, ve, vd = vel["n"], vel["e"], vel["d"]
        positions = []
        t0 = float(np.nanmin(t))
        for i in range(len(t)):
            positions.append({
                "time_boot_ms": (t[i] - t0) * 1e3, "lat": lat[i] * 1e7, "lon": lon[i] * 1e7,
                "alt": alt[i] * 1e3,
                "vx": None if math.isnan(vn[i]) else vn[i] * 100.0,
                "vy": None if math.isnan(ve[i]) else ve[i] * 100.0,
                "vz": None if math.isnan(vd[i]) else vd[i] * 100.0,
            })
        messages = build_messages(t + offset, positions, [], 1.0)
        return tidy(fuse(vid, messages, report), report)
