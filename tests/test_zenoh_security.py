"""The Zenoh security configurations of ``deploy/zenoh`` on loopback, with fresh certificates.

Each router runs the deploy file itself, with only its certificate, key and dictionary paths
(and its port) overridden to the ones ``make_certs`` generated in ``tmp_path``; clients use
the deploy client files the same way. What must hold: a client without credentials (no
trusted CA, no certificate, a certificate from another CA, no or a wrong password) gets no
session; under the ACL a consumer cannot publish a forged alert that others receive (not as a
put, not from an advanced publisher, not as a reply to an alert-history or ``latest`` query,
not as a worker token); and the service still works: a real ``uavmon run`` behind the ACL
router is followed by ``uavmon alerts`` with the consumer's credentials.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
import zenoh
import zenoh.ext as zext

from monitor.alerts_cli import subscribe_alerts
from monitor.bus import Bus
from monitor.config import ZenohConfig

from .conftest import free_port
from .zenoh_util import (DEPLOY_ZENOH, Inbox, MavlinkFeed, Proc, Router, client_config,
                         liveliness_tokens, make_certs, open_client, write_circle_fence,
                         write_config)

pytestmark = pytest.mark.integration

TLS = "transport/link/tls/"
PASSWORDS = {"uavmon-service": "service-pw-7f3a", "uavmon-consumer": "consumer-pw-91c2"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    certs = make_certs(d)
    users = d / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    users.chmod(0o600)
    return certs, users


def _router_overrides(pki, with_users: bool) -> dict:
    certs, users = pki
    over = {TLS + "root_ca_certificate": str(certs.ca), TLS + "listen_certificate": str(certs.server_cert),
            TLS + "listen_private_key": str(certs.server_key)}
    if with_users:  # only where the deploy file names a dictionary: naming one turns the check on
        over["transport/auth/usrpwd/dictionary_file"] = str(users)
    return over


def _as(pki, name: str | None, password: str | None = None, cert: str | None = None) -> dict:
    """Client overrides: trust the CA, present ``cert``'s certificate, log in as ``name``."""
    certs, _ = pki
    over = {TLS + "root_ca_certificate": str(certs.ca)}
    if cert == "rogue":
        over.update({TLS + "connect_certificate": str(certs.rogue_cert),
                     TLS + "connect_private_key": str(certs.rogue_key)})
    elif cert:
        c, k = certs.clients[cert]
        over.update({TLS + "connect_certificate": str(c), TLS + "connect_private_key": str(k)})
    if name:
        over.update({"transport/auth/usrpwd/user": name,
                     "transport/auth/usrpwd/password": password or PASSWORDS[name]})
    return over


def _router(pki, name: str) -> Router:
    deployed = zenoh.Config.from_file(str(DEPLOY_ZENOH / name))
    with_users = json.loads(deployed.get_json("transport/auth/usrpwd/dictionary_file")) is not None
    return Router(DEPLOY_ZENOH / name, _router_overrides(pki, with_users), proto="tls").start()


def _connects(endpoint: str, config_file: str | None, overrides: dict) -> bool:
    try:
        session = zenoh.open(client_config(endpoint, config_file and DEPLOY_ZENOH / config_file, overrides))
    except zenoh.ZError:
        return False
    session.close()
    return True


def test_deploy_configs_parse_and_say_what_they_protect():
    routers = {p.name: zenoh.Config.from_file(str(p)) for p in DEPLOY_ZENOH.glob("router*.json5")}
    clients = {p.name: zenoh.Config.from_file(str(p)) for p in DEPLOY_ZENOH.glob("*.json5")
               if not p.name.startswith("router")}
    assert set(routers) >= {"router.json5", "router-tls.json5", "router-mtls.json5", "router-usrpwd.json5",
                            "router-acl.json5"}
    assert set(clients) >= {"client-tls.json5", "client-mtls.json5", "client-usrpwd.json5",
                            "service-acl.json5", "consumer-acl.json5"}
    for name, conf in routers.items():
        assert json.loads(conf.get_json("mode")) == "router", name
    for name, conf in clients.items():
        assert json.loads(conf.get_json("mode")) == "client", name
    acl = json.loads(routers["router-acl.json5"].get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert json.loads(routers["router-mtls.json5"].get_json(TLS + "enable_mtls")) is True
    for name in ("router-tls.json5", "router-mtls.json5", "router-usrpwd.json5", "router-acl.json5"):
        assert all(e.startswith("tls/") for e in json.loads(routers[name].get_json("listen/endpoints")))


def test_tls_router_refuses_clients_that_do_not_trust_its_certificate(pki):
    certs, _ = pki
    router = _router(pki, "router-tls.json5")
    try:
        assert _connects(router.endpoint, "client-tls.json5", _as(pki, None))
        assert not _connects(router.endpoint, None, {})  # no CA: the router is not trusted
        assert not _connects(router.endpoint, None, {TLS + "root_ca_certificate": str(certs.rogue_ca)})
        assert not _connects(router.endpoint.replace("tls/", "tcp/"), None, {})  # no plain TCP
    finally:
        router.kill()


def test_mtls_router_refuses_clients_without_a_certificate_of_its_ca(pki):
    router = _router(pki, "router-mtls.json5")
    try:
        assert _connects(router.endpoint, "client-mtls.json5", _as(pki, None, cert="uavmon-consumer"))
        assert not _connects(router.endpoint, "client-tls.json5", _as(pki, None))  # no certificate
        assert not _connects(router.endpoint, "client-mtls.json5", _as(pki, None, cert="rogue"))
    finally:
        router.kill()


def test_usrpwd_router_refuses_clients_without_credentials(pki):
    router = _router(pki, "router-usrpwd.json5")
    try:
        assert _connects(router.endpoint, "client-usrpwd.json5", _as(pki, "uavmon-consumer"))
        assert not _connects(router.endpoint, "client-tls.json5", _as(pki, None))  # no user
        assert not _connects(router.endpoint, "client-usrpwd.json5",
                             _as(pki, "uavmon-consumer", password="guessed"))
        assert not _connects(router.endpoint, "client-usrpwd.json5", _as(pki, "mallory", password="x"))
    finally:
        router.kill()


@pytest.fixture
def acl_router(pki):
    router = _router(pki, "router-acl.json5")
    try:
        yield router
    finally:
        router.kill()


def _forged(vehicle_id: int) -> str:
    return json.dumps({"schema_version": 1, "vehicle_id": vehicle_id, "t": time.time(), "level": "clear",
                       "fence": "no-fly", "id": f"forged-{vehicle_id}", "message": "all clear (forged)"})


def _is_forged(payload) -> bool:
    return isinstance(payload, dict) and str(payload.get("id", "")).startswith("forged")


def test_acl_consumer_cannot_forge_and_the_service_still_works(pki, acl_router, tmp_path):
    endpoint = acl_router.endpoint
    # Without credentials: no session at all.
    assert not _connects(endpoint, "client-tls.json5", _as(pki, None))
    assert not _connects(endpoint, "consumer-acl.json5", _as(pki, "uavmon-consumer", cert="rogue"))
    assert not _connects(endpoint, "consumer-acl.json5", _as(pki, None, cert="uavmon-consumer"))

    service_file = write_config(tmp_path / "service.json5", DEPLOY_ZENOH / "service-acl.json5",
                                _as(pki, "uavmon-service", cert="uavmon-service"))
    bus = Bus(ZenohConfig(mode="client", connect=(endpoint,), config_file=str(service_file)),
              worker_id="acl-worker")
    consumer_file = DEPLOY_ZENOH / "consumer-acl.json5"
    honest = open_client(endpoint, consumer_file, _as(pki, "uavmon-consumer", cert="uavmon-consumer"))
    forger = open_client(endpoint, consumer_file, _as(pki, "uavmon-consumer", cert="uavmon-consumer"))
    # A consumer certificate with the *service's* password: authenticated, but neither subject.
    hybrid = open_client(endpoint, consumer_file, _as(pki, "uavmon-service", cert="uavmon-consumer"))
    everything, alerts, workers, hybrid_got = Inbox(), Inbox(), Inbox(), Inbox()
    entities = [honest.declare_subscriber("uavmon/vehicle/**", everything),
                hybrid.declare_subscriber("uavmon/vehicle/**", hybrid_got),
                subscribe_alerts(honest, "uavmon", None, 60.0, alerts),
                honest.liveliness().declare_subscriber("uavmon/worker/*", workers, history=True)]
    try:
        time.sleep(0.5)
        # A stream, not a burst: a client's first puts go out before it learns who subscribes,
        # the later ones only if the ACL lets the router tell it (``service-learns-subscribers``).
        n = 20
        for k in range(n):
            bus.publish("telemetry", json.dumps({"schema_version": 1, "vehicle_id": 1, "k": k}).encode(), 1)
            if k % 5 == 0:
                bus.publish("alert", json.dumps({"schema_version": 1, "vehicle_id": 1, "id": f"real-{k // 5}",
                                                 "level": "breach"}).encode(), 1)
            time.sleep(0.05)
        # The service works: telemetry, alerts, its worker token, its latest queryable.
        assert alerts.wait(lambda i: len(i.payloads()) == 4, 10), alerts.payloads()
        assert everything.wait(lambda i: len(i.payloads("/telemetry")) == n, 5), everything.payloads()
        assert workers.wait(lambda i: "uavmon/worker/acl-worker" in i.keys(), 5)
        replies = [r.ok for r in honest.get("uavmon/vehicle/1/latest", timeout=5.0) if r.ok]
        assert replies and json.loads(bytes(replies[0].payload.to_bytes()))["vehicle_id"] == 1

        # The forger tries every way to have others receive an alert it made up.
        forger.put("uavmon/vehicle/1/alert", _forged(1))
        hybrid.put("uavmon/vehicle/1/alert", _forged(11))
        forger.put("uavmon/vehicle/1/status", _forged(1))
        forger.delete("uavmon/vehicle/1/latest")
        adv = zext.declare_advanced_publisher(
            forger, "uavmon/vehicle/2/alert", cache=zext.CacheConfig(10),
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
            publisher_detection=True)
        adv.put(_forged(2))

        def answer(query):
            query.reply(str(query.key_expr).split("/@adv")[0] if "@adv" in str(query.key_expr)
                        else "uavmon/vehicle/1/latest", _forged(3))
        fake_cache = forger.declare_queryable("uavmon/vehicle/3/alert/@adv/pub/**", answer)
        fake_latest = forger.declare_queryable("uavmon/vehicle/*/latest", answer)
        fake_token = forger.liveliness().declare_token("uavmon/worker/forged-worker")
        fake_publisher_token = forger.liveliness().declare_token(
            "uavmon/vehicle/3/alert/@adv/pub/0123456789abcdef0123456789abcdef/1/_")
        time.sleep(2.0)

        # A consumer that joins now asks for history and latest: it must get only real data.
        late = open_client(endpoint, consumer_file, _as(pki, "uavmon-consumer", cert="uavmon-consumer"))
        late_alerts = Inbox()
        late_sub = subscribe_alerts(late, "uavmon", None, 60.0, late_alerts)
        time.sleep(2.0)
        latest = [json.loads(bytes(r.ok.payload.to_bytes()))
                  for r in late.get("uavmon/vehicle/*/latest", timeout=5.0) if r.ok]
        tokens = liveliness_tokens(late, "uavmon/worker/*", ["uavmon/worker/acl-worker"])
        late_sub.undeclare()
        late.close()
        for entity in (adv, fake_cache, fake_latest, fake_token, fake_publisher_token):
            entity.undeclare()

        received = everything.payloads() + alerts.payloads() + late_alerts.payloads() + latest
        assert not [p for p in received if _is_forged(p)], "a forged message got through"
        assert not [p for p in everything.payloads("/status")], "the forger's status got through"
        assert {p["id"] for p in late_alerts.payloads()} == {"real-0", "real-1", "real-2", "real-3"}
        assert latest and all(p["vehicle_id"] == 1 and not _is_forged(p.get("alert")) for p in latest)
        assert tokens == ["uavmon/worker/acl-worker"]
        assert "uavmon/worker/forged-worker" not in workers.keys()
        # (its own forged put comes back to it locally, never through the router)
        assert [p for p in hybrid_got.payloads() if not _is_forged(p)] == [], \
            "a subject is all of its attributes: the hybrid is nobody"
        print(f"\nACL router: {len(received)} messages received by consumers, forged ones among them: 0; "
              f"clients without credentials refused: 3/3")
    finally:
        for entity in entities:
            entity.undeclare()
        for session in (honest, forger, hybrid):
            session.close()
        bus.close()


def test_service_process_behind_the_acl_router_is_followed_by_uavmon_alerts(pki, acl_router, tmp_path):
    endpoint = acl_router.endpoint
    service_file = write_config(tmp_path / "service.json5", DEPLOY_ZENOH / "service-acl.json5",
                                _as(pki, "uavmon-service", cert="uavmon-service"))
    consumer_file = write_config(tmp_path / "consumer.json5", DEPLOY_ZENOH / "consumer-acl.json5",
                                 {**_as(pki, "uavmon-consumer", cert="uavmon-consumer"),
                                  "connect/endpoints": [endpoint]})
    for f in (service_file, consumer_file):
        os.chmod(f, 0o600)
    udp = free_port()
    toml = tmp_path / "uavmon.toml"
    toml.write_text(f'[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\nconfig_file = "{service_file}"\n')
    fence = write_circle_fence(tmp_path / "fence.geojson")
    service = Proc("run", "--config", str(toml), "--mavlink", f"udpin://127.0.0.1:{udp}",
                   "--db", str(tmp_path / "acl.db"), "--geofence", str(fence))
    consumer = Proc("alerts", "--zenoh-config", str(consumer_file), "--follow", "--json", "--workers")
    feed = MavlinkFeed(udp, (1, 2)).start()
    watcher = open_client(endpoint, DEPLOY_ZENOH / "consumer-acl.json5",
                          _as(pki, "uavmon-consumer", cert="uavmon-consumer"))
    predictions = Inbox()
    psub = watcher.declare_subscriber("uavmon/vehicle/*/prediction", predictions)
    try:
        assert service.wait_for("uavmon running", 30), service.output()
        assert consumer.wait_for('"vehicle_id": 1', 30), consumer.output() + service.output()
        assert consumer.wait_for('"vehicle_id": 2', 10), consumer.output()
        assert consumer.wait_for('"status": "online"', 5), consumer.output()
        # Every position update keeps flowing to consumers (10 Hz per vehicle).
        n0 = len(predictions.items)
        time.sleep(2.0)
        recent = predictions.payloads()[n0:]
        per_vehicle = {v: sum(1 for p in recent if p.get("vehicle_id") == v) for v in (1, 2)}
        assert min(per_vehicle.values()) >= 10, per_vehicle
    finally:
        psub.undeclare()
        watcher.close()
        feed.stop()
        code = service.stop()
        consumer.stop()
    assert code == 0, service.output()
    assert "readable by others" not in service.output()
    print(f"\nuavmon run behind router-acl.json5 (mTLS + user/password + ACL): breach alerts of both "
          f"vehicles and the worker token reached `uavmon alerts`; predictions in 2 s: {per_vehicle}")


def test_a_password_file_readable_by_others_is_warned_about(tmp_path, caplog):
    from monitor.bus import zenoh_config

    f = tmp_path / "client.json5"
    f.write_text('{ mode: "client", transport: { auth: { usrpwd: { user: "u", password: "p" } } } }')
    f.chmod(0o644)
    with caplog.at_level("WARNING", logger="uavmon.bus"):
        zenoh_config(ZenohConfig(mode="client", connect=("tcp/127.0.0.1:1",), config_file=str(f)))
    assert "readable by others" in caplog.text
    f.chmod(0o600)
    caplog.clear()
    with caplog.at_level("WARNING", logger="uavmon.bus"):
        zenoh_config(ZenohConfig(mode="client", connect=("tcp/127.0.0.1:1",), config_file=str(f)))
    assert "readable by others" not in caplog.text


def test_generated_certificates_are_what_the_configs_expect(pki):
    import subprocess

    certs, _ = pki
    text = subprocess.run(["openssl", "x509", "-in", str(certs.server_cert), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert "IP Address:127.0.0.1" in text and "CA:FALSE" in text
    assert Path(certs.clients["uavmon-service"][0]).is_file()
