"""``uavmon bench service``: the whole service under a simulated fleet, on loopback.

For each fleet size it starts ``uavmon run`` worker processes (real MAVSDK, real Zenoh,
a real SQLite file each; ``--per-worker`` vehicles per worker), replays a pre-generated
simulator stream to them over UDP in real time at 10 Hz (one datagram per vehicle and tick,
at the vehicle's own phase, or with ``--synchronized`` all vehicles' at once), subscribes to
every prediction with a separate Zenoh session, and reports: vehicles served, position updates sent and
processed per second (position updates that reached a pipeline, against those sent),
receipt-to-publish latency p50 / p99 of every update predicted over the run, all workers
together (measured inside the service from the moment a sample was received to the moment
its prediction was put on Zenoh; ``monitor.latency``),
MAVSDK callback drops, inbox drops and datagrams the kernel dropped for a full socket
buffer, CPU (cores used, summed over workers and their MAVSDK and history-writer
processes) and peak RSS (likewise). ``--pin`` gives each worker's event loop a CPU of its own where there
are CPUs to spare (``service.loop_cpus``), everything else the rest.
It prints a table and writes it as JSON. It never fails on a timing.
"""

from __future__ import annotations

import argparse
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
from collections import defaultdict
from pathlib import Path

import numpy as np

from .. import config
from ..errors import ServiceError
from ..latency import LatencyHistogram
from ..pipeline import warm_up
from . import write_rows

DEFAULT_SIZES = (1, 10, 50, 100, 200)
#: How long (s) a worker may take from its start to answering on Zenoh (its warm-up included).
START_TIMEOUT_S = 60.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, nargs="+", default=list(DEFAULT_SIZES), metavar="N")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="measured seconds per size")
    p.add_argument("--per-worker", type=int, default=100, metavar="N",
                   help="vehicles per uavmon run worker process (default 100)")
    p.add_argument("--rate", type=float, default=10.0, metavar="HZ")
    p.add_argument("--out", default="bench-service.json", metavar="FILE")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--synchronized", action="store_true",
                   help="every vehicle's telemetry of a tick at the same instant (default: each at "
                        "its own phase)")
    p.add_argument("--pin", action="store_true",
                   help="give worker i's event loop CPU i (modulo the CPUs), and its other threads, its "
                        "processes and this bench the CPUs left (service.loop_cpus / helper_cpus)")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _datagrams(n: int, duration_s: float, rate_hz: float, seed: int, synchronized: bool = False):
    """[(t_offset_s, system_id, bytes)] grouped per vehicle and tick, and position updates sent
    (GLOBAL_POSITION_INT, and as the service takes them, a vehicle's GPS_RAW_INT before its
    first GLOBAL_POSITION_INT).

    A vehicle's datagrams go out at its own phase within the tick (drawn uniformly, seeded),
    as vehicles on their own clocks send them. ``synchronized``: every vehicle's at the tick
    itself, all at once (the worst case)."""
    from ..sim import SensorSpec, SimSpec, simulate

    spec = SimSpec(vehicles=n, seed=seed, duration_s=duration_s + 3.0, rate_hz=rate_hz,
                   sensors=SensorSpec(dropouts=False))
    messages, _ = simulate(spec)
    ticks: dict[tuple[int, int], bytearray] = defaultdict(bytearray)
    t0 = None
    positions = 0
    global_position: set[int] = set()  # vehicles that have sent a GLOBAL_POSITION_INT
    for t, sid, data in messages:
        t0 = t if t0 is None else t0
        ticks[(int((t - t0) * rate_hz), sid)] += data
        if data[0] == 0xFD and data[8] == 0 and data[9] == 0:
            if data[7] == 33:
                global_position.add(sid)
                positions += 1
            elif data[7] == 24 and sid not in global_position:
                positions += 1
    phase = defaultdict(float)
    if not synchronized:
        rng = np.random.default_rng(seed)
        phase.update({sid: rng.uniform(0.0, 1.0 / rate_hz) for sid in sorted({sid for _, sid in ticks})})
    out = sorted((k / rate_hz + phase[sid], sid, bytes(d)) for (k, sid), d in ticks.items())
    return out, positions


def _send(datagrams, ports: dict[int, int], stop: threading.Event) -> float:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    start = time.monotonic()
    for t, sid, data in datagrams:
        if stop.is_set():
            break
        delay = start + t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        sock.sendto(data, ("127.0.0.1", ports[sid]))
    sock.close()
    return time.monotonic() - start


def _tree_sum(p, measure) -> float:
    """``measure(process)`` summed over a worker and its children (the history writer)."""
    import psutil

    try:
        procs = [p] + p.children(recursive=True)
    except psutil.NoSuchProcess:
        return 0.0
    total = 0.0
    for q in procs:
        try:
            total += measure(q)
        except psutil.NoSuchProcess:
            pass
    return total


def _cpu_s(q) -> float:
    return sum(q.cpu_times()[:2])


def _rss(q) -> int:
    return q.memory_info().rss


def _pin_self(cpus) -> None:
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), set(cpus))
        except OSError:  # ended meanwhile
            pass


def _one_size(n: int, args: argparse.Namespace, tmp: Path) -> dict:
    import psutil
    import zenoh

    workers = max(1, math.ceil(n / args.per_worker))
    datagrams, positions_sent = _datagrams(n, args.duration, args.rate, args.seed, args.synchronized)
    procs, ports, zports, reports = [], {}, [], []
    cpus = args.cpus
    loops = sorted({cpus[w % len(cpus)] for w in range(workers)})
    helpers = sorted(set(cpus) - set(loops)) or cpus
    for w in range(workers):
        udp, zp = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
        rep = tmp / f"n{n}-w{w}.json"
        cmd = [sys.executable, "-m", "monitor.cli", "--log-level", "warning", "run",
               "--mavlink", f"udpin://127.0.0.1:{udp}", "--zenoh-listen", f"tcp/127.0.0.1:{zp}",
               "--db", str(tmp / f"n{n}-w{w}.db"), "--report", str(rep)]
        if args.pin:
            pins = tmp / f"n{n}-w{w}.toml"
            pins.write_text(f"[service]\nloop_cpus = [{cpus[w % len(cpus)]}]\nhelper_cpus = {helpers}\n")
            cmd += ["--config", str(pins)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        zports.append(zp)
        reports.append(rep)
        for sid in range(1 + w * args.per_worker, 1 + min(n, (w + 1) * args.per_worker)):
            ports[sid] = udp
    counts: dict[int, int] = defaultdict(int)
    lock = threading.Lock()

    def on_prediction(sample) -> None:
        vid = int(str(sample.key_expr).split("/")[-2])
        with lock:
            counts[vid] += 1

    sessions, subs = [], []
    deadline = time.time() + START_TIMEOUT_S
    for proc, zp in zip(procs, zports):
        while True:
            try:
                zc = zenoh.Config()
                zc.insert_json5("mode", '"client"')
                zc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{zp}"]))
                zc.insert_json5("scouting/multicast/enabled", "false")
                s = zenoh.open(zc)
                break
            except zenoh.ZError:
                if proc.poll() is not None or time.time() > deadline:
                    for p in procs:
                        p.kill()
                    why = (proc.stderr.read().strip().splitlines() or ["no output"])[-1] \
                        if proc.poll() is not None else f"no Zenoh answer in {START_TIMEOUT_S:.0f} s"
                    raise ServiceError(f"bench service: worker on tcp/127.0.0.1:{zp} did not start: {why}")
                time.sleep(0.3)
        sessions.append(s)
        subs.append(s.declare_subscriber("uavmon/vehicle/*/prediction", on_prediction))
    time.sleep(1.0)
    if args.pin:  # this bench (sender, subscribers) is a helper too, until the next size
        _pin_self(helpers)
    ps = [psutil.Process(p.pid) for p in procs]
    cpu0 = [_tree_sum(p, _cpu_s) for p in ps]
    peak_rss = [0] * workers
    stop = threading.Event()
    t_start = time.monotonic()
    sender = threading.Thread(target=lambda: _send(datagrams, ports, stop), daemon=True)
    sender.start()
    while sender.is_alive():
        sender.join(0.5)
        for i, p in enumerate(ps):
            peak_rss[i] = max(peak_rss[i], _tree_sum(p, _rss))
    wall = time.monotonic() - t_start
    time.sleep(1.0)
    cpu = sum(_tree_sum(p, _cpu_s) - c0 for p, c0 in zip(ps, cpu0))
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
    if args.pin:
        _pin_self(cpus)  # the next size's workers inherit it
    for sub in subs:
        sub.undeclare()
    for s in sessions:
        s.close()
    rep = [json.loads(r.read_text()) for r in reports if r.exists()]
    processed = sum(r["updates_in"] for r in rep)
    predicted = sum(r["processed"] for r in rep)
    coalesced = sum(r.get("coalesced", 0) for r in rep)
    latency = LatencyHistogram()
    for r in rep:
        latency.merge(LatencyHistogram(r["latency_histogram"]))
    inbox_drops = sum(c.get("inbox_dropped", 0) for r in rep for c in r["per_vehicle"].values())
    mavsdk_drops = sum(r["ingest"].get("mavsdk_callbacks_dropped", 0) for r in rep)
    udp_drops = sum(n for r in rep for k, n in r["ingest"].items() if k.startswith("udp_buffer_drops"))
    served = sum(len(r["vehicles"]) for r in rep)
    return {
        "vehicles": n, "workers": workers, "served": served,
        "position_updates_sent_per_s": positions_sent / wall,
        "updates_processed_per_s": processed / wall,
        "processed_share": processed / max(1, positions_sent),
        "updates_predicted_per_s": predicted / wall, "coalesced": coalesced,
        "predictions_received": sum(counts.values()),
        "latency_p50_ms": 1e3 * latency.quantile_s(0.5), "latency_p99_ms": 1e3 * latency.quantile_s(0.99),
        "mavsdk_callback_drops": mavsdk_drops, "inbox_drops": inbox_drops, "udp_buffer_drops": udp_drops,
        "cpu_cores": cpu / wall, "peak_rss_mb": sum(peak_rss) / 2 ** 20, "wall_s": wall,
        "loop_cpus": loops if args.pin else [], "helper_cpus": helpers if args.pin else [],
    }


def run(args: argparse.Namespace) -> int:
    rows = []
    args.cpus = sorted(os.sched_getaffinity(0))  # before ``--pin`` narrows this process's
    # Compile (first run after an install) or load the numeric core here, once, so that the
    # workers load it from the cache instead of compiling it side by side while timed.
    print(f"numeric core ready in {warm_up(config.load(None)):.1f} s", flush=True)
    with tempfile.TemporaryDirectory(prefix="uavmon-bench-") as tmp:
        for n in args.vehicles:
            row = _one_size(n, args, Path(tmp))
            rows.append(row)
            print(f"{n:4d} vehicles, {row['workers']} worker(s): served {row['served']}, "
                  f"{row['updates_processed_per_s']:7.0f}/{row['position_updates_sent_per_s']:7.0f} updates/s "
                  f"({100 * row['processed_share']:.1f} %), predicted {row['updates_predicted_per_s']:.0f}/s "
                  f"(coalesced {row['coalesced']}), latency p50 {row['latency_p50_ms']:6.1f} ms "
                  f"p99 {row['latency_p99_ms']:6.1f} ms, drops mavsdk {row['mavsdk_callback_drops']} "
                  f"inbox {row['inbox_drops']} udp {row['udp_buffer_drops']}, cpu {row['cpu_cores']:.2f} cores, "
                  f"rss {row['peak_rss_mb']:.0f} MB", flush=True)
    write_rows(args.out, rows, rate_hz=args.rate, duration_s=args.duration)
    return 0
