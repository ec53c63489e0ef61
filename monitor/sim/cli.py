"""``uavmon sim``: run the fleet simulator from the command line.

In: command-line options. Out: MAVLink over UDP (default 127.0.0.1:14550) or, with
``--tlog FILE``, a tlog plus ``FILE.truth.csv``; one summary line on stdout. Bad values
raise ``ConfigError`` (the CLI prints it as one line and exits 2).
"""

from __future__ import annotations

import argparse
import signal
import threading

from ..errors import ConfigError
from .fleet import send_udp, simulate_vehicle, write_tlog_stats
from .spec import SCENARIOS, VEHICLE_TYPES, SensorSpec, SimSpec, validate
from .truth import write_track_csv


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicles", type=int, default=3, help="number of vehicles (3)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument("--duration", type=float, default=300.0, help="flight seconds (300)")
    parser.add_argument("--rate", type=float, default=10.0,
                        help="position/attitude/pressure/IMU rate in Hz (10)")
    parser.add_argument("--types", default="multicopter,fixed_wing",
                        help="vehicle types, cycled over the vehicles "
                             f"({','.join(VEHICLE_TYPES)})")
    parser.add_argument("--udp", default="127.0.0.1:14550", metavar="HOST:PORT",
                        help="where to send MAVLink (127.0.0.1:14550)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="1 real time, >1 faster, 0 as fast as possible")
    parser.add_argument("--tlog", metavar="FILE",
                        help="write a tlog and FILE.truth.csv instead of sending UDP")
    parser.add_argument("--track-csv", metavar="FILE",
                        help="write the true paths as a motion-capture CSV track (x, y, z east/north/up "
                             "m, 2 mm noise, no velocity) instead of sending UDP")
    parser.add_argument("--scenario", default="random", help=f"{' | '.join(SCENARIOS)}")
    parser.add_argument("--zone", metavar="E,N,R",
                        help="exclusion zone for the scenarios: centre east, north, radius m")
    parser.add_argument("--no-noise", action="store_true",
                        help="no sensor noise at all (white noise and GPS bias)")
    parser.add_argument("--no-glitches", action="store_true", help="no GPS glitches")
    parser.add_argument("--no-dropouts", action="store_true", help="no lost messages")
    parser.add_argument("--no-baro-drift", action="store_true", help="no barometer drift")
    parser.add_argument("--no-wind", action="store_true", help="still air (no wind or gusts)")
    parser.add_argument("--glitch-rate", type=float, default=0.5,
                        help="GPS glitches per minute (0.5)")
    parser.add_argument("--link-delay", type=float, default=0.0, metavar="S",
                        help="radio buffering: record times lag up to S seconds now and then")
    parser.add_argument("--param-ranges", default="train", choices=("train", "test"),
                        help="vehicle parameter set (train)")
    parser.add_argument("--outage", metavar="START,DURATION",
                        help="silence the first vehicle completely for this window (s)")
    parser.add_argument("--gps-no-fix", metavar="START,DURATION",
                        help="the first vehicle reports no GPS fix for this window (s)")
    parser.add_argument("--zero-velocity", action="store_true",
                        help="send vx = vy = vz = 0 in GLOBAL_POSITION_INT")
    parser.add_argument("--bad-field-rate", type=float, default=0.0,
                        help="fraction of messages with a NaN or out-of-range field")
    parser.add_argument("--reboot", type=float, metavar="S",
                        help="the first vehicle's autopilot reboots at S (its clock restarts)")
    parser.add_argument("--damage-rate", type=float, default=0.0,
                        help="fraction of frames damaged (bad CRC, cut short, garbage)")
    parser.add_argument("--duplicate-rate", type=float, default=0.0,
                        help="fraction of frames delivered twice")
    parser.add_argument("--companion", action="store_true",
                        help="also send heartbeats from a radio (component 68)")
    parser.add_argument("--sysid-base", type=int, default=1,
                        help="system id of the first vehicle (1)")
    parser.add_argument("--per-vehicle-sockets", action="store_true",
                        help="send each vehicle from its own UDP socket")


def _floats(text: str, n: int, option: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n:
        raise ConfigError(f"sim: {option} expects {n} comma-separated numbers, got {text!r}")
    return values


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"sim: --udp expects HOST:PORT, got {text!r}")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 1 <= number <= 65535:
        raise ConfigError(f"sim: --udp port must be 1..65535, got {port!r}")
    return host, number


def spec_from_args(args: argparse.Namespace) -> SimSpec:
    """The ``SimSpec`` the options describe (validated)."""
    types = tuple(t.strip() for t in args.types.split(",") if t.strip())
    sensors = SensorSpec(noise=not args.no_noise, gps_bias=not args.no_noise,
                         glitches=not args.no_glitches, dropouts=not args.no_dropouts,
                         baro_drift=not args.no_baro_drift, wind=not args.no_wind,
                         glitch_rate_per_min=args.glitch_rate, link_delay_s=args.link_delay)
    spec = SimSpec(
        vehicles=args.vehicles, seed=args.seed, duration_s=args.duration, rate_hz=args.rate,
        vehicle_types=types, sensors=sensors, scenario=args.scenario,
        zone=_floats(args.zone, 3, "--zone") if args.zone else None,  # type: ignore[arg-type]
        outage=_floats(args.outage, 2, "--outage") if args.outage else None,  # type: ignore
        gps_no_fix=(_floats(args.gps_no_fix, 2, "--gps-no-fix")  # type: ignore[arg-type]
                    if args.gps_no_fix else None),
        zero_velocity=args.zero_velocity, bad_field_rate=args.bad_field_rate,
        companion=args.companion, param_ranges=args.param_ranges, sysid_base=args.sysid_base,
        reboot_s=args.reboot, frame_damage_rate=args.damage_rate,
        duplicate_rate=args.duplicate_rate)
    return validate(spec)


def run(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)
    if args.track_csv:
        rows = write_track_csv(args.track_csv, [simulate_vehicle(spec, k).truth for k in range(spec.vehicles)],
                               seed=spec.seed)
        print(f"sim: wrote {rows} rows of {spec.vehicles} vehicle(s)' true paths to {args.track_csv}")
        return 0
    if args.tlog:
        truths, stats = write_tlog_stats(args.tlog, spec)
        rows = sum(len(t) for t in truths)
        print(f"sim: wrote {stats['messages']} messages ({stats['bytes']} bytes) from "
              f"{spec.vehicles} vehicle(s) to {args.tlog}, truth ({rows} rows) to "
              f"{args.tlog}.truth.csv")
        return 0
    if not args.speed >= 0.0:
        raise ConfigError(f"sim: --speed must be >= 0, got {args.speed!r}")
    host, port = _host_port(args.udp)
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        stats = send_udp(spec, host, port, speed=args.speed, stop=stop,
                         per_vehicle_sockets=args.per_vehicle_sockets)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"sim: sent {stats['messages_sent']} messages ({stats['bytes_sent']} bytes) from "
          f"{spec.vehicles} vehicle(s) to {host}:{port} in {stats['duration_s']:.1f} s; "
          f"received {stats['bytes_received']} bytes ({stats['packets_received']} packets) "
          "from the other side" + (" (stopped early)" if stop.is_set() else ""))
    return 0
