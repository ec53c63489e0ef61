"""``uavmon run``: the config file, the flags that override it, and the service."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging

from . import config as config_mod
from .config import Config

log = logging.getLogger("uavmon.run")


def add_service_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="service config (TOML); flags override it")
    p.add_argument("--mavlink", metavar="URL", action="append",
                   help="where MAVLink arrives (repeatable): udpin://HOST:PORT, tcp://HOST:PORT, "
                        "serial://DEVICE:BAUD (default udpin://0.0.0.0:14550)")
    p.add_argument("--zenoh-listen", metavar="ENDPOINT", action="append", help="e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append", help="e.g. tcp/router:7447")
    p.add_argument("--zenoh-mode", choices=["peer", "client", "router"])
    p.add_argument("--db", metavar="FILE", help="history database (SQLite)")
    p.add_argument("--geofence", metavar="FILE", action="append", help="GeoJSON or QGC .plan (repeatable)")
    p.add_argument("--active", action="store_true", default=None,
                   help="let MAVSDK talk to the vehicles (default: passive, send nothing)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_service_arguments(p)
    p.add_argument("--duration", type=float, metavar="S", help="stop by itself after S seconds")
    p.add_argument("--report", metavar="FILE", help="write the service's counters as JSON on exit")


def config_from_args(args: argparse.Namespace) -> Config:
    cfg = config_mod.load(args.config)
    zenoh_over = {"listen": tuple(args.zenoh_listen) if args.zenoh_listen else None,
                  "connect": tuple(args.zenoh_connect) if args.zenoh_connect else None,
                  "mode": args.zenoh_mode}
    if args.zenoh_connect and not args.zenoh_mode and not args.zenoh_listen:
        zenoh_over["mode"] = "client"
    return config_mod.replace(
        cfg,
        service={"mavlink": tuple(args.mavlink) if args.mavlink else None, "active": args.active},
        zenoh=zenoh_over,
        database={"path": args.db},
        geofence={"files": tuple(args.geofence) if args.geofence else None},
    )


def load_fences(cfg: Config) -> tuple[list, dict[int, list]]:
    """The service-wide fences and those given per vehicle, validated (FenceError on a bad file)."""
    files = list(cfg.geofence.files)
    per_vehicle_files = cfg.geofence.per_vehicle
    if not files and not per_vehicle_files:
        return [], {}
    from alerts.fences import load_fences as load

    fences = [f for path in files for f in load(str(config_mod.check_path("geofence", path)))]
    per_vehicle = {}
    for sid, paths in per_vehicle_files.items():
        try:
            key = int(sid)
        except ValueError:
            raise config_mod.ConfigError(f"geofence.per_vehicle: {sid!r} is not a system id") from None
        per_vehicle[key] = [f for path in paths for f in load(str(config_mod.check_path(
            f"geofence.per_vehicle.{sid}", path)))]
    return fences, per_vehicle


async def serve(cfg: Config, duration_s: float | None = None, service_ready=None):
    from .service import Service

    fences, per_vehicle = load_fences(cfg)
    service = Service(cfg, fences, per_vehicle)
    if service_ready is not None:
        service_ready(service)
    task = asyncio.create_task(service.run())
    if duration_s:
        done, _ = await asyncio.wait({task}, timeout=duration_s)
        if not done:
            service.stop()
    await task
    return service


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    service = asyncio.run(serve(cfg, args.duration))
    report = service.report()
    log.info("processed %d updates from %d vehicles; latency p50 %.1f ms, p99 %.1f ms",
             report["processed"], len(report["vehicles"]), report["latency_p50_ms"], report["latency_p99_ms"])
    if args.report:
        with open(args.report, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1, default=str)
    return 0
