"""``uavmon alerts``: the alert stream as an operator or safety officer receives it.

Live: an advanced Zenoh subscriber with history and recovery on
``{prefix}/vehicle/{id|*}/alert`` — it asks the services' alert caches for what was raised
before it joined (``--history``) and recovers alerts missed while a router was away. From a
database (``--db``): the ``alerts`` table, oldest first. One line per alert; ``--json`` prints
the payloads instead.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time

from .config import ZenohConfig
from .errors import ConfigError

LEVELS = ("advisory", "warning", "breach", "clear")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--follow", action="store_true", help="keep following the live stream")
    p.add_argument("--vehicle", type=int, metavar="ID", help="only this system id")
    p.add_argument("--level", choices=LEVELS, help="only this level (and, for advisory/warning, above)")
    p.add_argument("--db", metavar="FILE", help="read a history database instead of the live stream")
    p.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint of a service or router (e.g. tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (TLS, credentials)")
    p.add_argument("--prefix", default="uavmon")
    p.add_argument("--history", type=float, default=60.0, metavar="S",
                   help="on joining, fetch alerts raised in the last S seconds (default 60)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--count", type=int, metavar="N", help="stop after N alerts")
    p.add_argument("--json", action="store_true", help="print JSON payloads, one per line")


def wanted(alert: dict, vehicle: int | None, level: str | None) -> bool:
    if vehicle is not None and alert.get("vehicle_id") != vehicle:
        return False
    if level is None or level == "clear":
        return level is None or alert.get("level") == "clear"
    order = {"advisory": 0, "warning": 1, "breach": 2}
    return alert.get("level") in order and order[alert["level"]] >= order[level]


def line(alert: dict) -> str:
    t = alert.get("t")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t)) if isinstance(t, (int, float)) else "?"
    ttb = alert.get("time_to_breach_s")
    ttb_text = f" in {ttb:.1f} s" if isinstance(ttb, (int, float)) and alert.get("level") != "breach" else ""
    return (f"{when}Z {alert.get('level', '?'):8} vehicle {alert.get('vehicle_id')} "
            f"fence {alert.get('fence')!r}{ttb_text}: {alert.get('message', '')}")


def _from_db(args: argparse.Namespace) -> int:
    from .store import open_existing

    store = open_existing(args.db)
    try:
        for row in store.alerts():
            alert = {**row, "t": row.get("t")}
            if wanted(alert, args.vehicle, args.level):
                print(json.dumps(alert) if args.json else line(alert))
    finally:
        store.close()
    return 0


def subscribe_alerts(session, prefix: str, vehicle: int | None, history_s: float, callback):
    """An advanced subscriber with history (late join) and recovery (missed samples)."""
    import zenoh.ext as zext

    key = f"{prefix}/vehicle/{vehicle if vehicle is not None else '*'}/alert"
    return zext.declare_advanced_subscriber(
        session, key, callback,
        history=zext.HistoryConfig(detect_late_publishers=True, max_age=history_s),
        recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        subscriber_detection=True,
    )


def run(args: argparse.Namespace) -> int:
    if args.db:
        return _from_db(args)
    from .bus import open_session

    if not args.connect and not args.zenoh_config:
        raise ConfigError("uavmon alerts: give --connect ENDPOINT (or --zenoh-config FILE, or --db FILE)")
    cfg = ZenohConfig(mode="client", connect=tuple(args.connect or ()),
                      config_file=args.zenoh_config or "", prefix=args.prefix)
    session = open_session(cfg)
    inbox: queue.Queue = queue.Queue()

    def on_sample(sample) -> None:  # Zenoh thread: hand over, nothing else
        inbox.put(bytes(sample.payload.to_bytes()))

    sub = subscribe_alerts(session, args.prefix, args.vehicle, args.history, on_sample)
    deadline = time.monotonic() + args.duration if args.duration else None
    if not args.follow and deadline is None:
        deadline = time.monotonic() + 3.0  # without --follow: what history gives, then stop
    shown = 0
    try:
        while deadline is None or time.monotonic() < deadline:
            try:
                payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                alert = json.loads(payload)
            except ValueError:
                continue
            if not wanted(alert, args.vehicle, args.level):
                continue
            print(json.dumps(alert) if args.json else line(alert), flush=True)
            shown += 1
            if args.count and shown >= args.count:
                break
    except KeyboardInterrupt:
        pass
    finally:
        sub.undeclare()
        session.close()
    sys.stdout.flush()
    return 0
