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

Faults the bus rides out (``tests/test_zenoh_faults.py``):

- **The router goes away** (client mode): Zenoh reconnects by itself, retrying every
  0.25 s at first and then every second (``RECONNECT``, unless the config file sets
  ``connect/retry``); plain puts made meanwhile are lost (telemetry, state, prediction,
  status: the next update replaces them), alerts are kept in the advanced publisher's cache
  and recovered by the subscribers.
- **No router at start-up** (client mode): a client session cannot be opened without a
  router, so the bus starts *offline*: a connector thread retries (``RETRY_*_S``) while
  ``publish`` keeps the latest values and queues alerts (at most ``ALERT_CACHE_SAMPLES``,
  older ones dropped and counted); once a router answers, the queryable and the liveliness
  token are declared and the queued alerts are published, in order. ``session`` is ``None``
  while offline.

In client mode the config file's ``connect/timeout_ms`` is replaced by 0 (one quick attempt
per try): the bus does the retrying, so start-up never blocks on a missing router. Files a
Zenoh config names (TLS certificates and keys, the user/password dictionary, public keys)
are checked at start: a missing one is a ``ConfigError`` naming the key.

Zenoh callbacks (the ``latest`` queryable) only read an immutable bytes object from a dict;
nothing in them blocks or touches the event loop.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import re
import socket
import stat
import threading
import time
from typing import Any

import zenoh
import zenoh.ext as zext

from .config import ZenohConfig, check_path
from .errors import ConfigError, ServiceError

log = logging.getLogger("uavmon.bus")

ALERT_CACHE_SAMPLES = 1000
ALERT_HEARTBEAT_S = 0.5
#: Offline (no router yet): first retry after RETRY_MIN_S, doubling up to RETRY_MAX_S.
RETRY_MIN_S = 0.25
RETRY_MAX_S = 1.0
#: How a client session retries its router after losing it (zenoh's default backs off to 4 s).
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0}

#: Keys of a Zenoh config that name files the session will read.
CONFIG_FILE_KEYS = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
)
_KEY_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")


def default_worker_id() -> str:
    """``{hostname}-{pid}``: unique on a network of hosts, and says where the worker runs."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "_", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def _config_value(zc: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(zc.get_json(key))
    except Exception:  # a key this zenoh version does not know
        return None


def _check_files(zc: zenoh.Config, where: str) -> None:
    for key in CONFIG_FILE_KEYS:
        value = _config_value(zc, key)
        if isinstance(value, str) and value:
            check_path(f"{where}: {key}", value)


def _warn_if_readable(path: str, zc: zenoh.Config) -> None:
    """A config holding a password should be private to its user."""
    if not _config_value(zc, "transport/auth/usrpwd/password"):
        return
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s holds a Zenoh password and is readable by others (mode %o): chmod 600 it",
                    path, stat.S_IMODE(mode))


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """A ``zenoh.Config`` from our section: file first, then mode/listen/connect on top."""
    try:
        if cfg.config_file:
            path = str(check_path("zenoh.config_file", cfg.config_file))
            zc = zenoh.Config.from_file(path)
        else:
            path = ""
            zc = zenoh.Config()
        zc.insert_json5("mode", json.dumps(cfg.mode))
        if cfg.listen:
            zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        if cfg.connect:
            zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        if not cfg.config_file:
            zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.scouting_multicast))
        if cfg.mode == "client":
            # One quick attempt per open: without a router zenoh.open fails at once instead of
            # blocking, and Bus retries in the background (see the module docstring).
            zc.insert_json5("connect/timeout_ms", "0")
            zc.insert_json5("connect/exit_on_failure", "false")
            if _config_value(zc, "connect/retry") is None:
                zc.insert_json5("connect/retry", json.dumps(RECONNECT))
        elif cfg.mode == "peer" and _config_value(zc, "connect/exit_on_failure") is None:
            # A peer connects to its endpoints in the background, retrying: never fatal.
            zc.insert_json5("connect/exit_on_failure", "false")
    except ConfigError:
        raise
    except Exception as e:  # zenoh raises ZError with its own message
        where = f"zenoh config {cfg.config_file}" if cfg.config_file else "zenoh config"
        raise ConfigError(f"{where}: {_zenoh_text(e)}") from e
    _check_files(zc, f"zenoh config {path}" if path else "zenoh config")
    if path:
        _warn_if_readable(path, zc)
    return zc


def _zenoh_text(error: BaseException) -> str:
    """Zenoh's message on one line, without the Rust source location it ends with."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", str(error)).strip()
    return " ".join(part.strip() for part in text.splitlines() if part.strip(" |"))


def _unreachable(error: Exception) -> bool:
    """A failed open because no router/peer answered (worth retrying), not a bad config."""
    return "Unable to connect" in str(error) or "Timeout" in str(error)


def open_session(cfg: ZenohConfig, retry_for_s: float = 0.0) -> zenoh.Session:
    """A session; with ``retry_for_s`` > 0, retried that long while no router answers."""
    deadline = time.monotonic() + retry_for_s
    delay = RETRY_MIN_S
    while True:
        try:
            return zenoh.open(zenoh_config(cfg))
        except ConfigError:
            raise
        except Exception as e:
            if _unreachable(e) and time.monotonic() + delay < deadline:
                time.sleep(delay)
                delay = min(2 * delay, RETRY_MAX_S)
                continue
            raise ServiceError(f"cannot open Zenoh session ({cfg.mode}, listen={list(cfg.listen)}, "
                               f"connect={list(cfg.connect)}): {_zenoh_text(e)}") from e


class Bus:
    """The service's Zenoh side. Thread-safe ``publish``; ``close()`` undeclares everything.

    Counters: ``published`` (puts made), ``publish_errors`` (puts that raised),
    ``offline_dropped`` (non-alert messages while no session existed), ``alerts_queued`` /
    ``alerts_queue_dropped`` (alerts held while offline / dropped from a full queue).
    ``connected_after_s`` is how long after start the session opened (0 when at once).
    """

    def __init__(self, cfg: ZenohConfig, worker_id: str | None = None):
        self.cfg = cfg
        self.prefix = cfg.prefix.rstrip("/")
        self.worker_id = worker_id or default_worker_id()
        if not _KEY_CHUNK.fullmatch(self.worker_id):
            raise ConfigError(f"worker id {self.worker_id!r}: use letters, digits, '_', '.', '-'")
        self.session: zenoh.Session | None = None
        self._lock = threading.Lock()  # publisher creation
        self._state = threading.Lock()  # going online vs. publishing while offline
        self._online = False
        self._closed = False
        self._stop = threading.Event()
        self._connector: threading.Thread | None = None
        self._publishers: dict[tuple[int, str], Any] = {}
        self._latest: dict[int, dict[str, Any]] = {}
        self._latest_bytes: dict[int, bytes] = {}
        self._pending: collections.deque[tuple[int, bytes]] = collections.deque()
        self._queryable = self._token = None
        self.published = 0
        self.publish_errors = 0
        self.offline_dropped = 0
        self.alerts_queued = 0
        self.alerts_queue_dropped = 0
        self.connect_attempts = 0
        self.connected_after_s: float | None = None
        self._started_s = time.monotonic()
        # A bad config fails now, with one line, whatever the network does.
        self._zconfig = zenoh_config(cfg)
        try:
            session = self._try_open()
        except ServiceError as e:
            if cfg.mode != "client" or not _unreachable(e.__cause__ or e):
                raise
            log.warning("no Zenoh router at %s yet: starting offline, retrying in the background "
                        "(alerts are queued, up to %d)", ", ".join(cfg.connect) or "(scouting)",
                        ALERT_CACHE_SAMPLES)
            self._connector = threading.Thread(target=self._connect_loop, name="zenoh connector",
                                               daemon=True)
            self._connector.start()
        else:
            self._go_online(session)

    # ---- connection ------------------------------------------------------------------
    def _try_open(self) -> zenoh.Session:
        self.connect_attempts += 1
        try:
            return zenoh.open(self._zconfig)
        except Exception as e:
            raise ServiceError(f"cannot open Zenoh session ({self.cfg.mode}, "
                               f"listen={list(self.cfg.listen)}, connect={list(self.cfg.connect)}): "
                               f"{_zenoh_text(e)}") from e

    def _connect_loop(self) -> None:
        delay = RETRY_MIN_S
        while not self._stop.wait(delay):
            try:
                session = self._try_open()
            except ServiceError as e:
                if self.connect_attempts in (2, 10) or self.connect_attempts % 100 == 0:
                    log.warning("still no Zenoh router (%d attempts): %s", self.connect_attempts,
                                _zenoh_text(e.__cause__ or e))
                delay = min(2 * delay, RETRY_MAX_S)
                continue
            except Exception:  # never let the connector die silently
                log.exception("zenoh connector")
                delay = RETRY_MAX_S
                continue
            if self._stop.is_set():  # closed while this attempt was under way
                session.close()
                return
            self._go_online(session)
            log.info("zenoh session open after %.1f s (%d attempts), %d queued alerts published",
                     self.connected_after_s, self.connect_attempts, self.alerts_queued)
            return

    def _go_online(self, session: zenoh.Session) -> None:
        self._queryable = session.declare_queryable(f"{self.prefix}/vehicle/*/latest", self._on_latest_query)
        self._token = session.liveliness().declare_token(f"{self.prefix}/worker/{self.worker_id}")
        with self._state:
            self.session = session
            self.connected_after_s = time.monotonic() - self._started_s
            while self._pending:  # alerts raised while offline, oldest first
                vehicle_id, payload = self._pending.popleft()
                self._put("alert", payload, vehicle_id)
            self._online = True
        log.info("zenoh %s session %s, worker id %s", self.cfg.mode, session.info.zid(), self.worker_id)

    @property
    def online(self) -> bool:
        """True once a session exists (its router may still be away for a while)."""
        return self._online

    def wait_online(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self._online and time.monotonic() < deadline:
            time.sleep(0.05)
        return self._online

    # ---- publishing ------------------------------------------------------------------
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

    def _put(self, suffix: str, payload: bytes, vehicle_id: int) -> None:
        try:
            self._publisher(vehicle_id, suffix).put(payload)
            self.published += 1
        except Exception as e:  # a closed session or a transport error must not stop the monitor
            self.publish_errors += 1
            if self.publish_errors in (1, 10, 100, 1000) or self.publish_errors % 10000 == 0:
                log.warning("zenoh publish on %s failed (%d so far): %s",
                            self.key(vehicle_id, suffix), self.publish_errors, e)

    def publish(self, suffix: str, payload: bytes, vehicle_id: int) -> None:
        """Put ``payload`` on ``{prefix}/vehicle/{vehicle_id}/{suffix}`` and remember it as latest."""
        latest = self._latest.setdefault(vehicle_id, {})
        latest[suffix] = payload
        self._latest_bytes.pop(vehicle_id, None)
        if not self._online:
            with self._state:
                if not self._online:
                    self._offline(suffix, payload, vehicle_id)
                    return
        self._put(suffix, payload, vehicle_id)

    def _offline(self, suffix: str, payload: bytes, vehicle_id: int) -> None:
        if self._closed:
            return
        if suffix != "alert":
            self.offline_dropped += 1  # the next update (or status tick) replaces it
            return
        if len(self._pending) >= ALERT_CACHE_SAMPLES:
            self._pending.popleft()
            self.alerts_queue_dropped += 1
            if self.alerts_queue_dropped in (1, 100) or self.alerts_queue_dropped % 1000 == 0:
                log.error("no Zenoh router: %d queued alerts dropped (queue of %d full)",
                          self.alerts_queue_dropped, ALERT_CACHE_SAMPLES)
        self._pending.append((vehicle_id, payload))
        self.alerts_queued += 1

    def forget(self, vehicle_id: int, suffix: str) -> None:
        """Drop a stale latest value (a lost vehicle's prediction)."""
        latest = self._latest.get(vehicle_id)
        if latest and latest.pop(suffix, None) is not None:
            self._latest_bytes.pop(vehicle_id, None)

    def report(self) -> dict[str, Any]:
        return {"worker_id": self.worker_id, "online": self._online,
                "connected_after_s": self.connected_after_s, "connect_attempts": self.connect_attempts,
                "published": self.published, "publish_errors": self.publish_errors,
                "offline_dropped": self.offline_dropped, "alerts_queued": self.alerts_queued,
                "alerts_queue_dropped": self.alerts_queue_dropped}

    # ---- the latest queryable ----------------------------------------------------------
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
        self._stop.set()
        with self._state:
            self._closed = True
            if self._pending:
                log.error("zenoh: %d alerts never published (no router until shutdown)", len(self._pending))
        if self._connector is not None:
            self._connector.join(timeout=3.0)
        for pub in list(self._publishers.values()):
            try:
                pub.undeclare()
            except Exception:  # already closed with the session
                pass
        self._publishers.clear()
        for entity in (self._queryable, self._token):
            if entity is None:
                continue
            try:
                entity.undeclare()
            except Exception:
                pass
        if self.session is not None:
            try:
                self.session.close()
            except Exception as e:
                log.debug("zenoh session close: %s", e)
