"""``uavmon history``: list and export what a history database holds.

In: a history database (``monitor.store``). Out: text tables on stdout, or a flight
exported as CSV, GeoJSON or KML::

    uavmon history flights --db FILE [--json]
    uavmon history states  --db FILE --flight ID [--rows] [--json]
    uavmon history alerts  --db FILE [--flight ID] [--json]
    uavmon history export  --db FILE --flight ID --format csv|geojson|kml --out FILE
    uavmon history stats   --db FILE [--flight ID] [--json]

``export``: CSV has one row per telemetry sample with the flight state at that time;
GeoJSON (RFC 7946, lon/lat/alt) has the track as a LineString, one Point per sample with
its state, and the alerts as Points; KML has the track (``altitudeMode`` absolute: AMSL
altitudes, as stored), one coloured LineString per stretch of one state, and the alerts,
so it opens in Google Earth and QGIS.

``stats``: per flight its duration, samples and rate, the share of time in each state,
the prediction error by horizon where the flight's own later positions are known
(``prediction_errors``), the alerts by level and the preprocessing summary.

A missing or corrupt database, or an unknown flight, is one line and exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import io
import json
import math
import sys
from typing import Any, Sequence
from xml.sax.saxutils import escape

import numpy as np

from .errors import InputError
from .geo import LocalFrame
from .messages import FLIGHT_STATES
from .store import HistoryStore

#: Positions are interpolated for the error of a prediction only between samples at
#: most this far apart (no made-up truth across a dropout).
MAX_TRUTH_GAP_S = 2.0
STATE_COLOURS = {  # RGB hex, shared with the report
    "climb": "#d62728", "level": "#1f77b4", "circle": "#2ca02c", "turn": "#ff7f0e",
    "descent": "#9467bd", "unknown": "#7f7f7f",
}


# ------------------------------------------------------------------ helpers shared with reports

def iso(t: float | None) -> str:
    """UTC ISO-8601 of UNIX seconds ('' for None/NaN)."""
    if t is None or not math.isfinite(t):
        return ""
    return dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def states_at(state_t: np.ndarray, states: np.ndarray, t: np.ndarray) -> list[str]:
    """The state in force at each time (the newest state row at or before it)."""
    if len(state_t) == 0:
        return [""] * len(t)
    idx = np.searchsorted(state_t, t, side="right") - 1
    return [str(states[i]) if i >= 0 else "" for i in idx]


def segments(t: np.ndarray, labels: Sequence[str]) -> list[tuple[int, int, str]]:
    """Runs of one label: (first index, last index, label)."""
    out: list[tuple[int, int, str]] = []
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            out.append((start, i - 1, labels[start]))
            start = i
    return out


def truth_at(tel: dict[str, np.ndarray], frame: LocalFrame, when: np.ndarray) -> np.ndarray:
    """(N, 3) ENU of the flight's own positions interpolated at ``when``; NaN outside the
    record or across a gap longer than ``MAX_TRUTH_GAP_S``."""
    t = tel["t"]
    ok = np.isfinite(tel["lat"]) & np.isfinite(tel["lon"]) & np.isfinite(tel["alt_m"])
    t = t[ok]
    e, n, u = frame.to_enu(tel["lat"][ok], tel["lon"][ok], tel["alt_m"][ok])
    out = np.full((len(when), 3), np.nan)
    if len(t) < 2:
        return out
    j = np.searchsorted(t, when, side="right")
    inside = (j > 0) & (j < len(t))
    jj = np.clip(j, 1, len(t) - 1)
    gap_ok = inside & ((t[jj] - t[jj - 1]) <= MAX_TRUTH_GAP_S)
    exact = np.isin(when, t)
    use = gap_ok | exact
    for k, axis in enumerate((e, n, u)):
        out[use, k] = np.interp(when[use], t, axis)
    return out


def prediction_errors(store: HistoryStore, flight_id: int) -> dict[float, dict[str, float]]:
    """Per stored horizon: ``n``, ``mean_m`` (the paper's error distance μ, formula (26)),
    ``median_m`` and ``p95_m`` of the 3-D distance d (formula (25)) between the predicted
    point and where the flight's own record puts the vehicle at ``t + horizon``, and
    ``coverage``: the share within the envelope radius ``radius_m`` (§IV-B.2, formulas
    (16)–(17) before calibration). Empty when nothing is computable."""
    tel = store.arrays("telemetry", flight_id, ["t", "lat", "lon", "alt_m"])
    pred = store.arrays("predictions", flight_id,
                        ["t", "horizon_s", "lat", "lon", "alt_m", "radius_m"])
    if len(tel["t"]) < 2 or len(pred["t"]) == 0:
        return {}
    good = np.isfinite(tel["lat"])
    if not good.any():
        return {}
    i0 = int(np.argmax(good))
    frame = LocalFrame(float(tel["lat"][i0]), float(tel["lon"][i0]), float(tel["alt_m"][i0]))
    truth = truth_at(tel, frame, pred["t"] + pred["horizon_s"])
    pe, pn, pu = frame.to_enu(pred["lat"], pred["lon"], pred["alt_m"])
    err = np.linalg.norm(truth - np.column_stack([pe, pn, pu]), axis=1)
    out: dict[float, dict[str, float]] = {}
    for h in np.unique(pred["horizon_s"]):
        sel = (pred["horizon_s"] == h) & np.isfinite(err)
        if not sel.any():
            continue
        e = err[sel]
        radius = pred["radius_m"][sel]
        has_r = np.isfinite(radius)
        out[float(h)] = {
            "n": int(sel.sum()),
            "mean_m": float(np.mean(e)),
            "median_m": float(np.median(e)),
            "p95_m": float(np.percentile(e, 95)),
            "coverage": float(np.mean(e[has_r] <= radius[has_r])) if has_r.any() else math.nan,
        }
    return out


def prediction_error_rows(store: HistoryStore, flight_id: int) -> dict[str, np.ndarray]:
    """Every prediction row (with its model, state and probability) and its error
    (``error_m``; NaN where not computable)."""
    tel = store.arrays("telemetry", flight_id, ["t", "lat", "lon", "alt_m"])
    pred = store.arrays("predictions", flight_id,
                        ["t", "horizon_s", "lat", "lon", "alt_m", "radius_m", "model", "state",
                         "probability"])
    for key in ("model", "state"):  # text columns, even when empty or all NULL
        pred[key] = np.array(["" if v is None or (isinstance(v, float) and math.isnan(v))
                              else str(v) for v in pred[key]], dtype=object)
    pred["error_m"] = np.full(len(pred["t"]), np.nan)
    good = np.isfinite(tel["lat"]) if len(tel["t"]) else np.array([], bool)
    if len(pred["t"]) == 0 or not good.any():
        return pred
    i0 = int(np.argmax(good))
    frame = LocalFrame(float(tel["lat"][i0]), float(tel["lon"][i0]), float(tel["alt_m"][i0]))
    truth = truth_at(tel, frame, pred["t"] + pred["horizon_s"])
    pe, pn, pu = frame.to_enu(pred["lat"], pred["lon"], pred["alt_m"])
    pred["error_m"] = np.linalg.norm(truth - np.column_stack([pe, pn, pu]), axis=1)
    return pred


def flight_stats(store: HistoryStore, flight: dict[str, Any]) -> dict[str, Any]:
    """The per-flight figures of ``stats`` (and of the report's header)."""
    fid = flight["id"]
    tel = store.arrays("telemetry", fid, ["t"])
    st = store.arrays("states", fid, ["t", "state"])
    t = tel["t"]
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    share: dict[str, float] = {}
    if len(st["t"]):
        # Time-weighted: each state row lasts until the next one (the last one, one step).
        ts = st["t"]
        dur = np.diff(ts, append=ts[-1] + (np.median(np.diff(ts)) if len(ts) > 1 else 0.0))
        total = float(dur.sum())
        for name in sorted(set(st["state"].tolist()), key=_state_order):
            share[name] = float(dur[st["state"] == name].sum() / total) if total > 0 else \
                float(np.mean(st["state"] == name))
    alerts = store.alerts(fid)
    by_level: dict[str, int] = {}
    for a in alerts:
        by_level[a["level"]] = by_level.get(a["level"], 0) + 1
    return {
        "flight": fid, "vehicle_id": flight["vehicle_id"], "source": flight["source"],
        "started": iso(flight["started_t"]), "ended": iso(flight["ended_t"]),
        "duration_s": duration, "samples": int(len(t)),
        "rate_hz": float((len(t) - 1) / duration) if duration > 0 else 0.0,
        "states": share, "prediction_error": prediction_errors(store, fid),
        "alerts": by_level, "preprocess": store.summary(fid),
    }


def _state_order(name: str) -> int:
    return FLIGHT_STATES.index(name) if name in FLIGHT_STATES else len(FLIGHT_STATES)


# ------------------------------------------------------------------ exports

def export_csv(store: HistoryStore, flight_id: int) -> str:
    tel = store.rows("telemetry", flight_id)
    st = store.arrays("states", flight_id, ["t", "state", "confidence"])
    t = np.array([r["t"] for r in tel], dtype=float)
    labels = states_at(st["t"], st["state"], t) if len(st["t"]) else [""] * len(t)
    conf_idx = np.searchsorted(st["t"], t, side="right") - 1 if len(st["t"]) else []
    buf = io.StringIO()
    columns = ["t", "time_utc", "lat", "lon", "alt_m", "vn_m_s", "ve_m_s", "vd_m_s",
               "roll_rad", "pitch_rad", "yaw_rad", "press_hpa", "state", "confidence"]
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for i, r in enumerate(tel):
        conf = ""
        if len(st["t"]) and conf_idx[i] >= 0:
            conf = _fmt(st["confidence"][conf_idx[i]])
        writer.writerow([_fmt(r["t"]), iso(r["t"])] + [_fmt(r[c]) for c in columns[2:12]]
                        + [labels[i], conf])
    return buf.getvalue()


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return str(v)


def _track(store: HistoryStore, flight_id: int):
    tel = store.arrays("telemetry", flight_id, ["t", "lat", "lon", "alt_m"])
    ok = np.isfinite(tel["lat"]) & np.isfinite(tel["lon"])
    tel = {k: v[ok] for k, v in tel.items()}
    st = store.arrays("states", flight_id, ["t", "state"])
    labels = states_at(st["t"], st["state"], tel["t"])
    return tel, labels


def _coord(lon: float, lat: float, alt: float) -> list[float]:
    c = [round(float(lon), 8), round(float(lat), 8)]
    if math.isfinite(alt):
        c.append(round(float(alt), 3))
    return c


def export_geojson(store: HistoryStore, flight_id: int) -> str:
    flight = store.flight(flight_id)
    tel, labels = _track(store, flight_id)
    coords = [_coord(lo, la, al) for lo, la, al in zip(tel["lon"], tel["lat"], tel["alt_m"])]
    features: list[dict[str, Any]] = [{
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": coords},
        "properties": {"kind": "track", "flight_id": flight_id,
                       "vehicle_id": flight["vehicle_id"], "source": flight["source"],
                       "started": iso(flight["started_t"]), "ended": iso(flight["ended_t"])},
    }]
    for i, c in enumerate(coords):
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": c},
                         "properties": {"kind": "sample", "t": float(tel["t"][i]),
                                        "time": iso(tel["t"][i]), "state": labels[i] or None}})
    for a in store.alerts(flight_id):
        if a["lat"] is None or a["lon"] is None:
            continue
        features.append({
            "type": "Feature",
            "geometry": {"type": "Point",
                         "coordinates": _coord(a["lon"], a["lat"], a["alt_m"] if a["alt_m"] is not None else math.nan)},
            "properties": {"kind": "alert", "id": a["id"], "level": a["level"],
                           "fence": a["fence"], "time": iso(a["t"]), "message": a["message"],
                           "cleared": iso(a["cleared_t"])}})
    return json.dumps({"type": "FeatureCollection", "features": features}, indent=1)


def _kml_colour(hex_rgb: str, alpha: str = "ff") -> str:
    r, g, b = hex_rgb[1:3], hex_rgb[3:5], hex_rgb[5:7]
    return f"{alpha}{b}{g}{r}"  # KML is aabbggrr


def export_kml(store: HistoryStore, flight_id: int) -> str:
    flight = store.flight(flight_id)
    tel, labels = _track(store, flight_id)
    name = f"uavmon flight {flight_id} (vehicle {flight['vehicle_id']})"

    def coords(i0: int, i1: int) -> str:
        return " ".join(
            f"{tel['lon'][i]:.8f},{tel['lat'][i]:.8f},"
            f"{(tel['alt_m'][i] if math.isfinite(tel['alt_m'][i]) else 0.0):.2f}"
            for i in range(i0, i1 + 1))

    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           '<kml xmlns="http://www.opengis.net/kml/2.2">', "<Document>",
           f"<name>{escape(name)}</name>",
           f"<description>{escape(flight['source'] or '')} from {iso(flight['started_t'])} "
           f"to {iso(flight['ended_t'])}</description>"]
    for state, colour in STATE_COLOURS.items():
        out.append(f'<Style id="{state}"><LineStyle><color>{_kml_colour(colour)}</color>'
                   f"<width>3</width></LineStyle></Style>")
    out.append('<Style id="alert"><IconStyle><color>ff0000ff</color></IconStyle></Style>')
    if len(tel["t"]):
        out += ["<Placemark>", "<name>track</name>", '<styleUrl>#unknown</styleUrl>',
                "<LineString><tessellate>0</tessellate><altitudeMode>absolute</altitudeMode>",
                f"<coordinates>{coords(0, len(tel['t']) - 1)}</coordinates>",
                "</LineString>", "</Placemark>"]
        out.append("<Folder><name>flight states</name>")
        for i0, i1, state in segments(tel["t"], labels):
            # Each stretch also takes the next point, so the coloured pieces join up.
            end = min(i1 + 1, len(tel["t"]) - 1)
            if end == i0:
                continue
            label = state or "unknown"
            out += ["<Placemark>", f"<name>{escape(label)} {iso(tel['t'][i0])}</name>",
                    "<TimeSpan>", f"<begin>{iso(tel['t'][i0])}</begin>",
                    f"<end>{iso(tel['t'][end])}</end>", "</TimeSpan>",
                    f"<styleUrl>#{label if label in STATE_COLOURS else 'unknown'}</styleUrl>",
                    "<LineString><altitudeMode>absolute</altitudeMode>",
                    f"<coordinates>{coords(i0, end)}</coordinates>",
                    "</LineString>", "</Placemark>"]
        out.append("</Folder>")
    alerts = [a for a in store.alerts(flight_id) if a["lat"] is not None and a["lon"] is not None]
    if alerts:
        out.append("<Folder><name>alerts</name>")
        for a in alerts:
            alt = a["alt_m"] if a["alt_m"] is not None else 0.0
            out += ["<Placemark>", f"<name>{escape(a['level'])}: {escape(a['fence'] or '')}</name>",
                    f"<description>{escape(a['message'] or '')}</description>",
                    f"<TimeStamp><when>{iso(a['t'])}</when></TimeStamp>",
                    "<styleUrl>#alert</styleUrl>",
                    "<Point><altitudeMode>absolute</altitudeMode>",
                    f"<coordinates>{a['lon']:.8f},{a['lat']:.8f},{alt:.2f}</coordinates>",
                    "</Point>", "</Placemark>"]
        out.append("</Folder>")
    out += ["</Document>", "</kml>"]
    return "\n".join(out) + "\n"


EXPORTERS = {"csv": export_csv, "geojson": export_geojson, "kml": export_kml}


# ------------------------------------------------------------------ text tables

def _table(rows: list[list[Any]], header: list[str]) -> str:
    cells = [header] + [[("" if c is None else str(c)) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines) + "\n"


def _num(v: Any, fmt: str = "{:.1f}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return fmt.format(v)


def cmd_flights(store: HistoryStore, args: argparse.Namespace) -> str:
    flights = store.flights()
    if args.json:
        return "".join(json.dumps(f) + "\n" for f in flights)
    rows = []
    for f in flights:
        duration = (f["ended_t"] - f["started_t"]) if f["ended_t"] and f["started_t"] else None
        rows.append([f["id"], f["vehicle_id"], f["source"], iso(f["started_t"]),
                     _num(duration), f["samples"], f["state_rows"], f["prediction_rows"],
                     f["alerts"]])
    return _table(rows, ["id", "vehicle", "source", "started (UTC)", "duration_s", "samples",
                         "states", "predictions", "alerts"])


def cmd_states(store: HistoryStore, args: argparse.Namespace) -> str:
    store.flight(args.flight)
    rows = store.rows("states", args.flight)
    if args.rows:
        if args.json:
            return "".join(json.dumps(r) + "\n" for r in rows)
        return _table([[iso(r["t"]), r["state"], _num(r["confidence"], "{:.2f}")] for r in rows],
                      ["time (UTC)", "state", "confidence"])
    t = np.array([r["t"] for r in rows], dtype=float)
    labels = [r["state"] for r in rows]
    runs = []
    for i0, i1, state in segments(t, labels):
        end = t[i1 + 1] if i1 + 1 < len(t) else t[i1]
        conf = [rows[i]["confidence"] for i in range(i0, i1 + 1) if rows[i]["confidence"] is not None]
        runs.append({"start": iso(t[i0]), "end": iso(end), "duration_s": float(end - t[i0]),
                     "state": state, "rows": i1 - i0 + 1,
                     "mean_confidence": float(np.mean(conf)) if conf else None})
    if args.json:
        return "".join(json.dumps(r) + "\n" for r in runs)
    return _table([[r["start"], r["end"], _num(r["duration_s"]), r["state"], r["rows"],
                    _num(r["mean_confidence"], "{:.2f}")] for r in runs],
                  ["start (UTC)", "end (UTC)", "duration_s", "state", "rows", "confidence"])


def cmd_alerts(store: HistoryStore, args: argparse.Namespace) -> str:
    if args.flight is not None:
        store.flight(args.flight)
    alerts = store.alerts(args.flight)
    if args.json:
        return "".join(json.dumps(a) + "\n" for a in alerts)
    return _table([[a["id"], a["flight_id"], a["vehicle_id"], iso(a["t"]), a["level"], a["fence"],
                    _num(a["time_to_breach_s"]), _num(a["distance_m"]), iso(a["cleared_t"]),
                    a["message"]] for a in alerts],
                  ["id", "flight", "vehicle", "time (UTC)", "level", "fence", "ttb_s",
                   "distance_m", "cleared (UTC)", "message"])


def cmd_stats(store: HistoryStore, args: argparse.Namespace) -> str:
    flights = [store.flight(args.flight)] if args.flight is not None else store.flights()
    stats = [flight_stats(store, f) for f in flights]
    if args.json:
        def clean(o):
            if isinstance(o, float):
                return o if math.isfinite(o) else None
            if isinstance(o, dict):
                return {str(k): clean(v) for k, v in o.items()}
            return o
        return "".join(json.dumps(clean(s)) + "\n" for s in stats)
    out = []
    for s in stats:
        out.append(f"flight {s['flight']}  vehicle {s['vehicle_id']}  {s['source']}  "
                   f"{s['started']} → {s['ended']}")
        out.append(f"  duration {s['duration_s']:.1f} s, {s['samples']} samples "
                   f"({s['rate_hz']:.2f} Hz)")
        if s["states"]:
            out.append("  states: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in s["states"].items()))
        if s["prediction_error"]:
            out.append("  prediction error (3-D, against the flight's own later positions):")
            for h, e in s["prediction_error"].items():
                cov = "" if not math.isfinite(e["coverage"]) else f", envelope covers {100 * e['coverage']:.1f}%"
                out.append(f"    {h:g} s: mean {e['mean_m']:.2f} m, median {e['median_m']:.2f} m, 95th pct "
                           f"{e['p95_m']:.2f} m over {e['n']}{cov}")
        else:
            out.append("  prediction error: not computable (no predictions or no later positions)")
        out.append("  alerts: " + (", ".join(f"{k} {v}" for k, v in s["alerts"].items()) or "none"))
        if s["preprocess"]:
            out.append("  preprocessing: " + ", ".join(f"{k} {v}" for k, v in s["preprocess"].items()))
    return "\n".join(out) + ("\n" if out else "no flights\n")


def cmd_export(store: HistoryStore, args: argparse.Namespace) -> str:
    store.flight(args.flight)
    text = EXPORTERS[args.format](store, args.flight)
    if args.out == "-":
        return text
    try:
        with open(args.out, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
    except OSError as e:
        raise InputError(f"{args.out}: cannot write: {e.strerror}") from e
    return f"flight {args.flight} written to {args.out} ({args.format})\n"


COMMANDS = {"flights": cmd_flights, "states": cmd_states, "alerts": cmd_alerts,
            "export": cmd_export, "stats": cmd_stats}


# ------------------------------------------------------------------ CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", metavar="FILE", help="the history database")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--db", metavar="FILE", default=argparse.SUPPRESS,
                        help="the history database")
    common.add_argument("--json", action="store_true", help="JSON lines instead of a table")
    sub = parser.add_subparsers(dest="history_command", metavar="COMMAND", required=True,
                                parser_class=type(parser))
    sub.add_parser("flights", parents=[common], help="list the flights")
    p = sub.add_parser("states", parents=[common], help="flight-state stretches of one flight")
    p.add_argument("--flight", type=int, required=True, metavar="ID")
    p.add_argument("--rows", action="store_true", help="every state row, not the stretches")
    p = sub.add_parser("alerts", parents=[common], help="the alerts (of one flight)")
    p.add_argument("--flight", type=int, metavar="ID")
    p = sub.add_parser("export", parents=[common], help="export one flight's track")
    p.add_argument("--flight", type=int, required=True, metavar="ID")
    p.add_argument("--format", choices=sorted(EXPORTERS), required=True)
    p.add_argument("--out", required=True, metavar="FILE", help="output file ('-': stdout)")
    p = sub.add_parser("stats", parents=[common], help="per-flight figures")
    p.add_argument("--flight", type=int, metavar="ID")


def run(args: argparse.Namespace) -> int:
    if not getattr(args, "db", None):
        raise InputError("uavmon history: --db FILE is required")
    with HistoryStore(args.db, create=False) as store:
        text = COMMANDS[args.history_command](store, args)
    sys.stdout.write(text)
    return 0
