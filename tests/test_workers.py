"""Several workers, one router: one fleet under ``uavmon/vehicle/**``, worker liveliness.

Two real ``uavmon run`` workers (each its own MAVLink port and vehicles) and one
``uavmon alerts --workers`` consumer share a router on loopback; a test session sees every
vehicle of both workers, both workers' liveliness tokens, and one token vanish when its
worker stops while the other worker keeps publishing. The three-worker layout of
``deploy/three-workers`` loads as configs.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

import monitor.config as config_mod
from monitor.bus import default_worker_id

from .conftest import free_port
from .zenoh_util import (ROOT, Inbox, wait_until, MavlinkFeed, Proc, Router, liveliness_tokens,
                         open_client, write_circle_fence)

pytestmark = pytest.mark.integration

LAYOUT = ROOT / "deploy" / "three-workers"


class Tokens:
    """Liveliness changes as (key, alive, time)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.events: list[tuple[str, bool, float]] = []

    def __call__(self, sample) -> None:
        with self.lock:
            self.events.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.monotonic()))

    def alive(self) -> set[str]:
        state: dict[str, bool] = {}
        with self.lock:
            for key, up, _ in self.events:
                state[key] = up
        return {k for k, up in state.items() if up}

    def wait(self, predicate, timeout_s: float) -> bool:
        return wait_until(lambda: predicate(self), timeout_s)


def _vehicles(inbox: Inbox, suffix: str) -> set[int]:
    return {p["vehicle_id"] for p in inbox.payloads(suffix) if isinstance(p, dict) and "vehicle_id" in p}


def test_two_workers_share_one_router_as_one_fleet(tmp_path):
    router = Router().start()
    fence = write_circle_fence(tmp_path / "fence.geojson")
    ports = {"a": free_port(), "b": free_port()}
    fleets = {"a": (1, 2), "b": (11, 12)}
    workers = {w: Proc("run", "--mavlink", f"udpin://127.0.0.1:{ports[w]}",
                       "--zenoh-connect", router.endpoint,
                       "--db", str(tmp_path / f"worker-{w}.db"), "--geofence", str(fence))
               for w in ("a", "b")}
    consumer = Proc("alerts", "--connect", router.endpoint, "--follow", "--json", "--workers")
    feeds = {w: MavlinkFeed(ports[w], fleets[w]).start() for w in ("a", "b")}
    host = default_worker_id().rsplit("-", 1)[0]
    token = {w: f"uavmon/worker/{host}-{p.pid}" for w, p in workers.items()}
    session = open_client(router.endpoint)
    tokens, telemetry = Tokens(), Inbox()
    entities = [session.liveliness().declare_subscriber("uavmon/worker/*", tokens, history=True),
                session.declare_subscriber("uavmon/vehicle/**", telemetry)]
    try:
        for w, p in workers.items():
            assert p.wait_for("uavmon running", 30), p.output()
        assert tokens.wait(lambda t: t.alive() == set(token.values()), 15), (tokens.events, token)
        everyone = {1, 2, 11, 12}
        assert telemetry.wait(lambda i: _vehicles(i, "/telemetry") == everyone, 20), _vehicles(telemetry, "")
        # A prediction needs a filled window, so it may trail a vehicle's first telemetry.
        assert telemetry.wait(lambda i: _vehicles(i, "/prediction") == everyone, 20), _vehicles(telemetry, "/prediction")
        # Any worker's vehicles answer ``latest`` through the one router.
        latest = {json.loads(bytes(r.ok.payload.to_bytes()))["vehicle_id"]
                  for r in session.get("uavmon/vehicle/*/latest", timeout=5.0) if r.ok}
        assert latest == everyone
        assert liveliness_tokens(session, "uavmon/worker/*", list(token.values())) == sorted(token.values())
        for vid in everyone:  # breach alerts of both workers reach the one consumer
            assert consumer.wait_for(f'"vehicle_id": {vid}', 15), consumer.output()
        for w in ("a", "b"):
            online = json.dumps({"worker": token[w].rsplit("/", 1)[-1], "status": "online"})
            assert consumer.wait_for(online, 5), consumer.output()

        # Worker a stops: its token vanishes, worker b's stays, b's vehicles keep coming.
        feeds["a"].stop()
        stopped = time.monotonic()
        assert workers["a"].stop() == 0, workers["a"].output()
        assert tokens.wait(lambda t: t.alive() == {token["b"]}, 10), tokens.events
        vanished_s = next(t for k, up, t in tokens.events if k == token["a"] and not up) - stopped
        n = len(telemetry.items)
        assert telemetry.wait(lambda i: {p.get("vehicle_id") for p in i.payloads("/telemetry")[n:]
                                         if isinstance(p, dict)} >= {11, 12}, 5)
        assert liveliness_tokens(session, "uavmon/worker/*", [token["b"]]) == [token["b"]]
        offline = json.dumps({"worker": token["a"].rsplit("/", 1)[-1], "status": "offline"})
        assert consumer.wait_for(offline, 5), consumer.output()
        print(f"\ntwo workers, one router: vehicles {sorted(everyone)} under uavmon/vehicle/**, "
              f"tokens {sorted(token.values())}; worker a's token gone {vanished_s:.2f} s after SIGTERM")
    finally:
        for entity in entities:
            entity.undeclare()
        session.close()
        for f in feeds.values():
            f.stop()
        codes = {w: p.stop() for w, p in workers.items()}
        consumer.stop()
        router.kill()
    assert codes["b"] == 0, workers["b"].output()


def test_three_worker_layout_loads_and_keeps_workers_apart():
    cfgs = {p.stem: config_mod.load(str(p)) for p in sorted(LAYOUT.glob("worker-*.toml"))}
    assert sorted(cfgs) == ["worker-a", "worker-b", "worker-c"]
    router = zenoh.Config.from_file(str(LAYOUT / "router.json5"))
    assert json.loads(router.get_json("mode")) == "router"
    port = json.loads(router.get_json("listen/endpoints"))[0].rsplit(":", 1)[-1]
    ids_seen: set[int] = set()
    for name, cfg in cfgs.items():
        assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == (f"tcp/uavmon-router:{port}",), name
        ids = set(cfg.service.allow_system_ids)
        assert ids and not ids & ids_seen, f"{name}: system ids overlap another worker's"
        ids_seen |= ids
    assert len({c.service.mavlink for c in cfgs.values()}) == 3
    assert len({c.database.path for c in cfgs.values()}) == 3
    assert (LAYOUT / "README.md").read_text().count("worker") > 3
