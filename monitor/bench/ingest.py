"""``uavmon bench ingest``: what receiving telemetry alone costs, before the numeric core.

The service's own ingest (``monitor.ingest.MavlinkIngest``: the UDP reader thread, the frame
checks, one ``Mavsdk`` instance fed through ``raw://``, a MavlinkDirect tap per vehicle) in
this process, under the same simulated fleet as ``bench service`` sent over loopback at 10 Hz.
Each vehicle's inbox is drained by an asyncio task that decodes every message's JSON, the
least the service does with a message; nothing is preprocessed, predicted, published or
stored. Per fleet size: position updates delivered against those sent, MAVSDK callback
drops, inbox drops, datagrams the kernel dropped, and the CPU this costs (cores, the sender thread's own time left out),
split into the event loop thread and the rest (MAVSDK's threads, the reader), and how far
behind the ingest was when the sender stopped (how long the last messages took to drain). That is the
floor under ``bench service``'s CPU per update. It prints a table, writes it as JSON and
never fails on a timing.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import threading
import time

import orjson

from . import write_rows
from .service import _datagrams, _free_port, _send

DEFAULT_SIZES = (10, 50, 100, 200)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, nargs="+", default=list(DEFAULT_SIZES), metavar="N")
    p.add_argument("--duration", type=float, default=15.0, metavar="S", help="measured seconds per size")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ")
    p.add_argument("--out", default="bench-ingest.json", metavar="FILE")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--synchronized", action="store_true",
                   help="every vehicle's telemetry of a tick at the same instant (default: each at "
                        "its own phase)")


def _thread_cpu_s() -> dict[int, float]:
    """CPU seconds (user + system) of each thread of this process, by native id."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / tick
    return out


async def _one_size(n: int, args: argparse.Namespace) -> dict:
    from ..config import ServiceConfig
    from ..ingest import Inbox, MavlinkIngest
    from .. import ingest as ingest_mod

    datagrams, positions_sent = _datagrams(n, args.duration, args.rate, args.seed, args.synchronized)
    port = _free_port(socket.SOCK_DGRAM)
    cfg = ServiceConfig(mavlink=(f"udpin://127.0.0.1:{port}",))
    loop = asyncio.get_running_loop()
    inboxes: dict[int, Inbox] = {}
    positions = [0]
    decoded = [0]

    async def consume(inbox: Inbox) -> None:
        global_position = False  # counted as ``_datagrams`` counts them sent
        while True:
            for _t, _comp, name, fields_json in await inbox.drain():
                orjson.loads(fields_json)  # as the service does
                decoded[0] += 1
                if name == "GLOBAL_POSITION_INT":
                    global_position = True
                    positions[0] += 1
                elif name == "GPS_RAW_INT" and not global_position:
                    positions[0] += 1

    tasks = []

    def on_system(system_id: int, _has_autopilot: bool = False) -> Inbox:
        if system_id not in inboxes:
            inboxes[system_id] = Inbox(loop, cfg.queue_size)
            tasks.append(asyncio.create_task(consume(inboxes[system_id])))
        return inboxes[system_id]

    ingest_mod.mavsdk_callbacks_dropped = 0
    ingest = MavlinkIngest(cfg, on_system)
    await ingest.start()
    stop = threading.Event()
    sender_tid: list[int] = []

    def send() -> None:
        sender_tid.append(threading.get_native_id())
        _send(datagrams, {sid: port for sid in range(1, n + 1)}, stop)

    main_tid = threading.get_native_id()
    cpu0 = _thread_cpu_s()
    t0 = time.monotonic()
    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    while sender.is_alive():
        await asyncio.sleep(0.2)
    wall = time.monotonic() - t0
    # Let the backlog drain: until nothing arrives for 0.5 s (at most 10 s). The time that
    # took is how far the ingest was behind when the sender stopped.
    ended, seen, last_growth = time.monotonic(), decoded[0], time.monotonic()
    while time.monotonic() - last_growth < 0.5 and time.monotonic() - ended < 10.0:
        await asyncio.sleep(0.05)
        if decoded[0] != seen:
            seen, last_growth = decoded[0], time.monotonic()
    backlog_s = last_growth - ended
    cpu1 = _thread_cpu_s()
    spent = {tid: s - cpu0.get(tid, 0.0) for tid, s in cpu1.items() if tid not in sender_tid}
    report = ingest.report()
    for task in tasks:
        task.cancel()
    await ingest.stop()
    return {
        "vehicles": n, "served": len(inboxes),
        "position_updates_sent_per_s": positions_sent / wall,
        "position_updates_delivered_per_s": positions[0] / wall,
        "delivered_share": positions[0] / max(1, positions_sent),
        "messages_decoded_per_s": decoded[0] / wall,
        "mavsdk_callback_drops": report.get("mavsdk_callbacks_dropped", 0),
        "inbox_drops": sum(b.dropped for b in inboxes.values()),
        "udp_buffer_drops": sum(v for k, v in report.items() if k.startswith("udp_buffer_drops")),
        "cpu_cores": sum(spent.values()) / wall,
        "cpu_cores_event_loop": spent.get(main_tid, 0.0) / wall,
        "cpu_ms_per_update": 1e3 * sum(spent.values()) / max(1, positions[0]),
        "backlog_s": backlog_s, "wall_s": wall,
    }


def run(args: argparse.Namespace) -> int:
    rows = []
    for n in args.vehicles:
        row = asyncio.run(_one_size(n, args))
        rows.append(row)
        print(f"{n:4d} vehicles: delivered {row['position_updates_delivered_per_s']:7.0f}/"
              f"{row['position_updates_sent_per_s']:7.0f} position updates/s "
              f"({100 * row['delivered_share']:.1f} %), {row['messages_decoded_per_s']:.0f} messages/s, "
              f"drops mavsdk {row['mavsdk_callback_drops']} inbox {row['inbox_drops']} udp {row['udp_buffer_drops']}, "
              f"cpu {row['cpu_cores']:.2f} cores (event loop {row['cpu_cores_event_loop']:.2f}), "
              f"{row['cpu_ms_per_update']:.2f} ms per update, behind by {row['backlog_s']:.2f} s at the end",
              flush=True)
    write_rows(args.out, rows, rate_hz=args.rate, duration_s=args.duration)
    return 0
