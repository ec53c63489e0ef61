"""``uavmon train predictors``: BP networks per state, state-aware weights, envelope tables.

In: simulator flights with the ``train`` parameter ranges (seeded), run through the
service's preprocessing and classifier (``VehiclePipeline``). Out: the shipped model files
``monitor/models/predictors.{npz,json}`` (BP networks of §IV-A per state and for all
states, the state-aware predictor's weights and spreads) and
``monitor/models/pred_envelope.{npz,json}`` (split-conformal tables of every predictor
variant, per recognised state, horizon and link-rate bucket).

Three disjoint sets of flights, all from the ``train`` ranges, seeds ``--seed + k``; every
``--stopgo-every``-th fitting and calibration flight (default: every second) flies the
``stopgo`` mission, whose multicopters brake into corners and stop as they do between
waypoints (the independent ``waypoints`` generator showed the plain missions never do),
and the flights cycle through the link rates ``--rates`` (the test flights' 10, 5, 2 and
4 Hz, and 1 Hz, the rate of many ground-station logs):

1. ``--flights`` fitting flights: each vehicle's cleaned track and recognised state are
   logged once; the BP networks learn one-step kinematic changes (inputs from the track,
   targets from the truth), and for the state-aware predictor, per state, the kinematics
   window is chosen among ``WINDOW_CHOICES_S`` and the candidate weights are fitted by
   constrained least squares (sum one, ridge towards the defaults) for every horizon;
2. ``--calibration-flights`` held-out flights (seeds after the fitting ones) run through
   the real pipeline with every variant; their normalised errors ``|e|/sigma`` give the
   split-conformal quantiles;
3. test flights (``uavmon evaluate prediction``, ``param_ranges="test"``, other seeds) are
   never touched here.

The shipped files are the output of ``uavmon train predictors`` with its defaults (20
fitting + 15 calibration flights of 2 vehicles x 300 s, seed 100; about 4 minutes here,
deterministic); the command and seed are recorded in the JSON headers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .errors import ConfigError
from .messages import FLIGHT_STATES

WINDOW_CHOICES_S = (1.5, 2.0, 3.0, 4.5, 6.0)
TRACK_CAPACITY = 600
BP_STEP_S = 0.5
FIT_STRIDE_S = 0.5


# ----------------------------------------------------------------------- track replay
class TrackView:
    """A read-only stand-in for ``monitor.track.Track`` over logged rows (for offline fits)."""

    def __init__(self, rows: np.ndarray):
        self._rows = rows

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def data(self) -> np.ndarray:
        return self._rows

    @property
    def t(self) -> np.ndarray:
        return self._rows[:, 0]

    @property
    def pos(self) -> np.ndarray:
        return self._rows[:, 1:4]

    @property
    def vel(self) -> np.ndarray:
        return self._rows[:, 4:7]

    def column(self, name: str) -> np.ndarray:
        from .track import COL

        return self._rows[:, COL[name]]

    def last(self, name: str) -> float:
        from .track import COL

        return float(self._rows[-1, COL[name]])

    def tail(self, seconds: float) -> np.ndarray:
        d = self._rows
        if not len(d):
            return d
        i = np.searchsorted(d[:, 0], d[-1, 0] - seconds, side="left")
        return d[i:]


@dataclass
class FlightLog:
    """One vehicle's flight as the pipeline saw it: every track row in order."""

    rows: np.ndarray  # (N, len(COLUMNS))
    segment: np.ndarray  # (N,) track segment (a reset starts a new one)
    state: np.ndarray  # (N,) recognised state when the row was the newest
    truth: Any  # evaluate_prediction.TruthInFrame
    vehicle_type: str
    rate_hz: float
    flight: int

    def view(self, end: int, capacity: int = TRACK_CAPACITY) -> TrackView:
        """The track as it was when row ``end - 1`` was the newest."""
        seg = self.segment[end - 1]
        start = max(end - capacity, 0)
        first = int(np.searchsorted(self.segment[:end], seg, side="left")) if self.segment[start] != seg else start
        return TrackView(self.rows[max(start, first):end])

    def points(self, stride_s: float, min_rows: int = 10) -> list[int]:
        """Row indices (exclusive ends) every ``stride_s`` with ``min_rows`` in their segment."""
        out, next_t = [], -math.inf
        seg_start = 0
        for i in range(len(self.rows)):
            if i and self.segment[i] != self.segment[i - 1]:
                seg_start, next_t = i, -math.inf
            if i - seg_start + 1 >= min_rows and self.rows[i, 0] >= next_t:
                out.append(i + 1)
                next_t = self.rows[i, 0] + stride_s - 1e-6
        return out


def log_flights(flights: Iterable, classifier: str | None = None, progress: bool = False) -> list[FlightLog]:
    """Run flights through the pipeline (constant-velocity predictor: cheap) and log rows."""
    from . import evaluate_prediction as ev
    from .pipeline import VehiclePipeline
    from plugins.kalman import TrackCursor

    cfg = ev.make_config("constant_velocity", classifier)
    logs: list[FlightLog] = []
    for fi, (spec, (messages, truths)) in enumerate(flights):
        acc: dict[int, dict[str, Any]] = {}

        def on_step(ctx) -> None:
            a = acc.get(ctx.vehicle_id)
            if a is None:
                a = acc[ctx.vehicle_id] = {"cursor": TrackCursor(max_gap_s=1e9), "rows": [], "seg": [],
                                           "state": [], "n_seg": 0, "truth": ctx.truth}
            rows, restart = a["cursor"].new_rows(ctx.pipeline.track)
            if restart and a["rows"]:
                a["n_seg"] += 1
            for r in rows:
                a["rows"].append(r.copy())
                a["seg"].append(a["n_seg"])
                a["state"].append(ctx.result.state.state)

        ev.run_flight(messages, truths, on_step, lambda vid: VehiclePipeline(vid, cfg), spec.rate_hz, fi)
        for vid, a in sorted(acc.items()):
            if len(a["rows"]) < 50:
                continue
            logs.append(FlightLog(np.asarray(a["rows"]), np.asarray(a["seg"]), np.asarray(a["state"]),
                                  a["truth"], a["truth"].vehicle_type, spec.rate_hz, fi))
        if progress:
            print(f"  logged flight {fi + 1} ({sum(len(l.rows) for l in logs)} rows)", file=sys.stderr, flush=True)
    return logs


# --------------------------------------------------------------------- true kinematics
def truth_kinematics(truth, times: np.ndarray) -> dict[str, np.ndarray]:
    """True horizontal speed, course (unwrapped), vertical speed and turn rate at ``times``."""
    t = truth.t
    v = truth.vel
    course = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    speed = np.hypot(v[:, 0], v[:, 1])
    omega = np.gradient(course, t)
    return {"speed": np.interp(times, t, speed), "course": np.interp(times, t, course),
            "vu": np.interp(times, t, v[:, 2]), "omega": np.interp(times, t, omega)}


# ----------------------------------------------------------------------------- BP data
def bp_dataset(logs: list[FlightLog], stride_s: float = FIT_STRIDE_S, window_s: float = 3.0):
    """Inputs (N, 7), targets (N, 4), the true state at each point and its key arrays."""
    from plugins.bpnet import kinematic_inputs
    from plugins.kinematics import estimate_kinematics

    xs, ys, states, rec_states = [], [], [], []
    for log in logs:
        for end in log.points(stride_s):
            view = log.view(end)
            t = float(view.t[-1])
            if t + BP_STEP_S > log.truth.t[-1]:
                continue
            k = estimate_kinematics(view, window_s)
            x, sign = kinematic_inputs(k, float(k.acc[2]))
            tk = truth_kinematics(log.truth, np.array([t, t + BP_STEP_S]))
            if tk["speed"][0] < 0.5:
                continue
            y = np.array([sign * (tk["course"][1] - tk["course"][0]),
                          tk["speed"][1] - tk["speed"][0],
                          tk["vu"][1] - tk["vu"][0],
                          sign * (tk["omega"][1] - tk["omega"][0])])
            xs.append(x)
            ys.append(y)
            states.append(str(log.truth.state[log.truth.index(t)]))
            rec_states.append(str(log.state[end - 1]))
    return np.asarray(xs), np.asarray(ys), np.asarray(states), np.asarray(rec_states)


def train_bp(x: np.ndarray, y: np.ndarray, seed: int, max_iter: int = 400) -> dict[str, np.ndarray]:
    """One 7-8-4 ReLU network (Table IV: learning rate 0.001), trained with scikit-learn's
    Adam on standardised inputs and outputs, exported as plain arrays."""
    from sklearn.neural_network import MLPRegressor

    x_mean, x_scale = x.mean(axis=0), x.std(axis=0) + 1e-6
    y_mean, y_scale = y.mean(axis=0), y.std(axis=0) + 1e-6
    from sklearn.exceptions import ConvergenceWarning

    warnings.filterwarnings("ignore", category=ConvergenceWarning)
    net = MLPRegressor(hidden_layer_sizes=(8,), activation="relu", solver="adam",
                       learning_rate_init=0.001, max_iter=max_iter, random_state=seed,
                       early_stopping=True, validation_fraction=0.15, n_iter_no_change=20,
                       alpha=1e-4, batch_size=min(256, len(x)))
    net.fit((x - x_mean) / x_scale, (y - y_mean) / y_scale)
    lo, hi = np.percentile(x, 0.5, axis=0), np.percentile(x, 99.5, axis=0)
    return {"x_mean": x_mean, "x_scale": x_scale, "x_lo": lo, "x_hi": hi,
            "w1": net.coefs_[0], "b1": net.intercepts_[0], "w2": net.coefs_[1], "b2": net.intercepts_[1],
            "y_mean": y_mean, "y_scale": y_scale}


def bp_rollout_rms(logs: list[FlightLog], nets: dict[str, dict[str, np.ndarray]], hs: np.ndarray,
                   stride_s: float = 2.0) -> dict[str, np.ndarray]:
    """RMS roll-out error per horizon of each network on (a subsample of) its own data."""
    from plugins.bpnet import rollout
    from plugins.kinematics import estimate_kinematics

    sq: dict[str, list] = {s: [] for s in nets}
    n_steps = int(math.ceil(hs[-1] / BP_STEP_S))
    grid = np.arange(n_steps + 1) * BP_STEP_S
    for log in logs:
        for end in log.points(stride_s):
            view = log.view(end)
            t = float(view.t[-1])
            truth = log.truth.positions(t + hs)
            if not np.all(np.isfinite(truth)):
                continue
            k = estimate_kinematics(view, 3.0)
            st = str(log.state[end - 1])
            for key in (st, "any"):
                if key not in nets:
                    continue
                rel = rollout(nets[key], k, float(k.acc[2]), BP_STEP_S, n_steps)
                c = k.p0 + np.stack([np.interp(hs, grid, rel[:, j]) for j in range(3)], axis=1)
                sq[key].append(np.sum((c - truth) ** 2, axis=1))
    out = {}
    for key, rows in sq.items():
        out[key] = np.sqrt(np.mean(rows, axis=0)) if rows else 1.0 + 0.5 * hs
    return out


# ------------------------------------------------------------------- state-aware data
def manoeuvre_totals(logs: list[FlightLog]) -> dict[str, np.ndarray]:
    """Total heading change (deg) of every true turn and circle segment of the flights."""
    out: dict[str, list] = {"turn": [], "circle": []}
    for log in logs:
        tr = log.truth
        seg = getattr(tr, "seg_index", None)
        if seg is None:
            continue
        for kind in out:
            sel = tr.state == kind
            for s_id in np.unique(seg[sel]):
                m = sel & (seg == s_id)
                # Segments cut by the end of the flight are not complete manoeuvres.
                if m[-1]:
                    continue
                out[kind].append(float(np.max(np.abs(tr.seg_turned_deg[m]))))
    return {k: np.asarray(v) for k, v in out.items()}


def sa_dataset(logs: list[FlightLog], windows: Iterable[float], stride_s: float = FIT_STRIDE_S,
               fade_s: float = 4.0, orbit_min_turn_deg: float = 200.0,
               remaining: dict[str, np.ndarray] | None = None):
    """Candidates, turning phase and spread regressors per window choice, the truth and
    the states at every fitting point."""
    from plugins.kinematics import estimate_kinematics
    from plugins.state_aware import WEIGHT_HORIZONS_S, candidates, sigma_features, turning_phase

    hs = np.asarray(WEIGHT_HORIZONS_S)
    windows = tuple(windows)
    cand_h = {w: [] for w in windows}
    cand_v = {w: [] for w in windows}
    feats = {w: [] for w in windows}
    phase = {w: [] for w in windows}
    truth, rec, tru, vtype = [], [], [], []
    for log in logs:
        for end in log.points(stride_s):
            view = log.view(end)
            t = float(view.t[-1])
            tp = log.truth.positions(t + hs)
            if not np.all(np.isfinite(tp)):
                continue
            for w in windows:
                k = estimate_kinematics(view, w, with_rates=False)
                h, v = candidates(view, k, hs, fade_s, orbit_min_turn_deg, str(log.state[end - 1]), remaining)
                cand_h[w].append(h.astype(np.float32))
                cand_v[w].append(v.astype(np.float32))
                feats[w].append(sigma_features(k))
                phase[w].append(turning_phase(k))
            truth.append(tp)
            rec.append(str(log.state[end - 1]))
            tru.append(str(log.truth.state[log.truth.index(t)]))
            vtype.append(log.vehicle_type)
    return ({w: np.asarray(cand_h[w]) for w in windows}, {w: np.asarray(cand_v[w]) for w in windows},
            {w: np.asarray(feats[w]) for w in windows}, np.asarray(truth), np.asarray(rec), np.asarray(tru),
            np.asarray(vtype), {w: np.asarray(phase[w]) for w in windows})


def fit_simplex_weights(cands: np.ndarray, target: np.ndarray, prior: np.ndarray,
                        ridge: float = 0.05, irls_iterations: int = 6, delta_m: float = 0.5) -> np.ndarray:
    """Weights w (M,) summing to one that minimise the mean distance ``Σ|Σ_m w_m c_m − y|``
    (plus a ridge ``ridge·n·|w − prior|²`` scaled to the data).

    ``cands`` (M, N, D), ``target`` (N, D). The mean distance (the metric of formula (26))
    is minimised by iteratively reweighted least squares (weights ``1/max(d, delta_m)``),
    each step solved in closed form with a Lagrange multiplier for the sum; a squared
    error would let a few large misses (manoeuvres starting) decide the weights of
    every ordinary update. The weights are then clipped to [-0.5, 1.5] and renormalised,
    a blend rather than an extrapolation."""
    m, n, dim = cands.shape
    u = np.ones(n)
    sol = np.asarray(prior, dtype=float)
    for _ in range(irls_iterations):
        sw = np.sqrt(u)[None, :, None]
        a = (cands * sw).reshape(m, -1)
        y = (target[None] * sw).reshape(-1)
        scale = max(float(np.mean(np.sum((a - y) ** 2, axis=1))) / max(float(u.sum()), 1e-9), 1e-6)
        lam = ridge * float(u.sum()) * scale
        g = a @ a.T + lam * np.eye(m)
        b = a @ y + lam * prior
        kkt = np.zeros((m + 1, m + 1))
        kkt[:m, :m] = 2 * g
        kkt[:m, m] = 1.0
        kkt[m, :m] = 1.0
        sol = np.linalg.lstsq(kkt, np.concatenate([2 * b, [1.0]]), rcond=None)[0][:m]
        resid = np.einsum("mnd,m->nd", cands, sol) - target
        u = 1.0 / np.maximum(np.sqrt(np.sum(resid * resid, axis=1)), delta_m)
    sol = np.clip(sol, -0.5, 1.5)
    return sol / sol.sum()


def fit_sigma(feats: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Non-negative least squares of squared errors (n, H) on the spread regressors (n, J):
    coefficients (H, J) of ``sigma(h)² = Σ_j b_hj x_j`` (``plugins.state_aware``)."""
    from scipy.optimize import nnls

    scale = np.maximum(np.sqrt(np.mean(feats * feats, axis=0)), 1e-9)  # condition the columns
    return np.stack([nnls(feats / scale, d2[:, h])[0] / scale for h in range(d2.shape[1])])


def fit_state_aware(data, prior_h: np.ndarray, prior_v: np.ndarray, min_points: int = 60,
                    by: str = "rec") -> dict[str, Any]:
    """Per state: the best kinematics window, the vertical candidates' weights per horizon,
    then per turning phase and horizon the horizontal weights and the spread coefficients
    (``fit_sigma``). The vertical weights are the state's in every phase: the training
    flights never climb in a turn, so weights fitted per phase held the altitude in every
    turn, where autopilots change altitude at a waypoint.

    Weight arrays are (states + any, phases, H, M); a cell with fewer than
    ``min_points`` points keeps its prior horizontal weights and takes the spread of the same phase
    over all states (``any``)."""
    from plugins.state_aware import (DEFAULT_SIGMA_COEF, H_MODELS, N_PHASES, PHASES,
                                     WEIGHT_HORIZONS_S, WEIGHT_KEYS)

    cand_h, cand_v, feats, truth, rec, tru, _vt, phase = data
    windows = sorted(cand_h)
    states = rec if by == "rec" else tru
    n_h = len(WEIGHT_HORIZONS_S)
    w_h = np.array(prior_h, dtype=float)
    w_v = np.array(prior_v, dtype=float)
    sig = np.tile(DEFAULT_SIGMA_COEF, (len(WEIGHT_KEYS), N_PHASES, 1, 1))
    fitted_sig = np.zeros((len(WEIGHT_KEYS), N_PHASES), bool)
    chosen: dict[str, float] = {}
    report: dict[str, Any] = {}

    def fit_vertical(sel: np.ndarray, w: float, si: int) -> np.ndarray:
        cv = cand_v[w][sel].astype(float)  # (n, M, H)
        y = truth[sel]
        return np.stack([fit_simplex_weights(np.transpose(cv[:, :, hi], (1, 0))[:, :, None], y[:, hi, 2:3],
                                             prior_v[si, 0, hi]) for hi in range(n_h)])

    def fit_cell(sel: np.ndarray, w: float, si: int, ph: int, wv: np.ndarray):
        ch = cand_h[w][sel].astype(float)  # (n, M, H, 2)
        cv = cand_v[w][sel].astype(float)  # (n, M, H)
        y = truth[sel]
        wh = np.zeros((n_h, len(H_MODELS)))
        d2 = np.zeros((int(sel.sum()), n_h))
        for hi in range(n_h):
            wh[hi] = fit_simplex_weights(np.transpose(ch[:, :, hi, :], (1, 0, 2)), y[:, hi, :2], prior_h[si, ph, hi])
            p_h = np.einsum("nmj,m->nj", ch[:, :, hi, :], wh[hi])
            p_v = cv[:, :, hi] @ wv[hi]
            d2[:, hi] = np.sum((p_h - y[:, hi, :2]) ** 2, axis=1) + (p_v - y[:, hi, 2]) ** 2
        return wh, np.mean(np.sqrt(d2), axis=0), fit_sigma(feats[w][sel], d2)

    for si, key in enumerate(WEIGHT_KEYS):
        in_state = np.ones(len(states), bool) if key == "any" else states == key
        if in_state.sum() < min_points:
            chosen[key] = 2.5
            continue
        best = None
        for w in windows:
            total, cells = 0.0, []
            wv = fit_vertical(in_state, w, si)
            for ph in range(N_PHASES):
                sel = in_state & (phase[w] == ph)
                if sel.sum() < min_points:
                    cells.append(None)
                    continue
                wh, err, sg = fit_cell(sel, w, si, ph, wv)
                cells.append((wh, err, sg, int(sel.sum())))
                total += float(np.mean(err[[1, 5, 9, 13, 19]])) * sel.sum()  # 1, 3, 5, 7, 10 s
            score = total / max(sum(c[3] for c in cells if c), 1)
            if best is None or score < best[0]:
                best = (score, w, wv, cells)
        _score, w, w_v[si], cells = best
        chosen[key] = w
        report[key] = {"window_s": w}
        for ph, cell in enumerate(cells):
            if cell is None:
                continue
            wh, err, sg, n = cell
            w_h[si, ph], sig[si, ph] = wh, sg
            fitted_sig[si, ph] = True
            report[key][PHASES[ph]] = {"n": n, "mean_err_1_3_5_10_m": [float(err[i]) for i in (1, 5, 9, 19)]}
    any_i = WEIGHT_KEYS.index("any")
    for si in range(len(WEIGHT_KEYS)):
        for ph in range(N_PHASES):
            if not fitted_sig[si, ph] and fitted_sig[any_i, ph]:
                sig[si, ph] = sig[any_i, ph]
    return {"w_h": w_h, "w_v": w_v, "sigma_coef": sig, "windows_s": chosen, "report": report}


# --------------------------------------------------------------------------- Adams
ADAMS_GRID = tuple({"window_s": w, "ridge": r, "clamp_margin": c}
                   for w in (2.0, 3.0, 5.0) for r in (0.3, 3.0, 30.0) for c in (0.25, 1.0))


def tune_adams(logs: list[FlightLog], stride_s: float = 3.0) -> dict[str, dict[str, float]]:
    """Per recognised state (and ``any``): the grid setting of least mean error (1–10 s)."""
    from plugins.adams import AdamsPredictor
    from plugins.state_aware import WEIGHT_HORIZONS_S

    hs = np.asarray(WEIGHT_HORIZONS_S)
    pts = []
    for log in logs:
        for end in log.points(stride_s, 20):
            view = log.view(end)
            tp = log.truth.positions(view.t[-1] + hs)
            if np.all(np.isfinite(tp)):
                pts.append((view, tp, str(log.state[end - 1])))
    errors = np.zeros((len(ADAMS_GRID), len(pts)))
    for gi, setting in enumerate(ADAMS_GRID):
        p = AdamsPredictor(state_aware=False, settings={"any": setting})
        for j, (view, tp, _st) in enumerate(pts):
            c = p.predict(view, "any", hs).centres_enu_m
            errors[gi, j] = float(np.mean(np.linalg.norm(c - tp, axis=1)))
    states = np.array([st for _v, _t, st in pts])
    out: dict[str, dict[str, float]] = {}
    for key in FLIGHT_STATES + ("any",):
        sel = np.ones(len(pts), bool) if key == "any" else states == key
        if sel.sum() < 20:
            continue
        best = int(np.argmin(errors[:, sel].mean(axis=1)))
        out[key] = dict(ADAMS_GRID[best])
    return out


# ------------------------------------------------------------------------- calibration
def calibrate(flights: Iterable, variants: tuple[str, ...], classifier: str | None, probability: float = 0.95,
              stride_s: float = 0.5, progress: bool = False, model_path: str = ""):
    """Split-conformal tables of every variant from held-out flights (uncalibrated run)."""
    from .envelope import CalibrationTable, dt_bucket, fit_calibration_table

    rec = _collect_uncalibrated(flights, variants, stride_s, classifier, probability, progress, model_path)
    arr = rec.arrays()
    hs = rec.horizons_s
    state_idx = np.array([FLIGHT_STATES.index(s) if s in FLIGHT_STATES else -1 for s in arr["state"]])
    buckets = np.array([dt_bucket(dt) for dt in arr["grid_step_s"]])  # as the envelope sees it
    tables = {}
    for v in variants:
        d = np.linalg.norm(arr[f"c:{v}"] - arr["truth"], axis=2)  # (N, H)
        score = d / np.maximum(arr[f"s:{v}"], 0.05)
        n, n_h = score.shape
        ok = np.isfinite(score)
        hidx = np.broadcast_to(np.arange(n_h), (n, n_h))[ok]
        sidx = np.broadcast_to(state_idx[:, None], (n, n_h))[ok]
        bidx = np.broadcast_to(buckets[:, None], (n, n_h))[ok]
        q, counts = fit_calibration_table(score[ok], sidx, hidx, bidx, n_h)
        tables[v] = CalibrationTable(hs.copy(), q, counts)
    return tables, rec


def _collect_uncalibrated(flights, variants, stride_s, classifier, probability, progress, model_path=""):
    """``evaluate_prediction.collect`` with every envelope uncalibrated (raw sigma only)."""
    from . import envelope as env_mod
    from . import evaluate_prediction as ev

    saved = env_mod.DEFAULT_ENVELOPE_PATH
    env_mod.DEFAULT_ENVELOPE_PATH = Path("/nonexistent/uavmon-none.npz")
    try:
        return ev.collect(flights, variants, stride_s, classifier, probability, "", progress, model_path)
    finally:
        env_mod.DEFAULT_ENVELOPE_PATH = saved


# ------------------------------------------------------------------------------- CLI
#: Link rates the fitting and calibration flights cycle through: the test flights' and 1 Hz,
#: the rate of many ground-station logs (its own row of the conformal tables).
TRAIN_RATES_HZ = (10.0, 5.0, 2.0, 4.0, 1.0)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=100, help="first flight seed (default 100)")
    p.add_argument("--flights", type=int, default=20, help="fitting flights (default 20)")
    p.add_argument("--calibration-flights", type=int, default=15, help="held-out calibration flights (default 15)")
    p.add_argument("--vehicles", type=int, default=2, help="vehicles per flight (default 2)")
    p.add_argument("--duration", type=float, default=300.0, help="seconds per flight (default 300)")
    p.add_argument("--rates", type=float, nargs="+", default=list(TRAIN_RATES_HZ), metavar="HZ",
                   help="link rates the fitting and calibration flights cycle through (default 10 5 2 4 1)")
    p.add_argument("--stopgo-every", type=int, default=2, metavar="K",
                   help="every K-th fitting and calibration flight flies the stopgo scenario "
                        "(multicopters braking into corners and stopping; 0: none; default 2)")
    p.add_argument("--classifier", help="classifier plugin the states come from (default: the config's)")
    p.add_argument("--out", default="", help="folder for the model files (default: the shipped monitor/models)")
    p.add_argument("--skip-calibration", action="store_true", help="write the networks and weights only")


def run(args: argparse.Namespace) -> int:
    from . import evaluate_prediction as ev
    from .envelope import MODELS_DIR, save_calibration
    from plugins import bpnet, state_aware as sa

    if (args.flights < 2 or args.calibration_flights < 1 or args.vehicles < 1 or args.duration < 60
            or args.stopgo_every < 0):
        raise ConfigError("--flights >= 2, --calibration-flights >= 1, --vehicles >= 1, --duration >= 60 s, "
                          "--stopgo-every >= 0")
    out = Path(args.out) if args.out else MODELS_DIR
    out.mkdir(parents=True, exist_ok=True)
    command = "uavmon train predictors " + " ".join(sys.argv[3:])
    t0 = time.time()
    print(f"fitting flights: {args.flights} x {args.vehicles} vehicles, seeds {args.seed}..", flush=True)
    logs = log_flights(ev.sim_flights(args.flights, args.seed, "train", args.vehicles, args.duration,
                                      rates_hz=args.rates, stopgo_every=args.stopgo_every),
                       args.classifier, progress=True)

    # BP networks: one per true state and one for all states (Table IV: 7-8-4, ReLU, lr 0.001).
    x, y, tstate, _rstate = bp_dataset(logs)
    nets: dict[str, dict[str, np.ndarray]] = {}
    for i, key in enumerate(bpnet.NET_KEYS):
        sel = np.ones(len(x), bool) if key == "any" else tstate == key
        if sel.sum() < 50:
            sel = np.ones(len(x), bool)
        nets[key] = train_bp(x[sel], y[sel], args.seed + i)
        print(f"  BP {key:<8} {int(sel.sum()):6d} samples", flush=True)
    hs = np.asarray(sa.WEIGHT_HORIZONS_S)
    rms = bp_rollout_rms(logs, nets, hs)

    # State-aware weights: per recognised state, window and weights per horizon.
    totals = manoeuvre_totals(logs)
    remaining = {k: sa.remaining_table(v) if len(v) >= 10 else sa.DEFAULT_REMAINING[k] for k, v in totals.items()}
    print("  manoeuvres: " + ", ".join(f"{k} {len(v)} (median {np.median(v) if len(v) else math.nan:.0f} deg)"
                                      for k, v in totals.items()), flush=True)
    data = sa_dataset(logs, WINDOW_CHOICES_S, remaining=remaining)
    prior_h, prior_v = sa.DEFAULT_WEIGHTS
    fitted = fit_state_aware(data, prior_h, prior_v)
    for key, rep in fitted["report"].items():
        for phase in sa.PHASES:
            if phase in rep:
                print(f"  state-aware {key:<8} {phase:<9} window {rep['window_s']:.1f} s, n {rep[phase]['n']:5d}, "
                      f"mean error 1/3/5/10 s " + " ".join(f"{e:.2f}" for e in rep[phase]["mean_err_1_3_5_10_m"]),
                      flush=True)

    adams = tune_adams(logs)
    for key, setting in adams.items():
        print(f"  Adams {key:<8} " + ", ".join(f"{k} {v:g}" for k, v in setting.items()), flush=True)

    arrays: dict[str, np.ndarray] = {}
    for key, net in nets.items():
        for name, arr in net.items():
            arrays[f"bp_{key}__{name}"] = np.asarray(arr, dtype=float)
        arrays[f"bp_{key}__rms_m"] = np.asarray(rms[key], dtype=float)
    arrays["sa__w_h"] = fitted["w_h"]
    arrays["sa__w_v"] = fitted["w_v"]
    arrays["sa__sigma_coef"] = fitted["sigma_coef"]
    for kind, tab in remaining.items():
        arrays[f"sa__remaining_{kind}_deg"] = np.asarray(tab, dtype=float)
    header = {"format": bpnet.PREDICTORS_FORMAT, "version": bpnet.PREDICTORS_VERSION,
              "command": command, "seed": args.seed, "flights": args.flights, "vehicles": args.vehicles,
              "duration_s": args.duration, "param_ranges": "train", "stopgo_every": args.stopgo_every,
              "rates_hz": list(args.rates),
              "bp_inputs": list(bpnet.INPUT_NAMES), "bp_outputs": list(bpnet.OUTPUT_NAMES),
              "bp_step_s": BP_STEP_S, "bp_horizons_s": list(sa.WEIGHT_HORIZONS_S),
              "bp_hidden": bpnet.N_HIDDEN, "bp_learning_rate": 0.001, "bp_activation": "relu",
              "adams": adams,
              "state_aware": {"windows_s": fitted["windows_s"], "fade_s": 4.0, "orbit_min_turn_deg": 200.0,
                              "h_models": list(sa.H_MODELS), "v_models": list(sa.V_MODELS),
                              "phases": list(sa.PHASES), "sigma_features": list(sa.SIGMA_FEATURES),
                              "weight_keys": list(sa.WEIGHT_KEYS), "report": fitted["report"]}}
    np.savez_compressed(out / "predictors.npz", **arrays)
    (out / "predictors.json").write_text(json.dumps(header, indent=1) + "\n")
    bpnet._CACHE.clear()
    print(f"wrote {out / 'predictors.npz'} ({(out / 'predictors.npz').stat().st_size} bytes)", flush=True)

    if not args.skip_calibration:
        seed_cal = args.seed + args.flights
        print(f"calibration flights: {args.calibration_flights}, seeds {seed_cal}..", flush=True)
        flights = ev.sim_flights(args.calibration_flights, seed_cal, "train", args.vehicles, args.duration,
                                 rates_hz=args.rates, stopgo_every=args.stopgo_every)
        tables, _rec = calibrate(flights, tuple(ev.VARIANTS), args.classifier, progress=True,
                                  model_path=str(out / "predictors.npz"))
        save_calibration(out / "pred_envelope.npz", tables,
                         {"command": command, "seed": seed_cal, "flights": args.calibration_flights,
                          "param_ranges": "train", "stopgo_every": args.stopgo_every,
                          "rates_hz": list(args.rates),
                          "score": "|true - centre| / sigma_m"})
        print(f"wrote {out / 'pred_envelope.npz'}", flush=True)
    print(f"done in {time.time() - t0:.0f} s")
    return 0
