"""``uavmon replay``: the live pipeline over recorded logs, as fast as the CPU allows.

In: ``.tlog``, ``.ulg``, DataFlash ``.bin``/``.log`` or CSV track files (the source is chosen by
content, ``monitor.sources.open_log``). Out: the same history tables as ``uavmon run``,
one flight per (log, vehicle). Deterministic for the same input and config: samples are
processed in log time order, each vehicle by its own ``VehiclePipeline``.

A log damaged part-way keeps what was read before the damage, prints one line naming the
file and exits with code 2.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

from . import config as config_mod
from .errors import InputError, LogFormatError
from .pipeline import VehiclePipeline, fleet_factor
from .run_cli import load_fences
from .sources import open_log
from .store import HistoryStore

log = logging.getLogger("uavmon.replay")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", help=".tlog, .ulg, DataFlash .bin/.log or a CSV track")
    p.add_argument("--db", required=True, metavar="FILE", help="history database to fill")
    p.add_argument("--geofence", metavar="FILE", action="append", help="GeoJSON or QGC .plan")
    p.add_argument("--config", metavar="FILE", help="service config (TOML): pipeline and fences")
    p.add_argument("--predictor", help="predictor plugin (default: the config's)")
    p.add_argument("--classifier", help="classifier plugin (default: the config's)")
    p.add_argument("--position-sigma", type=float, metavar="M",
                   help="hidden error (radial RMS, m) of the log's positions, for the envelope: 0 for "
                        "motion capture or RTK (no receiver-bias floor); default: the source's (a GNSS "
                        "receiver's, or 0 for local tracks)")


def replay_file(path: str, store: HistoryStore, cfg: config_mod.Config, fences: list,
                per_vehicle: dict[int, list], position_sigma_m: float | None = None) -> dict[int, int]:
    """Replay one log into ``store``; returns {vehicle id: flight id}. ``position_sigma_m``
    overrides the source's own (``LogSource``)."""
    if not Path(path).is_file():
        raise InputError(f"{path}: no such file")
    source_name, source = open_log(path)
    report: dict[str, int] = {}
    pipelines: dict[int, VehiclePipeline] = {}
    fleet = fleet_factor(cfg)
    flights: dict[int, int] = {}
    last_t: dict[int, float] = {}
    stored = cfg.pipeline.stored_horizons_s
    damaged: LogFormatError | None = None
    try:
        for sample in source.read(path, report):
            vid = sample.vehicle_id
            pipe = pipelines.get(vid)
            if pipe is None:
                sigma = position_sigma_m if position_sigma_m is not None else getattr(
                    source, "position_sigma_m", {}).get(vid)
                pipe = pipelines[vid] = VehiclePipeline(vid, cfg, fences + per_vehicle.get(vid, []), sigma, fleet)
                flights[vid] = store.open_flight(vid, f"replay:{source_name}:{Path(path).name}", sample.t_s)
            last_t[vid] = sample.t_s
            result = pipe.process(sample)
            if result is None:
                continue
            fid = flights[vid]
            store.add_telemetry(fid, result.clean)
            store.add_state(fid, result.state)
            if result.prediction is not None:
                store.add_prediction(fid, result.prediction, stored)
            for alert in result.alerts:
                store.add_alert(alert, fid)
    except LogFormatError as e:
        damaged = e
    for vid, fid in flights.items():
        summary = dict(pipelines[vid].summary)
        for k, n in report.items():
            summary[f"source:{k}"] = n
        store.set_summary(fid, summary)
        store.end_flight(fid, last_t[vid])
    store.flush()
    if damaged is not None:
        raise damaged
    return flights


def run(args: argparse.Namespace) -> int:
    sigma = args.position_sigma
    if sigma is not None and not (math.isfinite(sigma) and 0.0 <= sigma <= 100.0):
        raise InputError(f"--position-sigma: must be 0..100 m, got {sigma!r}")
    cfg = config_mod.load(args.config)
    cfg = config_mod.replace(
        cfg, geofence={"files": tuple(args.geofence) if args.geofence else None},
        pipeline={"predictor": args.predictor, "classifier": args.classifier})
    fences, per_vehicle = load_fences(cfg)
    store = HistoryStore(args.db, cfg.database.batch_size)
    try:
        for path in args.logs:
            flights = replay_file(path, store, cfg, fences, per_vehicle, sigma)
            if not flights:
                log.warning("%s: no vehicle with a position fix", path)
            for vid, fid in flights.items():
                n = store.query("SELECT count(*) AS n FROM predictions WHERE flight_id = ?", [fid])[0]["n"]
                print(f"{path}: vehicle {vid} → flight {fid} ({n} prediction rows) in {args.db}")
    finally:
        store.close()
    return 0
