"""``uavmon bench geofence``: the cost of the fence checks of one vehicle update.

In: a seeded synthetic scene — ``--fences`` fences (half polygons of ``--vertices``
vertices, star-shaped and often concave, half circles; a quarter of them inclusion
fences) around a vehicle flying a curving path at 15 m/s — and a predicted path of 20
horizons (0.5 … 10 s) with growing envelope radii. Out: per-update wall and CPU time of
``GeofenceMonitor.update`` (checks + alert lifecycle), mean / median / p99 in µs, for two
scenes: ``spread`` (fences scattered over ±1.5 km, as in a real fence file) and
``cluster`` (every fence within ~300 m of the vehicle, so no fence can be skipped).
A benchmark, not a test: it prints figures and never fails on them (target ≤ 100 µs).
"""

from __future__ import annotations

import argparse
import gc
import math
import time

import numpy as np

from alerts.fences import Fence, circle_fence, polygon_fence
from alerts.rules import GeofenceMonitor
from monitor.config import AlertConfig, GeofenceConfig
from monitor.geo import LocalFrame
from monitor.messages import TelemetrySample
from monitor.protocols import PredictedPath

HOME = LocalFrame(47.397742, 8.545594, 488.0)
HORIZONS_S = np.round(np.arange(1, 21) * 0.5, 1)


def make_scene(n_fences: int, n_vertices: int, spread_m: float, rng: np.random.Generator) -> list[Fence]:
    """``n_fences`` fences within ``spread_m`` of home: polygons and circles, some keep-in."""
    fences = []
    for i in range(n_fences):
        kind = "inclusion" if i % 4 == 3 else "exclusion"
        if kind == "inclusion":
            # Keep-in areas are large and hold the vehicle: centred near home.
            centre = rng.uniform(-0.1, 0.1, 2) * spread_m
            size = rng.uniform(1.5, 3.0) * spread_m
        else:
            centre = rng.uniform(-1, 1, 2) * spread_m
            size = rng.uniform(0.03, 0.12) * spread_m + 20.0
        if i % 2 == 0:
            gaps = rng.uniform(0.2, 1.0, n_vertices)
            ang = np.cumsum(gaps) / gaps.sum() * 2 * math.pi
            rad = size * rng.uniform(0.5, 1.0, n_vertices)
            lat, lon, _ = HOME.to_geodetic(centre[0] + rad * np.cos(ang), centre[1] + rad * np.sin(ang), 0.0)
            fences.append(polygon_fence(f"{kind} polygon {i}", kind, list(zip(lat.tolist(), lon.tolist()))))
        else:
            lat, lon, _ = HOME.to_geodetic(centre[0], centre[1], 0.0)
            fences.append(circle_fence(f"{kind} circle {i}", kind, float(lat), float(lon), float(size),
                                       ceiling_m=150.0 if i % 3 == 0 else math.nan, frame="home"))
    return fences


def flight(n_updates: int, rng: np.random.Generator, radius_m: float):
    """Positions, velocities on a slow S-curve through the scene, 10 Hz, 15 m/s."""
    t = np.arange(n_updates) * 0.1
    heading = 0.6 * np.sin(t / 40.0) + rng.uniform(0, 2 * math.pi)
    v = np.stack([15 * np.sin(heading), 15 * np.cos(heading), 0.5 * np.sin(t / 7.0)], axis=1)
    p = np.cumsum(v * 0.1, axis=0) + np.array([0.0, 0.0, 60.0])
    p[:, :2] = (p[:, :2] + radius_m) % (2 * radius_m) - radius_m  # wrap to stay among the fences
    return t, p, v


def measure(fences: list[Fence], n_updates: int, seed: int, radius_m: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    gm = GeofenceMonitor(1, fences, AlertConfig(), GeofenceConfig())
    t, p, v = flight(n_updates, rng, radius_m)
    radii = 1.0 + 1.2 * HORIZONS_S
    paths = [PredictedPath(HORIZONS_S, p[i] + HORIZONS_S[:, None] * v[i], radii) for i in range(n_updates)]
    lat, lon, alt = HOME.to_geodetic(p[:, 0], p[:, 1], p[:, 2])
    samples = [TelemetrySample(1, 1.7e9 + t[i], float(lat[i]), float(lon[i]), float(alt[i]),
                               vn_m_s=float(v[i, 1]), ve_m_s=float(v[i, 0]), vd_m_s=-float(v[i, 2]))
               for i in range(n_updates)]
    for i in range(min(200, n_updates)):  # warm up (projection, caches)
        gm.update(1.7e9 + t[i], HOME, p[i], paths[i], radii, samples[i])
    gm = GeofenceMonitor(1, fences, AlertConfig(), GeofenceConfig())
    wall = np.empty(n_updates)
    cpu = np.empty(n_updates)
    alerts = 0
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    gc.disable()
    try:
        for i in range(n_updates):
            c0, t0 = cpu_clock(), clock()
            alerts += len(gm.update(1.7e9 + t[i], HOME, p[i], paths[i], radii, samples[i]))
            wall[i], cpu[i] = clock() - t0, cpu_clock() - c0
    finally:
        gc.enable()
    return wall / 1000.0, cpu / 1000.0, alerts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fences", type=int, default=20, help="fences in the scene (default 20)")
    parser.add_argument("--vertices", type=int, default=12, help="vertices per polygon (default 12)")
    parser.add_argument("--updates", type=int, default=5000, help="timed updates per scene (default 5000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scene", choices=["spread", "cluster", "both"], default="both")


def run(args: argparse.Namespace) -> int:
    scenes = ["spread", "cluster"] if args.scene == "both" else [args.scene]
    print(f"geofence checks per vehicle update: {args.fences} fences "
          f"({(args.fences + 1) // 2} polygons of {args.vertices} vertices, {args.fences // 2} circles), "
          f"{len(HORIZONS_S)} horizons, {args.updates} updates")
    print(f"{'scene':8s} {'':5s} {'mean µs':>8s} {'p50 µs':>8s} {'p99 µs':>8s} {'max µs':>8s} {'alerts':>7s}")
    for name in scenes:
        spread = 1500.0 if name == "spread" else 300.0
        rng = np.random.default_rng(args.seed)
        fences = make_scene(args.fences, args.vertices, spread, rng)
        wall, cpu, alerts = measure(fences, args.updates, args.seed + 1, spread)
        for label, us in (("wall", wall), ("cpu", cpu)):
            print(f"{name if label == 'wall' else '':8s} {label:5s} {us.mean():8.1f} {np.percentile(us, 50):8.1f} "
                  f"{np.percentile(us, 99):8.1f} {us.max():8.1f} {alerts if label == 'wall' else '':>7}")
    print("target: <= 100 µs per update. wall = elapsed, cpu = this thread's CPU time (what a "
          "loaded, shared machine does not inflate); both depend on the machine")
    return 0
