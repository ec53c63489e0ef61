"""The history store: schema and migrations, round trips, batching, WAL, failures."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time

import pytest
from hypothesis import given, settings, HealthCheck
from hypothesis import strategies as st

from monitor.errors import InputError, ServiceError
from monitor.messages import NAN, Alert, Prediction, StateEstimate, TelemetrySample
from monitor.store import (SCHEMA_VERSION, TELEMETRY_COLUMNS, HistoryStore, StoreWriter,
                           migrate, schema_version)

T0 = 1_700_000_000.0


@pytest.fixture
def db_path(tmp_path):
    return str(tmp_path / "history.db")


@pytest.fixture
def fresh_store(db_path):
    store = HistoryStore(db_path)
    yield store
    store.close()


def sample(t: float, vehicle: int = 1, **kw) -> TelemetrySample:
    fields = dict(vehicle_id=vehicle, t_s=t, lat_deg=47.4, lon_deg=8.5, alt_m=500.0,
                  vn_m_s=1.0, ve_m_s=2.0, vd_m_s=-0.5, roll_rad=0.1, pitch_rad=0.05,
                  yaw_rad=1.0, press_hpa=955.0)
    fields.update(kw)
    return TelemetrySample(**fields)


def prediction(t: float, horizons=(1.0, 2.0, 3.0, 5.0)) -> Prediction:
    n = len(horizons)
    return Prediction(vehicle_id=1, t_s=t, model="constant_velocity", state="level",
                      horizons_s=tuple(horizons), lat_deg=(47.4,) * n, lon_deg=(8.5,) * n,
                      alt_m=tuple(500.0 + h for h in horizons),
                      radii_m=tuple(2.0 * h for h in horizons))


def alert(level: str, t: float, alert_id: str = "1:fence-a:1") -> Alert:
    return Alert(id=alert_id, vehicle_id=1, t_s=t, level=level, fence="fence-a",
                 time_to_breach_s=4.0, distance_m=12.0, lat_deg=47.4, lon_deg=8.5,
                 alt_m=500.0, message=f"{level} fence-a", breach_count=0, breach_type=3)


def count(path: str, table: str) -> int:
    conn = sqlite3.connect(path)
    try:
        return conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
    finally:
        conn.close()


# ------------------------------------------------------------------ schema and migrations

def test_new_database_is_wal_and_at_latest_version(fresh_store, db_path):
    assert fresh_store.version == SCHEMA_VERSION
    mode = fresh_store.conn.execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"
    tables = set(fresh_store.db.table_names())
    assert {"schema_migrations", "flights", "telemetry", "states", "predictions", "alerts",
            "preprocess_summary"} <= tables
    for table in ("telemetry", "states", "predictions", "alerts"):
        indexes = fresh_store.db[table].indexes
        assert any(ix.columns == ["flight_id", "t"] for ix in indexes), table


def test_migrations_are_idempotent(db_path):
    HistoryStore(db_path).close()
    HistoryStore(db_path).close()
    conn = sqlite3.connect(db_path)
    rows = conn.execute("SELECT version FROM schema_migrations ORDER BY version").fetchall()
    assert [r[0] for r in rows] == list(range(1, SCHEMA_VERSION + 1))
    assert migrate(conn, db_path) == SCHEMA_VERSION  # nothing left to do
    conn.close()


def test_an_older_database_is_upgraded_keeping_its_rows(db_path):
    conn = sqlite3.connect(db_path, isolation_level=None)
    assert migrate(conn, db_path, upto=1) == 1
    conn.execute("INSERT INTO flights (vehicle_id, source, started_t) VALUES (3, 'old', 1.0)")
    conn.execute("INSERT INTO telemetry (flight_id, vehicle_id, t, lat, lon, alt_m) "
                 "VALUES (1, 3, 1.0, 47.0, 8.0, 400.0)")
    conn.close()
    with HistoryStore(db_path) as store:
        assert store.version == SCHEMA_VERSION
        assert store.flights()[0]["source"] == "old"
        row = store.rows("telemetry", 1)[0]
        assert row["alt_m"] == 400.0 and row["time_boot_s"] is None
        assert store.summary(1) == {}


def test_a_newer_database_is_refused_with_one_line(db_path):
    HistoryStore(db_path).close()
    conn = sqlite3.connect(db_path)
    conn.execute("INSERT INTO schema_migrations VALUES (99, 'future', 0)")
    conn.commit()
    conn.close()
    with pytest.raises(InputError, match="schema version 99 is newer") as info:
        HistoryStore(db_path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("content", [b"hello, not a database\n" * 20, b"\x00" * 4096],
                         ids=["text", "zeros"])
def test_a_file_that_is_not_sqlite_is_refused(tmp_path, content):
    path = tmp_path / "not.db"
    path.write_bytes(content)
    with pytest.raises(InputError, match="not a SQLite database"):
        HistoryStore(str(path))


def test_a_missing_database_is_refused_for_reading(tmp_path):
    with pytest.raises(InputError, match="no such database"):
        HistoryStore(str(tmp_path / "missing.db"), create=False)


# ------------------------------------------------------------------ round trips

def test_round_trip_of_every_table(fresh_store):
    store = fresh_store
    flight = store.open_flight(1, "tlog", T0, vehicle_type="quadrotor", log_path="a.tlog")
    for i in range(5):
        store.add_telemetry(flight, sample(T0 + i, gyro_x_rad_s=0.01 * i, time_boot_s=10.0 + i))
        store.add_state(flight, StateEstimate(1, T0 + i, "level", 0.8))
    store.add_prediction(flight, prediction(T0 + 4), horizons=(1.0, 3.0, 5.0))
    store.add_alert(alert("warning", T0 + 4), flight)
    store.set_summary(flight, {"no_fix": 3, "repaired_gap": 2})
    store.end_flight(flight, T0 + 4)
    assert store.pending == 0

    [f] = store.flights()
    assert (f["vehicle_id"], f["source"], f["started_t"], f["ended_t"]) == (1, "tlog", T0, T0 + 4)
    assert (f["vehicle_type"], f["log_path"], f["samples"], f["state_rows"]) == (
        "quadrotor", "a.tlog", 5, 5)
    tel = store.rows("telemetry", flight)
    assert [r["t"] for r in tel] == [T0 + i for i in range(5)]
    assert tel[2]["vn_m_s"] == 1.0 and tel[2]["press_hpa"] == 955.0
    assert tel[2]["gyro_x_rad_s"] == pytest.approx(0.02) and tel[2]["time_boot_s"] == 12.0
    states = store.rows("states", flight)
    assert {(r["state"], r["confidence"]) for r in states} == {("level", 0.8)}
    preds = store.rows("predictions", flight)
    assert [r["horizon_s"] for r in preds] == [1.0, 3.0, 5.0]
    assert [r["alt_m"] for r in preds] == [501.0, 503.0, 505.0]
    assert [r["radius_m"] for r in preds] == [2.0, 6.0, 10.0]
    assert preds[0]["model"] == "constant_velocity" and preds[0]["probability"] == 0.95
    [a] = store.alerts(flight)
    assert (a["level"], a["fence"], a["distance_m"], a["breach_type"]) == (
        "warning", "fence-a", 12.0, 3)
    assert a["cleared_t"] is None
    assert store.summary(flight) == {"no_fix": 3, "repaired_gap": 2}
    arrays = store.arrays("telemetry", flight, ["t", "alt_m", "yaw_rad"])
    assert arrays["t"].dtype == float and arrays["alt_m"].tolist() == [500.0] * 5


def test_predictions_keep_only_the_requested_horizons(fresh_store):
    flight = fresh_store.open_flight(1, "live", T0)
    fresh_store.add_prediction(flight, prediction(T0, horizons=(0.5, 1.0 + 1e-9, 2.5, 5.0)),
                               horizons=(1.0, 3.0, 5.0))
    fresh_store.add_prediction(flight, prediction(T0 + 1, horizons=(1.0, 2.0)))  # all
    fresh_store.flush()
    rows = fresh_store.rows("predictions", flight)
    assert [(r["t"] - T0, r["horizon_s"]) for r in rows] == [
        (0, pytest.approx(1.0)), (0, 5.0), (1, 1.0), (1, 2.0)]


def test_a_clear_keeps_the_level_and_stamps_cleared_t(fresh_store):
    flight = fresh_store.open_flight(1, "live", T0)
    fresh_store.add_alert(alert("advisory", T0))  # no flight id: the vehicle's latest flight
    fresh_store.add_alert(alert("breach", T0 + 2))
    fresh_store.add_alert(alert("clear", T0 + 5))
    fresh_store.add_alert(alert("clear", T0 + 9, alert_id="never-raised"))
    fresh_store.flush()
    by_id = {a["id"]: a for a in fresh_store.alerts()}
    assert by_id["1:fence-a:1"]["level"] == "breach"
    assert by_id["1:fence-a:1"]["t"] == T0 + 2
    assert by_id["1:fence-a:1"]["cleared_t"] == T0 + 5
    assert by_id["1:fence-a:1"]["flight_id"] == flight
    assert by_id["never-raised"]["level"] == "clear"
    assert by_id["never-raised"]["cleared_t"] == T0 + 9


def test_set_summary_replaces_the_flights_rows(fresh_store):
    flight = fresh_store.open_flight(1, "tlog", T0)
    other = fresh_store.open_flight(2, "tlog", T0)
    fresh_store.set_summary(flight, {"no_fix": 1, "duplicate": 4})
    fresh_store.set_summary(other, {"no_fix": 7})
    fresh_store.set_summary(flight, {"out_of_order": 2})
    assert fresh_store.summary(flight) == {"out_of_order": 2}
    assert fresh_store.summary(other) == {"no_fix": 7}


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(NAN))
#: Database column → TelemetrySample field, for the measured columns.
COLUMN_FIELD = {c: {"lat": "lat_deg", "lon": "lon_deg", "received_t": "received_t_s"}.get(c, c)
                for c in TELEMETRY_COLUMNS[3:]}


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.lists(finite_or_not, min_size=len(COLUMN_FIELD), max_size=len(COLUMN_FIELD)))
def test_nan_and_infinity_are_stored_as_null_and_numbers_round_trip(fresh_store, values):
    s = TelemetrySample(vehicle_id=1, t_s=T0, **dict(zip(COLUMN_FIELD.values(), values)))
    fresh_store.conn.execute("DELETE FROM telemetry")
    fresh_store.add_telemetry(1, s)
    fresh_store.flush()
    [row] = fresh_store.rows("telemetry")
    for column, name in COLUMN_FIELD.items():
        value = getattr(s, name)
        assert row[column] == (value if math.isfinite(value) else None), column


# ------------------------------------------------------------------ batching and WAL

def test_flush_writes_every_buffered_row_in_one_transaction(db_path):
    store = HistoryStore(db_path, batch_size=10_000)
    flight = store.open_flight(1, "live", T0)
    statements: list[str] = []
    store.conn.set_trace_callback(statements.append)
    for i in range(300):
        store.add_telemetry(flight, sample(T0 + i))
        store.add_state(flight, StateEstimate(1, T0 + i, "climb", 0.7))
        store.add_prediction(flight, prediction(T0 + i), horizons=(1.0, 3.0, 5.0))
    store.add_alert(alert("warning", T0))
    assert statements == []  # nothing reaches SQLite before the flush
    assert store.pending == 300 * 5 + 1
    assert count(db_path, "telemetry") == 0
    assert store.flush() == 1501
    begins = [s for s in statements if s.startswith("BEGIN")]
    commits = [s for s in statements if s.startswith("COMMIT")]
    assert len(begins) == 1 and len(commits) == 1
    assert count(db_path, "predictions") == 900
    store.close()


def test_buffers_flush_by_themselves_at_batch_size(fresh_store, db_path):
    store = HistoryStore(db_path, batch_size=50)
    flight = store.open_flight(1, "live", T0)
    for i in range(120):
        store.add_telemetry(flight, sample(T0 + i))
    assert count(db_path, "telemetry") == 100
    assert store.pending == 20
    store.close()
    assert count(db_path, "telemetry") == 120


def test_a_long_reader_does_not_block_the_writer(db_path):
    store = HistoryStore(db_path, batch_size=100)
    flight = store.open_flight(1, "live", T0)
    store.add_telemetry(flight, sample(T0))
    store.flush()
    reader = sqlite3.connect(db_path, isolation_level=None)
    reader.execute("BEGIN")
    assert reader.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 1
    started = time.monotonic()
    for i in range(1, 1001):
        store.add_telemetry(flight, sample(T0 + i))
    store.flush()
    assert time.monotonic() - started < 4.0  # no waiting on the reader's lock
    # The reader's snapshot is unchanged until it ends its transaction.
    assert reader.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 1
    reader.execute("COMMIT")
    assert reader.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 1001
    reader.close()
    store.close()


# ------------------------------------------------------------------ failures

def _fill_up(store: HistoryStore) -> None:
    pages = store.conn.execute("PRAGMA page_count").fetchone()[0]
    store.conn.execute(f"PRAGMA max_page_count = {pages + 2}")


def test_disk_full_keeps_the_batch_for_one_retry_then_drops_it_counted(db_path):
    store = HistoryStore(db_path, batch_size=100_000)
    flight = store.open_flight(1, "live", T0)
    _fill_up(store)
    for i in range(3000):
        store.add_telemetry(flight, sample(T0 + i))
    with pytest.raises(ServiceError, match="full"):
        store.flush()
    assert store.pending == 3000 and store.dropped == 0
    with pytest.raises(ServiceError, match="full"):
        store.flush()
    assert store.pending == 0 and store.dropped == 3000
    assert store.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    store.close()


def test_the_writer_survives_a_full_disk(db_path, caplog):
    writer = StoreWriter(db_path, batch_size=200, flush_interval_s=0.05)
    writer.start()
    flight = writer.open_flight(1, "live", T0).result(5)
    writer.call("_execute", "PRAGMA max_page_count = 1")  # smaller than the file: full
    for i in range(2000):
        writer.call("add_telemetry", flight, sample(T0 + i))
    writer.stop()
    assert writer.errors >= 1 and "full" in writer.last_error
    assert writer.dropped > 0
    assert any("history writer" in r.getMessage() for r in caplog.records)
    conn = sqlite3.connect(db_path)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()


def test_calls_may_name_a_flight_by_the_future_of_its_id(db_path):
    """The service never waits on the event loop for a new flight's id."""
    writer = StoreWriter(db_path, batch_size=10, flush_interval_s=0.05)
    writer.start()
    future = writer.open_flight(7, "live", T0)
    for i in range(5):
        writer.add_update(future, sample(T0 + i, vehicle=7), StateEstimate(7, T0 + i, "level", 0.9),
                          prediction(T0 + i))
    writer.call("add_alert", alert("warning", T0 + 4, "7:fence-a:1"), future)
    writer.stop()
    conn = sqlite3.connect(db_path)
    fid = future.result(0)
    assert conn.execute("SELECT count(*) FROM telemetry WHERE flight_id = ?", (fid,)).fetchone()[0] == 5
    assert conn.execute("SELECT count(*) FROM alerts WHERE flight_id = ?", (fid,)).fetchone()[0] == 1
    conn.close()


def test_the_writer_stores_an_update_as_the_store_itself_does(tmp_path):
    """The service's writer sends an update's rows, not its messages: the rows must be the
    ones ``HistoryStore.add_update`` makes (NaN as NULL, no prediction, stored horizons)."""
    updates = [(sample(T0 + i, roll_rad=NAN if i == 1 else 0.1), StateEstimate(1, T0 + i, "turn", 0.7),
                None if i == 2 else prediction(T0 + i)) for i in range(4)]
    direct = HistoryStore(str(tmp_path / "direct.db"))
    fid = direct.open_flight(1, "live", T0)
    for s, e, p in updates:
        direct.add_update(fid, s, e, p, (1.0, 3.0))
    direct.close()
    writer = StoreWriter(str(tmp_path / "writer.db"), batch_size=10, flush_interval_s=0.05)
    writer.start()
    future = writer.open_flight(1, "live", T0)
    for s, e, p in updates:
        writer.add_update(future, s, e, p, (1.0, 3.0))
    writer.stop()
    tables = {}
    for name in ("direct", "writer"):
        conn = sqlite3.connect(tmp_path / f"{name}.db")
        tables[name] = [conn.execute(f"SELECT * FROM {t} ORDER BY rowid").fetchall()
                        for t in ("telemetry", "states", "predictions")]
        conn.close()
    assert tables["writer"] == tables["direct"]
    assert [len(rows) for rows in tables["direct"]] == [4, 4, 6]


def test_a_locked_database_is_counted_and_writing_resumes(db_path):
    HistoryStore(db_path).close()
    writer = StoreWriter(db_path, batch_size=10, flush_interval_s=0.05, busy_timeout_s=0.1)
    writer.start()
    flight = writer.open_flight(1, "live", T0).result(5)
    blocker = sqlite3.connect(db_path, isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")
    for i in range(10):
        writer.call("add_telemetry", flight, sample(T0 + i))
    with pytest.raises(ServiceError):
        writer.sync().result(5)
    assert writer.errors >= 1 and "locked" in writer.last_error
    blocker.execute("COMMIT")
    blocker.close()
    for i in range(10, 20):
        writer.call("add_telemetry", flight, sample(T0 + i))
    writer.stop()
    assert count(db_path, "telemetry") >= 10  # the rows after the lock went, at least


def test_writer_stop_flushes_everything(db_path):
    writer = StoreWriter(db_path, batch_size=500, flush_interval_s=10.0)
    writer.start()
    flight = writer.open_flight(4, "live", T0).result(5)
    for i in range(1234):
        writer.call("add_telemetry", flight, sample(T0 + i, vehicle=4))
        writer.call("add_state", flight, StateEstimate(4, T0 + i, "turn", 0.5))
    writer.call("end_flight", flight, T0 + 1233)
    writer.stop()
    assert writer.errors == 0 and writer.dropped == 0
    assert count(db_path, "telemetry") == 1234 and count(db_path, "states") == 1234
    with HistoryStore(db_path, create=False) as store:
        assert store.flight(flight)["ended_t"] == T0 + 1233


def test_writer_drops_calls_past_max_pending_counted(db_path):
    HistoryStore(db_path).close()
    writer = StoreWriter(db_path, max_pending=10, busy_timeout_s=1.0)
    writer.start()
    blocker = sqlite3.connect(db_path, isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")
    writer.open_flight(1, "live", T0)  # the thread now waits on the lock
    time.sleep(0.1)
    started = time.monotonic()
    for i in range(100):
        writer.call("add_telemetry", 1, sample(T0 + i))
    assert time.monotonic() - started < 0.5  # call() never blocks
    blocker.execute("COMMIT")
    blocker.close()
    writer.stop()
    assert writer.dropped >= 89


def test_writer_start_reports_a_bad_file_at_once(tmp_path):
    path = tmp_path / "bad.db"
    path.write_text("not sqlite\n" * 100)
    writer = StoreWriter(str(path))
    with pytest.raises(InputError, match="not a SQLite database"):
        writer.start()


def test_writer_calls_from_many_threads(db_path):
    writer = StoreWriter(db_path, batch_size=100, flush_interval_s=0.05)
    writer.start()
    flight = writer.open_flight(1, "live", T0).result(5)

    def feed(offset: int) -> None:
        for i in range(500):
            writer.call("add_telemetry", flight, sample(T0 + offset + i))

    threads = [threading.Thread(target=feed, args=(k * 1000,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    writer.stop()
    assert count(db_path, "telemetry") == 2000


WRITER_SCRIPT = textwrap.dedent("""
    import sys
    from monitor.messages import TelemetrySample
    from monitor.store import HistoryStore
    store = HistoryStore(sys.argv[1], batch_size=200)
    flight = store.open_flight(1, "live", 0.0)
    i = 0
    while True:
        for _ in range(200):
            store.add_telemetry(flight, TelemetrySample(1, float(i), 47.0, 8.0, 500.0))
            i += 1
        # the 200th row flushed the batch by itself
        print(i, flush=True)
""")


def _start_script(tmp_path, text: str, db_path: str) -> subprocess.Popen:
    script = tmp_path / "script.py"
    script.write_text(text)
    return subprocess.Popen([sys.executable, str(script), db_path], stdout=subprocess.PIPE,
                            text=True, cwd=os.getcwd())


def test_integrity_after_the_writer_process_is_killed_mid_batch(db_path, tmp_path):
    proc = _start_script(tmp_path, WRITER_SCRIPT, db_path)
    try:
        reported = 0
        while reported < 4000:
            line = proc.stdout.readline()
            assert line, "writer process ended early"
            reported = int(line)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()
    conn = sqlite3.connect(db_path)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    rows = conn.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0]
    conn.close()
    assert rows >= reported  # every reported batch survived
    assert rows % 200 == 0  # batches are all or nothing


def test_schema_version_of_an_empty_database(tmp_path):
    conn = sqlite3.connect(str(tmp_path / "empty.db"))
    assert schema_version(conn) == 0
    conn.close()


def test_the_writer_process_ignores_interrupts_and_stop_flushes(db_path):
    """Ctrl-C and systemd's SIGTERM reach the whole process group; the writer must outlast
    them so that the service's own shutdown can flush through it."""
    writer = StoreWriter(db_path, batch_size=500, flush_interval_s=10.0)
    writer.start()
    flight = writer.open_flight(1, "live", T0).result(5)
    os.kill(writer.pid, signal.SIGINT)
    os.kill(writer.pid, signal.SIGTERM)
    for i in range(300):
        writer.call("add_telemetry", flight, sample(T0 + i))
    writer.stop()
    assert writer.errors == 0 and writer.dropped == 0
    assert count(db_path, "telemetry") == 300


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan is reaped by whoever adopted it, maybe never)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


ORPHAN_SCRIPT = textwrap.dedent("""
    import sys, time
    from monitor.messages import TelemetrySample
    from monitor.store import StoreWriter
    writer = StoreWriter(sys.argv[1], batch_size=5000, flush_interval_s=60.0)
    writer.start()
    flight = writer.open_flight(1, "live", 0.0).result(5)
    for i in range(700):
        writer.call("add_telemetry", flight, TelemetrySample(1, float(i), 47.0, 8.0, 500.0))
    while writer.pending:  # handed over and applied, not yet written (no flush is due)
        time.sleep(0.01)
    print(writer.pid, flush=True)
    time.sleep(60)
""")


def test_a_killed_service_s_writer_writes_what_it_had_and_exits(db_path, tmp_path):
    proc = _start_script(tmp_path, ORPHAN_SCRIPT, db_path)
    try:
        child = int(proc.stdout.readline())
        assert count(db_path, "telemetry") == 0
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()
    deadline = time.monotonic() + 10
    while _running(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(child), "the writer process outlived the service"
    assert count(db_path, "telemetry") == 700
