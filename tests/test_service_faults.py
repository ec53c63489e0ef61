"""Faults at the service level: a vehicle lost and back; a stalled consumer (bounded queues)."""

from __future__ import annotations

import json
import os
import sqlite3
import time

import pytest

from monitor.sim import SimSpec, send_udp

from .conftest import free_port
from .test_service_e2e import Collector, start_service, start_watched, stop_service

pytestmark = pytest.mark.integration


def test_vehicle_lost_and_back_continues_its_flight(tmp_path, udp_port):
    db = str(tmp_path / "lost.db")
    proc, session = start_service(udp_port, db)
    status, preds = Collector(), Collector()
    subs = [session.declare_subscriber("uavmon/vehicle/*/status", status),
            session.declare_subscriber("uavmon/vehicle/*/prediction", preds)]
    time.sleep(0.5)
    outage_start, outage_len = 8.0, 5.0
    t_start = time.time()
    send_udp(SimSpec(vehicles=2, seed=9, duration_s=20.0, outage=(outage_start, outage_len)),
             "127.0.0.1", udp_port, speed=1.0)
    latest = list(session.get("uavmon/vehicle/1/latest", timeout=5.0))
    code, _, out = stop_service(proc)
    for s in subs:
        s.undeclare()
    session.close()
    assert code == 0, out

    with status.lock:
        v1 = [(p["status"], recv) for k, p, recv in status.samples if p["vehicle_id"] == 1]
    lost_at = next(recv for st, recv in v1 if st == "lost")
    silent_from = t_start + outage_start
    # Marked lost within the heartbeat timeout (3 s) plus one watchdog tick.
    assert silent_from < lost_at < silent_from + 3.0 + 1.5, lost_at - silent_from
    back = [recv for st, recv in v1 if st == "online" and recv > lost_at]
    assert back and back[0] < silent_from + outage_len + 2.0

    with preds.lock:
        v1_preds = [recv for k, p, recv in preds.samples if p["vehicle_id"] == 1]
    assert not [r for r in v1_preds if lost_at < r < back[0]], "stale prediction while lost"
    assert [r for r in v1_preds if r > back[0]], "no predictions after coming back"
    assert latest and json.loads(bytes(latest[0].ok.payload.to_bytes()))["status"]["status"] == "online"

    con = sqlite3.connect(db)
    flights = con.execute("SELECT vehicle_id, count(*) FROM flights GROUP BY vehicle_id").fetchall()
    assert sorted(flights) == [(1, 1), (2, 1)]  # the same flight continues


def _fly(udp_port: int, seconds: float, vehicles: int = 2, seed: int = 4) -> None:
    send_udp(SimSpec(vehicles=vehicles, seed=seed, duration_s=seconds), "127.0.0.1", udp_port, speed=1.0)


def test_full_database_never_stops_publishing(tmp_path, udp_port):
    db = str(tmp_path / "full.db")
    cfg = tmp_path / "small.toml"
    cfg.write_text("[database]\nmax_size_mb = 0.15\nflush_interval_s = 0.2\n")
    report = tmp_path / "report.json"
    proc, session = start_service(udp_port, db, "--config", str(cfg), "--report", str(report))
    preds = Collector()
    sub = session.declare_subscriber("uavmon/vehicle/*/prediction", preds)
    time.sleep(0.5)
    _fly(udp_port, 12.0)
    code, _, out = stop_service(proc)
    sub.undeclare()
    session.close()
    assert code == 0, out
    figures = json.loads(report.read_text())
    assert figures["store"]["errors"] > 0 or figures["store"]["dropped"] > 0, figures["store"]
    con = sqlite3.connect(db)
    stored = con.execute("SELECT count(*) FROM predictions WHERE horizon_s = 5.0").fetchone()[0]
    published = len(preds.of("prediction"))
    # The database filled up and lost rows; publishing went on for every update regardless.
    assert stored < 0.9 * published and published > 150, (stored, published)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def _ingest_child(proc, timeout_s: float = 10.0):
    """The service's MAVSDK ingest process (it starts after the Zenoh session)."""
    import psutil

    deadline = time.time() + timeout_s
    while True:
        children = [c for c in psutil.Process(proc.pid).children()
                    if "monitor.ingest_process" in " ".join(c.cmdline())]
        if children or time.time() > deadline:
            assert len(children) == 1, children
            return children[0]
        time.sleep(0.1)


def test_sigterm_while_starting_is_a_clean_stop(tmp_path, udp_port):
    """SIGTERM the moment Zenoh listens, while the writer and MAVSDK are still starting:
    the service stops through its shutdown (exit 0), not by the signal's default."""
    db = str(tmp_path / "early.db")
    proc, session = start_service(udp_port, db)
    session.close()
    code, _, out = stop_service(proc)
    assert code == 0, out
    assert sqlite3.connect(db).execute("PRAGMA integrity_check").fetchone() == ("ok",)


def test_sigkill_mid_flight_leaves_a_sound_database(tmp_path, udp_port):
    db = str(tmp_path / "killed.db")
    proc, session = start_service(udp_port, db)
    session.close()
    child = _ingest_child(proc)
    _fly(udp_port, 6.0)
    proc.kill()
    proc.wait(timeout=10)
    child.wait(timeout=10)  # the ingest process ends with its parent, never orphaned
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    rows = con.execute("SELECT count(*) FROM telemetry").fetchone()[0]
    # At most the last batch (flush_interval_s = 0.5 s ≈ 10 updates per vehicle) is lost.
    assert rows >= 2 * 10 * (6.0 - 1.5) - 2 * 10, rows


def test_ingest_process_killed_is_started_again_and_flights_continue(tmp_path, udp_port):
    import signal
    import threading

    proc, session, sub, preds, db, report = start_watched(tmp_path, udp_port, "child")
    time.sleep(0.5)
    sender = threading.Thread(target=_fly, args=(udp_port, 12.0))
    sender.start()
    time.sleep(4.0)
    _ingest_child(proc).send_signal(signal.SIGKILL)
    killed_at = time.time()
    sender.join()
    code, _, out = stop_service(proc)
    sub.undeclare()
    session.close()
    assert code == 0, out
    assert "the MAVLink ingest process ended" in out
    with preds.lock:
        after = {p["vehicle_id"] for _, p, recv in preds.samples if recv > killed_at + 3.0}
    assert after == {1, 2}, "no predictions after the ingest process was started again"
    figures = json.loads(report.read_text())
    assert figures["ingest"]["ingest_process_restarts"] == 1
    con = sqlite3.connect(db)
    flights = con.execute("SELECT vehicle_id, count(*) FROM flights GROUP BY vehicle_id").fetchall()
    assert sorted(flights) == [(1, 1), (2, 1)]  # the same flights continue


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_loop_cpus_pin_the_loop_apart_from_every_helper(tmp_path, udp_port):
    import psutil

    loop, *rest = sorted(os.sched_getaffinity(0))
    cfg = tmp_path / "pin.toml"
    cfg.write_text(f"[service]\nloop_cpus = [{loop}]\nhelper_cpus = [{rest[0]}]\n")
    proc, session = start_service(udp_port, str(tmp_path / "pin.db"), "--config", str(cfg))
    session.close()
    child = _ingest_child(proc)
    _fly(udp_port, 3.0, vehicles=1)  # the pinning is in place by the first status tick

    def cpus(pid: int) -> dict[int, set[int]]:
        return {int(t): os.sched_getaffinity(int(t)) for t in os.listdir(f"/proc/{pid}/task")}

    worker = cpus(proc.pid)
    helpers = psutil.Process(proc.pid).children()
    try:
        assert worker.pop(proc.pid) == {loop}  # the event loop runs on the worker's main thread
        assert worker and all(c == {rest[0]} for c in worker.values()), worker
        assert len(helpers) == 2 and child.pid in {h.pid for h in helpers}  # MAVSDK, writer
        for h in helpers:
            assert all(c == {rest[0]} for c in cpus(h.pid).values()), h.cmdline()
    finally:
        code, _, out = stop_service(proc)
    assert code == 0, out


def test_long_reader_does_not_stall_the_service(tmp_path, udp_port):
    db = str(tmp_path / "read.db")
    proc, session = start_service(udp_port, db)
    preds = Collector()
    sub = session.declare_subscriber("uavmon/vehicle/*/prediction", preds)
    time.sleep(1.0)
    reader = sqlite3.connect(db, isolation_level=None)
    reader.execute("BEGIN")
    reader.execute("SELECT count(*) FROM telemetry").fetchone()  # holds a read snapshot
    _fly(udp_port, 8.0)
    reader.execute("COMMIT")
    code, _, out = stop_service(proc)
    sub.undeclare()
    session.close()
    assert code == 0, out
    published = {(p["vehicle_id"], round(p["t"], 6)) for p in preds.of("prediction")}
    con = sqlite3.connect(db)
    stored = {(v, round(t, 6)) for v, t in con.execute(
        "SELECT vehicle_id, t FROM predictions WHERE horizon_s = 5.0")}
    assert len(published) > 100 and published <= stored


@pytest.mark.parametrize("ingest_process", [True, False], ids=["ingest-child", "ingest-in-worker"])
def test_a_stalled_pipeline_drops_counted_per_vehicle_and_recovers(tmp_path, udp_port, ingest_process):
    import asyncio
    import threading

    import psutil

    from monitor import config as config_mod
    from monitor.run_cli import serve

    cfg = config_mod.replace(
        config_mod.load(None),
        service={"mavlink": (f"udpin://127.0.0.1:{udp_port}",), "queue_size": 16,
                 "ingest_process": ingest_process},
        zenoh={"listen": (f"tcp/127.0.0.1:{free_port(2)}",)},
        database={"path": str(tmp_path / "stall.db")})
    holder: dict = {}
    rss: list[int] = []

    async def scenario():
        task = asyncio.create_task(serve(cfg, None, lambda s: holder.setdefault("s", s)))
        while "s" not in holder or not holder["s"].started.is_set():
            await asyncio.sleep(0.05)
        service = holder["s"]
        sender = threading.Thread(target=_fly, args=(udp_port, 14.0, 3))
        sender.start()
        await asyncio.sleep(4.0)
        rss.append(psutil.Process().memory_info().rss)
        before = service.processed
        time.sleep(3.0)  # a stage that stalls the event loop: MAVSDK keeps delivering
        await asyncio.sleep(4.0)
        rss.append(psutil.Process().memory_info().rss)
        assert service.processed > before + 3 * 10 * 2, "did not recover after the stall"
        await asyncio.to_thread(sender.join)
        service.stop()
        await task
        return service.report()

    report = asyncio.run(scenario())
    drops = {int(vid): counts.get("inbox_dropped", 0) for vid, counts in report["per_vehicle"].items()}
    assert sorted(drops) == [1, 2, 3] and all(n > 0 for n in drops.values()), drops
    assert rss[1] - rss[0] < 40 * 2**20, (rss[1] - rss[0]) / 2**20  # bounded inboxes: no build-up
