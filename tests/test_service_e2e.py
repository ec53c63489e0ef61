"""The whole path with real parts: simulator → UDP → MAVSDK → pipeline → Zenoh + SQLite.

The service runs as a real ``uavmon run`` process; the test is an operator with its own
Zenoh session on loopback.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from pymavlink.dialects.v20 import common as mavlink2

from monitor.sim import SimSpec, send_udp

from .conftest import STARTED, free_port

pytestmark = pytest.mark.integration


def zenoh_client(port: int) -> zenoh.Session:
    zc = zenoh.Config()
    zc.insert_json5("mode", '"client"')
    zc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    zc.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(zc)


class Collector:
    def __init__(self):
        self.lock = threading.Lock()
        self.samples: list[tuple[str, dict, float]] = []

    def __call__(self, sample):
        payload = json.loads(bytes(sample.payload.to_bytes()))
        with self.lock:
            self.samples.append((str(sample.key_expr), payload, time.time()))

    def of(self, suffix: str) -> list[dict]:
        with self.lock:
            return [p for k, p, _ in self.samples if k.endswith("/" + suffix)]


def start_service(udp: int, db: str, *extra: str, timeout: float = 20.0) -> tuple[subprocess.Popen, zenoh.Session]:
    """A ``uavmon run`` listening for Zenoh on a free port, and a client session to it.

    The port is free when picked, not when the service binds it: another socket may take
    it in between, so a service that exits because its port is in use is started again on
    another."""
    for _ in range(3):
        zport = free_port(socket.SOCK_STREAM)
        cmd = [sys.executable, "-m", "monitor.cli", "run", "--mavlink", f"udpin://127.0.0.1:{udp}",
               "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--db", db, *extra]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        STARTED.append(proc)
        deadline = time.time() + timeout
        while time.time() < deadline:
            if proc.poll() is not None:
                out = proc.stdout.read()
                if "Address already in use" in out and f":{zport}" in out:
                    break
                raise AssertionError(f"service exited early:\n{out}")
            try:
                return proc, zenoh_client(zport)
            except Exception:
                time.sleep(0.2)
        else:
            raise AssertionError("service never listened on Zenoh")
    raise AssertionError("service found no free Zenoh port in three tries")


def start_watched(tmp_path, udp_port: int, name: str):
    """A service with a history file ``{name}.db`` and a report, and a Zenoh subscriber
    collecting its predictions: (process, session, subscriber, collector, db, report)."""
    db, report = str(tmp_path / f"{name}.db"), tmp_path / "report.json"
    proc, session = start_service(udp_port, db, "--report", str(report))
    got = Collector()
    sub = session.declare_subscriber("uavmon/vehicle/*/prediction", got)
    return proc, session, sub, got, db, report


def stop_service(proc: subprocess.Popen) -> tuple[int, float, str]:
    t0 = time.time()
    proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, time.time() - t0, out


def test_three_vehicles_end_to_end(tmp_path, udp_port):
    proc, session, sub, got, db, report = start_watched(tmp_path, udp_port, "live")
    status = Collector()
    sub2 = session.declare_subscriber("uavmon/vehicle/*/status", status)
    time.sleep(0.5)
    spec = SimSpec(vehicles=3, seed=11, duration_s=14.0)
    stats = send_udp(spec, "127.0.0.1", udp_port, speed=1.0)

    # Passive: the simulator received not one byte from the service.
    assert stats["bytes_received"] == 0 and stats["packets_received"] == 0

    preds = got.of("prediction")
    by_vehicle = {}
    for p in preds:
        by_vehicle.setdefault(p["vehicle_id"], []).append(p)
    assert sorted(by_vehicle) == [1, 2, 3]
    for vid, ps in by_vehicle.items():
        # Every position update (10 Hz over ~14 s, minus start-up) gave a prediction.
        assert len(ps) > 80, (vid, len(ps))
        p = ps[-1]
        assert p["schema_version"] == 1 and isinstance(p["t"], float)
        assert 5.0 in p["horizons_s"] and len(p["radii_m"]) == len(p["horizons_s"])
        assert len(p["normals_enu"]) == len(p["horizons_s"])

    # ``latest`` answers from another session.
    replies = list(session.get("uavmon/vehicle/2/latest", timeout=5.0))
    assert replies and replies[0].ok is not None
    latest = json.loads(bytes(replies[0].ok.payload.to_bytes()))
    assert latest["vehicle_id"] == 2 and latest["prediction"]["vehicle_id"] == 2
    assert latest["state"]["state"] in ("climb", "level", "circle", "turn", "descent")
    assert any(s["status"] == "online" for s in status.of("status"))

    code, took, out = stop_service(proc)
    sub.undeclare(), sub2.undeclare(), session.close()
    assert code == 0, out
    assert took < 5.0, f"SIGTERM took {took:.1f} s"

    # The same rows are in the database: every published prediction, one row per stored horizon.
    con = sqlite3.connect(db)
    rows = con.execute("SELECT vehicle_id, t, horizon_s FROM predictions").fetchall()
    stored = {(v, round(t, 6)) for v, t, h in rows if h == 5.0}
    published = {(p["vehicle_id"], round(p["t"], 6)) for p in preds}
    assert published <= stored and len(stored - published) <= 3
    assert {h for _, _, h in rows} >= {1.0, 3.0, 5.0}
    for table in ("telemetry", "states"):
        vids = {v for (v,) in con.execute(f"SELECT DISTINCT vehicle_id FROM {table}")}
        assert vids == {1, 2, 3}, table
    assert con.execute("SELECT count(*) FROM flights").fetchone()[0] == 3
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    figures = json.loads(report.read_text())
    assert figures["gc"]["frozen_objects"] > 10_000  # long-lived objects out of the collector's way
    fleet = figures["fleet_factor"]  # one for the three vehicles, learnt from their tracks
    assert fleet["horizons_s"] == p["horizons_s"]
    assert all(1.0 <= f <= 2.0 for row in fleet["by_confidence"].values() for f in row), fleet
    print(f"\nreceipt-to-publish latency p50 {figures['latency_p50_ms']:.2f} ms, "
          f"p99 {figures['latency_p99_ms']:.2f} ms over {figures['processed']} updates; "
          f"SIGTERM to exit {took:.2f} s")


def test_bad_fields_are_rejected_counted_and_service_keeps_serving(tmp_path, udp_port):
    proc, session, sub, got, _db, report = start_watched(tmp_path, udp_port, "bad")
    time.sleep(0.5)
    send_udp(SimSpec(vehicles=2, seed=5, duration_s=8.0, bad_field_rate=0.1), "127.0.0.1", udp_port,
             speed=2.0)
    code, _, out = stop_service(proc)
    sub.undeclare(), session.close()
    assert code == 0, out
    assert {p["vehicle_id"] for p in got.of("prediction")} == {1, 2}
    per_vehicle = json.loads(report.read_text())["per_vehicle"]
    rejected = sum(n for counts in per_vehicle.values() for k, n in counts.items()
                   if k in ("non_finite", "out_of_range", "bad_field"))
    assert rejected > 0, per_vehicle


def test_vehicle_without_global_position_is_read_from_its_local_one(tmp_path, udp_port):
    """An indoor vehicle (motion capture: LOCAL_POSITION_NED about a GPS_GLOBAL_ORIGIN, no
    GLOBAL_POSITION_INT) beside a GNSS one: both are predicted, and only the indoor one
    costs the extra subscription."""
    report = tmp_path / "report.json"
    proc, session = start_service(udp_port, str(tmp_path / "local.db"), "--report", str(report))
    got = Collector()
    sub = session.declare_subscriber("uavmon/vehicle/*/prediction", got)
    time.sleep(0.5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    class Out:
        def write(self, data):
            sock.sendto(data, ("127.0.0.1", udp_port))

    indoor = mavlink2.MAVLink(Out(), srcSystem=21, srcComponent=1)
    outdoor = mavlink2.MAVLink(Out(), srcSystem=22, srcComponent=1)
    for k in range(140):  # 14 s at 10 Hz: a 10 m circle at 2 m/s, 1.5 m up
        t, w = k / 10, 0.2
        if k == 5:  # once, after its first heartbeat made it a vehicle
            indoor.gps_global_origin_send(-353632610, 1491652300, 584000)
        if k % 10 == 0:
            for m in (indoor, outdoor):
                m.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4)
        indoor.attitude_send(100 * k, 0.05, 0.0, w * t, 0.0, 0.0, w)
        indoor.local_position_ned_send(100 * k, 10 * math.cos(w * t), 10 * math.sin(w * t), -1.5,
                                       -2 * math.sin(w * t), 2 * math.cos(w * t), 0.0)
        outdoor.global_position_int_send(100 * k, 473977420 + 9 * k, 85455940, 520000, 20000, 100, 0, 0, 9000)
        time.sleep(0.1)
    code, _, out = stop_service(proc)
    sub.undeclare(), session.close()
    assert code == 0, out
    preds = got.of("prediction")
    assert {p["vehicle_id"] for p in preds} == {21, 22}
    lat = [p["lat_deg"][0] for p in preds if p["vehicle_id"] == 21]
    figures = json.loads(report.read_text())
    # Within 20 m of the origin it sent (47.40 would be LOCAL_ORIGIN: the origin was lost).
    assert all(abs(x - (-35.36326)) < 2e-4 for x in lat), (min(lat), max(lat), figures["per_vehicle"]["21"], out[-2000:])
    assert figures["ingest"]["local_position_taps"] == [21]
    assert figures["per_vehicle"]["21"]["local_position"] > 50
