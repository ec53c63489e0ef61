"""Faults at the service level: a vehicle lost and back; a stalled consumer (bounded queues)."""

from __future__ import annotations

import json
import sqlite3
import time

import pytest

from monitor.sim import SimSpec, send_udp

from .conftest import free_port
from .test_service_e2e import Collector, start_service, stop_service, wait_listening

pytestmark = pytest.mark.integration


def test_vehicle_lost_and_back_continues_its_flight(tmp_path, udp_port):
    zport, db = free_port(2), str(tmp_path / "lost.db")
    proc = start_service(udp_port, zport, db)
    session = wait_listening(proc, zport)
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
