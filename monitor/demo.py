"""``uavmon demo``: a simulated fleet, the service, and a live terminal view.

Starts the simulator (a few vehicles over MAVLink/UDP on loopback), the service with its
embedded Zenoh peer, an example geofence and ``./uavmon-demo.db``, then shows what an
operator would subscribe to (a separate Zenoh session on ``uavmon/vehicle/**``): each
vehicle's state, position, predicted position at 5 s with its envelope radius, and alerts.
Ctrl-C ends it cleanly; ``--duration`` ends it by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import sys
import threading
import time
from importlib import resources
from pathlib import Path

from . import config as config_mod

DEMO_FENCES = "demo_fences.geojson"
MISSION_S = 900.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, default=3)
    p.add_argument("--duration", type=float, metavar="S", help="end by itself after S seconds")
    p.add_argument("--db", default="uavmon-demo.db", help="history database (default ./uavmon-demo.db)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--refresh", type=float, default=1.0, metavar="S", help="view refresh period")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class View:
    """The latest of each key per vehicle, fed from Zenoh callbacks (dict writes only)."""

    def __init__(self):
        self.latest: dict[int, dict[str, dict]] = {}
        self.alerts: dict[str, dict] = {}  # by alert id, the latest refresh last

    def on_sample(self, sample) -> None:
        parts = str(sample.key_expr).split("/")
        try:
            vid, kind = int(parts[-2]), parts[-1]
            payload = json.loads(bytes(sample.payload.to_bytes()))
        except (ValueError, IndexError):
            return
        self.latest.setdefault(vid, {})[kind] = payload
        if kind == "alert":  # a standing alert is refreshed: one line per alert, not per refresh
            self.alerts.pop(payload.get("id"), None)
            self.alerts[payload.get("id")] = payload

    def render(self, elapsed_s: float) -> str:
        lines = [f"uavmon demo — {elapsed_s:5.0f} s — {len(self.latest)} vehicles",
                 f"{'id':>3} {'status':7} {'state':8} {'conf':>4} {'lat':>10} {'lon':>10} {'alt m':>6}"
                 f" {'lat+5s':>10} {'lon+5s':>10} {'r95 m':>6}  alert"]
        for vid in sorted(self.latest):
            d = self.latest[vid]
            tel, st, pr = d.get("telemetry", {}), d.get("state", {}), d.get("prediction", {})
            status = d.get("status", {}).get("status", "?")
            k = (pr.get("horizons_s") or []).index(5.0) if 5.0 in (pr.get("horizons_s") or []) else None
            plat = pr["lat_deg"][k] if k is not None else float("nan")
            plon = pr["lon_deg"][k] if k is not None else float("nan")
            rad = pr["radii_m"][k] if k is not None else float("nan")
            al = d.get("alert", {})
            alert = f"{al.get('level')} {al.get('fence')}" if al and al.get("level") != "clear" else ""
            lines.append(f"{vid:>3} {status:7} {st.get('state', '?'):8} {st.get('confidence') or 0:4.2f}"
                         f" {tel.get('lat_deg') or 0:10.6f} {tel.get('lon_deg') or 0:10.6f}"
                         f" {tel.get('alt_m') or 0:6.1f} {plat:10.6f} {plon:10.6f} {rad:6.1f}  {alert}")
        for a in list(self.alerts.values())[-5:]:
            lines.append(f"  alert {a.get('level'):8} vehicle {a.get('vehicle_id')}: {a.get('message')}")
        return "\n".join(lines)


async def _demo(args: argparse.Namespace) -> int:
    import zenoh

    from .run_cli import serve
    from .sim import SimSpec, send_udp

    udp, zport = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    fence_file = resources.files("monitor") / "data" / DEMO_FENCES
    cfg = config_mod.replace(
        config_mod.load(None),
        service={"mavlink": (f"udpin://127.0.0.1:{udp}",)},
        zenoh={"listen": (f"tcp/127.0.0.1:{zport}",)},
        database={"path": args.db},
        geofence={"files": (str(fence_file),)},
    )
    stop = threading.Event()
    duration = args.duration or float("inf")

    def fly() -> None:
        # Missions of at most MISSION_S each (the simulator integrates a mission up front),
        # a new one, from a new seed, until the demo ends.
        k = 0
        while not stop.is_set():
            spec = SimSpec(vehicles=args.vehicles, seed=args.seed + k,
                           duration_s=min(MISSION_S, duration + 5.0))
            send_udp(spec, "127.0.0.1", udp, 1.0, stop)
            k += 1

    sim = threading.Thread(target=fly, daemon=True)

    zc = zenoh.Config()
    zc.insert_json5("mode", '"client"')
    zc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{zport}"]))
    zc.insert_json5("scouting/multicast/enabled", "false")
    view = View()
    holder: dict = {}
    service_task = asyncio.create_task(serve(cfg, None, lambda s: holder.setdefault("service", s)))
    while "service" not in holder or not holder["service"].started.is_set():
        if service_task.done():
            return service_task.result() and 1
        await asyncio.sleep(0.05)
    session = zenoh.open(zc)
    sub = session.declare_subscriber(f"{cfg.zenoh.prefix}/vehicle/**", view.on_sample)
    sim.start()
    t0 = time.monotonic()
    tty = sys.stdout.isatty()
    try:
        while time.monotonic() - t0 < duration and not service_task.done():
            await asyncio.sleep(args.refresh)
            text = view.render(time.monotonic() - t0)
            print(("\x1b[2J\x1b[H" if tty else "") + text + ("" if tty else "\n"), flush=True)
    except asyncio.CancelledError:
        pass
    finally:
        stop.set()
        holder["service"].stop()
        await service_task
        sub.undeclare()
        session.close()
    report = holder["service"].report()
    db = Path(args.db).resolve()
    print(f"\n{report['processed']} updates from {len(report['vehicles'])} vehicles "
          f"(receipt-to-publish latency p50 {report['latency_p50_ms']:.1f} ms, "
          f"p99 {report['latency_p99_ms']:.1f} ms).")
    print(f"History database: {db}  (try: uavmon history flights --db {args.db})")
    print(f"Zenoh keys: {cfg.zenoh.prefix}/vehicle/{{id}}/telemetry|state|prediction|alert|status, "
          f"queryable {cfg.zenoh.prefix}/vehicle/{{id}}/latest (listened on tcp/127.0.0.1:{zport}).")
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        return asyncio.run(_demo(args))
    except KeyboardInterrupt:
        return 0
