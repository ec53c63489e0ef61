"""``uavmon evaluate alerts``: how early and how rarely the geofence alerts fire.

In: simulator flights (``monitor.sim``) of the geofence scenarios — ``breach`` (flies into
a circular exclusion zone), ``nearmiss`` (passes or circles 18–36 m beside it) and
``return`` (turns back 6–14 m before its edge) — for multicopters and fixed-wing
separately. Each flight's MAVLink goes through exactly what the service runs
(``monitor.convert.samples_from_mavlink`` → ``monitor.pipeline.VehiclePipeline`` with the
zone as a circle exclusion fence at home + offset). Out: a table on stdout and a JSON
file, per scenario and vehicle type:

* breach flights: the share of breaches preceded by an advisory or warning of the same
  episode, the lead time from the first such alert to the true entry (median, and from
  the first warning), the delay to the breach alert (target ≤ 1 s) from the first
  position inside the zone that the link delivered (the simulator's dropouts can hide
  an entry for seconds: the delay from the true entry is reported beside it);
* near-miss and return flights: warning episodes per flight (target ≤ 1), breaches
  (target 0), advisory episodes, and the closest true approach to the zone edge.

"True entry" is the first truth sample inside the zone (``TruthTrack``, about home);
alert times are the sample times the pipeline stamped on them (vehicle time), so the
delay includes the link's sample period but not the CPU time of the service (see
``uavmon bench geofence`` / ``bench service`` for that).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from alerts.fences import circle_fence

from . import config as config_mod
from .convert import samples_from_mavlink
from .errors import ConfigError
from .geo import LocalFrame

SCENARIOS = ("breach", "nearmiss", "return")
TYPES = ("multicopter", "fixed_wing")
LEAD_TARGET_S = 8.0
DELAY_TARGET_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--flights", type=int, default=12,
                        help="flights per scenario and vehicle type (default 12)")
    parser.add_argument("--per-sim", type=int, default=4,
                        help="vehicles per simulation sharing one zone (default 4)")
    parser.add_argument("--seed", type=int, default=500, help="first simulator seed (default 500)")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated, of: "
                        + ", ".join(SCENARIOS))
    parser.add_argument("--types", default=",".join(TYPES), help="comma-separated vehicle types")
    parser.add_argument("--rate", type=float, default=10.0, help="telemetry rate in Hz (default 10)")
    parser.add_argument("--duration", type=float, default=150.0, help="seconds per flight (default 150)")
    parser.add_argument("--param-ranges", choices=["train", "test"], default="test",
                        help="simulator parameter set (default test: never used in training)")
    parser.add_argument("--config", metavar="FILE", help="service config (TOML): pipeline and alerts")
    parser.add_argument("--predictor", help="predictor plugin (default: the config's)")
    parser.add_argument("--json", default="out/evaluate_alerts.json", metavar="FILE",
                        help="where to write the figures (default out/evaluate_alerts.json)")


def _zone(rng: np.random.Generator) -> tuple[float, float, float]:
    """A zone 350–700 m from home on a random bearing, radius 40–120 m."""
    dist, bearing = rng.uniform(350.0, 700.0), rng.uniform(0, 2 * math.pi)
    return (round(dist * math.sin(bearing), 1), round(dist * math.cos(bearing), 1),
            round(float(rng.uniform(40.0, 120.0)), 1))


def _episodes(alerts: list) -> dict[str, dict]:
    """Alert id → summary of that episode (levels seen, first times, breach/clear times)."""
    out: dict[str, dict] = {}
    for a in alerts:
        ep = out.setdefault(a.id, {"first_t": a.t_s, "levels": [], "first": {}, "clear_t": None})
        if a.level == "clear":
            ep["clear_t"] = a.t_s
            continue
        if a.level not in ep["first"]:
            ep["first"][a.level] = a.t_s
            ep["levels"].append(a.level)
    return out


def fly(sim_spec, cfg: config_mod.Config) -> list[dict]:
    """Run one simulation through the pipeline; one result dict per vehicle."""
    from .pipeline import VehiclePipeline, fleet_factor
    from .sim import simulate

    stream, truths = simulate(sim_spec)
    home = LocalFrame(*sim_spec.home)
    ce, cn, radius = sim_spec.zone
    lat, lon, _ = home.to_geodetic(ce, cn, 0.0)
    fence = circle_fence("zone", "exclusion", float(lat), float(lon), radius)
    pipes: dict[int, VehiclePipeline] = {}
    fleet = fleet_factor(cfg)
    alerts: dict[int, list] = defaultdict(list)
    counts: dict[str, int] = {}
    cpu = 0.0
    n_samples = 0
    for sample in samples_from_mavlink(stream, counts):
        pipe = pipes.get(sample.vehicle_id)
        if pipe is None:
            pipe = pipes[sample.vehicle_id] = VehiclePipeline(sample.vehicle_id, cfg, fences=[fence], fleet=fleet)
        t0 = time.perf_counter()
        step = pipe.process(sample)
        cpu += time.perf_counter() - t0
        n_samples += 1
        if step is not None and step.alerts:
            alerts[sample.vehicle_id].extend(step.alerts)
    results = []
    for truth in truths:
        gap = np.hypot(truth.e_m - ce, truth.n_m - cn) - radius
        inside = np.flatnonzero(gap <= 0.0)
        entry_t = float(truth.t_unix_s[inside[0]]) if len(inside) else None
        # The first position inside that the link delivered intact (a dropout can hide
        # the entry: then no monitor can know before it).
        sent = truth.sent if truth.sent is not None else np.ones(len(gap), dtype=int)
        seen = inside[sent[inside] == 1] if len(inside) else inside
        seen_t = float(truth.t_unix_s[seen[0]]) if len(seen) else None
        results.append({
            "system_id": int(truth.system_id), "vehicle_type": truth.vehicle_type,
            "zone": list(sim_spec.zone), "seed": sim_spec.seed,
            "entry_t": entry_t, "first_inside_received_t": seen_t, "min_gap_m": float(gap.min()),
            "episodes": _episodes(alerts.get(truth.system_id, [])),
            "rejected": dict(pipes[truth.system_id].summary) if truth.system_id in pipes else {},
        })
    fly.cpu_s_per_sample = cpu / max(n_samples, 1)  # type: ignore[attr-defined]
    return results


def score_breach(flight: dict) -> dict:
    """Lead and delay of one breach flight (None where it does not apply)."""
    entry = flight["entry_t"]
    out = {"entered": entry is not None, "breach_alert": False, "preceded": False,
           "lead_s": None, "warning_lead_s": None, "delay_s": None, "delay_from_entry_s": None}
    if entry is None:
        return out
    # The episode that carried the breach nearest the true entry.
    best = None
    for ep in flight["episodes"].values():
        if "breach" in ep["first"]:
            d = abs(ep["first"]["breach"] - entry)
            if best is None or d < best[0]:
                best = (d, ep)
    if best is None:
        return out
    ep = best[1]
    t_breach = ep["first"]["breach"]
    out["breach_alert"] = True
    out["delay_from_entry_s"] = t_breach - entry
    seen = flight["first_inside_received_t"]
    out["delay_s"] = t_breach - (seen if seen is not None else entry)
    early = [ep["first"][lv] for lv in ("advisory", "warning") if lv in ep["first"]]
    early = [t for t in early if t < t_breach]
    if early:
        out["preceded"] = True
        out["lead_s"] = entry - min(early)
    if "warning" in ep["first"] and ep["first"]["warning"] < t_breach:
        out["warning_lead_s"] = entry - ep["first"]["warning"]
    return out


def score_miss(flight: dict) -> dict:
    eps = flight["episodes"].values()
    return {
        "warning_episodes": sum(1 for ep in eps if "warning" in ep["first"] and "breach" not in ep["first"]),
        "breach_episodes": sum(1 for ep in eps if "breach" in ep["first"]),
        "advisory_only_episodes": sum(1 for ep in eps if ep["levels"] == ["advisory"]),
        "entered": flight["entry_t"] is not None,
        "min_gap_m": flight["min_gap_m"],
    }


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def summarise(scenario: str, flights: list[dict]) -> dict:
    if scenario == "breach":
        scores = [score_breach(f) for f in flights]
        entered = [s for s in scores if s["entered"]]
        leads = [s["lead_s"] for s in entered if s["lead_s"] is not None]
        wleads = [s["warning_lead_s"] for s in entered if s["warning_lead_s"] is not None]
        delays = [s["delay_s"] for s in entered if s["delay_s"] is not None]
        raw = [s["delay_from_entry_s"] for s in entered if s["delay_from_entry_s"] is not None]
        return {
            "flights": len(flights), "entered": len(entered),
            "breach_alerts": sum(s["breach_alert"] for s in entered),
            "preceded": sum(s["preceded"] for s in entered),
            "preceded_share": (sum(s["preceded"] for s in entered) / len(entered)) if entered else None,
            "median_lead_s": _median(leads), "min_lead_s": min(leads) if leads else None,
            "median_warning_lead_s": _median(wleads),
            "median_delay_s": _median(delays), "max_delay_s": max(delays) if delays else None,
            "max_delay_from_entry_s": max(raw) if raw else None,
            "flights_detail": scores,
        }
    scores = [score_miss(f) for f in flights]
    return {
        "flights": len(flights),
        "entered": sum(s["entered"] for s in scores),
        "warning_episodes": sum(s["warning_episodes"] for s in scores),
        "max_warning_episodes_per_flight": max((s["warning_episodes"] for s in scores), default=0),
        "flights_with_more_than_one_warning": sum(s["warning_episodes"] > 1 for s in scores),
        "breach_episodes": sum(s["breach_episodes"] for s in scores),
        "advisory_only_episodes": sum(s["advisory_only_episodes"] for s in scores),
        "min_gap_m": min((s["min_gap_m"] for s in scores), default=None),
        "max_gap_m": max((s["min_gap_m"] for s in scores), default=None),
        "flights_detail": scores,
    }


def _fmt(x, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def run(args: argparse.Namespace) -> int:
    from .sim import SimSpec

    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    types = [t.strip() for t in args.types.split(",") if t.strip()]
    for s in scenarios:
        if s not in SCENARIOS:
            raise ConfigError(f"--scenarios: unknown scenario {s!r} (known: {', '.join(SCENARIOS)})")
    for t in types:
        if t not in TYPES:
            raise ConfigError(f"--types: unknown vehicle type {t!r} (known: {', '.join(TYPES)})")
    if args.flights < 1 or args.per_sim < 1:
        raise ConfigError("--flights and --per-sim must be >= 1")
    cfg = config_mod.load(args.config)
    if args.predictor:
        cfg = config_mod.replace(cfg, pipeline={"predictor": args.predictor})
    rng = np.random.default_rng(args.seed)
    report: dict = {"config": {"predictor": cfg.pipeline.predictor, "horizons_s": list(cfg.pipeline.horizons_s),
                               "alerts": {k: getattr(cfg.alerts, k) for k in
                                          ("raise_m", "raise_n", "clear_after_s", "clear_margin_m",
                                           "min_interval_s")},
                               "rate_hz": args.rate, "duration_s": args.duration,
                               "param_ranges": args.param_ranges, "seed": args.seed},
                    "results": {}}
    seed = args.seed
    started = time.perf_counter()
    cpu = []
    for scenario in scenarios:
        for vtype in types:
            flights: list[dict] = []
            while len(flights) < args.flights:
                n = min(args.per_sim, args.flights - len(flights))
                spec = SimSpec(vehicles=n, seed=seed, duration_s=args.duration, rate_hz=args.rate,
                               vehicle_types=(vtype,), scenario=scenario, zone=_zone(rng),
                               param_ranges=args.param_ranges)
                seed += 1
                flights += fly(spec, cfg)
                cpu.append(fly.cpu_s_per_sample)  # type: ignore[attr-defined]
            report["results"].setdefault(scenario, {})[vtype] = summarise(scenario, flights)
    report["pipeline_cpu_ms_per_sample"] = 1000.0 * float(np.mean(cpu)) if cpu else None
    report["wall_s"] = time.perf_counter() - started

    print(f"geofence alerts on simulated flights (predictor {cfg.pipeline.predictor}, "
          f"{args.rate:g} Hz, param ranges {args.param_ranges}, seeds {args.seed}..{seed - 1})")
    res = report["results"]
    if "breach" in res:
        print(f"\nbreach flights: {'type':11s} {'n':>3s} {'entered':>7s} {'alerted':>7s} {'preceded':>8s} "
              f"{'lead med':>8s} {'lead min':>8s} {'warn lead':>9s} {'delay med':>9s} {'delay max':>9s} "
              f"{'max from entry':>14s}")
        for vtype, r in res["breach"].items():
            share = None if r["preceded_share"] is None else 100 * r["preceded_share"]
            print(f"               {vtype:11s} {r['flights']:3d} {r['entered']:7d} {r['breach_alerts']:7d} "
                  f"{r['preceded']:4d} ({_fmt(share, '.0f')}%)"
                  f" {_fmt(r['median_lead_s']):>7s}s {_fmt(r['min_lead_s']):>7s}s"
                  f" {_fmt(r['median_warning_lead_s']):>8s}s"
                  f" {_fmt(r['median_delay_s'], '.2f'):>8s}s {_fmt(r['max_delay_s'], '.2f'):>8s}s"
                  f" {_fmt(r['max_delay_from_entry_s'], '.2f'):>13s}s")
        print(f"               targets: every breach preceded, median lead >= {LEAD_TARGET_S:g} s, "
              f"delay <= {DELAY_TARGET_S:g} s (from the first position inside the link delivered;\n"
              f"               'max from entry' also counts telemetry dropouts that hid the entry)")
    for scenario in ("nearmiss", "return"):
        if scenario not in res:
            continue
        print(f"\n{scenario} flights: {'type':11s} {'n':>3s} {'entered':>7s} {'warn eps':>8s} "
              f"{'max/flight':>10s} {'>1 warn':>7s} {'breaches':>8s} {'advisories':>10s} {'closest m':>10s}")
        for vtype, r in res[scenario].items():
            print(f"{'':{len(scenario) + 9}s} {vtype:11s} {r['flights']:3d} {r['entered']:7d} "
                  f"{r['warning_episodes']:8d} {r['max_warning_episodes_per_flight']:10d} "
                  f"{r['flights_with_more_than_one_warning']:7d} {r['breach_episodes']:8d} "
                  f"{r['advisory_only_episodes']:10d} {_fmt(r['min_gap_m']):>5s}-{_fmt(r['max_gap_m'])}")
        print(f"{'':{len(scenario) + 9}s} targets: <= 1 warning episode per flight, 0 breaches")
    print(f"\npipeline CPU {_fmt(report['pipeline_cpu_ms_per_sample'], '.2f')} ms per sample; "
          f"wall {report['wall_s']:.0f} s")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=1, default=float))
        print(f"wrote {path}")
    return 0
