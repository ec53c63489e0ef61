"""The Zenoh adapter: one session, the service's publishers, its queryable and liveliness.

In: encoded messages (``monitor.messages.encode``) from the service. Out: samples on

=================================================  =========================================
key                                                payload
=================================================  =========================================
``{prefix}/vehicle/{id}/telemetry``                cleaned TelemetrySample (every update)
``{prefix}/vehicle/{id}/state``                    StateEstimate (every update)
``{prefix}/vehicle/{id}/prediction``               Prediction: path, radii, circle normals
``{prefix}/vehicle/{id}/alert``                    Alert (reliable, BLOCK, high priority,
                                                   cached for late joiners and recovery)
``{prefix}/vehicle/{id}/status``                   VehicleStatus (on change and every second)
``{prefix}/vehicle/{id}/latest``                   queryable: the latest of each of the above
``{prefix}/worker/{worker_id}``                    liveliness token of this service process
=================================================  =========================================

Telemetry, state and prediction are best-effort in spirit (congestion control DROP, so a
slow consumer never stalls the monitor); alerts use zenoh-ext's advanced publisher with a
cache and miss detection, so an ``AdvancedSubscriber`` with recovery (``uavmon alerts``)
gets alerts published while it or a router was away.

Zenoh callbacks (the ``latest`` queryable) only read an immutable bytes object from a dict;
nothing in them blocks or touches the event loop.
"""

from __future__ import annotations

import json
import logging
import threading
import uuid
from typing import Any

import zenoh
import zenoh.ext as zext

from .config import ZenohConfig, check_path
from .errors import ConfigError, ServiceError

log = logging.getLogger("uavmon.bus")

ALERT_CACHE_SAMPLES = 1000
ALERT_HEARTBEAT_S = 0.5


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """A ``zenoh.Config`` from our section: file first, then mode/listen/connect on top."""
    try:
        if cfg.config_file:
            zc = zenoh.Config.from_file(str(check_path("zenoh.config_file", cfg.config_file)))
        else:
            zc = zenoh.Config()
        zc.insert_json5("mode", json.dumps(cfg.mode))
        if cfg.listen:
            zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        if cfg.connect:
            zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        if not cfg.config_file:
            zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.scouting_multicast))
        # Keep retrying a router that is not there (yet): start-up must not wait for it.
        if cfg.mode == "client" and not cfg.config_file:
            zc.insert_json5("connect/timeout_ms", "0")
            zc.insert_json5("connect/exit_on_failure", "false")
    except ConfigError:
        raise
    except Exception as e:  # zenoh raises ZError with its own message
        raise ConfigError(f"zenoh config: {e}") from e
    return zc


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg))
    except ConfigError:
        raise
    except Exception as e:
        raise ServiceError(f"cannot open Zenoh session ({cfg.mode}, listen={list(cfg.listen)}, "
                           f"connect={list(cfg.connect)}): {e}") from e


class Bus:
    """The service's Zenoh side. Thread-safe ``publish``; ``close()`` undeclares everything."""

    def __init__(self, cfg: ZenohConfig, worker_id: str | None = None):
        self.cfg = cfg
        self.prefix = cfg.prefix.rstrip("/")
        self.worker_id = worker_id or uuid.uuid4().hex[:12]
        self.session = open_session(cfg)
        self._lock = threading.Lock()
        self._publishers: dict[tuple[int, str], Any] = {}
        self._latest: dict[int, dict[str, Any]] = {}
        self._latest_bytes: dict[int, bytes] = {}
        self.published = 0
        self.publish_errors = 0
        self._queryable = self.session.declare_queryable(
            f"{self.prefix}/vehicle/*/latest", self._on_latest_query)
        self._token = self.session.liveliness().declare_token(f"{self.prefix}/worker/{self.worker_id}")

    def key(self, vehicle_id: int, suffix: str) -> str:
        return f"{self.prefix}/vehicle/{vehicle_id}/{suffix}"

    def _publisher(self, vehicle_id: int, suffix: str):
        pub = self._publishers.get((vehicle_id, suffix))
        if pub is not None:
            return pub
        with self._lock:
            pub = self._publishers.get((vehicle_id, suffix))
            if pub is None:
                key = self.key(vehicle_id, suffix)
                if suffix == "alert":
                    pub = zext.declare_advanced_publisher(
                        self.session, key,
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.INTERACTIVE_HIGH,
                        reliability=zenoh.Reliability.RELIABLE,
                        cache=zext.CacheConfig(ALERT_CACHE_SAMPLES),
                        sample_miss_detection=zext.MissDetectionConfig(
                            heartbeat=ALERT_HEARTBEAT_S, sporadic_heartbeat=None),
                        publisher_detection=True,
                    )
                elif suffix == "status":
                    pub = self.session.declare_publisher(
                        key, encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE)
                else:
                    pub = self.session.declare_publisher(
                        key, encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.DROP)
                self._publishers[(vehicle_id, suffix)] = pub
        return pub

    def publish(self, suffix: str, payload: bytes, vehicle_id: int) -> None:
        """Put ``payload`` on ``{prefix}/vehicle/{vehicle_id}/{suffix}`` and remember it as latest."""
        try:
            self._publisher(vehicle_id, suffix).put(payload)
            self.published += 1
        except Exception as e:  # a closed session or a transport error must not stop the monitor
            self.publish_errors += 1
            if self.publish_errors in (1, 10, 100, 1000) or self.publish_errors % 10000 == 0:
                log.warning("zenoh publish on %s failed (%d so far): %s",
                            self.key(vehicle_id, suffix), self.publish_errors, e)
            return
        latest = self._latest.setdefault(vehicle_id, {})
        latest[suffix] = payload
        self._latest_bytes.pop(vehicle_id, None)

    def forget(self, vehicle_id: int, suffix: str) -> None:
        """Drop a stale latest value (a lost vehicle's prediction)."""
        latest = self._latest.get(vehicle_id)
        if latest and latest.pop(suffix, None) is not None:
            self._latest_bytes.pop(vehicle_id, None)

    def _latest_payload(self, vehicle_id: int) -> bytes | None:
        cached = self._latest_bytes.get(vehicle_id)
        if cached is not None:
            return cached
        latest = self._latest.get(vehicle_id)
        if latest is None:
            return None
        parts = ",".join(f'"{k}":{v.decode()}' for k, v in sorted(dict(latest).items()))
        payload = ('{"schema_version":1,"vehicle_id":%d,%s}' % (vehicle_id, parts)).encode()
        self._latest_bytes[vehicle_id] = payload
        return payload

    def _on_latest_query(self, query) -> None:
        # Runs on a Zenoh thread: dictionary reads and a reply, nothing that blocks.
        parts = str(query.key_expr).split("/")
        targets: list[int]
        try:
            vid = int(parts[-2])
            targets = [vid]
        except ValueError:
            targets = list(self._latest)
        for vid in targets:
            payload = self._latest_payload(vid)
            if payload is not None:
                query.reply(self.key(vid, "latest"), payload,
                            encoding=zenoh.Encoding.APPLICATION_JSON)

    def close(self) -> None:
        for pub in list(self._publishers.values()):
            try:
                pub.undeclare()
            except Exception:  # already closed with the session
                pass
        self._publishers.clear()
        for entity in (self._queryable, self._token):
            try:
                entity.undeclare()
            except Exception:
                pass
        try:
            self.session.close()
        except Exception as e:
            log.debug("zenoh session close: %s", e)
