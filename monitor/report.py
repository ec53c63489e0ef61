"""``uavmon report --db FILE [--flight ID] --out DIR``: an HTML page per flight.

In: a history database. Out: ``DIR/index.html`` (the flights) and, per flight,
``DIR/flight-ID/index.html`` with its PNG figures beside it (matplotlib, Agg backend):
plain files with no script and nothing fetched from the network, so the folder reads
offline and can be copied or zipped as it is.

Each flight page shows:

- the figures of ``history.flight_stats`` (duration, samples, rate, state shares, alerts);
- ``track.png``: the track on the local east/north plane (metres from the first fix),
  coloured by flight state, with start, end and alert positions;
- ``altitude.png``: altitude (AMSL) against time, coloured by state;
- ``tubes.png``: at up to ``TUBE_MOMENTS`` moments spread over the flight, the predicted
  points with their envelope radius (the tube, in plan view) against the track the
  vehicle then flew;
- ``error.png``: the prediction error (the 3-D distance d of the paper's formula (25)
  against the flight's own later positions: median and 95th percentile; the table also
  gives the mean, the paper's μ of formula (26)) and the envelope coverage by horizon, per model, with
  the envelope's nominal probability for reference;
- ``alerts.png``: the alerts on a timeline (raised → cleared) above the flight states;
- the preprocessing summary (what was rejected, repaired or skipped, and why).

A flight without predictions, states or alerts gets a line saying so instead of an
empty figure.
"""

from __future__ import annotations

import argparse
import html
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .geo import LocalFrame
from .history import (STATE_COLOURS, flight_stats, iso, prediction_error_rows, segments,
                      states_at)
from .messages import FLIGHT_STATES
from .store import HistoryStore

TUBE_MOMENTS = 6
LEVEL_ORDER = ("advisory", "warning", "breach", "clear")
LEVEL_COLOURS = {"advisory": "#f2c14e", "warning": "#f78154", "breach": "#d7263d",
                 "clear": "#4daa57"}
DPI = 90

CSS = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: .5em 0; }
td, th { border: 1px solid #ccc; padding: .25em .6em; text-align: left; }
th { background: #f3f3f3; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { color: #666; font-style: italic; }
.swatch { display: inline-block; width: .9em; height: .9em; vertical-align: middle; }
"""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    """Lay out, write as PNG and release one figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)


def _colour(state: str) -> str:
    return STATE_COLOURS.get(state, STATE_COLOURS["unknown"])


# ------------------------------------------------------------------ data of one flight

class FlightData:
    """Everything a report page draws, read once."""

    def __init__(self, store: HistoryStore, flight: dict[str, Any]):
        self.flight = flight
        fid = flight["id"]
        self.stats = flight_stats(store, flight)
        tel = store.arrays("telemetry", fid, ["t", "lat", "lon", "alt_m"])
        ok = np.isfinite(tel["lat"]) & np.isfinite(tel["lon"]) & np.isfinite(tel["alt_m"])
        self.tel = {k: v[ok] for k, v in tel.items()}
        self.frame: LocalFrame | None = None
        if len(self.tel["t"]):
            self.frame = LocalFrame(float(self.tel["lat"][0]), float(self.tel["lon"][0]),
                                    float(self.tel["alt_m"][0]))
            e, n, u = self.frame.to_enu(self.tel["lat"], self.tel["lon"], self.tel["alt_m"])
            self.enu = np.column_stack([e, n, u])
        else:
            self.enu = np.zeros((0, 3))
        st = store.arrays("states", fid, ["t", "state", "confidence"])
        self.state_t, self.state = st["t"], st["state"]
        self.labels = states_at(self.state_t, self.state, self.tel["t"])
        self.pred = prediction_error_rows(store, fid)
        self.alerts = store.alerts(fid)
        self.summary = store.summary(fid)


# ------------------------------------------------------------------ figures

def _coloured_line(ax, x, y, labels, **kw) -> None:
    for i0, i1, state in segments(x, labels):
        end = min(i1 + 1, len(x) - 1)
        ax.plot(x[i0:end + 1], y[i0:end + 1], color=_colour(state), **kw)


def _legend(ax, labels) -> None:
    from matplotlib.lines import Line2D

    present = [s for s in FLIGHT_STATES if s in set(labels)]
    if any(not s for s in labels):
        present.append("unknown")
    handles = [Line2D([0], [0], color=_colour(s), lw=3) for s in present]
    if handles:
        ax.legend(handles, present, loc="best", fontsize=8)


def fig_track(data: FlightData, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    e, n = data.enu[:, 0], data.enu[:, 1]
    _coloured_line(ax, e, n, data.labels, lw=2)
    ax.plot(e[0], n[0], "k^", ms=8, label="start")
    ax.plot(e[-1], n[-1], "ks", ms=7, label="end")
    if data.frame is not None:
        for a in data.alerts:
            if a["lat"] is None or a["lon"] is None:
                continue
            ae, an, _ = data.frame.to_enu(a["lat"], a["lon"], a["alt_m"] or 0.0)
            ax.plot(float(ae), float(an), "x", color=LEVEL_COLOURS.get(a["level"], "k"),
                    ms=10, mew=2)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"track from {data.frame.lat0_deg:.6f}, {data.frame.lon0_deg:.6f}"
                 if data.frame else "track")
    ax.grid(alpha=.3)
    _legend(ax, data.labels)
    _save(fig, path)


def fig_altitude(data: FlightData, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 3.5))
    t = data.tel["t"] - data.tel["t"][0]
    _coloured_line(ax, t, data.tel["alt_m"], data.labels, lw=2)
    ax.set_xlabel("time since the first sample (s)")
    ax.set_ylabel("altitude AMSL (m)")
    ax.grid(alpha=.3)
    _legend(ax, data.labels)
    _save(fig, path)


def tube_moments(pred_t: np.ndarray, count: int = TUBE_MOMENTS) -> np.ndarray:
    """Up to ``count`` prediction times spread evenly over the flight."""
    times = np.unique(pred_t)
    if len(times) <= count:
        return times
    return times[np.linspace(0, len(times) - 1, count).round().astype(int)]


def fig_tubes(data: FlightData, path: Path) -> int:
    """Small multiples of predicted tubes against the flown track; the moments drawn."""
    plt = _pyplot()
    from matplotlib.patches import Circle

    model = _main_model(data)
    sel_model = data.pred["model"] == model
    moments = tube_moments(data.pred["t"][sel_model])
    cols = min(3, len(moments))
    rows = int(math.ceil(len(moments) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.8 * rows), squeeze=False)
    horizon_max = float(np.nanmax(data.pred["horizon_s"]))
    t = data.tel["t"]
    for ax, moment in zip(axes.flat, moments):
        sel = sel_model & (data.pred["t"] == moment)
        order = np.argsort(data.pred["horizon_s"][sel])
        pe, pn, _ = data.frame.to_enu(data.pred["lat"][sel][order], data.pred["lon"][sel][order],
                                      data.pred["alt_m"][sel][order])
        radius = data.pred["radius_m"][sel][order]
        horizons = data.pred["horizon_s"][sel][order]
        before = (t >= moment - horizon_max) & (t <= moment)
        after = (t >= moment) & (t <= moment + horizon_max + 0.5)
        ax.plot(data.enu[before, 0], data.enu[before, 1], color="#999", lw=1.5, label="before")
        ax.plot(data.enu[after, 0], data.enu[after, 1], color="k", lw=2, label="then flew")
        now = np.searchsorted(t, moment)
        if now < len(t):
            ax.plot(data.enu[now, 0], data.enu[now, 1], "ko", ms=5)
        ax.plot(pe, pn, "o-", color="#1f77b4", ms=4, lw=1, label="predicted")
        for x, y, r in zip(pe, pn, radius):
            if math.isfinite(r):
                ax.add_patch(Circle((x, y), r, fill=True, alpha=.12, color="#1f77b4"))
                ax.add_patch(Circle((x, y), r, fill=False, alpha=.5, color="#1f77b4", lw=.8))
        state = str(data.pred["state"][sel][0]) if sel.any() else ""
        ax.set_title(f"+{moment - t[0]:.0f} s  {state}  (h ≤ {horizons.max():g} s)", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=.3)
    for ax in list(axes.flat)[len(moments):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"predicted tubes ({model}) against what the vehicle then did; east/north m",
                 fontsize=10)
    _save(fig, path)
    return len(moments)


def _main_model(data: FlightData) -> str:
    models = data.pred["model"]
    if not len(models):
        return ""
    names, counts = np.unique(models.astype(str), return_counts=True)
    return str(names[np.argmax(counts)])


def error_table(data: FlightData) -> list[dict[str, Any]]:
    """Per model and horizon: n, mean (the paper's μ, formula (26)), median and 95th
    percentile of the 3-D distance d (formula (25)), and the envelope's coverage."""
    rows = []
    models = data.pred["model"].astype(str) if len(data.pred["t"]) else np.array([])
    for model in sorted(set(models.tolist())):
        for h in np.unique(data.pred["horizon_s"][models == model]):
            sel = (models == model) & (data.pred["horizon_s"] == h) & np.isfinite(data.pred["error_m"])
            if not sel.any():
                continue
            err = data.pred["error_m"][sel]
            radius = data.pred["radius_m"][sel]
            has_r = np.isfinite(radius)
            rows.append({"model": model, "horizon_s": float(h), "n": int(sel.sum()),
                         "mean_m": float(np.mean(err)),
                         "median_m": float(np.median(err)),
                         "p95_m": float(np.percentile(err, 95)),
                         "coverage": float(np.mean(err[has_r] <= radius[has_r])) if has_r.any()
                         else math.nan})
    return rows


def nominal_probability(data: FlightData) -> float:
    p = data.pred["probability"].astype(float)
    if not len(p) or not np.isfinite(p).any():
        return math.nan
    return float(np.nanmedian(p))


def fig_error(table: list[dict[str, Any]], probability: float, path: Path) -> None:
    plt = _pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8))
    for model in sorted({r["model"] for r in table}):
        rows = [r for r in table if r["model"] == model]
        h = [r["horizon_s"] for r in rows]
        line, = ax.plot(h, [r["median_m"] for r in rows], "o-", label=f"{model} median")
        ax.plot(h, [r["p95_m"] for r in rows], "o--", color=line.get_color(), alpha=.6,
                label=f"{model} 95th pct")
        bx.plot(h, [100 * r["coverage"] for r in rows], "o-", color=line.get_color(),
                label=model)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("3-D error (m)")
    ax.set_title("prediction error by horizon", fontsize=10)
    ax.grid(alpha=.3)
    ax.legend(fontsize=7)
    if math.isfinite(probability):
        bx.axhline(100 * probability, color="k", ls=":", label=f"nominal {100 * probability:.0f}%")
    bx.set_ylim(0, 105)
    bx.set_xlabel("horizon (s)")
    bx.set_ylabel("inside the envelope (%)")
    bx.set_title("envelope coverage by horizon", fontsize=10)
    bx.grid(alpha=.3)
    bx.legend(fontsize=7)
    _save(fig, path)


def fig_alerts(data: FlightData, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 3))
    t0 = data.tel["t"][0] if len(data.tel["t"]) else (data.alerts[0]["t"] or 0.0)
    t_end = data.tel["t"][-1] if len(data.tel["t"]) else t0
    levels = [lv for lv in LEVEL_ORDER if any(a["level"] == lv for a in data.alerts)]
    ypos = {lv: i + 1 for i, lv in enumerate(levels)}
    for a in data.alerts:
        y = ypos[a["level"]]
        start = (a["t"] or t0) - t0
        end = ((a["cleared_t"] if a["cleared_t"] is not None else t_end) - t0)
        colour = LEVEL_COLOURS.get(a["level"], "k")
        ax.plot([start, end], [y, y], color=colour, lw=4, alpha=.7, solid_capstyle="butt")
        ax.plot(start, y, "o", color=colour)
        if a["cleared_t"] is not None:
            ax.plot(end, y, "|", color=colour, ms=12, mew=2)
    # the flight states as a band under the alerts
    if len(data.state_t):
        st = data.state_t - t0
        labels = [str(s) for s in data.state]
        for i0, i1, state in segments(st, labels):
            end = st[i1 + 1] if i1 + 1 < len(st) else st[i1]
            ax.axvspan(st[i0], end, ymin=0, ymax=0.12, color=_colour(state), alpha=.8, lw=0)
    ax.set_yticks(list(ypos.values()), list(ypos))
    ax.set_ylim(0, len(levels) + 0.8)
    ax.set_xlim(0, max(t_end - t0, 1.0))
    ax.set_xlabel("time since the first sample (s); band: flight state")
    ax.set_title("alerts: raised → cleared", fontsize=10)
    ax.grid(alpha=.3, axis="x")
    _save(fig, path)


# ------------------------------------------------------------------ HTML

def _esc(value: Any) -> str:
    return html.escape("" if value is None else str(value))


def _rows(header: list[str], rows: list[list[Any]]) -> str:
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _f(v: Any, fmt: str = "{:.2f}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return fmt.format(v)


def flight_page(store: HistoryStore, flight: dict[str, Any], out_dir: Path) -> Path:
    """Write one flight's folder; the path of its ``index.html``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    data = FlightData(store, flight)
    s = data.stats
    parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
             f"<title>uavmon flight {flight['id']}</title><style>{CSS}</style></head><body>",
             f"<h1>Flight {flight['id']}: vehicle {_esc(flight['vehicle_id'])}</h1>",
             _rows(["source", "started (UTC)", "ended (UTC)", "duration", "samples", "rate"],
                   [[flight["source"], s["started"], s["ended"], f"{s['duration_s']:.1f} s",
                     s["samples"], f"{s['rate_hz']:.2f} Hz"]])]
    if s["states"]:
        parts.append("<p>Time in each state: " + ", ".join(
            f"<span class='swatch' style='background:{_colour(k)}'></span> {_esc(k)} "
            f"{100 * v:.0f}%" for k, v in s["states"].items()) + "</p>")

    parts.append("<h2>Track</h2>")
    if len(data.tel["t"]) >= 2:
        fig_track(data, out_dir / "track.png")
        fig_altitude(data, out_dir / "altitude.png")
        parts.append("<img src='track.png' alt='track on the local map, coloured by state'>")
        parts.append("<h2>Altitude</h2>")
        parts.append("<img src='altitude.png' alt='altitude profile, coloured by state'>")
    else:
        parts.append("<p class='note'>Fewer than two positions: no track to draw.</p>")

    parts.append("<h2>Predictions</h2>")
    table = error_table(data) if data.frame is not None else []
    if data.frame is not None and len(data.pred["t"]):
        n = fig_tubes(data, out_dir / "tubes.png")
        parts.append(f"<p>Predicted tubes at {n} moments (model {_esc(_main_model(data))}): "
                     "the predicted point of each stored horizon with its envelope radius, "
                     "against the track flown afterwards.</p>")
        parts.append("<img src='tubes.png' alt='predicted tubes against the flown track'>")
    else:
        parts.append("<p class='note'>No predictions stored for this flight.</p>")
    if table:
        probability = nominal_probability(data)
        fig_error(table, probability, out_dir / "error.png")
        parts.append("<p>Error: 3-D distance between each predicted point and where the "
                     "flight's own record puts the vehicle at that time (interpolated between "
                     "samples at most 2 s apart). Coverage: share of those inside the "
                     "envelope radius" + (f" (nominal {100 * probability:.0f}%)"
                                          if math.isfinite(probability) else "") + ".</p>")
        parts.append("<img src='error.png' alt='prediction error and envelope coverage by horizon'>")
        parts.append(_rows(["model", "horizon (s)", "n", "mean μ (m)", "median (m)",
                            "95th pct (m)", "coverage"],
                           [[r["model"], f"{r['horizon_s']:g}", r["n"], _f(r["mean_m"]),
                             _f(r["median_m"]),
                             _f(r["p95_m"]), _f(100 * r["coverage"], "{:.1f}%")]
                            for r in table]))
    elif len(data.pred["t"]):
        parts.append("<p class='note'>No prediction could be scored: the record has no "
                     "positions at the predicted times.</p>")

    parts.append("<h2>Alerts</h2>")
    if data.alerts:
        fig_alerts(data, out_dir / "alerts.png")
        parts.append("<img src='alerts.png' alt='alerts on a timeline'>")
        parts.append(_rows(["time (UTC)", "level", "fence", "time to breach (s)",
                            "distance (m)", "cleared (UTC)", "message"],
                           [[iso(a["t"]), a["level"], a["fence"], _f(a["time_to_breach_s"], "{:.1f}"),
                             _f(a["distance_m"], "{:.1f}"), iso(a["cleared_t"]), a["message"]]
                            for a in data.alerts]))
    else:
        parts.append("<p class='note'>No alerts in this flight.</p>")

    parts.append("<h2>Preprocessing</h2>")
    if data.summary:
        parts.append("<p>What was rejected, repaired or skipped, and why:</p>")
        parts.append(_rows(["reason", "count"], [[k, v] for k, v in data.summary.items()]))
    else:
        parts.append("<p class='note'>Nothing was rejected, repaired or skipped "
                     "(or no summary was recorded).</p>")
    parts.append("<p class='note'>Written by uavmon report.</p></body></html>")
    page = out_dir / "index.html"
    page.write_text("\n".join(parts), encoding="utf-8")
    return page


def write_report(db: str, out: str, flight_id: int | None = None) -> list[Path]:
    """Write the report folder; the flight pages written."""
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out}: cannot create the report folder: {e.strerror}") from e
    with HistoryStore(db, create=False) as store:
        flights = [store.flight(flight_id)] if flight_id is not None else store.flights()
        pages = []
        rows = []
        for flight in flights:
            page = flight_page(store, flight, out_dir / f"flight-{flight['id']}")
            pages.append(page)
            rows.append(f"<tr><td><a href='flight-{flight['id']}/index.html'>{flight['id']}</a></td>"
                        f"<td>{_esc(flight['vehicle_id'])}</td><td>{_esc(flight['source'])}</td>"
                        f"<td>{_esc(iso(flight['started_t']))}</td></tr>")
    index = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<title>uavmon report</title><style>{CSS}</style></head><body>"
             f"<h1>uavmon report: {_esc(os.path.basename(db))}</h1>"
             "<table><tr><th>flight</th><th>vehicle</th><th>source</th><th>started (UTC)</th></tr>"
             + "".join(rows) + "</table></body></html>")
    (out_dir / "index.html").write_text(index, encoding="utf-8")
    return pages


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", required=True, metavar="FILE", help="the history database")
    parser.add_argument("--flight", type=int, metavar="ID", help="only this flight")
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into")


def run(args: argparse.Namespace) -> int:
    pages = write_report(args.db, args.out, args.flight)
    print(f"{len(pages)} flight page(s) written under {args.out} (open {Path(args.out) / 'index.html'})")
    return 0
