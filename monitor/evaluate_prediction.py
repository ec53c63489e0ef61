"""``uavmon evaluate prediction``: predictors and envelopes scored against the truth.

In: simulator flights (``--flights N --seed S --param-ranges test``; ``--scenario
waypoints`` for flights from the independent guidance-law generator ``sim.waypoints``
instead of the scripted segments the predictors were tuned on, ``stopgo`` for the
scripted missions whose multicopters brake and stop), run through the
service's own ``VehiclePipeline`` (preprocessing, classifier, the default predictor and
its envelope), with every other predictor asked on the same track at every
``--stride`` seconds; or a history database with the truth of the replayed log
(``--db FILE --truth LOG.tlog``). Out: a table (printed and ``prediction_eval.json``) and
PNG figures in ``--out``:

* the paper's Figure 8: the error μ of formula (26) — the mean over prediction times of
  the mean distance (formula (25)) between the predicted and the true positions over
  every horizon — for the BP network and the Adams model, each with and without state
  recognition, per (true) state (``fig8_error_by_state.png``), with every baseline;
* ADE (mean distance over the horizons up to H) and FDE (distance at H) for H = 1, 3, 5,
  10 s, and the ratios of the default predictor to constant velocity and to the best
  single baseline (coordinated turn or IMM);
* the coverage of the envelope (the share of true positions inside the sphere of the
  published radius) per horizon and per state, recognised and true; for each of the
  default's cells outside ``COVERAGE_BAND``, how far its vehicles alone can move it (a
  cell's predictions are not independent: a receiver's bias is the vehicle's all flight);
* Figures 6–7: predicted paths, true paths and tubes (``fig6_paths_<model>.png``).

Scoring rules: every update after the track holds ``MIN_ROWS`` rows is a prediction
time (no time left out); a horizon counts only where the truth extends that far.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from .errors import ConfigError, InputError
from .messages import FLIGHT_STATES

#: name → (entry-point name, options). The ``*_nostate`` variants are the same models
#: without state recognition (one model for every state).
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "constant_velocity": ("constant_velocity", {}),
    "kf_cv": ("kf_cv", {}),
    "kf_ca": ("kf_ca", {}),
    "coordinated_turn": ("coordinated_turn", {}),
    "imm": ("imm", {}),
    "adams": ("adams", {"state_aware": True}),
    "adams_nostate": ("adams", {"state_aware": False}),
    "bpnet": ("bpnet", {"state_aware": True}),
    "bpnet_nostate": ("bpnet", {"state_aware": False}),
    "state_aware": ("default", {"state_aware": True}),
    "state_aware_nostate": ("default", {"state_aware": False}),
}
BASELINES = ("constant_velocity", "kf_cv", "kf_ca", "coordinated_turn", "imm")
SINGLE_BASELINES = ("coordinated_turn", "imm")
DEFAULT_VARIANT = "state_aware"
#: Simulator scenarios the prediction is scored on: the scripted segments of ``sim.mission``
#: (``random``, ``stopgo``) or the independent guidance-law flights of ``sim.waypoints``.
EVAL_SCENARIOS = ("random", "waypoints", "stopgo")
REPORT_HORIZONS_S = (1.0, 3.0, 5.0, 10.0)
#: The share of true positions the 95 % envelope should hold, per horizon and state.
COVERAGE_BAND = (0.92, 0.98)


# ------------------------------------------------------------------------------ truth
@dataclass
class TruthInFrame:
    """One vehicle's truth on a pipeline's local frame, interpolated in time."""

    t: np.ndarray
    enu: np.ndarray  # (N, 3)
    state: np.ndarray  # (N,) str
    seg_t_s: np.ndarray
    vel: np.ndarray  # (N, 3)
    vehicle_type: str = ""
    seg_index: np.ndarray | None = None
    seg_turned_deg: np.ndarray | None = None

    @classmethod
    def from_track(cls, truth, frame) -> "TruthInFrame":
        e, n, u = frame.to_enu(truth.lat_deg, truth.lon_deg, truth.alt_m)
        vel = np.stack([truth.ve_m_s, truth.vn_m_s, truth.vu_m_s], axis=1)
        return cls(np.asarray(truth.t_unix_s, float), np.stack([e, n, u], axis=1), np.asarray(truth.state),
                   np.asarray(truth.seg_t_s, float), vel, truth.vehicle_type,
                   np.asarray(truth.seg_index), np.asarray(truth.seg_turned_deg, float))

    def positions(self, times: np.ndarray) -> np.ndarray:
        """(len, 3) true positions at ``times``; NaN outside the truth's span."""
        times = np.asarray(times, dtype=float)
        out = np.stack([np.interp(times, self.t, self.enu[:, k]) for k in range(3)], axis=-1)
        out[(times < self.t[0]) | (times > self.t[-1])] = np.nan
        return out

    def index(self, t: float) -> int:
        return int(min(max(np.searchsorted(self.t, t, side="right") - 1, 0), len(self.t) - 1))


# ------------------------------------------------------------------------ flight runs
@dataclass
class StepContext:
    """What a per-update callback sees: the vehicle's pipeline, the step and its truth."""

    vehicle_id: int
    pipeline: Any
    result: Any
    truth: TruthInFrame
    rate_hz: float
    flight: int


#: Link rates the test flights cycle through (and, with 1 Hz, the training flights).
EVAL_RATES_HZ = (10.0, 5.0, 2.0, 4.0)


def sim_flights(n_flights: int, seed: int, param_ranges: str, vehicles: int = 2,
                duration_s: float = 240.0, rates_hz: Iterable[float] = EVAL_RATES_HZ,
                scenario: str = "random", stopgo_every: int = 0) -> Iterator[tuple[Any, list]]:
    """Varied simulator flights: both vehicle types, several link rates, all sensor
    errors on (noise, bias, glitches, dropouts, wind); a third of them without reported
    velocity (``zero_velocity``, as some autopilots send). ``scenario`` is the simulator's
    (``EVAL_SCENARIOS``); with ``stopgo_every`` = k, every k-th flight flies ``stopgo``
    instead (training's mix). Yields (spec, (messages, truths))."""
    from .sim import SimSpec, simulate

    rates = tuple(rates_hz)
    for i in range(n_flights):
        spec = SimSpec(vehicles=vehicles, seed=seed + i, duration_s=duration_s,
                       rate_hz=rates[i % len(rates)],
                       vehicle_types=("multicopter", "fixed_wing") if i % 2 == 0 else ("fixed_wing", "multicopter"),
                       param_ranges=param_ranges, zero_velocity=(i % 3 == 2),
                       sysid_base=1 + (i % 50),
                       scenario=("stopgo" if stopgo_every and i % stopgo_every == stopgo_every - 1
                                 else scenario))
        yield spec, simulate(spec)


def run_flight(messages, truths: list, on_step: Callable[[StepContext], None],
               make_pipeline: Callable[[int], Any], rate_hz: float, flight: int = 0) -> dict[int, Any]:
    """Every sample of a simulated flight through a pipeline per vehicle; ``on_step`` after
    each accepted update. Returns the pipelines by vehicle id."""
    from .convert import samples_from_mavlink

    by_id = {tr.system_id: tr for tr in truths}
    pipes: dict[int, Any] = {}
    truth_frames: dict[int, TruthInFrame] = {}
    for sample in samples_from_mavlink(messages):
        vid = sample.vehicle_id
        if vid not in by_id:
            continue
        pipe = pipes.get(vid)
        if pipe is None:
            pipe = pipes[vid] = make_pipeline(vid)
        result = pipe.process(sample)
        if result is None:
            continue
        if vid not in truth_frames:
            truth_frames[vid] = TruthInFrame.from_track(by_id[vid], pipe.frame)
        on_step(StepContext(vid, pipe, result, truth_frames[vid], rate_hz, flight))
    return pipes


def make_config(predictor: str = "default", classifier: str | None = None,
                horizons_s: tuple[float, ...] | None = None, options: dict | None = None):
    from . import config as config_mod

    cfg = config_mod.load(None)
    pipeline: dict[str, Any] = {"predictor": predictor}
    if classifier:
        pipeline["classifier"] = classifier
    if horizons_s:
        pipeline["horizons_s"] = tuple(horizons_s)
        pipeline["stored_horizons_s"] = tuple(h for h in cfg.pipeline.stored_horizons_s if h in horizons_s) or (horizons_s[0],)
    if options:
        pipeline["options"] = options
    return config_mod.replace(cfg, pipeline=pipeline)


# ---------------------------------------------------------------------------- records
@dataclass
class Records:
    """Per prediction time and variant: centres, radii, truth; plus the states."""

    horizons_s: np.ndarray
    variants: tuple[str, ...]
    t: list = field(default_factory=list)
    vehicle: list = field(default_factory=list)
    vehicle_type: list = field(default_factory=list)
    rate_hz: list = field(default_factory=list)
    grid_step_s: list = field(default_factory=list)
    state: list = field(default_factory=list)  # recognised
    truth_state: list = field(default_factory=list)
    seg_t_s: list = field(default_factory=list)
    truth: list = field(default_factory=list)  # (H, 3)
    now: list = field(default_factory=list)  # (3,) newest track position
    centres: dict = field(default_factory=dict)  # variant -> list of (H, 3)
    radii: dict = field(default_factory=dict)
    sigma: dict = field(default_factory=dict)
    flight: list = field(default_factory=list)
    velocity_reported: list = field(default_factory=list)  # False: the flight sent zero velocity
    fleet: dict = field(default_factory=dict)  # variant -> its fleet factor after the last flight

    def arrays(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "t": np.asarray(self.t), "vehicle": np.asarray(self.vehicle),
            "vehicle_type": np.asarray(self.vehicle_type), "rate_hz": np.asarray(self.rate_hz),
            "grid_step_s": np.asarray(self.grid_step_s),
            "state": np.asarray(self.state), "truth_state": np.asarray(self.truth_state),
            "seg_t_s": np.asarray(self.seg_t_s), "truth": np.asarray(self.truth).reshape(-1, len(self.horizons_s), 3),
            "now": np.asarray(self.now).reshape(-1, 3), "flight": np.asarray(self.flight),
            "velocity_reported": np.asarray(self.velocity_reported, dtype=bool),
        }
        for v in self.variants:
            out[f"c:{v}"] = np.asarray(self.centres[v]).reshape(-1, len(self.horizons_s), 3)
            out[f"r:{v}"] = np.asarray(self.radii[v]).reshape(-1, len(self.horizons_s))
            out[f"s:{v}"] = np.asarray(self.sigma[v]).reshape(-1, len(self.horizons_s))
        return out


#: Variants whose plugin reads the predictors model file (option ``model``).
MODEL_FILE_PLUGINS = ("bpnet", "default")


class VariantBank:
    """The predictors of every variant (and their envelopes) for one vehicle."""

    def __init__(self, variants: Iterable[str], probability: float, calibration: str = "",
                 online: bool = True, model_path: str = "", fleets: dict | None = None):
        from . import registry
        from .envelope import Envelope

        self.predictors = {}
        self.envelopes = {}
        for v in variants:
            ep, opts = VARIANTS[v]
            opts = dict(opts)
            if model_path and ep in MODEL_FILE_PLUGINS:
                opts["model"] = model_path
            self.predictors[v] = registry.create("uavmon.predictors", ep, opts)
            self.envelopes[v] = Envelope.load(v, probability, calibration, online=online,
                                              fleet=(fleets or {}).get(v))


def collect(flights: Iterable[tuple[Any, tuple]], variants: tuple[str, ...], stride_s: float,
            classifier: str | None = None, probability: float = 0.95, calibration: str = "",
            progress: bool = False, model_path: str = "") -> Records:
    """Run flights and record every variant at every ``stride_s`` of each vehicle's track.

    The default variant is the pipeline's own prediction and envelope when the pipeline
    runs the ``default`` predictor; the others are asked on the same track and state.
    """
    from .config import DEFAULT_HORIZONS_S

    hs = np.asarray(DEFAULT_HORIZONS_S, dtype=float)
    rec = Records(hs, variants)
    for v in variants:
        rec.centres[v], rec.radii[v], rec.sigma[v] = [], [], []
    cfg = make_config("default", classifier,
                      options={"default": {"model": model_path}} if model_path else None)
    if calibration:
        # The pipeline's own envelope reads the shipped table; point it at this one.
        from . import envelope as env_mod

        env_mod_default = env_mod.DEFAULT_ENVELOPE_PATH
        env_mod.DEFAULT_ENVELOPE_PATH = Path(calibration)
    try:
        _collect_flights(flights, variants, stride_s, probability, calibration, progress, model_path, cfg, rec, hs)
    finally:
        if calibration:
            env_mod.DEFAULT_ENVELOPE_PATH = env_mod_default
    return rec


def _collect_flights(flights, variants, stride_s, probability, calibration, progress, model_path, cfg, rec, hs):
    from .envelope import FleetFactor, grid_step_s
    from .pipeline import VehiclePipeline

    # One fleet factor per variant for all the flights, flown one after another through
    # what is in effect one service.
    fleets = {v: FleetFactor() for v in variants}

    for fi, (spec, (messages, truths)) in enumerate(flights):
        banks: dict[int, VariantBank] = {}
        next_t: dict[int, float] = {}

        def on_step(ctx: StepContext) -> None:
            res = ctx.result
            track = ctx.pipeline.track
            t = float(track.t[-1])
            bank = banks.get(ctx.vehicle_id)
            if bank is None:
                bank = banks[ctx.vehicle_id] = VariantBank(
                    [v for v in variants if v != DEFAULT_VARIANT], probability, calibration,
                    model_path=model_path, fleets=fleets)
            # Stateful envelopes/filters see every update; the rest only at the stride.
            due = t >= next_t.get(ctx.vehicle_id, -math.inf)
            if not due:
                return
            next_t[ctx.vehicle_id] = t + stride_s - 1e-6
            truth_pos = ctx.truth.positions(t + hs)
            j = ctx.truth.index(t)
            rec.t.append(t)
            rec.vehicle.append(ctx.vehicle_id)
            rec.vehicle_type.append(ctx.truth.vehicle_type)
            rec.rate_hz.append(ctx.rate_hz)
            rec.grid_step_s.append(grid_step_s(track))
            rec.state.append(res.state.state)
            rec.truth_state.append(str(ctx.truth.state[j]))
            rec.seg_t_s.append(float(ctx.truth.seg_t_s[j]))
            rec.truth.append(truth_pos)
            rec.now.append(track.pos[-1].copy())
            rec.flight.append(fi)
            rec.velocity_reported.append(not getattr(spec, "zero_velocity", False))
            for v in variants:
                if v == DEFAULT_VARIANT:
                    path, radii = res.path, res.radii_m
                else:
                    path = bank.predictors[v].predict(track, res.state.state, hs)
                    radii = bank.envelopes[v].radii(path, res.state.state, track, res.state.confidence)
                rec.centres[v].append(np.asarray(path.centres_enu_m, float))
                rec.radii[v].append(np.asarray(radii, float))
                rec.sigma[v].append(np.asarray(path.sigma_m, float))

        def make_pipeline(vid: int):
            return VehiclePipeline(vid, cfg, fleet=fleets.get(DEFAULT_VARIANT))

        run_flight(messages, truths, on_step, make_pipeline, spec.rate_hz, fi)
        if progress:
            print(f"  flight {fi + 1}: {len(rec.t)} prediction times so far", file=sys.stderr, flush=True)
    rec.fleet = {v: f.report() for v, f in fleets.items()}


# ---------------------------------------------------------------------------- metrics
def displacement(arr: dict[str, Any], variant: str) -> np.ndarray:
    """(N, H) formula (25) distances; NaN where the truth does not reach the horizon."""
    return np.linalg.norm(arr[f"c:{variant}"] - arr["truth"], axis=2)


def horizon_index(hs: np.ndarray, h: float) -> int:
    return int(np.argmin(np.abs(hs - h)))


def summarise(arr: dict[str, Any], hs: np.ndarray, variants: Iterable[str]) -> dict[str, Any]:
    """The evaluation table as a dict (see the module docstring)."""
    variants = list(variants)
    out: dict[str, Any] = {"n_prediction_times": int(len(arr["t"])), "horizons_s": list(REPORT_HORIZONS_S),
                           "variants": {}, "by_state": {}, "coverage": {}}
    for v in variants:
        d = displacement(arr, v)
        row: dict[str, Any] = {}
        for h in REPORT_HORIZONS_S:
            k = horizon_index(hs, h)
            ok = np.isfinite(d[:, k])
            row[f"fde_{h:g}s"] = float(np.mean(d[ok, k])) if ok.any() else math.nan
            part = d[:, : k + 1]
            ade = np.nansum(part, axis=1) / np.maximum(np.sum(np.isfinite(part), axis=1), 1)
            row[f"ade_{h:g}s"] = float(np.mean(ade[ok])) if ok.any() else math.nan
        full = np.all(np.isfinite(d), axis=1)
        row["mu_m"] = float(np.mean(np.mean(d[full], axis=1))) if full.any() else math.nan
        out["variants"][v] = row
        # Formula (26) per true and per recognised state.
        mu_state: dict[str, Any] = {}
        for key in ("truth_state", "state"):
            per = {}
            for s in FLIGHT_STATES:
                sel = full & (arr[key] == s)
                per[s] = float(np.mean(np.mean(d[sel], axis=1))) if sel.any() else math.nan
            mu_state[key] = per
        out["by_state"][v] = mu_state
        # Coverage per horizon, overall and per state.
        r = arr[f"r:{v}"]
        inside = d <= r
        cov: dict[str, Any] = {"all": {}, "truth_state": {}, "state": {}}
        for h in REPORT_HORIZONS_S + (2.0, 4.0, 6.0, 7.0, 8.0, 9.0):
            k = horizon_index(hs, h)
            ok = np.isfinite(d[:, k])
            cov["all"][f"{h:g}"] = float(np.mean(inside[ok, k])) if ok.any() else math.nan
            for key in ("truth_state", "state"):
                for s in FLIGHT_STATES:
                    sel = ok & (arr[key] == s)
                    cov[key].setdefault(s, {})[f"{h:g}"] = float(np.mean(inside[sel, k])) if sel.sum() >= 20 else math.nan
        cov["mean_radius_5s_m"] = float(np.nanmean(r[:, horizon_index(hs, 5.0)]))
        if v == DEFAULT_VARIANT and "vehicle" in arr:
            cov["out_of_band"] = out_of_band(cov, inside, d, arr, hs)
        out["coverage"][v] = cov
    n_states = {s: int(np.sum(arr["truth_state"] == s)) for s in FLIGHT_STATES}
    out["n_by_truth_state"] = n_states
    out["state_accuracy"] = float(np.mean(arr["state"] == arr["truth_state"])) if len(arr["t"]) else math.nan
    if DEFAULT_VARIANT in out["variants"] and "constant_velocity" in out["variants"]:
        d_row, cv = out["variants"][DEFAULT_VARIANT], out["variants"]["constant_velocity"]
        ratios = {f"vs_cv_{h:g}s": d_row[f"fde_{h:g}s"] / cv[f"fde_{h:g}s"] for h in REPORT_HORIZONS_S}
        singles = [b for b in SINGLE_BASELINES if b in out["variants"]]
        if singles:
            best = min(singles, key=lambda b: out["variants"][b]["fde_5s"])
            ratios["best_single_baseline"] = best
            ratios["vs_best_5s"] = d_row["fde_5s"] / out["variants"][best]["fde_5s"]
            ratios["vs_best_3s"] = d_row["fde_3s"] / out["variants"][best]["fde_3s"]
        # Where the ratio is won and lost: per link rate, with and without reported velocity.
        by_link = {}
        d_def, d_cv = displacement(arr, DEFAULT_VARIANT), displacement(arr, "constant_velocity")
        for rate in np.unique(arr["rate_hz"]):
            for rep in (True, False):
                sel = (arr["rate_hz"] == rate) & (arr["velocity_reported"] == rep)
                if sel.sum() < 50:
                    continue
                cell = {"n": int(sel.sum())}
                for h in (3.0, 5.0):
                    k = horizon_index(hs, h)
                    ok = sel & np.isfinite(d_def[:, k])
                    cell[f"vs_cv_{h:g}s"] = float(np.mean(d_def[ok, k]) / np.mean(d_cv[ok, k]))
                by_link[f"{rate:g} Hz, velocity {'reported' if rep else 'zero'}"] = cell
        ratios["by_link"] = by_link
        out["ratios"] = ratios
    return out


def vehicle_interval(hits: np.ndarray, vehicles: np.ndarray, draws: int = 1000,
                     level: float = 0.90, seed: int = 0) -> tuple[float, float]:
    """The ``level`` interval of a share of ``hits`` when its vehicles are drawn again with
    replacement (a cluster bootstrap: each vehicle's predictions stay together)."""
    _, inv = np.unique(vehicles, return_inverse=True)
    k = int(inv.max()) + 1
    h = np.bincount(inv, weights=hits.astype(float), minlength=k)
    n = np.bincount(inv, minlength=k).astype(float)
    w = np.random.default_rng(seed).multinomial(k, np.full(k, 1.0 / k), size=draws)
    share = (w @ h) / np.maximum(w @ n, 1.0)
    lo, hi = np.quantile(share, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


def out_of_band(cov: dict[str, Any], inside: np.ndarray, d: np.ndarray, arr: dict[str, Any],
                hs: np.ndarray) -> list[dict[str, Any]]:
    """The coverage cells (true or recognised state, horizon 1…10 s) outside
    ``COVERAGE_BAND``, each with its count, its vehicles and ``vehicle_interval``."""
    vehicle = np.asarray(arr["flight"]) * 1000 + np.asarray(arr["vehicle"]) if "flight" in arr \
        else np.asarray(arr["vehicle"])
    cells = []
    for key in ("truth_state", "state"):
        for s in FLIGHT_STATES:
            for h in range(1, 11):
                share = cov[key][s].get(f"{h:g}", math.nan)
                if not (share < COVERAGE_BAND[0] or share > COVERAGE_BAND[1]):
                    continue
                k = horizon_index(hs, float(h))
                sel = np.isfinite(d[:, k]) & (arr[key] == s)
                lo, hi = vehicle_interval(inside[sel, k], vehicle[sel])
                cells.append({"by": key, "state": s, "horizon_s": h, "coverage": share,
                              "n": int(sel.sum()), "vehicles": int(len(np.unique(vehicle[sel]))),
                              "interval90": [lo, hi],
                              "wholly_outside": bool(hi < COVERAGE_BAND[0] or lo > COVERAGE_BAND[1])})
    return cells


def format_table(summary: dict[str, Any]) -> str:
    lines = []
    flights = summary.get("flights")
    if flights:
        lines.append(f"simulated flights: scenario {flights.get('scenario', 'random')}, {flights['n']} from seed "
                     f"{flights['seed']}, {flights['param_ranges']} parameter ranges")
    lines += [f"prediction times: {summary['n_prediction_times']}  (by true state: "
             + ", ".join(f"{s} {n}" for s, n in summary["n_by_truth_state"].items())
             + f"; recognised = true for {100 * summary['state_accuracy']:.1f} %)"]
    head = f"{'model':<22}" + "".join(f"{'ADE' + format(h, 'g'):>8}" for h in REPORT_HORIZONS_S) \
        + "".join(f"{'FDE' + format(h, 'g'):>8}" for h in REPORT_HORIZONS_S) + f"{'mu(26)':>8}" \
        + "".join(f"{'cov' + format(h, 'g'):>7}" for h in REPORT_HORIZONS_S) + f"{'r5':>7}"
    lines += ["", "displacement errors (m), envelope coverage and mean 5-s radius (m):", head]
    for v, row in summary["variants"].items():
        cov = summary["coverage"][v]["all"]
        lines.append(f"{v:<22}" + "".join(f"{row[f'ade_{h:g}s']:8.2f}" for h in REPORT_HORIZONS_S)
                     + "".join(f"{row[f'fde_{h:g}s']:8.2f}" for h in REPORT_HORIZONS_S) + f"{row['mu_m']:8.2f}"
                     + "".join(f"{cov[f'{h:g}']:7.3f}" for h in REPORT_HORIZONS_S)
                     + f"{summary['coverage'][v]['mean_radius_5s_m']:7.2f}")
    lines += ["", "error mu of formula (26) by TRUE state (m), Figure 8:",
              f"{'model':<22}" + "".join(f"{s:>9}" for s in FLIGHT_STATES)]
    for v, per in summary["by_state"].items():
        lines.append(f"{v:<22}" + "".join(f"{per['truth_state'][s]:9.2f}" for s in FLIGHT_STATES))
    lines += ["", "coverage of the default envelope by TRUE state (horizons 1, 2, …, 10 s):"]
    if DEFAULT_VARIANT in summary["coverage"]:
        cov = summary["coverage"][DEFAULT_VARIANT]
        for s in FLIGHT_STATES:
            lines.append(f"  {s:<9}" + "".join(f"{cov['truth_state'][s].get(f'{h:g}', math.nan):7.3f}"
                                                 for h in (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)))
        lines.append("  by RECOGNISED state:")
        for s in FLIGHT_STATES:
            lines.append(f"  {s:<9}" + "".join(f"{cov['state'][s].get(f'{h:g}', math.nan):7.3f}"
                                                 for h in (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)))
        cells = cov.get("out_of_band")
        if cells is not None:
            lo, hi = COVERAGE_BAND
            lines.append(f"  {len(cells)} cell(s) outside {100 * lo:.0f}-{100 * hi:.0f} %, "
                         f"{sum(c['wholly_outside'] for c in cells)} of them with the 90 % interval "
                         "of their vehicles drawn again (1000 draws) wholly outside:")
            for c in cells:
                lines.append(f"    {'true' if c['by'] == 'truth_state' else 'recognised'} {c['state']} "
                             f"{c['horizon_s']} s: {c['coverage']:.3f} (n {c['n']}, {c['vehicles']} vehicles; "
                             f"{c['interval90'][0]:.3f}-{c['interval90'][1]:.3f})"
                             + ("  outside" if c["wholly_outside"] else ""))
    if "ratios" in summary:
        r = summary["ratios"]
        lines += ["", f"default ({DEFAULT_VARIANT}) / constant velocity: 1 s {r['vs_cv_1s']:.3f}, "
                  f"3 s {r['vs_cv_3s']:.3f}, 5 s {r['vs_cv_5s']:.3f}, 10 s {r['vs_cv_10s']:.3f}"]
        if "vs_best_5s" in r:
            lines.append(f"default / best single baseline ({r['best_single_baseline']}): "
                         f"3 s {r['vs_best_3s']:.3f}, 5 s {r['vs_best_5s']:.3f}")
        for link, cell in r.get("by_link", {}).items():
            lines.append(f"  {link:<28} n {cell['n']:5d}: default / constant velocity "
                         f"3 s {cell['vs_cv_3s']:.3f}, 5 s {cell['vs_cv_5s']:.3f}")
    fleet = summary.get("fleet_factor") or {}
    if fleet.get("horizons_s"):
        ks = [horizon_index(np.asarray(fleet["horizons_s"]), h) for h in (1.0, 3.0, 5.0, 10.0)]
        lines += ["", "default's fleet factor after the last flight, at 1 / 3 / 5 / 10 s, by the classifier's confidence:"]
        lines += [f"  {band:<8} " + " ".join(f"{row[k]:.2f}" for k in ks) for band, row in fleet["by_confidence"].items()]
    lines += ["", "does state recognition help? (mu of formula (26), m; with / without):"]
    for base in ("bpnet", "adams", "state_aware"):
        if base in summary["variants"] and f"{base}_nostate" in summary["variants"]:
            a, b = summary["variants"][base]["mu_m"], summary["variants"][f"{base}_nostate"]["mu_m"]
            fa = summary["variants"][base]["fde_5s"]
            fb = summary["variants"][f"{base}_nostate"]["fde_5s"]
            verdict = "helps" if a < 0.97 * b else ("hurts" if a > 1.03 * b else "no clear difference")
            lines.append(f"  {base:<12} mu {a:.2f} / {b:.2f}   FDE5 {fa:.2f} / {fb:.2f}   -> {verdict}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- figures
def plot_figures(arr: dict[str, Any], hs: np.ndarray, summary: dict[str, Any], out: Path,
                 variants: Iterable[str]) -> list[str]:
    """Figure 8 (μ per state, BP and Adams with/without recognition and the baselines)
    and Figures 6–7 (predicted path, true path and envelope circles, one panel per state)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .envelope import circle_points, travel_normals

    written = []
    out.mkdir(parents=True, exist_ok=True)
    variants = list(variants)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    x = np.arange(len(FLIGHT_STATES))
    for ax, group, title in ((axes[0], ("bpnet", "bpnet_nostate"), "a) BP neural network"),
                             (axes[1], ("adams", "adams_nostate"), "b) Adams model")):
        shown = [g for g in group if g in summary["by_state"]] + \
                [b for b in ("constant_velocity", "coordinated_turn", "imm", DEFAULT_VARIANT) if b in summary["by_state"]]
        w = 0.8 / max(len(shown), 1)
        for i, v in enumerate(shown):
            vals = [summary["by_state"][v]["truth_state"][s] for s in FLIGHT_STATES]
            ax.bar(x + (i - (len(shown) - 1) / 2) * w, vals, w, label=v.replace("_nostate", " (no state)"))
        ax.set_xticks(x, FLIGHT_STATES)
        ax.set_title(title)
        ax.set_ylabel("error μ, formula (26) (m)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    p = out / "fig8_error_by_state.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(str(p))

    ring_horizons = (1.0, 2.0, 3.0, 4.0, 5.0)
    for v in [v for v in ("bpnet", "adams", DEFAULT_VARIANT) if v in variants]:
        fig = plt.figure(figsize=(4.2 * len(FLIGHT_STATES), 4.4))
        d = displacement(arr, v)
        for si, s in enumerate(FLIGHT_STATES):
            ax = fig.add_subplot(1, len(FLIGHT_STATES), si + 1, projection="3d")
            sel = np.nonzero((arr["truth_state"] == s) & (arr["state"] == s) & np.all(np.isfinite(d), axis=1)
                             & (arr["seg_t_s"] > 3.0))[0]
            if not len(sel):
                ax.set_title(f"{s}: no sample")
                continue
            i = sel[len(sel) // 2]
            c, tr, r, now = arr[f"c:{v}"][i], arr["truth"][i], arr[f"r:{v}"][i], arr["now"][i]
            c, tr = c - now, tr - now
            normals = travel_normals(np.zeros(3), c)
            for h in ring_horizons:  # the tube: circles of formulas (19)-(24) up to 5 s
                k = horizon_index(hs, h)
                pts = circle_points(c[k], normals[k], r[k], 48)
                pts = np.vstack([pts, pts[:1]])
                ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color="tab:orange", lw=0.8, alpha=0.8)
            ax.plot(c[:, 0], c[:, 1], c[:, 2], "o-", ms=2, color="tab:red", label="predicted")
            ax.plot(tr[:, 0], tr[:, 1], tr[:, 2], "s-", ms=2, color="tab:blue", label="true")
            ax.scatter([0], [0], [0], color="k", marker="^", label="now")
            ax.set_title(f"{s}: error 5 s {d[i, horizon_index(hs, 5.0)]:.1f} m, 10 s {d[i, -1]:.1f} m", fontsize=9)
            ax.set_xlabel("east (m)")
            ax.set_ylabel("north (m)")
            ax.set_zlabel("up (m)")
            ax.legend(fontsize=7)
        fig.suptitle(f"{v}: predicted path (10 s), true path and the {100 * summary.get('probability', 0.95):.0f} % "
                     f"envelope circles at 1-5 s")
        fig.tight_layout()
        p = out / f"fig6_paths_{v}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(str(p))

    if DEFAULT_VARIANT in summary["coverage"]:
        fig, ax = plt.subplots(figsize=(6, 4))
        hs_cov = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)
        for s in FLIGHT_STATES:
            ax.plot(hs_cov, [summary["coverage"][DEFAULT_VARIANT]["truth_state"][s].get(f"{h:g}", math.nan)
                             for h in hs_cov], "o-", label=s)
        ax.plot(hs_cov, [summary["coverage"][DEFAULT_VARIANT]["all"].get(f"{h:g}", math.nan) for h in hs_cov],
                "k-", lw=2, label="all")
        ax.axhspan(0.92, 0.98, color="green", alpha=0.1)
        ax.set_xlabel("horizon (s)")
        ax.set_ylabel("coverage")
        ax.set_title("envelope coverage by true state (target band 92–98 %)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / "coverage_by_state.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(str(p))
    return written


# --------------------------------------------------------------------------- db mode
def evaluate_db(db: str, truth_path: str) -> dict[str, Any]:
    """Score the ``predictions`` table of a history database against a truth sidecar.

    Each flight's vehicle id is matched with the truth's system id; distances are taken
    on a local frame at the truth's first position."""
    from .geo import LocalFrame
    from .sim import read_truth
    from .store import HistoryStore

    if not Path(truth_path).exists() and not Path(str(truth_path) + ".truth.csv").exists():
        raise InputError(f"{truth_path}: no truth sidecar ({truth_path}.truth.csv)")
    truths = {tr.system_id: tr for tr in read_truth(truth_path)}
    out: dict[str, Any] = {"models": {}}
    with HistoryStore(db, create=False) as store:
        per_model: dict[str, dict[str, list]] = {}
        for fl in store.flights():
            tr = truths.get(int(fl["vehicle_id"]))
            if tr is None:
                continue
            frame = LocalFrame(float(tr.lat_deg[0]), float(tr.lon_deg[0]), float(tr.alt_m[0]))
            te, tn, tu = frame.to_enu(tr.lat_deg, tr.lon_deg, tr.alt_m)
            p = store.arrays("predictions", fl["id"])
            if not len(p.get("t", [])):
                continue
            target = p["t"] + p["horizon_s"]
            ok = (target >= tr.t_unix_s[0]) & (target <= tr.t_unix_s[-1])
            true = np.stack([np.interp(target, tr.t_unix_s, a) for a in (te, tn, tu)], axis=1)
            pe, pn, pu = frame.to_enu(p["lat"], p["lon"], p["alt_m"])
            dist = np.linalg.norm(np.stack([pe, pn, pu], axis=1) - true, axis=1)
            idx = np.clip(np.searchsorted(tr.t_unix_s, p["t"], side="right") - 1, 0, len(tr.t_unix_s) - 1)
            tstate = np.asarray(tr.state)[idx]
            for m in np.unique(p["model"]):
                sel = ok & (p["model"] == m)
                acc = per_model.setdefault(str(m), {"h": [], "d": [], "r": [], "ts": [], "s": []})
                acc["h"].append(p["horizon_s"][sel])
                acc["d"].append(dist[sel])
                acc["r"].append(p["radius_m"][sel])
                acc["ts"].append(tstate[sel])
                acc["s"].append(p["state"][sel])
        for m, acc in per_model.items():
            h, d, r = (np.concatenate(acc[k]) for k in ("h", "d", "r"))
            ts = np.concatenate(acc["ts"])
            rows = {}
            for hv in np.unique(h):
                sel = h == hv
                cov_state = {st: float(np.mean(d[sel & (ts == st)] <= r[sel & (ts == st)]))
                             for st in FLIGHT_STATES if np.any(sel & (ts == st))}
                rows[f"{hv:g}"] = {"n": int(sel.sum()), "fde_m": float(np.mean(d[sel])),
                                   "coverage": float(np.mean(d[sel] <= r[sel])),
                                   "coverage_by_truth_state": cov_state,
                                   "fde_by_truth_state": {st: float(np.mean(d[sel & (ts == st)]))
                                                          for st in FLIGHT_STATES if np.any(sel & (ts == st))}}
            out["models"][m] = rows
    if not out["models"]:
        raise InputError(f"{db}: no predictions of a vehicle in {truth_path}")
    return out


def format_db(result: dict[str, Any]) -> str:
    lines = []
    for m, rows in result["models"].items():
        lines.append(f"model {m}:")
        lines.append(f"  {'horizon':>8}{'n':>8}{'FDE m':>9}{'coverage':>10}")
        for h, row in rows.items():
            lines.append(f"  {h:>8}{row['n']:>8}{row['fde_m']:9.2f}{row['coverage']:10.3f}")
    return "\n".join(lines)


#: A log position is interpolated only between samples at most this far apart.
SELF_MAX_GAP_S = 2.0
#: Without a reported velocity, constant velocity uses the positions' displacement over this.
SELF_CV_BACK_S = 0.5
#: The ``moving`` rows: predictions made while the log's positions covered at least this
#: (m/s, horizontally) over the newest second (the envelope's hover speed). A real log spends
#: much of its time on the ground, where every model is right and the ratio reads 1.
SELF_MOVING_MIN_SPEED_M_S = 1.0


def evaluate_db_self(db: str) -> dict[str, Any]:
    """Score a replayed log with no known truth: each stored prediction against the
    position the log itself reports at ``t + horizon`` (interpolated between samples at
    most ``SELF_MAX_GAP_S`` apart), beside constant velocity from the reported velocity at
    ``t`` (the cleaned telemetry row of the same update), or where none is reported (motion
    capture, some autopilots) from the displacement over the last ``SELF_CV_BACK_S``.
    Each horizon's row holds the same figures for the predictions made while the vehicle
    moved (``moving``, ``SELF_MOVING_MIN_SPEED_M_S``)."""
    from .geo import LocalFrame
    from .store import HistoryStore

    out: dict[str, Any] = {"models": {}, "flights": []}
    per_model: dict[str, dict[str, list]] = {}
    with HistoryStore(db, create=False) as store:
        for fl in store.flights():
            tel = store.arrays("telemetry", fl["id"])
            p = store.arrays("predictions", fl["id"])
            if len(tel.get("t", [])) < 2 or not len(p.get("t", [])):
                continue
            frame = LocalFrame(float(tel["lat"][0]), float(tel["lon"][0]), float(tel["alt_m"][0]))
            te, tn, tu = frame.to_enu(tel["lat"], tel["lon"], tel["alt_m"])
            t = tel["t"]
            target = p["t"] + p["horizon_s"]
            j = np.searchsorted(t, target)
            ok = (j > 0) & (j < len(t))
            jj = np.clip(j, 1, len(t) - 1)
            ok &= (t[jj] - t[jj - 1]) <= SELF_MAX_GAP_S
            true = np.stack([np.interp(target, t, a) for a in (te, tn, tu)], axis=1)
            pe, pn, pu = frame.to_enu(p["lat"], p["lon"], p["alt_m"])
            dist = np.linalg.norm(np.stack([pe, pn, pu], axis=1) - true, axis=1)
            # Constant velocity from the reported velocity of the row the prediction was made at.
            k = np.clip(np.searchsorted(t, p["t"]), 0, len(t) - 1)
            same = np.abs(t[k] - p["t"]) < 1e-6
            v = np.stack([tel["ve_m_s"][k], tel["vn_m_s"][k], -tel["vd_m_s"][k]], axis=1)
            start = np.stack([te[k], tn[k], tu[k]], axis=1)
            reported = np.all(np.isfinite(v), axis=1)
            back = t[k] - SELF_CV_BACK_S
            b = np.clip(np.searchsorted(t, back), 1, len(t) - 1)
            from_positions = ~reported & (back >= t[0]) & (t[k] - t[b - 1] <= SELF_MAX_GAP_S)
            then = np.stack([np.interp(back, t, a) for a in (te, tn, tu)], axis=1)
            v = np.where(reported[:, None], v, (start - then) / SELF_CV_BACK_S)
            cv = start + v * p["horizon_s"][:, None]
            cv_dist = np.linalg.norm(cv - true, axis=1)
            cv_ok = ok & same & (reported | from_positions)
            second = np.clip(np.searchsorted(t, t[k] - 1.0), 0, len(t) - 1)
            moved = np.hypot(te[k] - te[second], tn[k] - tn[second])
            moving = (t[k] - t[second] > 0) & (moved >= SELF_MOVING_MIN_SPEED_M_S * (t[k] - t[second]))
            out["flights"].append({"flight_id": fl["id"], "vehicle_id": fl["vehicle_id"],
                                   "source": fl.get("source"), "scored": int(ok.sum())})
            for m in np.unique(p["model"]):
                sel = p["model"] == m
                acc = per_model.setdefault(str(m), {"h": [], "d": [], "r": [], "cv": [], "ok": [], "cv_ok": [],
                                                    "cv_pos": [], "moving": []})
                for key, arr in (("h", p["horizon_s"]), ("d", dist), ("r", p["radius_m"]), ("cv", cv_dist),
                                 ("ok", ok), ("cv_ok", cv_ok), ("cv_pos", cv_ok & ~reported),
                                 ("moving", moving)):
                    acc[key].append(arr[sel])
    for m, acc in per_model.items():
        h, d, r, cvd, ok, cv_ok, cv_pos, moving = (
            np.concatenate(acc[k]) for k in ("h", "d", "r", "cv", "ok", "cv_ok", "cv_pos", "moving"))
        rows = {}
        for hv in np.unique(h):
            sel = (h == hv) & ok
            if not sel.any():
                continue
            row = _self_row(sel, d, r, cvd, cv_ok)
            row["n_cv_from_positions"] = int((sel & cv_pos).sum())
            row["moving"] = _self_row(sel & moving, d, r, cvd, cv_ok)
            rows[f"{hv:g}"] = row
        out["models"][m] = rows
    if not out["models"]:
        raise InputError(f"{db}: no prediction whose horizon the log covers")
    return out


def _self_row(sel, d, r, cvd, cv_ok) -> dict[str, Any]:
    """The self-scored figures of the predictions ``sel`` (n 0: the count alone)."""
    both = sel & cv_ok
    row: dict[str, Any] = {"n": int(sel.sum()), "n_cv": int(both.sum())}
    if sel.any():
        row.update(median_m=float(np.median(d[sel])), mean_m=float(np.mean(d[sel])),
                   coverage=float(np.mean(d[sel] <= r[sel])))
    if both.any():
        row["cv_median_m"] = float(np.median(cvd[both]))
        row["median_vs_cv"] = float(np.median(d[both]) / max(np.median(cvd[both]), 1e-9))
    return row


def format_db_self(result: dict[str, Any]) -> str:
    lines = ["scored against the log's own later positions (no truth); constant velocity from the "
             f"reported velocity beside (from the last {SELF_CV_BACK_S:g} s of positions where none is "
             "reported: 'CV from pos.'):"]
    for m, rows in result["models"].items():
        lines.append(f"model {m}:")
        lines.append(f"  {'horizon':>8}{'n':>7}{'median m':>10}{'CV median':>11}{'ratio':>7}{'coverage':>10}"
                     f"{'CV from pos.':>14}")
        for h, row in rows.items():
            lines.append(_self_line(h, row) + f"{row['n_cv_from_positions']:>14}")
        lines.append(f"  moving (at least {SELF_MOVING_MIN_SPEED_M_S:g} m/s over the newest second):")
        lines += [_self_line(h, row["moving"]) for h, row in rows.items()]
    return "\n".join(lines)


def _self_line(h: str, row: dict[str, Any]) -> str:
    nan = float("nan")
    return (f"  {h:>8}{row['n']:>7}{row.get('median_m', nan):10.2f}{row.get('cv_median_m', nan):11.2f}"
            f"{row.get('median_vs_cv', nan):7.2f}{row.get('coverage', nan):10.3f}")


# ------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--flights", type=int, default=24, help="simulated test flights (default 24: 48 vehicles)")
    p.add_argument("--vehicles", type=int, default=2, help="vehicles per flight (default 2)")
    p.add_argument("--duration", type=float, default=240.0, help="seconds per flight (default 240)")
    p.add_argument("--seed", type=int, default=9000, help="first flight seed (default 9000, never trained on)")
    p.add_argument("--param-ranges", default="test", choices=["train", "test"])
    p.add_argument("--scenario", default="random", choices=list(EVAL_SCENARIOS),
                   help="simulated flights: random (scripted segments, default), stopgo (random, with "
                        "multicopters braking and stopping, as in training) or waypoints (an independent "
                        "guidance-law generator)")
    p.add_argument("--rates", type=float, nargs="+", default=list(EVAL_RATES_HZ), metavar="HZ",
                   help="link rates the flights cycle through (default 10 5 2 4)")
    p.add_argument("--stride", type=float, default=0.5, help="seconds between scored predictions")
    p.add_argument("--classifier", help="classifier plugin (default: the config's)")
    p.add_argument("--variants", help="comma-separated subset of: " + ", ".join(VARIANTS))
    p.add_argument("--calibration", default="", help="envelope calibration file (default: shipped)")
    p.add_argument("--probability", type=float, default=0.95)
    p.add_argument("--db", help="history database of a replayed flight: scored against --truth, "
                                "or without it against the log's own later positions")
    p.add_argument("--truth", help="the replayed simulator .tlog: its .truth.csv sidecar, or an ArduPilot "
                                   "SITL log's own truth (a tlog's SIMSTATE, a DataFlash log's SIM)")
    p.add_argument("--out", default="prediction_eval", help="folder for the JSON table and PNGs")
    p.add_argument("--no-plots", action="store_true")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.truth and not args.db:
        raise ConfigError("--truth needs --db (the database the log was replayed into)")
    if args.db:
        if args.truth:
            result = evaluate_db(args.db, args.truth)
            print(format_db(result))
        else:
            result = evaluate_db_self(args.db)
            print(format_db_self(result))
        out.mkdir(parents=True, exist_ok=True)
        (out / "prediction_eval_db.json").write_text(json.dumps(result, indent=1))
        return 0
    variants = tuple(VARIANTS) if not args.variants else tuple(v.strip() for v in args.variants.split(","))
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ConfigError(f"--variants: unknown {unknown[0]!r} (choices: {', '.join(VARIANTS)})")
    if args.flights < 1 or args.vehicles < 1 or args.duration < 30 or args.stride <= 0:
        raise ConfigError("--flights and --vehicles must be >= 1, --duration >= 30 s, --stride > 0")
    if not 0.5 <= args.probability < 1:
        raise ConfigError("--probability must be in [0.5, 1)")
    flights = sim_flights(args.flights, args.seed, args.param_ranges, args.vehicles, args.duration,
                          rates_hz=args.rates, scenario=args.scenario)
    rec = collect(flights, variants, args.stride, args.classifier, args.probability, args.calibration,
                  progress=True)
    arr = rec.arrays()
    summary = summarise(arr, rec.horizons_s, variants)
    summary["command"] = " ".join(["uavmon", "evaluate", "prediction"] + sys.argv[3:])
    summary["probability"] = args.probability
    summary["fleet_factor"] = rec.fleet.get(DEFAULT_VARIANT, {})
    summary["flights"] = {"n": args.flights, "seed": args.seed, "param_ranges": args.param_ranges,
                          "vehicles": args.vehicles, "duration_s": args.duration,
                          "scenario": args.scenario, "rates_hz": list(args.rates)}
    print(format_table(summary))
    out.mkdir(parents=True, exist_ok=True)
    (out / "prediction_eval.json").write_text(json.dumps(summary, indent=1, default=float))
    if not args.no_plots:
        for p in plot_figures(arr, rec.horizons_s, summary, out, variants):
            print(f"wrote {p}")
    print(f"wrote {out / 'prediction_eval.json'}")
    return 0
