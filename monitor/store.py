"""The history database: SQLite via sqlite-utils, WAL mode, one batching writer.

In: the project's messages (``TelemetrySample``, ``StateEstimate``, ``Prediction``,
``Alert``) and per-flight preprocessing counters. Out: a plain SQLite file that
sqlite-utils and Datasette can browse, and read helpers (``flights()``, ``rows()``,
``arrays()``) for ``uavmon history``, evaluation and reports.

Schema (made by the numbered migrations below; ``schema_migrations`` records which ran).
``t`` columns are UNIX seconds of when the sample was measured; NaN is stored as NULL;
lat/lon in degrees, ``alt_m`` AMSL.

=====================  ==================================================================
table                  columns
=====================  ==================================================================
schema_migrations      version (PK), name, applied_t
flights                id (PK), vehicle_id, source, started_t, ended_t, vehicle_type,
                       log_path
telemetry              flight_id, vehicle_id, t, lat, lon, alt_m, vn_m_s, ve_m_s, vd_m_s,
                       roll_rad, pitch_rad, yaw_rad, press_hpa, gyro_x_rad_s,
                       gyro_y_rad_s, gyro_z_rad_s, acc_x_m_s2, acc_y_m_s2, acc_z_m_s2,
                       time_boot_s, received_t
states                 flight_id, vehicle_id, t, state, confidence
predictions            flight_id, vehicle_id, t, model, state, horizon_s, lat, lon, alt_m,
                       radius_m, probability — one row per stored horizon: the predicted
                       position at ``t + horizon_s`` made from samples up to ``t``
alerts                 id (PK, text), flight_id, vehicle_id, t, level, fence,
                       time_to_breach_s, lat, lon, alt_m, message, cleared_t, distance_m,
                       breach_count, breach_type
preprocess_summary     flight_id, reason, count (PK flight_id, reason): what was
                       rejected, repaired or skipped in a flight, and why
=====================  ==================================================================

Every time-series table has an index on ``(flight_id, t)``.

``HistoryStore`` is synchronous and belongs to one thread. ``StoreWriter`` is the
service's adapter: a child process that owns the store, fed over a pipe by non-blocking
``call()``s, flushing every ``batch_size`` rows or ``flush_interval_s``. A failed write
(disk full, database locked) never reaches the caller: the batch is kept for one retry,
then dropped and counted.
"""

from __future__ import annotations

import collections
import concurrent.futures
import itertools
import logging
import math
import os
import pickle
import sqlite3
import subprocess
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np
import sqlite_utils

from .errors import InputError, ServiceError
from .messages import Alert, Prediction, StateEstimate, TelemetrySample
from .pipe import child_streams, close, read_frame, spawn, write_frame

log = logging.getLogger("uavmon.store")

SQLITE_MAGIC = b"SQLite format 3\x00"
HORIZON_MATCH_S = 1e-6

TELEMETRY_COLUMNS: tuple[str, ...] = (
    "flight_id", "vehicle_id", "t", "lat", "lon", "alt_m", "vn_m_s", "ve_m_s", "vd_m_s",
    "roll_rad", "pitch_rad", "yaw_rad", "press_hpa",
    "gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2",
    "time_boot_s", "received_t",
)
STATE_COLUMNS: tuple[str, ...] = ("flight_id", "vehicle_id", "t", "state", "confidence")
PREDICTION_COLUMNS: tuple[str, ...] = (
    "flight_id", "vehicle_id", "t", "model", "state", "horizon_s", "lat", "lon", "alt_m",
    "radius_m", "probability",
)
ALERT_COLUMNS: tuple[str, ...] = (
    "id", "flight_id", "vehicle_id", "t", "level", "fence", "time_to_breach_s", "lat", "lon",
    "alt_m", "message", "cleared_t", "distance_m", "breach_count", "breach_type",
)
TABLES: tuple[str, ...] = ("flights", "telemetry", "states", "predictions", "alerts",
                           "preprocess_summary")


# --------------------------------------------------------------------------- migrations

def _m1_core(db: sqlite_utils.Database) -> None:
    """The tables and columns issue 2 asks for."""
    db["flights"].create({"id": int, "vehicle_id": int, "source": str,
                          "started_t": float, "ended_t": float}, pk="id")
    db["telemetry"].create({
        "flight_id": int, "vehicle_id": int, "t": float, "lat": float, "lon": float,
        "alt_m": float, "vn_m_s": float, "ve_m_s": float, "vd_m_s": float,
        "roll_rad": float, "pitch_rad": float, "yaw_rad": float, "press_hpa": float})
    db["states"].create({"flight_id": int, "vehicle_id": int, "t": float, "state": str,
                         "confidence": float})
    db["predictions"].create({
        "flight_id": int, "vehicle_id": int, "t": float, "model": str, "state": str,
        "horizon_s": float, "lat": float, "lon": float, "alt_m": float, "radius_m": float})
    db["alerts"].create({
        "id": str, "flight_id": int, "vehicle_id": int, "t": float, "level": str,
        "fence": str, "time_to_breach_s": float, "lat": float, "lon": float, "alt_m": float,
        "message": str, "cleared_t": float}, pk="id")
    for table in ("telemetry", "states", "predictions", "alerts"):
        db[table].create_index(["flight_id", "t"], index_name=f"idx_{table}_flight_t",
                               if_not_exists=True)


def _m2_details(db: sqlite_utils.Database) -> None:
    """Issue 6 and more: IMU and vehicle clock, alert distance and MAVLink breach fields,
    envelope probability, flight type and log path, the preprocessing summary."""
    for name, kind in (("vehicle_type", str), ("log_path", str)):
        db["flights"].add_column(name, kind)
    for name in ("gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "acc_x_m_s2", "acc_y_m_s2",
                 "acc_z_m_s2", "time_boot_s", "received_t"):
        db["telemetry"].add_column(name, float)
    db["predictions"].add_column("probability", float)
    db["alerts"].add_column("distance_m", float)
    db["alerts"].add_column("breach_count", int)
    db["alerts"].add_column("breach_type", int)
    db["preprocess_summary"].create({"flight_id": int, "reason": str, "count": int},
                                    pk=("flight_id", "reason"))
    db["flights"].create_index(["vehicle_id"], index_name="idx_flights_vehicle",
                               if_not_exists=True)


#: (version, function) in order; a new schema change is a new function appended here.
MIGRATIONS: tuple[tuple[int, Callable[[sqlite_utils.Database], None]], ...] = (
    (1, _m1_core),
    (2, _m2_details),
)
SCHEMA_VERSION = MIGRATIONS[-1][0]


def schema_version(conn: sqlite3.Connection) -> int:
    """The highest applied migration of a database (0 for an empty one)."""
    has = conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' "
                       "AND name='schema_migrations'").fetchone()
    if not has:
        return 0
    row = conn.execute("SELECT MAX(version) FROM schema_migrations").fetchone()
    return int(row[0] or 0)


def migrate(conn: sqlite3.Connection, path: str = "", upto: int = SCHEMA_VERSION) -> int:
    """Apply the migrations a database lacks, each in its own transaction; return the
    version reached. A database made by a newer uavmon is refused (``InputError``)."""
    current = schema_version(conn)
    if current > SCHEMA_VERSION:
        raise InputError(f"{path or 'database'}: schema version {current} is newer than this "
                         f"uavmon supports ({SCHEMA_VERSION}); upgrade uavmon")
    db = sqlite_utils.Database(conn, execute_plugins=False)
    if current == 0:
        conn.execute("CREATE TABLE IF NOT EXISTS schema_migrations "
                     "(version INTEGER PRIMARY KEY, name TEXT, applied_t REAL)")
    for version, step in MIGRATIONS:
        if version <= current or version > upto:
            continue
        conn.execute("BEGIN IMMEDIATE")
        try:
            # Re-check inside the write lock: another process may have migrated meanwhile.
            if schema_version(conn) >= version:
                conn.execute("COMMIT")
                continue
            step(db)
            conn.execute("INSERT INTO schema_migrations VALUES (?, ?, ?)",
                         (version, step.__name__.lstrip("_"), time.time()))
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        current = version
    return current


# --------------------------------------------------------------------------- helpers

def _f(value: float) -> float | None:
    """NaN and infinities are stored as NULL."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _fs(values) -> list:
    """``_f`` of each value; finite plain floats (nearly all) pass without a call."""
    return [v if v.__class__ is float and v - v == 0.0 else _f(v) for v in values]


def telemetry_row(flight_id: int, s: TelemetrySample) -> tuple:
    return (flight_id, *_telemetry_values(s))


def _telemetry_values(s: TelemetrySample) -> tuple:
    """A telemetry row without its first column, the flight id (likewise the other ``_values``)."""
    return (s.vehicle_id, *_fs((
        s.t_s, s.lat_deg, s.lon_deg, s.alt_m, s.vn_m_s, s.ve_m_s, s.vd_m_s,
        s.roll_rad, s.pitch_rad, s.yaw_rad, s.press_hpa,
        s.gyro_x_rad_s, s.gyro_y_rad_s, s.gyro_z_rad_s,
        s.acc_x_m_s2, s.acc_y_m_s2, s.acc_z_m_s2,
        s.time_boot_s, s.received_t_s)))


def _state_values(e: StateEstimate) -> tuple:
    return (e.vehicle_id, _f(e.t_s), e.state, _f(e.confidence))


def update_rows(s: TelemetrySample, e: StateEstimate, p: Prediction | None,
                horizons: Sequence[float] | None) -> tuple:
    """One pipeline update's rows without their flight id (``HistoryStore.add_update_rows``):
    the telemetry row, the state row and the prediction rows, each missing its first column."""
    return (_telemetry_values(s), _state_values(e),
            [] if p is None else _prediction_values(p, horizons))


#: (prediction horizons, stored horizons) → indices of the prediction's horizons to store.
_STORED_INDEX: dict[tuple, tuple[int, ...]] = {}


def _stored_indices(horizons_s: Sequence[float], horizons: Sequence[float] | None) -> tuple[int, ...]:
    key = (tuple(horizons_s), None if horizons is None else tuple(horizons))
    idx = _STORED_INDEX.get(key)
    if idx is None:
        idx = tuple(i for i, h in enumerate(horizons_s)
                    if horizons is None or any(abs(h - k) <= HORIZON_MATCH_S for k in horizons))
        if len(_STORED_INDEX) > 64:  # a few configurations per process, not unbounded
            _STORED_INDEX.clear()
        _STORED_INDEX[key] = idx
    return idx


def prediction_rows(flight_id: int, p: Prediction,
                    horizons: Sequence[float] | None) -> list[tuple]:
    """One row per horizon of ``p`` that matches one of ``horizons`` (all when None)."""
    return [(flight_id, *row) for row in _prediction_values(p, horizons)]


def _prediction_values(p: Prediction, horizons: Sequence[float] | None) -> list[tuple]:
    rows = []
    try:
        idx = _stored_indices(p.horizons_s, horizons)
    except TypeError:  # unhashable horizons (e.g. an array): match them here
        idx = tuple(i for i, h in enumerate(p.horizons_s)
                    if horizons is None or any(abs(h - k) <= HORIZON_MATCH_S for k in horizons))
    t, probability, n_radii = _f(p.t_s), _f(p.probability), len(p.radii_m)
    for i in idx:
        rows.append((p.vehicle_id, t, p.model, p.state, _f(p.horizons_s[i]),
                     _f(p.lat_deg[i]), _f(p.lon_deg[i]), _f(p.alt_m[i]),
                     _f(p.radii_m[i]) if i < n_radii else None, probability))
    return rows


def _insert_sql(table: str, columns: Sequence[str]) -> str:
    return (f"INSERT INTO {table} ({', '.join(columns)}) "
            f"VALUES ({', '.join('?' * len(columns))})")


_ALERT_UPSERT = (
    _insert_sql("alerts", ALERT_COLUMNS)
    + " ON CONFLICT(id) DO UPDATE SET flight_id = COALESCE(excluded.flight_id, alerts.flight_id),"
    " t = excluded.t, level = excluded.level, fence = excluded.fence,"
    " time_to_breach_s = excluded.time_to_breach_s, lat = excluded.lat, lon = excluded.lon,"
    " alt_m = excluded.alt_m, message = excluded.message, cleared_t = NULL,"
    " distance_m = excluded.distance_m, breach_count = excluded.breach_count,"
    " breach_type = excluded.breach_type")
# A clear keeps the level (and the rest) of the alert it clears; only stamps cleared_t.
_ALERT_CLEAR = (
    _insert_sql("alerts", ALERT_COLUMNS)
    + " ON CONFLICT(id) DO UPDATE SET cleared_t = excluded.cleared_t,"
    " flight_id = COALESCE(alerts.flight_id, excluded.flight_id)")


def check_sqlite_file(path: str) -> None:
    """Refuse an existing file that is not a SQLite database (one clear line)."""
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory, not a SQLite database")
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(SQLITE_MAGIC))
    except FileNotFoundError:
        return
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from e
    if head and head != SQLITE_MAGIC:
        raise InputError(f"{path}: not a SQLite database")


# --------------------------------------------------------------------------- the store

class HistoryStore:
    """The history database of one process, used from ONE thread only.

    Rows are buffered per table and written by ``flush()`` in one transaction, which
    happens by itself once ``batch_size`` rows are pending. ``create=False`` opens an
    existing database only (for readers: a missing file is an ``InputError``).
    """

    def __init__(self, path: str, batch_size: int = 500, *, create: bool = True,
                 busy_timeout_s: float = 5.0, max_size_mb: float = 0.0):
        self.path = str(path)
        self.batch_size = max(1, int(batch_size))
        self.dropped = 0  # rows given up after a failed retry
        self.written = 0  # rows written by flush() since opening
        self._failed_once = False
        self._telemetry: list[tuple] = []
        self._states: list[tuple] = []
        self._predictions: list[tuple] = []
        self._alerts: list[tuple[str, tuple]] = []
        self._flight_of_vehicle: dict[int, int] = {}
        if not create and not os.path.exists(self.path):
            raise InputError(f"{self.path}: no such database")
        check_sqlite_file(self.path)
        try:
            self.conn = sqlite3.connect(self.path, isolation_level=None,
                                        timeout=busy_timeout_s)
        except sqlite3.Error as e:
            raise InputError(f"{self.path}: cannot open database: {e}") from e
        try:
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=NORMAL")
            self.version = migrate(self.conn, self.path)
            if max_size_mb > 0:
                # A cap on the file (SQLite pages): once reached, writes fail as on a full
                # disk, and are retried once, then dropped and counted.
                page = self.conn.execute("PRAGMA page_size").fetchone()[0]
                self.conn.execute(f"PRAGMA max_page_count = {max(1, int(max_size_mb * 2**20 / page))}")
        except sqlite3.DatabaseError as e:
            self.conn.close()
            raise InputError(f"{self.path}: not a usable SQLite database ({e})") from e
        except BaseException:
            self.conn.close()
            raise
        self.db = sqlite_utils.Database(self.conn, execute_plugins=False)

    # ---- context manager

    def __enter__(self) -> "HistoryStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- writing

    @property
    def pending(self) -> int:
        """Rows buffered and not yet written."""
        return (len(self._telemetry) + len(self._states) + len(self._predictions)
                + len(self._alerts))

    def _maybe_flush(self) -> None:
        if (len(self._telemetry) + len(self._states) + len(self._predictions)
                + len(self._alerts)) >= self.batch_size:
            self.flush()

    def open_flight(self, vehicle_id: int, source: str, started_t: float, *,
                    vehicle_type: str | None = None, log_path: str | None = None) -> int:
        """A new flight row; its id. Written at once (buffered rows are flushed first)."""
        self.flush()
        try:
            cur = self.conn.execute(
                "INSERT INTO flights (vehicle_id, source, started_t, ended_t, vehicle_type, "
                "log_path) VALUES (?, ?, ?, NULL, ?, ?)",
                (int(vehicle_id), source, _f(started_t), vehicle_type, log_path))
        except sqlite3.Error as e:
            raise ServiceError(f"history database {self.path}: cannot open a flight: {e}") from e
        flight_id = int(cur.lastrowid)
        self._flight_of_vehicle[int(vehicle_id)] = flight_id
        return flight_id

    def end_flight(self, flight_id: int, ended_t: float) -> None:
        self.flush()
        self._execute("UPDATE flights SET ended_t = ? WHERE id = ?", (_f(ended_t), flight_id))

    def add_telemetry(self, flight_id: int, s: TelemetrySample) -> None:
        self._telemetry.append(telemetry_row(flight_id, s))
        self._maybe_flush()

    def add_state(self, flight_id: int, e: StateEstimate) -> None:
        self._states.append((flight_id, *_state_values(e)))
        self._maybe_flush()

    def add_prediction(self, flight_id: int, p: Prediction,
                       horizons: Sequence[float] | None = None) -> None:
        """One row per horizon of ``p.horizons_s`` found in ``horizons`` (within 1e-6 s);
        every horizon when ``horizons`` is None."""
        self._predictions.extend(prediction_rows(flight_id, p, horizons))
        self._maybe_flush()

    def add_update(self, flight_id: int, s: TelemetrySample, e: StateEstimate,
                   p: Prediction | None, horizons: Sequence[float] | None = None) -> None:
        """``add_telemetry``, ``add_state`` and (unless None) ``add_prediction`` of one
        pipeline update at once (one queued call of the service's writer, not three)."""
        self.add_update_rows(flight_id, *update_rows(s, e, p, horizons))

    def add_update_rows(self, flight_id: int, telemetry: tuple, state: tuple,
                        predictions: Sequence[tuple]) -> None:
        """``add_update`` of rows ``update_rows`` made (the service's writer makes them in
        the service: a few plain tuples cross the pipe instead of three messages)."""
        self._telemetry.append((flight_id, *telemetry))
        self._states.append((flight_id, *state))
        self._predictions.extend((flight_id, *row) for row in predictions)
        self._maybe_flush()

    def add_alert(self, a: Alert, flight_id: int | None = None) -> None:
        """Upsert by ``a.id``. A ``clear`` sets ``cleared_t`` on the existing row and keeps
        its level; without ``flight_id`` the vehicle's latest flight is used."""
        if flight_id is None:
            flight_id = self._flight_of_vehicle.get(int(a.vehicle_id))
        if a.level == "clear":
            cleared = a.cleared_t_s if math.isfinite(a.cleared_t_s) else a.t_s
            sql = _ALERT_CLEAR
        else:
            cleared = a.cleared_t_s
            sql = _ALERT_UPSERT
        row = (a.id, flight_id, a.vehicle_id, _f(a.t_s), a.level, a.fence,
               _f(a.time_to_breach_s), _f(a.lat_deg), _f(a.lon_deg), _f(a.alt_m), a.message,
               _f(cleared), _f(a.distance_m), int(a.breach_count), int(a.breach_type))
        self._alerts.append((sql, row))
        self._maybe_flush()

    def set_summary(self, flight_id: int, counts: dict[str, int]) -> None:
        """Replace the preprocessing summary of a flight (reason → count)."""
        self.flush()
        self._transaction(lambda: (
            self.conn.execute("DELETE FROM preprocess_summary WHERE flight_id = ?", (flight_id,)),
            self.conn.executemany(
                "INSERT INTO preprocess_summary (flight_id, reason, count) VALUES (?, ?, ?)",
                [(flight_id, str(k), int(v)) for k, v in sorted(counts.items())]),
        ))

    def flush(self) -> int:
        """Write every buffered row in ONE transaction; the number of rows written.

        On failure the rows are kept for one retry (the next flush); when that fails too
        they are dropped and counted in ``dropped``. Either way ``ServiceError`` is raised.
        """
        n = self.pending
        if n == 0:
            return 0

        def write() -> None:
            if self._telemetry:
                self.conn.executemany(_insert_sql("telemetry", TELEMETRY_COLUMNS),
                                      self._telemetry)
            if self._states:
                self.conn.executemany(_insert_sql("states", STATE_COLUMNS), self._states)
            if self._predictions:
                self.conn.executemany(_insert_sql("predictions", PREDICTION_COLUMNS),
                                      self._predictions)
            for sql, row in self._alerts:
                self.conn.execute(sql, row)

        try:
            self._transaction(write)
        except ServiceError:
            if self._failed_once:
                self.dropped += n
                self._clear_buffers()
                self._failed_once = False
            else:
                self._failed_once = True
            raise
        self._failed_once = False
        self._clear_buffers()
        self.written += n
        return n

    def discard(self) -> int:
        """Drop the buffered rows (counted in ``dropped``); how many."""
        n = self.pending
        self.dropped += n
        self._clear_buffers()
        return n

    def _clear_buffers(self) -> None:
        self._telemetry, self._states, self._predictions, self._alerts = [], [], [], []

    def _transaction(self, body: Callable[[], Any]) -> None:
        try:
            self.conn.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as e:
            raise ServiceError(f"history database {self.path}: cannot write: {e}") from e
        try:
            body()
            self.conn.execute("COMMIT")
        except sqlite3.Error as e:
            try:
                self.conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass
            raise ServiceError(f"history database {self.path}: write failed: {e}") from e

    def _execute(self, sql: str, params: tuple = ()) -> None:
        try:
            self.conn.execute(sql, params)
        except sqlite3.Error as e:
            raise ServiceError(f"history database {self.path}: write failed: {e}") from e

    def close(self) -> None:
        """Flush and close. A failed final flush drops (and counts) the rows, then closes."""
        try:
            if self.pending:
                try:
                    self.flush()
                except ServiceError:
                    if self.pending:
                        self.flush()
        finally:
            self.conn.close()

    # ---- reading

    def query(self, sql: str, params: Sequence[Any] = ()) -> list[dict[str, Any]]:
        cur = self.conn.execute(sql, tuple(params))
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row)) for row in cur.fetchall()]

    def flights(self) -> list[dict[str, Any]]:
        """Every flight with its row counts, oldest first."""
        return self.query(
            "SELECT f.*, "
            "(SELECT COUNT(*) FROM telemetry WHERE flight_id = f.id) AS samples, "
            "(SELECT COUNT(*) FROM states WHERE flight_id = f.id) AS state_rows, "
            "(SELECT COUNT(*) FROM predictions WHERE flight_id = f.id) AS prediction_rows, "
            "(SELECT COUNT(*) FROM alerts WHERE flight_id = f.id) AS alerts "
            "FROM flights f ORDER BY f.id")

    def flight(self, flight_id: int) -> dict[str, Any]:
        """One flight row; ``InputError`` when there is none with that id."""
        rows = self.query("SELECT * FROM flights WHERE id = ?", (int(flight_id),))
        if not rows:
            raise InputError(f"{self.path}: no flight {flight_id}")
        return rows[0]

    def rows(self, table: str, flight_id: int | None = None,
             columns: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """Rows of ``table`` (of one flight, or all) as dicts, in time order."""
        sql, params = self._select(table, flight_id, columns)
        return self.query(sql, params)

    def arrays(self, table: str, flight_id: int | None = None,
               columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Columns of ``table`` as numpy arrays (NULL → NaN in numeric columns; text
        columns as object arrays), in time order."""
        sql, params = self._select(table, flight_id, columns)
        cur = self.conn.execute(sql, params)
        names = [d[0] for d in cur.description]
        data = cur.fetchall()
        out: dict[str, np.ndarray] = {}
        for i, name in enumerate(names):
            values = [row[i] for row in data]
            if all(v is None or isinstance(v, (int, float)) for v in values):
                out[name] = np.array([np.nan if v is None else v for v in values], dtype=float)
            else:
                out[name] = np.array(values, dtype=object)
        return out

    def summary(self, flight_id: int) -> dict[str, int]:
        return {r["reason"]: r["count"] for r in self.query(
            "SELECT reason, count FROM preprocess_summary WHERE flight_id = ? ORDER BY reason",
            (int(flight_id),))}

    def alerts(self, flight_id: int | None = None) -> list[dict[str, Any]]:
        return self.rows("alerts", flight_id)

    def _select(self, table: str, flight_id: int | None,
                columns: Sequence[str] | None) -> tuple[str, tuple]:
        if table not in TABLES:
            raise ValueError(f"unknown table {table!r} (choices: {', '.join(TABLES)})")
        known = {r[1] for r in self.conn.execute(f"PRAGMA table_info({table})")}
        cols = list(columns) if columns else None
        if cols:
            unknown = [c for c in cols if c not in known]
            if unknown:
                raise ValueError(f"unknown column(s) {unknown} in {table}")
        sql = f"SELECT {', '.join(cols) if cols else '*'} FROM {table}"
        params: tuple = ()
        key = "id" if table == "flights" else "flight_id"
        if flight_id is not None:
            sql += f" WHERE {key} = ?"
            params = (int(flight_id),)
        order = "t, rowid" if "t" in known else ("id" if table == "flights" else "rowid")
        if table == "predictions":
            order = "t, horizon_s, rowid"
        return sql + f" ORDER BY {order}", params


# --------------------------------------------------------------------------- the writer

LOG_EVERY_S = 10.0
#: How often the parent hands what was queued to the writer process (a call with a Future
#: goes at once).
SEND_INTERVAL_S = 0.02
#: How often the writer process tells what it has applied (``pending``) besides after
#: each flush; and the end.
REPORT_EVERY_S = 0.2


class _Ref:
    """Stands, in a call sent to the writer process, for the result of an earlier call
    (the Future of an ``open_flight``)."""

    __slots__ = ("seq",)

    def __init__(self, seq: int):
        self.seq = seq


class StoreWriter:
    """The service's history writer: a child process that owns the ``HistoryStore``.

    ``call("add_telemetry", flight_id, sample)`` never blocks: it appends the call to a
    deque, or refuses it (counted in ``dropped``) when ``max_pending`` calls are queued and
    not yet applied. A sender thread hands the queue to the child every
    ``SEND_INTERVAL_S`` over a pipe; the child applies the calls in order, flushes each
    ``batch_size`` rows and at least every ``flush_interval_s``, and reports back (the
    results of Futures, rows written and dropped, failures). A failed write is counted in
    ``errors``, logged as one line (at most one per ``LOG_EVERY_S``) and described in
    ``last_error``, and the service goes on.

    Why a process and not a thread: a writer thread shares the interpreter lock with the
    event loop, and every hand-over between them costs both sides (the README's "Speed
    and scale" has the figures).

    The pipes carry ``monitor.pipe`` frames. The child ignores SIGINT and SIGTERM (the
    service's shutdown flushes through it); when the service dies, even by SIGKILL, it
    writes what it had received and exits.
    """

    def __init__(self, path: str, batch_size: int = 500, flush_interval_s: float = 0.5,
                 max_pending: int = 200_000, busy_timeout_s: float = 5.0, max_size_mb: float = 0.0):
        self.path = str(path)
        self.busy_timeout_s = busy_timeout_s
        self.max_size_mb = max_size_mb
        self.batch_size = batch_size
        self.flush_interval_s = flush_interval_s
        self.max_pending = max_pending
        self.refused = 0  # calls not queued (too many pending, or writer not running)
        self.errors = 0
        self.last_error = ""
        self.written = 0  # rows the writer process has written
        self._store_dropped = 0  # rows it gave up after a failed write and its retry
        self._queue: collections.deque = collections.deque()
        self._seq = itertools.count(1)
        self._last_seq = 0
        self._applied = 0  # the newest call the child has applied (calls run in order)
        self._futures: dict[int, concurrent.futures.Future] = {}
        self._proc: subprocess.Popen | None = None
        self._sender: threading.Thread | None = None
        self._reader: threading.Thread | None = None
        self._wake = threading.Event()
        self._opened = threading.Event()
        self._open_error: BaseException | None = None
        self._running = False
        self._stopping = False
        self._last_log = -math.inf

    # ---- lifecycle

    def start(self) -> None:
        """Start the writer process; raises the open error (``InputError``) here, at once."""
        if self._proc is not None:
            return
        options = (self.path, self.batch_size, self.flush_interval_s, self.busy_timeout_s,
                   self.max_size_mb)
        self._proc = spawn("monitor.store._writer_main")
        write_frame(self._proc.stdin.fileno(), options)
        self._reader = threading.Thread(target=self._read, name="uavmon-store-reader", daemon=True)
        self._reader.start()
        self._opened.wait()
        if self._open_error is not None:
            self._reader.join()
            self._close_process(0.0)
            raise self._open_error
        self._running = True
        self._sender = threading.Thread(target=self._send, name="uavmon-store", daemon=True)
        self._sender.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Hand over and flush everything queued, and wait for the writer process to end
        (the SIGTERM path)."""
        if self._proc is None:
            return
        deadline = time.monotonic() + timeout
        self._stopping = True
        self._wake.set()
        if self._sender is not None:
            self._sender.join(max(0.0, deadline - time.monotonic()))
        if self._reader is not None:
            self._reader.join(max(0.0, deadline - time.monotonic()))
            if self._reader.is_alive():
                log.warning("history writer did not finish within %.1f s", timeout)
        self._close_process(max(0.0, deadline - time.monotonic()))
        self._running = False

    def _close_process(self, timeout: float) -> None:
        proc, self._proc = self._proc, None
        close(proc, timeout)

    @property
    def dropped(self) -> int:
        """Calls refused (too many pending / not running) plus rows given up after a
        failed write and its retry."""
        return self.refused + self._store_dropped

    @property
    def pid(self) -> int | None:
        """The writer process's id while it runs."""
        return self._proc.pid if self._proc is not None else None

    @property
    def pending(self) -> int:
        """Calls queued and not yet applied by the writer process."""
        return max(0, self._last_seq - self._applied)

    # ---- calls

    def call(self, method: str, *args: Any) -> None:
        """Enqueue ``HistoryStore.<method>(*args)``; never blocks."""
        self._put(method, args, None)

    def add_update(self, flight_id: int, sample: TelemetrySample, state: StateEstimate,
                   prediction: Prediction | None, horizons: Sequence[float] | None = None) -> None:
        """``HistoryStore.add_update`` as one queued call; when refused it counts as the
        two or three calls (telemetry, state, prediction) it stands for."""
        self._put("add_update_rows", (flight_id, *update_rows(sample, state, prediction, horizons)),
                  None, weight=2 if prediction is None else 3)

    def open_flight(self, vehicle_id: int, source: str, started_t: float,
                    **kwargs: Any) -> concurrent.futures.Future:
        """A Future of the new flight's id (``asyncio.wrap_future`` to await it). Calls
        queued after it may pass the Future itself as their flight id: the writer runs
        them in order, so nobody has to wait for the id."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._put("open_flight", (vehicle_id, source, started_t), future, kwargs)
        return future

    def sync(self) -> concurrent.futures.Future:
        """A Future resolved (with the rows written) once everything queued before it
        is flushed."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._put("flush", (), future)
        return future

    def _put(self, method: str, args: tuple, future: concurrent.futures.Future | None,
             kwargs: dict | None = None, weight: int = 1) -> None:
        if self._stopping or not self._running:
            refusal = "history writer is not running"
        elif self._last_seq - self._applied >= self.max_pending:
            refusal = "history writer queue full"
        else:
            seq = self._last_seq = next(self._seq)
            if future is not None:
                future.uavmon_seq = seq  # type: ignore[attr-defined]  # for _Ref
                self._futures[seq] = future
            self._queue.append((seq, method, args, kwargs, future is not None))
            if future is not None:
                self._wake.set()  # a Future's call goes at once
            return
        self.refused += weight
        if future is not None:
            future.set_exception(ServiceError(refusal))

    # ---- the parent's threads

    def _send(self) -> None:
        fd = self._proc.stdin.fileno()
        queued = self._queue
        while True:
            self._wake.wait(SEND_INTERVAL_S)
            self._wake.clear()
            stopping = self._stopping
            batch = []
            for _ in range(len(queued)):
                seq, method, args, kwargs, reply = queued.popleft()
                if any(isinstance(a, concurrent.futures.Future) for a in args):
                    args = tuple(_Ref(a.uavmon_seq) if isinstance(a, concurrent.futures.Future) else a
                                 for a in args)
                batch.append((seq, method, args, kwargs, reply))
            try:
                if batch:
                    write_frame(fd, batch)
                if stopping and not queued:
                    write_frame(fd, None)  # the end: flush and exit
                    return
            except OSError as e:  # the writer process is gone; the reader says so
                self.refused += len(batch) + len(queued)
                queued.clear()
                self._running = False
                log.debug("history writer pipe: %s", e)
                return

    def _read(self) -> None:
        fd = self._proc.stdout.fileno()
        ended = False
        while True:
            try:
                msg = read_frame(fd)
            except (OSError, EOFError, pickle.UnpicklingError):
                msg = None
            if msg is None:
                break
            kind = msg[0]
            if kind == "applied":
                self._applied, self.written, self._store_dropped = msg[1:4]
            elif kind == "result":
                _, seq, ok, value = msg
                future = self._futures.pop(seq, None)
                if future is not None:
                    if ok:
                        future.set_result(value)
                    else:
                        future.set_exception(_error(*value))
            elif kind == "error":
                self._failed(msg[1])
            elif kind == "warning":
                log.warning("%s", msg[1])
            elif kind == "opened":
                self._opened.set()
            elif kind == "open_error":
                self._open_error = _error(*msg[1])
                self._opened.set()
            elif kind == "ended":
                ended = True
        self._running = False
        if not ended and not self._opened.is_set():
            self._open_error = ServiceError(f"history database {self.path}: the writer process did not start")
        elif not ended:
            self._failed(f"the writer process of {self.path} ended unexpectedly")
        self._opened.set()
        for future in self._futures.values():
            if not future.done():
                future.set_exception(ServiceError("history writer ended"))
        self._futures.clear()

    def _failed(self, message: str) -> None:
        self.errors += 1
        self.last_error = message
        now = time.monotonic()
        # One line per failure, but at most one per LOG_EVERY_S while a disk stays full.
        if now - self._last_log >= LOG_EVERY_S:
            self._last_log = now
            log.error("history writer (%d errors): %s", self.errors, message)


def _error(kind: str, message: str) -> Exception:
    """The writer process's exception, as the project's error class of that name."""
    return InputError(message) if kind == "InputError" else ServiceError(message)


def _writer_main() -> None:
    """The writer process (``StoreWriter``): frames of calls on stdin, reports on stdout."""
    import select

    inp, out = child_streams()

    def tell(msg: tuple) -> None:
        try:
            write_frame(out, msg)
        except OSError:  # the service is gone: write what was received all the same
            pass

    path, batch_size, flush_interval_s, busy_timeout_s, max_size_mb = read_frame(inp)
    try:
        store = HistoryStore(path, batch_size, busy_timeout_s=busy_timeout_s, max_size_mb=max_size_mb)
    except Exception as e:  # noqa: BLE001 - reported to start()
        tell(("open_error", (type(e).__name__, str(e))))
        return
    tell(("opened",))

    results: dict[int, Any] = {}  # seq → result of a call a later call may refer to
    applied = 0
    last_flush = time.monotonic()

    def guarded(fn: Callable[[], Any]) -> None:
        try:
            fn()
        except Exception as e:  # noqa: BLE001
            tell(("error", str(e)))

    reported = [0.0, 0]  # when, and what was applied then

    def report(now: bool = True) -> None:
        """What was applied and written; at most every ``REPORT_EVERY_S`` unless ``now``."""
        t = time.monotonic()
        if now or t - reported[0] >= REPORT_EVERY_S:
            reported[:] = [t, applied]
            tell(("applied", applied, store.written, store.dropped))

    try:
        while True:
            now = time.monotonic()
            waits = [REPORT_EVERY_S - (now - reported[0])] if reported[1] != applied else []
            if store.pending:
                waits.append(flush_interval_s - (now - last_flush))
            if select.select([inp], [], [], max(0.0, min(waits)) if waits else None)[0]:
                batch = read_frame(inp)
                if batch is None:  # the end, or the service is gone
                    break
                for seq, method, args, kwargs, reply in batch:
                    before = store.dropped
                    try:
                        if any(type(a) is _Ref for a in args):
                            args = tuple(_resolve(results, a) if type(a) is _Ref else a for a in args)
                        value = getattr(store, method)(*args, **(kwargs or {}))
                    except Exception as e:  # noqa: BLE001 - a failed write never stops the writer
                        tell(("error", str(e)))
                        if reply:
                            results[seq] = e
                            tell(("result", seq, False, (type(e).__name__, str(e))))
                    else:
                        if reply:
                            results[seq] = value
                            tell(("result", seq, True, value))
                    if store.dropped != before:
                        tell(("warning", f"history writer dropped {store.dropped - before} "
                                         "rows after a failed retry"))
                    applied = seq
            if store.pending and time.monotonic() - last_flush >= flush_interval_s:
                guarded(store.flush)
                last_flush = time.monotonic()
                report()
            elif not store.pending:
                last_flush = time.monotonic()
            if reported[1] != applied:
                report(now=False)  # else soon: the select above waits for it
    finally:
        guarded(store.flush)
        if store.pending:  # the retry of a failed final batch
            guarded(store.flush)
        try:
            store.conn.close()
        except sqlite3.Error:
            pass
        report()
        tell(("ended",))


def _resolve(results: dict[int, Any], ref: _Ref) -> Any:
    value = results.get(ref.seq)
    if isinstance(value, Exception) or value is None:
        raise ServiceError(f"the flight this call names was not opened ({value})")
    return value


def open_existing(path: str) -> HistoryStore:
    """A store over an existing database for reading (``InputError`` if missing/corrupt)."""
    return HistoryStore(path, create=False)
