"""Zenoh faults on loopback: the router killed and restarted, no router at start-up.

The router is a separate process (``tests.zenoh_util.Router``) killed with SIGKILL. The
service side is either the service's ``Bus`` driven directly (precise counts: N alerts put
while the router is away) or a real ``uavmon run`` fed MAVLink, with ``uavmon alerts`` as
the consumer. What must hold: the service keeps running and reconnects, every alert raised
during the outage reaches the advanced subscriber (N/N), and a service started before any
router publishes once one appears. Figures (N/N, reconnect times) are printed.
"""

from __future__ import annotations

import json
import sqlite3
import time

import pytest

from monitor.alerts_cli import subscribe_alerts
from monitor.bus import Bus
from monitor.config import ZenohConfig

from .conftest import free_port
from .zenoh_util import (Inbox, MavlinkFeed, Proc, Router, open_client,
                         write_circle_fence)

pytestmark = pytest.mark.integration

OUTAGE_S = 5.0


@pytest.fixture
def router():
    r = Router().start()
    try:
        yield r
    finally:
        r.kill()


def _alert(vehicle_id: int, seq: int, phase: str) -> bytes:
    return json.dumps({"schema_version": 1, "vehicle_id": vehicle_id, "t": time.time(), "level": "breach",
                       "fence": "test", "id": f"{vehicle_id}-{phase}-{seq}", "phase": phase}).encode()


def _ids(inbox: Inbox, phase: str) -> list[str]:
    return [p["id"] for p in inbox.payloads("/alert") if isinstance(p, dict) and p.get("phase") == phase]


def test_alerts_put_while_the_router_is_down_all_arrive_after_it_restarts(router):
    bus = Bus(ZenohConfig(mode="client", connect=(router.endpoint,)), worker_id="faults-restart")
    consumer = open_client(router.endpoint)
    alerts, telemetry = Inbox(), Inbox()
    sub = subscribe_alerts(consumer, "uavmon", None, 60.0, alerts)
    tsub = consumer.declare_subscriber("uavmon/vehicle/*/telemetry", telemetry)
    try:
        time.sleep(0.5)
        for k in range(3):
            bus.publish("alert", _alert(1, k, "before"), 1)
        assert alerts.wait(lambda i: len(_ids(i, "before")) == 3, 10), alerts.payloads()

        router.kill()
        killed = time.monotonic()
        # Vehicle 1's publisher is known to the subscriber; 2 and 3 first publish in the outage.
        sent = []
        n = 30
        for k in range(n):
            vid = 1 + k % 3
            bus.publish("alert", _alert(vid, k, "outage"), vid)
            bus.publish("telemetry", b'{"schema_version":1}', vid)  # a plain put: lost, no error
            sent.append(f"{vid}-outage-{k}")
            time.sleep(0.1)
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - killed)))
        router.start()
        restarted = time.monotonic()
        outage_s = restarted - killed

        assert alerts.wait(lambda i: len(set(_ids(i, "outage"))) == n, 20)
        got = _ids(alerts, "outage")
        arrival = [t - restarted for k, p, t in alerts.items
                   if isinstance(p, dict) and p.get("phase") == "outage"]
        # Telemetry flows again: the service's session reconnected by itself.
        n_tel = len(telemetry.items)

        def flowing(i):
            bus.publish("telemetry", b'{"schema_version":1}', 1)
            return len(i.items) > n_tel
        assert telemetry.wait(flowing, 10)
        reconnect_s = telemetry.items[-1][2] - restarted

        assert set(got) == set(sent) and len(got) == len(sent), "duplicates or losses"
        for vid in (1, 2, 3):  # in order per vehicle
            mine = [i for i in got if i.startswith(f"{vid}-")]
            assert mine == [i for i in sent if i.startswith(f"{vid}-")]
        assert bus.publish_errors == 0
        print(f"\nalerts delivered after the restart: {len(set(got))}/{n} "
              f"(router away {outage_s:.1f} s; first {min(arrival):.2f} s, last {max(arrival):.2f} s "
              f"after the restart; telemetry flowing again {reconnect_s:.2f} s after the restart)")
    finally:
        tsub.undeclare()
        sub.undeclare()
        consumer.close()
        bus.close()


def test_bus_starts_without_a_router_queues_alerts_and_publishes_once_one_appears():
    router = Router()  # its port is chosen, nothing listens there yet
    t0 = time.monotonic()
    bus = Bus(ZenohConfig(mode="client", connect=(router.endpoint,)), worker_id="faults-late")
    try:
        started_s = time.monotonic() - t0
        assert not bus.online and bus.session is None
        for k in range(5):
            bus.publish("alert", _alert(1 + k % 2, k, "offline"), 1 + k % 2)
            bus.publish("telemetry", b'{"schema_version":1}', 1)
        assert bus.alerts_queued == 5 and bus.offline_dropped == 5
        time.sleep(2.0)
        assert not bus.online
        router.start()
        appeared = time.monotonic()
        assert bus.wait_online(10), bus.report()
        online_s = time.monotonic() - appeared
        consumer = open_client(router.endpoint)
        alerts, telemetry, workers = Inbox(), Inbox(), Inbox()
        sub = subscribe_alerts(consumer, "uavmon", None, 60.0, alerts)
        tsub = consumer.declare_subscriber("uavmon/vehicle/*/telemetry", telemetry)
        lsub = consumer.liveliness().declare_subscriber("uavmon/worker/*", workers, history=True)
        try:
            # The alerts raised before any router existed, from the publisher's cache.
            assert alerts.wait(lambda i: len(_ids(i, "offline")) == 5, 10), alerts.payloads()

            def flowing(i):
                bus.publish("telemetry", b'{"schema_version":1}', 1)
                return len(i.items) > 0
            assert telemetry.wait(flowing, 10)
            assert workers.wait(lambda i: "uavmon/worker/faults-late" in i.keys(), 5)
            replies = list(consumer.get("uavmon/vehicle/1/latest", timeout=5.0))
            assert replies and replies[0].ok is not None
            print(f"\nno router at start: Bus up in {started_s * 1e3:.0f} ms offline; online "
                  f"{online_s:.2f} s after the router appeared ({bus.connect_attempts} attempts); "
                  f"queued alerts delivered: {len(_ids(alerts, 'offline'))}/5")
        finally:
            lsub.undeclare()
            tsub.undeclare()
            sub.undeclare()
            consumer.close()
    finally:
        bus.close()
        router.kill()


def test_bad_zenoh_config_fails_at_once_with_one_line(tmp_path):
    from monitor.errors import ConfigError

    cfg = tmp_path / "client.json5"
    cfg.write_text('{ mode: "client", transport: { link: { tls: { root_ca_certificate: "'
                   + str(tmp_path / "missing-ca.pem") + '" } } } }')
    with pytest.raises(ConfigError, match="root_ca_certificate"):
        Bus(ZenohConfig(mode="client", connect=("tls/127.0.0.1:1",), config_file=str(cfg)))
    with pytest.raises(ConfigError, match="worker id"):
        Bus(ZenohConfig(mode="client", connect=("tcp/127.0.0.1:1",)), worker_id="a/b")


def _alert_ids(db: str) -> dict[str, int]:
    con = sqlite3.connect(db)
    try:
        return dict(con.execute("SELECT id, vehicle_id FROM alerts").fetchall())
    finally:
        con.close()


def _printed_ids(proc: Proc) -> set[str]:
    ids = set()
    for text in proc.lines():
        if text.startswith("{"):
            try:
                payload = json.loads(text)
            except ValueError:
                continue
            if "id" in payload:
                ids.add(payload["id"])
    return ids


def test_service_process_rides_out_a_router_restart(tmp_path, router):
    """A real ``uavmon run`` (client) and ``uavmon alerts``; vehicles 3-5 fly only in the outage."""
    udp, db = free_port(), str(tmp_path / "restart.db")
    fence = write_circle_fence(tmp_path / "fence.geojson")
    service = Proc("run", "--mavlink", f"udpin://127.0.0.1:{udp}", "--zenoh-connect", router.endpoint,
                   "--db", db, "--geofence", str(fence))
    consumer = Proc("alerts", "--connect", router.endpoint, "--follow", "--json")
    feed = MavlinkFeed(udp, (1, 2)).start()
    late = MavlinkFeed(udp, (3, 4, 5))
    watcher = open_client(router.endpoint)
    telemetry = Inbox()
    tsub = watcher.declare_subscriber("uavmon/vehicle/*/telemetry", telemetry)
    try:
        assert service.wait_for("uavmon running", 30), service.output()
        assert consumer.wait_for('"vehicle_id": 2', 30), consumer.output() + service.output()

        router.kill()
        killed = time.monotonic()
        late.start()  # new vehicles, breaching the fence from their first sample
        for vid in (3, 4, 5):
            assert service.wait_for(f"vehicle {vid} breached", 10), service.output()
        time.sleep(1.0)
        late.stop()
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - killed)))
        assert service.alive(), service.output()
        router.start()
        restarted = time.monotonic()
        for vid in (3, 4, 5):
            assert consumer.wait_for(f'"vehicle_id": {vid}', 20), consumer.output()
        delivered_s = time.monotonic() - restarted
        n0 = len(telemetry.items)
        assert telemetry.wait(lambda i: len(i.items) > n0, 15)  # the service publishes again
        time.sleep(1.0)
    finally:
        feed.stop()
        late.stop()
        tsub.undeclare()
        watcher.close()
        code = service.stop()
        consumer.stop()
    assert code == 0, service.output()
    raised = _alert_ids(db)
    during = {i for i, vid in raised.items() if vid in (3, 4, 5)}
    printed = _printed_ids(consumer)
    assert during, raised
    assert during <= printed, (during - printed, consumer.output())
    assert set(raised) <= printed, set(raised) - printed
    print(f"\nuavmon run behind a restarted router: alerts raised during the outage delivered "
          f"{len(during & printed)}/{len(during)} (all alerts {len(set(raised) & printed)}/{len(raised)}); "
          f"router away {restarted - killed:.1f} s; the last of them printed by `uavmon alerts` "
          f"{delivered_s:.2f} s after the restart")


def test_service_process_starts_without_a_router_and_publishes_once_one_appears(tmp_path):
    udp, db = free_port(), str(tmp_path / "late.db")
    fence = write_circle_fence(tmp_path / "fence.geojson")
    router = Router()
    service = Proc("run", "--mavlink", f"udpin://127.0.0.1:{udp}", "--zenoh-connect", router.endpoint,
                   "--db", db, "--geofence", str(fence))
    feed = MavlinkFeed(udp, (1,)).start()
    consumer = None
    try:
        assert service.wait_for("uavmon running", 30), service.output()
        assert service.wait_for("starting offline", 5), service.output()
        assert service.wait_for("vehicle 1 breached", 15), service.output()
        time.sleep(1.0)
        assert service.alive()
        router.start()
        appeared = time.monotonic()
        consumer = Proc("alerts", "--connect", router.endpoint, "--follow", "--json")
        watcher = open_client(router.endpoint)
        telemetry = Inbox()
        tsub = watcher.declare_subscriber("uavmon/vehicle/1/telemetry", telemetry)
        try:
            assert telemetry.wait(lambda i: len(i.items) > 0, 15), service.output()
            first_s = telemetry.items[0][2] - appeared
            # The breach raised before any router existed reaches a consumer that joined later.
            assert consumer.wait_for('"vehicle_id": 1', 20), consumer.output() + service.output()
        finally:
            tsub.undeclare()
            watcher.close()
        assert service.wait_for("zenoh session open after", 5)
    finally:
        feed.stop()
        code = service.stop()
        if consumer:
            consumer.stop()
        router.kill()
    assert code == 0, service.output()
    print(f"\nuavmon run without a router at start: first telemetry {first_s:.2f} s after the router "
          f"appeared; queued breach alert delivered to a later `uavmon alerts`")
