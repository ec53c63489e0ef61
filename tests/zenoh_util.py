"""Helpers for the Zenoh tests: a router process on loopback, client sessions, certificates.

There is no ``zenohd`` binary here: a Python process that opens ``zenoh.open`` with
``mode: "router"`` is a router. ``Router`` starts one from a JSON5 file of ``deploy/zenoh``
(or none) with some keys overridden, can SIGKILL it and start it again on the same port.
``make_certs`` writes a certificate authority, a server certificate for 127.0.0.1 and client
certificates with the ``openssl`` command line, into a test's ``tmp_path``. ``MavlinkFeed``
sends HEARTBEAT + GLOBAL_POSITION_INT + ATTITUDE at 10 Hz per vehicle over UDP with
pymavlink, the least a ``uavmon run`` needs to publish.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from monitor.bus import RECONNECT

from .conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
DEPLOY_ZENOH = ROOT / "deploy" / "zenoh"

# The router: a config file (or "-"), overrides as a JSON object {key: value}, then it serves
# until its stdin closes or it is killed. "ready" on stdout once its listener is bound; its
# logs (RUST_LOG) go to stderr.
_ROUTER_MAIN = r"""
import json, os, sys, zenoh
ready = os.fdopen(os.dup(1), "w")
os.dup2(2, 1)  # Zenoh logs on stdout: send them to the log file with stderr
zenoh.init_log_from_env_or("error")
path, overrides = sys.argv[1], json.loads(sys.argv[2])
conf = zenoh.Config.from_file(path) if path != "-" else zenoh.Config()
for key, value in overrides.items():
    conf.insert_json5(key, json.dumps(value))
session = zenoh.open(conf)
print("ready", file=ready, flush=True)
try:
    sys.stdin.read()
except KeyboardInterrupt:
    pass
session.close()
"""


class Router:
    """A Zenoh router in its own process, listening on ``{proto}/127.0.0.1:{port}``."""

    def __init__(self, config_file: str | Path | None = None, overrides: dict[str, Any] | None = None,
                 proto: str = "tcp", port: int | None = None, env: dict[str, str] | None = None):
        self.config_file = str(config_file) if config_file else "-"
        self.proto, self.port_chosen = proto, port is None
        self.overrides = {"mode": "router", "scouting/multicast/enabled": False, **(overrides or {})}
        self._listen_on(port or free_port(socket.SOCK_STREAM))
        self.proc: subprocess.Popen | None = None
        self.log = None
        self.env = dict(env or {})
        self.started_at = 0.0

    def start(self, timeout_s: float = 15.0) -> "Router":
        deadline = time.monotonic() + timeout_s
        while True:  # the port may still be held for a moment after a kill
            self.log = tempfile.TemporaryFile(mode="w+")  # a pipe could fill and stall the router
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _ROUTER_MAIN, self.config_file, json.dumps(self.overrides)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True,
                env={**os.environ, **self.env})
            line = self.proc.stdout.readline().strip()
            if line == "ready":
                self.started_at = time.monotonic()
                return self
            self.proc.wait()
            err = self.read_log()
            if time.monotonic() > deadline:
                raise RuntimeError(f"router did not start on {self.endpoint}:\n{err[-2000:]}")
            if self.port_chosen and not self.started_at and "Address already in use" in err:
                self._listen_on(free_port(socket.SOCK_STREAM))  # taken between its choice and the bind
            time.sleep(0.3)

    def _listen_on(self, port: int) -> None:
        self.port = port
        self.endpoint = f"{self.proto}/127.0.0.1:{port}"
        self.overrides["listen/endpoints"] = [self.endpoint]

    def kill(self) -> None:
        """SIGKILL: the router vanishes without closing anything, as in a crash."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)
        self._close_pipes()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=5)
            except (subprocess.TimeoutExpired, OSError):
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._close_pipes()

    def read_log(self) -> str:
        """What the router wrote on stderr so far (RUST_LOG in ``env`` makes it talk)."""
        if self.log is None or self.log.closed:
            return ""
        self.log.seek(0)
        return self.log.read()

    def _close_pipes(self) -> None:
        if self.proc:
            for pipe in (self.proc.stdin, self.proc.stdout):
                try:
                    if pipe:
                        pipe.close()
                except OSError:
                    pass

    def __enter__(self) -> "Router":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.kill()


def client_config(endpoint: str, config_file: str | Path | None = None,
                  overrides: dict[str, Any] | None = None) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    # Consumers retry a lost router as the service does.
    settings = {"mode": "client", "connect/endpoints": [endpoint], "connect/retry": RECONNECT,
                "scouting/multicast/enabled": False, **(overrides or {})}
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_client(endpoint: str, config_file: str | Path | None = None,
                overrides: dict[str, Any] | None = None, timeout_s: float = 10.0) -> zenoh.Session:
    """A client session, retried until the router answers (it may be starting)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(client_config(endpoint, config_file, overrides))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def liveliness_tokens(session: zenoh.Session, key: str, expected: list[str],
                      timeout_s: float = 5.0) -> list[str]:
    """The tokens a liveliness query on ``key`` returns, sorted; asked again while they differ
    from ``expected`` (a query can come back empty while the router is still settling)."""
    deadline = time.monotonic() + timeout_s
    while True:
        present = sorted(str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=2.0) if r.ok)
        if present == sorted(expected) or time.monotonic() > deadline:
            return present
        time.sleep(0.2)


def write_config(path: Path, base: str | Path | None, overrides: dict[str, Any]) -> Path:
    """A deploy JSON5 file with some keys overridden (certificate paths), written as JSON."""
    conf = zenoh.Config.from_file(str(base)) if base else zenoh.Config()
    for key, value in overrides.items():
        conf.insert_json5(key, json.dumps(value))
    path.write_text(str(conf), encoding="utf-8")
    return path


class Inbox:
    """A thread-safe list of (key, payload dict or None, arrival time) from a Zenoh callback."""

    def __init__(self):
        self.lock = threading.Lock()
        self.items: list[tuple[str, Any, float]] = []

    def __call__(self, sample) -> None:
        raw = bytes(sample.payload.to_bytes())
        try:
            payload = json.loads(raw) if raw else None
        except ValueError:
            payload = raw
        with self.lock:
            self.items.append((str(sample.key_expr), payload, time.monotonic()))

    def payloads(self, suffix: str = "") -> list:
        with self.lock:
            return [p for k, p, _ in self.items if k.endswith(suffix)]

    def keys(self) -> list[str]:
        with self.lock:
            return [k for k, _, _ in self.items]

    def wait(self, predicate, timeout_s: float) -> bool:
        return wait_until(lambda: predicate(self), timeout_s)


def wait_until(condition, timeout_s: float) -> bool:
    """Poll ``condition()`` every 50 ms until it holds or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return bool(condition())


# ---- certificates ----------------------------------------------------------------------


@dataclass(frozen=True)
class Certs:
    ca: Path
    server_cert: Path
    server_key: Path
    clients: dict[str, tuple[Path, Path]]  # common name → (certificate, key)
    rogue_ca: Path  # a second authority that signed nothing the router trusts
    rogue_cert: Path
    rogue_key: Path


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _authority(d: Path, name: str) -> tuple[Path, Path]:
    key, cert = d / f"{name}.key", d / f"{name}.pem"
    ext = d / f"{name}.ext"
    ext.write_text("basicConstraints=critical,CA:TRUE\nkeyUsage=critical,keyCertSign,cRLSign\n"
                   "subjectKeyIdentifier=hash\n")
    _openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", key.name, cwd=d)
    _openssl("req", "-x509", "-new", "-key", key.name, "-sha256", "-days", "2", "-subj", f"/CN={name}",
             "-extensions", "v3", "-config", _req_config(d, name, ext), "-out", cert.name, cwd=d)
    return cert, key


def _req_config(d: Path, name: str, ext: Path) -> str:
    cnf = d / f"{name}.cnf"
    cnf.write_text("[req]\ndistinguished_name=dn\n[dn]\n[v3]\n" + ext.read_text())
    return cnf.name


def _leaf(d: Path, ca: tuple[Path, Path], name: str, server: bool) -> tuple[Path, Path]:
    key, csr, cert, ext = d / f"{name}.key", d / f"{name}.csr", d / f"{name}.pem", d / f"{name}.ext"
    usage = "serverAuth" if server else "clientAuth"
    san = "subjectAltName=IP:127.0.0.1,DNS:localhost\n" if server else f"subjectAltName=DNS:{name}\n"
    ext.write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                   f"extendedKeyUsage={usage}\n{san}")
    _openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", f"{name}.sec1", cwd=d)
    _openssl("pkcs8", "-topk8", "-nocrypt", "-in", f"{name}.sec1", "-out", key.name, cwd=d)
    _openssl("req", "-new", "-key", key.name, "-subj", f"/CN={name}", "-out", csr.name, cwd=d)
    _openssl("x509", "-req", "-in", csr.name, "-CA", ca[0].name, "-CAkey", ca[1].name, "-CAcreateserial",
             "-sha256", "-days", "2", "-extfile", ext.name, "-out", cert.name, cwd=d)
    return cert, key


def make_certs(d: Path, clients: tuple[str, ...] = ("uavmon-service", "uavmon-consumer")) -> Certs:
    """A CA, a server certificate for 127.0.0.1/localhost, one client certificate per name."""
    d.mkdir(parents=True, exist_ok=True)
    ca = _authority(d, "uavmon-test-ca")
    server = _leaf(d, ca, "router", server=True)
    issued = {name: _leaf(d, ca, name, server=False) for name in clients}
    rogue = _authority(d, "rogue-ca")
    rogue_leaf = _leaf(d, rogue, "rogue", server=False)
    return Certs(ca[0], server[0], server[1], issued, rogue[0], rogue_leaf[0], rogue_leaf[1])


# ---- MAVLink traffic -------------------------------------------------------------------


class MavlinkFeed:
    """Vehicles sending HEARTBEAT (1 Hz), GLOBAL_POSITION_INT and ATTITUDE (10 Hz) over UDP.

    Each vehicle flies east at ``speed_m_s`` from ``(lat_deg, lon_deg)`` at 100 m AMSL; run it
    in a thread with ``start()`` and end it with ``stop()``.
    """

    def __init__(self, port: int, system_ids: tuple[int, ...], lat_deg: float = 47.3977,
                 lon_deg: float = 8.5456, speed_m_s: float = 5.0, host: str = "127.0.0.1"):
        self.addr = (host, port)
        self.system_ids = system_ids
        self.lat_deg, self.lon_deg, self.speed_m_s = lat_deg, lon_deg, speed_m_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0

    def start(self) -> "MavlinkFeed":
        self._thread = threading.Thread(target=self._run, name="mavlink feed", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        class _Buf:
            data = b""

            def write(self, b):
                self.data += b

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        links = {}
        for sid in self.system_ids:
            buf = _Buf()
            links[sid] = (buf, mavlink2.MAVLink(buf, srcSystem=sid, srcComponent=1))
        t0 = time.monotonic()
        k = 0
        try:
            while not self._stop.is_set():
                t = time.monotonic() - t0
                for sid, (buf, mav) in links.items():
                    if k % 10 == 0:
                        mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                           mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0, mavlink2.MAV_STATE_ACTIVE)
                    east_m = self.speed_m_s * t
                    lat = self.lat_deg + 1e-4 * (sid - 1)
                    lon = self.lon_deg + math.degrees(east_m / (6378137.0 * math.cos(math.radians(lat))))
                    mav.global_position_int_send(int(t * 1000), int(lat * 1e7), int(lon * 1e7), 100_000,
                                                 60_000, 0, int(self.speed_m_s * 100), 0, 9000)
                    mav.attitude_send(int(t * 1000), 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0)
                    sock.sendto(buf.data, self.addr)
                    buf.data = b""
                    self.sent += 1
                k += 1
                self._stop.wait(max(0.0, t0 + 0.1 * k - time.monotonic()))
        finally:
            sock.close()


def uavmon_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "monitor.cli", *args]


class Proc:
    """A ``uavmon`` subprocess whose output (stdout and stderr) is collected by a thread."""

    def __init__(self, *args: str, env: dict[str, str] | None = None):
        self.args = args
        self.popen = subprocess.Popen(uavmon_cmd(*args), cwd=ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True, bufsize=1,
                                      env={**os.environ, **(env or {})})
        self.pid = self.popen.pid
        self._lock = threading.Lock()
        self._lines: list[tuple[float, str]] = []
        self._reader = threading.Thread(target=self._read, name=f"uavmon {args[0]} output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for text in self.popen.stdout:
            with self._lock:
                self._lines.append((time.monotonic(), text.rstrip("\n")))

    def lines(self) -> list[str]:
        with self._lock:
            return [t for _, t in self._lines]

    def timed_lines(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self._lines)

    def output(self) -> str:
        return "\n".join(self.lines())

    def wait_for(self, text: str, timeout_s: float) -> bool:
        """True once a line containing ``text`` appeared (False on timeout or exit)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in line for line in self.lines()):
                return True
            if self.popen.poll() is not None:
                self._reader.join(timeout=2)
                return any(text in line for line in self.lines())
            time.sleep(0.05)
        return False

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL if it does not end; the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
        try:
            self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(timeout=10)
        self._reader.join(timeout=5)
        return self.popen.returncode

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(timeout=10)
        self._reader.join(timeout=5)


def write_circle_fence(path: Path, lat_deg: float = 47.3977, lon_deg: float = 8.5456,
                       radius_m: float = 400.0, name: str = "no-fly") -> Path:
    """An exclusion circle around the ``MavlinkFeed`` start: breach alerts at once."""
    fence = {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"name": name, "type": "exclusion", "radius_m": radius_m},
        "geometry": {"type": "Point", "coordinates": [lon_deg, lat_deg]}}]}
    path.write_text(json.dumps(fence), encoding="utf-8")
    return path
