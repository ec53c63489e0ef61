"""The fleet: a ``SimSpec`` in; time-ordered MAVLink bytes and the truth out.

In: a validated ``SimSpec``. Out: ``simulate`` — an iterator of ``(send time UNIX s,
system id, packed MAVLink 2 bytes)`` over all vehicles in time order (lazy: messages are
packed as they are taken) and the eagerly computed ``TruthTrack`` of every vehicle;
``write_tlog`` — the same as a ``.tlog`` (each message preceded by its 8-byte big-endian
UNIX time in µs) plus ``.truth.csv``; ``send_udp`` — the same over UDP in real time or
faster, recording every byte that comes back.

Vehicle k draws everything from ``SeedSequence([seed, k])`` split into independent
streams (parameters, mission, gusts, sensors, link, faults, jitter), so the same spec and
seed give the same bytes, and switching a sensor effect off changes nothing else.
"""

from __future__ import annotations

import dataclasses
import select
import socket
import struct
import threading
import time
from typing import Iterator

import numpy as np

from ..errors import ConfigError, InputError
from ..geo import LocalFrame
from .kinematics import add_gusts, attitude_and_imu
from .mavlink_out import Schedule, pack, vehicle_schedule
from .mission import plan_flight
from .sensors import build_streams
from .spec import DEFAULT_ZONE, SimSpec, VehicleParams, draw_vehicle, validate
from .truth import TruthTrack, make_truth, truth_path, write_truth_csv

# Appending a name keeps every earlier stream (and so every earlier flight) unchanged.
_STREAMS = ("params", "mission", "gusts", "sensors", "link", "faults", "jitter", "damage")


@dataclasses.dataclass(frozen=True, eq=False)
class VehicleRun:
    """One simulated vehicle: its parameters, truth and message schedule.

    ``messages()`` packs this vehicle's messages alone (lazily)."""

    system_id: int
    params: VehicleParams
    truth: TruthTrack
    schedule: Schedule
    start_unix_s: float
    meta: dict

    def messages(self) -> Iterator[tuple[float, int, bytes]]:
        return pack([self.schedule], self.start_unix_s)


def simulate_vehicle(spec: SimSpec, index: int) -> VehicleRun:
    """Simulate vehicle ``index`` of the fleet (0-based)."""
    children = np.random.SeedSequence([int(spec.seed), int(index)]).spawn(len(_STREAMS))
    rng = {name: np.random.default_rng(c) for name, c in zip(_STREAMS, children)}
    vehicle_type = spec.vehicle_types[index % len(spec.vehicle_types)]
    params = draw_vehicle(rng["params"], vehicle_type, spec.param_ranges, spec.sensors)
    zone = spec.zone if spec.zone is not None else DEFAULT_ZONE
    kin, meta = plan_flight(params, rng["mission"], spec.param_ranges, spec.scenario,
                            spec.duration_s, tuple(float(v) for v in zone))
    kin = add_gusts(kin, rng["gusts"], params.gust_sigma_m_s)
    dyn = attitude_and_imu(kin, params)
    frame = LocalFrame(*spec.home)
    lat_lon = lambda e, n: frame.to_geodetic(e, n, 0.0)[:2]  # noqa: E731
    streams = build_streams(index, spec, params, kin, dyn, lat_lon, rng)
    gpi = streams.streams[0]
    sent = np.where(gpi.sent, np.where((gpi.bad > 0) | gpi.fields["no_fix"], 2, 1), 0)
    sysid = spec.sysid_base + index
    truth = make_truth(sysid, vehicle_type, kin, gpi.t_s, sent, frame, spec.start_unix_s)
    damaging = spec.frame_damage_rate > 0.0 or spec.duplicate_rate > 0.0
    schedule = vehicle_schedule(sysid, params, streams, rng["jitter"],
                                spec.sensors.link_delay_s,
                                rng["damage"] if damaging else None,
                                spec.frame_damage_rate, spec.duplicate_rate)
    meta = dict(meta, wind_en_m_s=kin.wind_en_m_s, segments=len(kin.segments))
    return VehicleRun(sysid, params, truth, schedule, spec.start_unix_s, meta)


def simulate(spec: SimSpec) -> tuple[Iterator[tuple[float, int, bytes]], list[TruthTrack]]:
    """(sim-time UNIX s, system id, packed MAVLink bytes) in time order, and the truth.

    The truth is computed eagerly; the message iterator packs lazily.
    """
    validate(spec)
    runs = [simulate_vehicle(spec, k) for k in range(spec.vehicles)]
    stream = pack([r.schedule for r in runs], spec.start_unix_s)
    return stream, [r.truth for r in runs]


def write_tlog(path: str, spec: SimSpec) -> list[TruthTrack]:
    """Write ``path`` (.tlog) and ``path + '.truth.csv'``; return the truth."""
    truths, _stats = write_tlog_stats(path, spec)
    return truths


def write_tlog_stats(path: str, spec: SimSpec) -> tuple[list[TruthTrack], dict]:
    """``write_tlog`` that also returns ``{"messages": n, "bytes": n}`` written."""
    stream, truths = simulate(spec)
    pack_time = struct.Struct(">Q").pack
    count = size = 0
    try:
        with open(path, "wb") as f:
            chunk: list[bytes] = []
            for t, _sid, data in stream:
                chunk.append(pack_time(int(round(t * 1e6))))
                chunk.append(data)
                count += 1
                size += len(data) + 8
                if len(chunk) >= 8192:
                    f.write(b"".join(chunk))
                    chunk.clear()
            f.write(b"".join(chunk))
        write_truth_csv(truth_path(path), truths)
    except OSError as e:
        raise InputError(f"cannot write {path}: {e.strerror or e}") from e
    return truths, {"messages": count, "bytes": size}


def send_udp(spec: SimSpec, host: str = "127.0.0.1", port: int = 14550, speed: float = 1.0,
             stop: threading.Event | None = None, per_vehicle_sockets: bool = False) -> dict:
    """Send the fleet's messages over UDP; return counts of what went out and came back.

    ``speed`` 1 is real time, > 1 faster, 0 as fast as possible. The messages come from
    one socket bound to an ephemeral port on 127.0.0.1 (or one per vehicle). Every datagram
    arriving on those sockets is counted (a passive monitor sends none). Flight time 0 is
    the wall clock when sending starts (after the set-up); it is returned as
    ``start_unix_s`` (the truth of the flight is ``simulate`` of the same spec with that
    start). Also returned: ``send_errors``, ``source_ports`` and ``received_first`` (up to
    16 datagrams that came back, for diagnosis).
    """
    if not speed >= 0.0:
        raise ConfigError(f"sim: speed must be >= 0, got {speed!r}")
    spec = dataclasses.replace(spec, start_unix_s=time.time())
    stream, _truths = simulate(spec)
    socks: dict[int, socket.socket] = {}
    n_socks = spec.vehicles if per_vehicle_sockets else 1
    try:
        for k in range(n_socks):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            socks[k] = s
    except OSError as e:
        for s in socks.values():
            s.close()
        raise ConfigError(f"sim: cannot open a UDP socket: {e}") from e
    stop = stop or threading.Event()
    received = {"bytes": 0, "packets": 0, "first": []}
    done = threading.Event()

    def receiver() -> None:
        sock_list = list(socks.values())
        while not done.is_set():
            ready, _, _ = select.select(sock_list, [], [], 0.05)
            for s in ready:
                while True:
                    try:
                        data = s.recv(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # e.g. ICMP port unreachable surfacing as an error
                        break
                    received["bytes"] += len(data)
                    received["packets"] += 1
                    if len(received["first"]) < 16:
                        received["first"].append(data)

    ports = [s.getsockname()[1] for s in socks.values()]
    rx = threading.Thread(target=receiver, name="sim-udp-rx", daemon=True)
    rx.start()
    sent = sent_bytes = errors = 0
    t0_wall = time.monotonic()
    t0_unix = time.time()       # the wall clock at flight time 0 (after the set-up)
    t0_sim = spec.start_unix_s
    addr = (host, int(port))
    try:
        for t, sid, data in stream:
            if stop.is_set():
                break
            if speed > 0.0:
                delay = t0_wall + (t - t0_sim) / speed - time.monotonic()
                if delay > 0.0005:
                    if stop.wait(delay):
                        break
            sock = socks[(sid - spec.sysid_base) if per_vehicle_sockets else 0]
            try:
                sock.sendto(data, addr)
            except BlockingIOError:
                # Full send buffer (speed 0 floods): wait for room rather than drop.
                select.select([], [sock], [], 1.0)
                try:
                    sock.sendto(data, addr)
                except OSError:
                    errors += 1
                    continue
            except OSError:
                errors += 1     # nobody listening yet (ICMP unreachable): a lost datagram
                continue
            sent += 1
            sent_bytes += len(data)
        # Give a reply in flight a moment to arrive before counting.
        time.sleep(0.1)
    finally:
        done.set()
        rx.join(timeout=2.0)
        for s in socks.values():
            s.close()
    return {"messages_sent": sent, "bytes_sent": sent_bytes,
            "bytes_received": received["bytes"], "packets_received": received["packets"],
            "duration_s": time.monotonic() - t0_wall, "send_errors": errors,
            "start_unix_s": t0_unix,
            "source_ports": ports, "received_first": received["first"]}
