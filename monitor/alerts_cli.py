"""``uavmon alerts``: the alert stream as an operator or safety officer receives it.

Live: an advanced Zenoh subscriber with history and recovery on
``{prefix}/vehicle/{id|*}/alert`` — it asks the services' alert caches for what was raised
before it joined (``--history``) and recovers alerts missed while a router was away (the
services' advanced publishers keep the last 1000 alerts of each vehicle and send a
heartbeat every 0.5 s, from which a gap is seen and fetched). Alerts the caches no longer
hold are reported on stderr ("... alerts lost"), never silently skipped. ``--workers`` also
shows the service workers coming and going (their liveliness tokens
``{prefix}/worker/{worker_id}``). With ``--follow`` and no router yet, it waits for one.
From a database (``--db``): the ``alerts`` table, oldest first. One line per alert;
``--json`` prints the payloads instead (worker lines as ``{"worker": ..., "status": ...}``).
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time

from .config import ZenohConfig
from .errors import ConfigError

LEVELS = ("advisory", "warning", "breach", "clear")
#: Alerts waiting between Zenoh's callback thread and the printing loop.
INBOX_SIZE = 10000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--follow", action="store_true", help="keep following the live stream")
    p.add_argument("--vehicle", type=int, metavar="ID", help="only this system id")
    p.add_argument("--level", choices=LEVELS, help="only this level (and, for advisory/warning, above)")
    p.add_argument("--db", metavar="FILE", help="read a history database instead of the live stream")
    p.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint of a service or router (e.g. tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config (TLS, credentials), e.g. deploy/zenoh/consumer-acl.json5")
    p.add_argument("--prefix", default="uavmon")
    p.add_argument("--history", type=float, default=60.0, metavar="S",
                   help="on joining, fetch alerts raised in the last S seconds (default 60)")
    p.add_argument("--workers", action="store_true",
                   help="also show service workers appearing and vanishing (liveliness)")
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


def subscribe_workers(session, prefix: str, callback):
    """``callback(worker_id, online)`` for every worker present now and every change later."""
    import zenoh

    def on_token(sample) -> None:  # Zenoh thread: hand over, nothing else
        worker = str(sample.key_expr).rsplit("/", 1)[-1]
        callback(worker, sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(f"{prefix}/worker/*", on_token, history=True)


def run(args: argparse.Namespace) -> int:
    if args.db:
        return _from_db(args)
    from .bus import open_session

    if not args.connect and not args.zenoh_config:
        raise ConfigError("uavmon alerts: give --connect ENDPOINT (or --zenoh-config FILE, or --db FILE)")
    cfg = ZenohConfig(mode="client", connect=tuple(args.connect or ()),
                      config_file=args.zenoh_config or "", prefix=args.prefix)
    # Without a router yet: wait for one when following, fail with one line otherwise.
    wait_s = (args.duration or math.inf) if args.follow else 0.0
    if wait_s:
        print(f"uavmon alerts: connecting to {', '.join(cfg.connect) or args.zenoh_config} ...",
              file=sys.stderr, flush=True)
    session = open_session(cfg, retry_for_s=wait_s)
    inbox: queue.Queue = queue.Queue(INBOX_SIZE)
    dropped = 0

    def hand_over(item) -> None:
        nonlocal dropped
        try:
            inbox.put_nowait(item)
        except queue.Full:
            dropped += 1

    def on_sample(sample) -> None:  # Zenoh thread: hand over, nothing else
        hand_over(("alert", bytes(sample.payload.to_bytes())))

    def on_miss(miss) -> None:
        hand_over(("miss", (str(miss.source.zid), miss.nb)))

    sub = subscribe_alerts(session, args.prefix, args.vehicle, args.history, on_sample)
    miss_listener = sub.sample_miss_listener(on_miss)
    workers = subscribe_workers(session, args.prefix, lambda w, up: hand_over(("worker", (w, up)))) \
        if args.workers else None
    deadline = time.monotonic() + args.duration if args.duration else None
    if not args.follow and deadline is None:
        deadline = time.monotonic() + 3.0  # without --follow: what history gives, then stop
    shown = lost = 0
    try:
        while deadline is None or time.monotonic() < deadline:
            try:
                kind, item = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            if kind == "miss":
                zid, n = item
                lost += n
                print(f"uavmon alerts: {n} alerts from service session {zid} lost (no longer in its "
                      f"cache)", file=sys.stderr, flush=True)
                continue
            if kind == "worker":
                worker, up = item
                status = "online" if up else "offline"
                print(json.dumps({"worker": worker, "status": status}) if args.json
                      else f"worker {worker} {status}", flush=True)
                continue
            try:
                alert = json.loads(item)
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
        for entity in (workers, miss_listener, sub):
            if entity is not None:
                entity.undeclare()
        session.close()
    if dropped:
        print(f"uavmon alerts: {dropped} notifications dropped (printing fell behind)", file=sys.stderr)
    sys.stdout.flush()
    return 0
