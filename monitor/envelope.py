"""Envelope stage: a predicted path becomes calibrated radii and oriented circles (§IV-B.2).

In: a ``PredictedPath`` (centres (H, 3) ENU m at the newest row's time + horizons, the
predictor's own spread ``sigma_m`` (H,)), the recognised state and the vehicle's ``Track``.
Out: ``radii(...)`` (H,) metres such that the true position at t + h lies inside the sphere
of that radius about the centre with the configured probability, ``normals(...)`` (H, 3)
unit vectors (direction of travel, formula (18)) and, for plotting, ``circle_points`` of
each circle (formulas (19)–(24), Algorithm 2).

How a radius is made::

    r(h) = q_p(predictor, state, h, rate) · sigma(h) · f_h(vehicle) · F_h(fleet, confidence)

* ``sigma(h)`` is the predictor's own spread (formula (16)/(17) for the Adams model,
  covariance- or residual-based for the others).
* ``q_p`` is a split-conformal quantile (Mondrian per recognised state, horizon and link
  rate bucket) of the normalised score ``|p_true(t + h) - c(h)| / sigma(h)`` on held-out
  simulator flights, written by ``uavmon train predictors`` into
  ``monitor/models/pred_envelope.{npz,json}``. Formula (16) alone is not calibrated: the
  table is what turns the spread into a radius with a stated probability.
* ``f_h`` is the vehicle's own online correction (adaptive conformal inference, Gibbs &
  Candès 2021): every past prediction whose horizon has elapsed is checked against the
  position the track then recorded; a miss widens ``f_h`` by ``exp(gamma·p)``, a hit narrows
  it by ``exp(-gamma·(1 - p))`` (per 0.1 s of flight the prediction stands for, so the
  speed of adaptation does not depend on the update rate), so over a flight the vehicle's
  own miss rate is driven to ``1 - p`` whatever generator or autopilot produced it. This
  is what carries the calibration to flights unlike the simulator's, and it widens the envelope by itself when
  the link rate drops or the vehicle's recent residuals grow. ``f_h`` never falls below 1
  (``f_bounds``): the track's own positions carry the GPS bias the vehicle cannot see,
  so checked against them a prediction looks better than it is against the truth at
  short horizons; the vehicle's residuals may widen the table's radius, never narrow it.
  Positions without such a bias (motion capture: the log source's ``position_sigma_m``)
  may narrow it too, to ``UNBIASED_F_BOUNDS``: there what the track records is the truth,
  and a vehicle far slower and steadier than the simulator's (indoors) gets tubes of its
  own size instead of the table's.
* ``F_h`` is the same correction learnt by all the vehicles of a worker together, per band
  of the classifier's confidence in the recognised state (``FleetFactor``; 1 to 2), so a
  vehicle just discovered starts with what its fleet has learnt (README, Prediction).

Whatever the table says, no radius is smaller than the p-quantile of a consumer GNSS
position error (``GNSS_SIGMA_M``; 4.0 m at 95 %): the receiver's own bias is invisible in
the telemetry, varies from vehicle to vehicle and day to day, and dominates the error of
the first second or two, so a table learnt on some receivers must not be trusted below it.
Positions that are not a GNSS receiver's (a motion-capture track) set their own floor
(``gnss_sigma_m``, from the log source's ``position_sigma_m``). Nor is the radius of a
hovering vehicle smaller than the distance it can cover if it leaves at once
(``departure_reach_m``): when a multicopter sets off from a waypoint is its mission's
secret, and a tube that stays where it hovers misses it by the time it is under way.

``sigma_m`` is read as a radial RMS spread in metres, ``sqrt(E|error|²)`` (the combination
of formula (17)). Unknown predictor or no table: ``Envelope.calibrated`` is False and ``q_p``
falls back to ``sqrt(-ln(1 - p))``, the p-quantile of ``|e|/sigma`` for a horizontal
isotropic Gaussian error (1.73 at 95 %); the online factor still applies. The envelope
keeps its per-vehicle online state keyed by the ``Track`` (weakly), so one instance may
serve one vehicle or many.
"""

from __future__ import annotations

import bisect
import json
import math
import weakref
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ModelFileError
from .jit import compiled
from .messages import FLIGHT_STATES
from .protocols import PredictedPath
from .track import Track

ENVELOPE_FORMAT = "uavmon.pred_envelope"
ENVELOPE_VERSION = 1
MODELS_DIR = Path(__file__).resolve().parent / "models"
DEFAULT_ENVELOPE_PATH = MODELS_DIR / "pred_envelope.npz"

#: Link-rate buckets by grid step (s): <=0.15 (7-10 Hz), <=0.3, <=0.6, beyond (1 Hz).
DT_BUCKET_EDGES_S: tuple[float, ...] = (0.15, 0.3, 0.6)
#: Probabilities the tables hold quantiles for; other probabilities are interpolated.
TABLE_PROBABILITIES: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.92, 0.94, 0.95,
                                          0.96, 0.97, 0.98, 0.99, 0.995)
#: Table row order: the five states, then "any" (pooled, for an unknown state).
TABLE_STATES: tuple[str, ...] = FLIGHT_STATES + ("any",)


_EPS = 1e-9
#: Radial RMS (m) of a consumer GNSS position error that no telemetry reveals (the bias of
#: the receiver's solution): the radius never falls below its p-quantile (4.0 m at 95 %).
GNSS_SIGMA_M = 2.3
#: ``f_bounds`` for positions with no hidden bias (see the module docstring): a hidden
#: error (``position_sigma_m``) of at most ``UNBIASED_SIGMA_M`` (motion capture, RTK).
UNBIASED_F_BOUNDS = (0.1, 6.0)
UNBIASED_SIGMA_M = 0.1
#: The online factor's step ``gamma`` is per this much flight time.
ACI_TIME_UNIT_S = 0.1
#: The fleet factor (``FleetFactor``): confidence bands of the recognised state (edges), its
#: step per ``ACI_TIME_UNIT_S`` of each vehicle's flight (the vehicle factor's is 0.05), and
#: its bounds: never narrower than the table, at most twice as wide.
FLEET_CONFIDENCE_EDGES: tuple[float, ...] = (0.5, 0.85, 0.99)
FLEET_GAMMA = 0.0006
FLEET_F_BOUNDS = (1.0, 2.0)
#: A vehicle that covered less than this (m/s, horizontally) over the newest second hovers,
#: and may leave at any moment (``departure_reach_m``).
HOVER_SPEED_M_S = 1.0
#: How far back (s) a hovering vehicle's own flight tells the speed and acceleration it
#: would leave with. One that flew slower than ``DEPARTURE_MIN_SPEED_M_S`` all that time
#: is parked (landed, or holding for longer than a waypoint's stop), and gets no allowance.
DEPARTURE_MEMORY_S = 30.0
DEPARTURE_MIN_SPEED_M_S = 2.0
#: Bounds (m/s²) of the acceleration a departure is allowed. The lower one is the autopilots'
#: own default for waypoint flight (ArduCopter ``WPNAV_ACCEL`` 2.5, PX4 ``MPC_ACC_HOR`` 3):
#: a vehicle that braked gently into its stop may still leave it at that.
DEPARTURE_ACCEL_M_S2 = (2.5, 5.0)


# ----------------------------------------------------------------------------- geometry
@compiled
def travel_normals(p_now, centres):
    """Unit normals of formula (18): the direction from each predicted point's predecessor
    (``p_now`` for the first) to it. Where the path does not move (hover), the previous
    normal is kept; points before the first movement take the first travel direction, and
    a path that never moves gets up (horizontal circles)."""
    n = len(centres)
    out = np.empty((n, 3))
    last = np.array([0.0, 0.0, 1.0])
    first_moving = -1
    for i in range(n):
        d = centres[i] - (p_now if i == 0 else centres[i - 1])
        norm = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        if norm > 1e-6:
            last = d / norm
            if first_moving < 0:
                first_moving = i
        out[i] = last
    for i in range(max(first_moving, 0)):
        out[i] = out[first_moving]
    return out


def givens_matrix(normal: np.ndarray) -> np.ndarray:
    """The product of two Givens rotations G (formula (21)) with ``G @ n = (0, 0, 1)``.

    Formula (22) names the two rotation factors: β turns the normal about the z axis
    into the x–z plane (its azimuth) and α then about the y axis onto z (90° minus its
    elevation). They are computed with ``atan2`` here, which is what the arcsines of (22)
    determine up to the quadrant, so every direction (including straight up or down) maps
    exactly. ``G`` is orthogonal, so ``G⁻¹ = Gᵀ`` (formula (23)).
    """
    n = np.asarray(normal, dtype=float)
    norm = float(np.linalg.norm(n))
    if not norm > _EPS:
        return np.eye(3)
    a, b, c = n / norm
    rho = math.hypot(a, b)
    beta = math.atan2(b, a)  # azimuth: zero the y component
    elevation = math.atan2(c, rho)
    alpha = elevation - math.pi / 2.0  # then rotate (rho, 0, c) onto +z
    cb, sb = math.cos(beta), math.sin(beta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    g_alpha = np.array([[ca, 0.0, sa], [0.0, 1.0, 0.0], [-sa, 0.0, ca]])
    g_beta = np.array([[cb, sb, 0.0], [-sb, cb, 0.0], [0.0, 0.0, 1.0]])
    return g_alpha @ g_beta


def circle_points(centre: np.ndarray, normal: np.ndarray, radius: float, n: int = 24) -> np.ndarray:
    """(n, 3) points of the confidence circle about ``centre`` orthogonal to ``normal``.

    Formula (19) draws the circle of ``radius`` in the x–y plane; formula (23) turns it
    with ``G⁻¹`` into the plane orthogonal to the normal and formula (24) shifts it to the
    predicted point.
    """
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    flat = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)], axis=1)
    g = givens_matrix(normal)
    return flat @ g + np.asarray(centre, dtype=float)[None, :]  # rows of G^T @ p


def regression_interval_radius(residual_std: float | np.ndarray, n: int,
                               x0: float | np.ndarray, x_mean: float | np.ndarray,
                               sxx: float | np.ndarray) -> np.ndarray:
    """Formula (16): the prediction-interval half width of a regression at ``x0``.

    ``r0 = S·sqrt(1 + 1/n + (x0 - x̄)² / Σ(xᵢ - x̄)²)`` with ``S`` the residual standard
    deviation, ``n`` samples, ``x̄`` their mean and ``sxx = Σ(xᵢ - x̄)²``. (The paper prints
    ``x0 + x̄``; the centred form, standard for a prediction interval, is meant.) Arrays
    broadcast, so one call gives the three axes; combine them with formula (17),
    ``combine_axes``.
    """
    s = np.asarray(residual_std, dtype=float)
    lever = (np.asarray(x0, dtype=float) - np.asarray(x_mean, dtype=float)) ** 2
    lever = lever / np.maximum(np.asarray(sxx, dtype=float), _EPS)
    return s * np.sqrt(1.0 + 1.0 / max(int(n), 1) + lever)


def leverage_interval_radius(residual_std: float | np.ndarray, design: np.ndarray,
                             x0: np.ndarray) -> np.ndarray:
    """Formula (16) for a multiple regression: ``S·sqrt(1 + x0ᵀ (XᵀX)⁻¹ x0)``.

    ``design`` is the (n, k) regressor matrix the fit used and ``x0`` (k,) or (m, k) the
    regressors where the interval is wanted; with the columns (1, x) it equals
    ``regression_interval_radius``.
    """
    x = np.asarray(design, dtype=float)
    gram_inv = np.linalg.pinv(x.T @ x)
    z = np.atleast_2d(np.asarray(x0, dtype=float))
    lever = np.einsum("ij,jk,ik->i", z, gram_inv, z)
    return np.asarray(residual_std, dtype=float)[..., None] * np.sqrt(1.0 + np.maximum(lever, 0.0))


def combine_axes(r_axes: np.ndarray) -> np.ndarray:
    """Formula (17): ``r = sqrt(r_x² + r_y² + r_z²)`` over the last axis."""
    return np.sqrt(np.sum(np.square(r_axes), axis=-1))


def departure_reach_m(t: np.ndarray, e: np.ndarray, n: np.ndarray,
                      horizons_s: np.ndarray) -> np.ndarray | None:
    """How far (m) a hovering vehicle can be from where it hovers at each horizon, or None.

    A multicopter stopped at a waypoint leaves it when its mission says, which no telemetry
    tells in advance: every predictor keeps it in place, and a radius learnt mostly from
    flight in motion does not reach where it is a few seconds after it set off. So while the
    vehicle hovers (under ``HOVER_SPEED_M_S`` over the newest second of ``t``, ``e``, ``n``,
    the track's times and east/north positions), the radius is at least the distance it
    covers from rest at acceleration ``a`` up to speed ``v``: ``a·h²/2``, then
    ``v·h − v²/(2a)``. ``v`` is the fastest it flew and ``a`` the fastest it changed speed
    in a second (within ``DEPARTURE_ACCEL_M_S2``) in the last ``DEPARTURE_MEMORY_S``, speeds
    taken over 1 s of positions on a 0.5 s grid. None when it does not hover, or is parked.
    """
    if len(t) < 3 or t[-1] - t[0] < 3.0:
        return None
    t_now = t[-1]
    back = t_now - 1.0
    if math.hypot(e[-1] - np.interp(back, t, e), n[-1] - np.interp(back, t, n)) >= HOVER_SPEED_M_S:
        return None
    grid = t_now - 0.5 * np.arange(int(min(DEPARTURE_MEMORY_S, t_now - t[0]) / 0.5), -1, -1)
    ge, gn = np.interp(grid, t, e), np.interp(grid, t, n)
    speed = np.hypot(ge[2:] - ge[:-2], gn[2:] - gn[:-2])  # over 1 s
    v = float(speed.max())
    if v < DEPARTURE_MIN_SPEED_M_S:
        return None
    accel = float(np.abs(speed[2:] - speed[:-2]).max()) if len(speed) > 2 else 0.0
    a = min(max(accel, DEPARTURE_ACCEL_M_S2[0]), DEPARTURE_ACCEL_M_S2[1])
    h = np.asarray(horizons_s, dtype=float)
    return np.where(h < v / a, 0.5 * a * h * h, v * h - v * v / (2.0 * a))


# -------------------------------------------------------------------------- calibration
def conformal_quantile(scores: np.ndarray, probability: float) -> float:
    """The split-conformal quantile: the ⌈(n + 1)·p⌉-th smallest score (``inf`` if n is too small)."""
    s = np.sort(np.asarray(scores, dtype=float)[np.isfinite(scores)])
    n = len(s)
    k = math.ceil((n + 1) * probability)
    if n == 0 or k > n:
        return math.inf
    return float(s[k - 1])


def dt_bucket(dt_s: float) -> int:
    """Index of the link-rate bucket of a track grid step (``DT_BUCKET_EDGES_S``)."""
    return bisect.bisect_left(DT_BUCKET_EDGES_S, dt_s)


def grid_step_s(track: Track) -> float:
    """The track's current grid step (the spacing of its newest rows; 0.1 s if unknown).

    The preprocessor keeps the track on a uniform grid, so the last spacing is the step."""
    n = len(track)
    if n < 2:
        return 0.1
    t = track.t
    return float(t[-1] - t[-2])


def fit_calibration_table(scores: np.ndarray, state_idx: np.ndarray, horizon_idx: np.ndarray,
                          bucket_idx: np.ndarray, n_horizons: int,
                          min_count: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Mondrian split-conformal table ``q[bucket, state, horizon, probability]``.

    ``state_idx`` indexes ``FLIGHT_STATES`` (the *recognised* state, as at run time);
    the last state row pools all states. A cell with fewer than ``min_count`` scores
    takes the value of its state over all rate buckets, else the pooled row of its
    bucket, else everything pooled, so every cell holds a finite quantile. Returns the table and the counts behind it.
    """
    n_b, n_s, n_p = len(DT_BUCKET_EDGES_S) + 1, len(TABLE_STATES), len(TABLE_PROBABILITIES)
    q = np.full((n_b, n_s, n_horizons, n_p), np.nan)
    counts = np.zeros((n_b, n_s, n_horizons), dtype=np.int64)
    scores = np.asarray(scores, dtype=float)

    def quantiles(sel: np.ndarray) -> np.ndarray:
        return np.array([conformal_quantile(scores[sel], p) for p in TABLE_PROBABILITIES])

    for h in range(n_horizons):
        at_h = horizon_idx == h
        pooled_all = quantiles(at_h)
        per_state_all = []
        for si in range(len(FLIGHT_STATES)):
            sel = at_h & (state_idx == si)
            per_state_all.append(quantiles(sel) if sel.sum() >= min_count else None)
        for b in range(n_b):
            in_b = at_h & (bucket_idx == b)
            counts[b, -1, h] = int(in_b.sum())
            pooled_b = quantiles(in_b) if counts[b, -1, h] >= min_count else pooled_all
            q[b, -1, h] = pooled_b
            for si in range(len(FLIGHT_STATES)):
                sel = in_b & (state_idx == si)
                counts[b, si, h] = int(sel.sum())
                if counts[b, si, h] >= min_count:
                    q[b, si, h] = quantiles(sel)
                elif per_state_all[si] is not None:
                    q[b, si, h] = per_state_all[si]
                else:
                    q[b, si, h] = pooled_b
    # A quantile must not fall as the probability rises (ties/inf guard), nor be inf.
    q = np.maximum.accumulate(np.where(np.isfinite(q), q, np.nan), axis=-1)
    q = np.where(np.isfinite(q), q, np.nanmax(q) if np.isfinite(np.nanmax(q)) else 3.0)
    return q, counts


@dataclass
class CalibrationTable:
    """The conformal quantiles of one predictor."""

    horizons_s: np.ndarray  # (H,)
    quantiles: np.ndarray  # (buckets, states + 1, H, P)
    counts: np.ndarray  # (buckets, states + 1, H)
    aci_gamma: float = 0.05

    def lookup(self, probability: float, bucket: int, state: str, horizons_s: np.ndarray) -> np.ndarray:
        """Quantiles (H,) for ``horizons_s`` (interpolated in probability and horizon)."""
        key = (probability, bucket, state, horizons_s.tobytes())
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        s = TABLE_STATES.index(state) if state in TABLE_STATES else len(TABLE_STATES) - 1
        b = min(max(bucket, 0), self.quantiles.shape[0] - 1)
        per_h = self.quantiles[b, s]  # (H, P)
        probs = np.asarray(TABLE_PROBABILITIES)
        col = np.array([np.interp(probability, probs, per_h[h]) for h in range(per_h.shape[0])])
        out = np.interp(horizons_s, self.horizons_s, col)
        if len(self._cache) < 1024:
            self._cache[key] = out
        return out

    def __post_init__(self) -> None:
        self._cache: dict = {}


def save_calibration(path: str | Path, tables: dict[str, CalibrationTable],
                     header_extra: dict[str, Any] | None = None) -> None:
    """Write ``path`` (.npz, no pickles) and its JSON header beside it (``.json``)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    predictors: dict[str, Any] = {}
    for name, tab in tables.items():
        arrays[f"{name}__horizons_s"] = np.asarray(tab.horizons_s, dtype=float)
        arrays[f"{name}__quantiles"] = np.asarray(tab.quantiles, dtype=float)
        arrays[f"{name}__counts"] = np.asarray(tab.counts, dtype=np.int64)
        predictors[name] = {"horizons": int(len(tab.horizons_s)),
                            "shape": list(tab.quantiles.shape), "aci_gamma": tab.aci_gamma}
    header = {"format": ENVELOPE_FORMAT, "version": ENVELOPE_VERSION,
              "states": list(TABLE_STATES), "probabilities": list(TABLE_PROBABILITIES),
              "dt_bucket_edges_s": list(DT_BUCKET_EDGES_S), "predictors": predictors}
    header.update(header_extra or {})
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    path.with_suffix(".json").write_text(json.dumps(header, indent=1, sort_keys=True) + "\n")


def load_model_arrays(path: str | Path, fmt: str, version: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Header and arrays of a model file pair ``X.npz`` + ``X.json``, checked.

    Missing, truncated, of another format or version: ``ModelFileError`` naming the file.
    """
    npz = Path(path)
    if npz.suffix != ".npz":
        npz = npz.with_suffix(".npz")
    js = npz.with_suffix(".json")
    for p in (npz, js):
        if not p.is_file():
            raise ModelFileError(f"{p}: model file missing")
    try:
        header = json.loads(js.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFileError(f"{js}: not a readable JSON header ({e.__class__.__name__})") from e
    if not isinstance(header, dict) or header.get("format") != fmt:
        raise ModelFileError(f"{js}: not a {fmt} file (format {header.get('format') if isinstance(header, dict) else None!r})")
    if header.get("version") != version:
        raise ModelFileError(f"{js}: format version {header.get('version')!r}, this uavmon reads {version}")
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise ModelFileError(f"{npz}: truncated or not an npz archive ({e.__class__.__name__})") from e
    return header, arrays


_TABLE_CACHE: dict[str, dict[str, CalibrationTable]] = {}


def load_calibration(path: str | Path) -> dict[str, CalibrationTable]:
    """Every predictor's table in an envelope file (cached per path at module level)."""
    key = str(Path(path).resolve())
    if key in _TABLE_CACHE:
        return _TABLE_CACHE[key]
    header, arrays = load_model_arrays(path, ENVELOPE_FORMAT, ENVELOPE_VERSION)
    n_b, n_s, n_p = len(DT_BUCKET_EDGES_S) + 1, len(TABLE_STATES), len(TABLE_PROBABILITIES)
    if (list(header.get("states", [])) != list(TABLE_STATES)
            or list(header.get("probabilities", [])) != list(TABLE_PROBABILITIES)
            or list(header.get("dt_bucket_edges_s", [])) != list(DT_BUCKET_EDGES_S)):
        raise ModelFileError(f"{path}: states, probabilities or rate buckets differ from this uavmon's")
    tables: dict[str, CalibrationTable] = {}
    for name, info in dict(header.get("predictors", {})).items():
        try:
            hs = arrays[f"{name}__horizons_s"]
            q = arrays[f"{name}__quantiles"]
            c = arrays[f"{name}__counts"]
        except KeyError as e:
            raise ModelFileError(f"{path}: array {e.args[0]} missing") from e
        n_h = len(hs)
        if hs.ndim != 1 or q.shape != (n_b, n_s, n_h, n_p) or c.shape != (n_b, n_s, n_h):
            raise ModelFileError(f"{path}: arrays of predictor {name!r} have the wrong shape {q.shape}")
        if not np.all(np.isfinite(q)) or not np.all(np.diff(hs) > 0):
            raise ModelFileError(f"{path}: table of predictor {name!r} holds non-finite or unordered values")
        tables[name] = CalibrationTable(hs.astype(float), q.astype(float), c,
                                        float(info.get("aci_gamma", 0.05)))
    _TABLE_CACHE[key] = tables
    return tables


# ------------------------------------------------------------------------ online state
class FleetFactor:
    """A widening per confidence band and horizon, shared by every vehicle it is given to.

    The vehicle's own factor learns what its own flight shows, but each vehicle starts at 1
    and unlearns at every change of what it does. What the models get wrong for a whole fleet
    (its autopilot's turns taken for level flight or circling, where the classifier's
    confidence is low) shows in every vehicle alike, so the fleet learns it once: each
    prediction's check against its track (the same check as the vehicle factor's) also
    moves the factor of the confidence band the prediction was made in, by ``gamma`` per
    0.1 s of flight, within ``bounds``. It sees no truth, only the tracks; a worker keeps
    one for all its vehicles and flights (not across restarts). A vehicle far off its own
    predictions raises its own factor about 80 times faster than the fleet's, so once that
    covers it the fleet sees few of its misses: one vehicle does not widen the others.
    """

    def __init__(self, gamma: float = FLEET_GAMMA, bounds: tuple[float, float] = FLEET_F_BOUNDS,
                 edges: tuple[float, ...] = FLEET_CONFIDENCE_EDGES):
        self.gamma = float(gamma)
        self.log_bounds = (math.log(bounds[0]), math.log(bounds[1]))
        self.edges = tuple(float(e) for e in edges)
        self.horizons_s: np.ndarray | None = None
        self.log_f = np.zeros((len(self.edges) + 1, 0))

    def band(self, confidence: float) -> int:
        return bisect.bisect_right(self.edges, confidence)

    def sized(self, horizons_s: np.ndarray) -> np.ndarray:
        """The (bands, H) log factors for these horizons (reset if they changed)."""
        if self.horizons_s is None or not np.array_equal(horizons_s, self.horizons_s):
            self.horizons_s = np.array(horizons_s, dtype=float)
            self.log_f = np.zeros((len(self.edges) + 1, len(self.horizons_s)))
        return self.log_f

    def factors(self) -> np.ndarray:
        """(bands, H) current widening factors."""
        return np.exp(self.log_f)

    def report(self) -> dict:
        """The factors per band (named by its lowest confidence) and horizon."""
        lows = (0.0,) + self.edges
        hs = [] if self.horizons_s is None else self.horizons_s.tolist()
        return {"horizons_s": hs,
                "by_confidence": {f">={lo:g}": row.round(3).tolist() for lo, row in zip(lows, self.factors())}}


@dataclass
class _Pending:
    """Predictions issued and not yet fully checked against the track (ring of ``size``)."""

    size: int
    n_h: int
    target_t: np.ndarray = field(init=False)
    centres: np.ndarray = field(init=False)
    radii: np.ndarray = field(init=False)
    weight: np.ndarray = field(init=False)
    band: np.ndarray = field(init=False)
    head: int = 0

    def __post_init__(self) -> None:
        self.target_t = np.full((self.size, self.n_h), np.inf)
        self.centres = np.zeros((self.size, self.n_h, 3))
        self.radii = np.zeros((self.size, self.n_h))
        self.weight = np.zeros(self.size)
        self.band = np.zeros(self.size, dtype=np.int64)


class _OnlineState:
    """One vehicle's adaptive factors (per horizon) and its pending predictions."""

    def __init__(self, horizons_s: np.ndarray, gamma: float):
        self.horizons_s = np.array(horizons_s, dtype=float)
        self._seen = None
        self.log_f = np.zeros(len(self.horizons_s))
        self.gamma = gamma
        self.pending = _Pending(size=256, n_h=len(self.horizons_s))
        self.fleet_log_f: np.ndarray | None = None  # the fleet's table for these horizons
        self.last_t = -math.inf
        self.last_issue_t = -math.inf
        self.checked = 0
        self.misses = 0

    def matches(self, horizons_s: np.ndarray) -> bool:
        if horizons_s is self._seen:  # the pipeline passes the same array every update
            return True
        same = len(horizons_s) == len(self.horizons_s) and np.array_equal(horizons_s, self.horizons_s)
        if same:
            self._seen = horizons_s
        return same


# ----------------------------------------------------------------------------- Envelope
class Envelope:
    """Calibrated radii and circle normals for one predictor (see the module docstring)."""

    def __init__(self, predictor_name: str, probability: float = 0.95,
                 table: CalibrationTable | None = None, source: str = "",
                 online: bool = True, aci_gamma: float | None = None,
                 f_bounds: tuple[float, float] = (1.0, 6.0),
                 gnss_sigma_m: float = GNSS_SIGMA_M, departures: bool = True,
                 fleet: FleetFactor | None = None):
        if not 0.5 <= probability < 1.0:
            raise ValueError(f"probability must be in [0.5, 1), got {probability}")
        self.predictor_name = predictor_name
        self.probability = float(probability)
        self.table = table
        self.source = source
        self.calibrated = table is not None
        self.online = online
        self.aci_gamma = aci_gamma if aci_gamma is not None else (table.aci_gamma if table else 0.05)
        self.log_f_bounds = (math.log(f_bounds[0]), math.log(f_bounds[1]))
        self._fallback_q = math.sqrt(-math.log(1.0 - self.probability))
        self.min_radius_m = self._fallback_q * max(gnss_sigma_m, 0.0)
        self.departures = departures
        self.fleet = fleet
        self._states: "weakref.WeakKeyDictionary[Track, _OnlineState]" = weakref.WeakKeyDictionary()

    @classmethod
    def load(cls, predictor_name: str, probability: float = 0.95, path: str = "", **options) -> "Envelope":
        """The envelope of ``predictor_name`` from ``path`` (empty: the shipped calibration).

        A predictor without a table (or no shipped file) gives an uncalibrated envelope
        (``calibrated=False``); a file named explicitly that cannot be read raises
        ``ModelFileError``.
        """
        if path:
            tables = load_calibration(path)
            source = str(path)
        else:
            try:
                tables = load_calibration(DEFAULT_ENVELOPE_PATH)
                source = str(DEFAULT_ENVELOPE_PATH)
            except ModelFileError:
                tables, source = {}, ""
        return cls(predictor_name, probability, tables.get(predictor_name), source, **options)

    # -- the two verbs the pipeline calls
    def radii(self, path: PredictedPath, state: str, track: Track, confidence: float = 1.0) -> np.ndarray:
        """Radii (H,) m of the spheres that hold the true positions with ``probability``
        (``confidence``: the classifier's in ``state``, which picks the fleet factor's band)."""
        h = np.asarray(path.horizons_s, dtype=float)
        sigma = np.maximum(np.asarray(path.sigma_m, dtype=float), 0.05)
        if self.table is not None:
            q = self.table.lookup(self.probability, dt_bucket(grid_step_s(track)), state, h)
        else:
            q = np.full(len(h), self._fallback_q)
        base = np.maximum(q * sigma, self.min_radius_m)
        if len(track) == 0:
            return base
        reach = departure_reach_m(track.t, track.pos[:, 0], track.pos[:, 1], h) if self.departures else None
        if not self.online:
            return base if reach is None else np.maximum(base, reach)
        st = self._online_state(track, h)
        self._check_matured(st, track)
        band = 0
        if self.fleet is None:
            r = base * np.exp(st.log_f)
        else:
            band = self.fleet.band(confidence)
            r = base * np.exp(st.log_f + self._fleet_table(st)[band])
        if reach is not None:
            r = np.maximum(r, reach)
        self._remember(st, track, path, r, band)
        return r

    def normals(self, track: Track, path: PredictedPath) -> np.ndarray:
        """(H, 3) unit directions of travel at each predicted point (formula (18))."""
        centres = np.asarray(path.centres_enu_m, dtype=float)
        return travel_normals(track.pos[-1] if len(track) else centres[0], centres)

    def circles(self, track: Track, path: PredictedPath, radii: np.ndarray, n: int = 24) -> np.ndarray:
        """(H, n, 3) points of every circle of the tube, for plotting (Algorithm 2)."""
        normals = self.normals(track, path)
        return np.stack([circle_points(c, nv, r, n)
                         for c, nv, r in zip(path.centres_enu_m, normals, radii)])

    def factors(self, track: Track) -> np.ndarray | None:
        """The vehicle's current online widening factors per horizon (None before any)."""
        st = self._states.get(track)
        return None if st is None else np.exp(st.log_f)

    # -- online correction
    def _online_state(self, track: Track, h: np.ndarray) -> _OnlineState:
        st = self._states.get(track)
        t_now = track.t[-1]
        if st is None or not st.matches(h):
            st = _OnlineState(h, self.aci_gamma)
            self._states[track] = st
        elif t_now < st.last_t - 1e-5 or (track.t[0] > st.last_t + 1e-5 and st.last_t > -math.inf):
            # The track was reset (a long gap) or rewound: the pending predictions refer to
            # another stretch of flight. Keep the learnt factors, forget the pending ones.
            st.pending = _Pending(size=st.pending.size, n_h=len(h))
        st.last_t = t_now
        return st

    def _fleet_table(self, st: _OnlineState) -> np.ndarray:
        table = st.fleet_log_f
        if table is not self.fleet.log_f:  # first use, or another horizon grid reset it
            table = st.fleet_log_f = self.fleet.sized(st.horizons_s)
        return table

    def _check_matured(self, st: _OnlineState, track: Track) -> None:
        pend = st.pending
        fleet = self.fleet
        if fleet is None:
            fleet_log_f, fleet_gamma, fleet_lo, fleet_hi = _NO_FLEET, 0.0, 0.0, 0.0
        else:
            fleet_log_f, fleet_gamma = self._fleet_table(st), fleet.gamma
            fleet_lo, fleet_hi = fleet.log_bounds
        checked, misses = _score_matured(pend.target_t, pend.centres, pend.radii, pend.weight, pend.band,
                                         track.t, track.pos, st.log_f, self.aci_gamma, self.probability,
                                         self.log_f_bounds[0], self.log_f_bounds[1],
                                         fleet_log_f, fleet_gamma, fleet_lo, fleet_hi)
        st.checked += checked
        st.misses += misses

    def _remember(self, st: _OnlineState, track: Track, path: PredictedPath, r: np.ndarray, band: int) -> None:
        pend = st.pending
        i = pend.head
        t_now = float(track.t[-1])
        # Each check weighs the flight time its prediction stands for (in 0.1 s units), so
        # the adaptation speed per second of flight does not depend on the update rate.
        pend.weight[i] = min(max(t_now - st.last_issue_t, 0.0), 1.0) / ACI_TIME_UNIT_S
        st.last_issue_t = t_now
        pend.target_t[i] = t_now + st.horizons_s
        pend.centres[i] = path.centres_enu_m
        pend.radii[i] = r
        pend.band[i] = band
        pend.head = (i + 1) % pend.size


_NO_FLEET = np.zeros((1, 0))


@compiled
def _score_matured(target_t, centres, radii, weight, band, t, pos, log_f, gamma, probability, lo, hi,
                   fleet_log_f, fleet_gamma, fleet_lo, fleet_hi):
    """Score every pending prediction whose time has come against the track's position
    then (interpolated; ones older than the track are dropped unscored): a miss raises the
    horizon's ``log_f`` by ``gamma·weight·p``, a hit lowers it by ``gamma·weight·(1 - p)``,
    within [lo, hi]; the same for the fleet's ``fleet_log_f`` row of the prediction's
    ``band`` with ``fleet_gamma`` (none when it has no columns). Marks them done
    (``target_t`` inf); returns (scored, missed)."""
    t_now, t_first = t[-1] + 1e-5, t[0]
    step = np.zeros(len(log_f))
    fleet = fleet_log_f.shape[1] > 0
    fleet_step = np.zeros(fleet_log_f.shape)
    checked = misses = 0
    for i in range(target_t.shape[0]):
        for h in range(target_t.shape[1]):
            target = target_t[i, h]
            if not target <= t_now:
                continue
            target_t[i, h] = np.inf
            if target < t_first:
                continue
            d2 = 0.0
            for c in range(3):
                d = np.interp(target, t, pos[:, c]) - centres[i, h, c]
                d2 += d * d
            miss = 1.0 if d2 > radii[i, h] ** 2 else 0.0
            s = weight[i] * (miss - (1.0 - probability))
            step[h] += s
            if fleet:
                fleet_step[band[i], h] += s
            checked += 1
            misses += int(miss)
    for h in range(len(log_f)):  # log_f is within [lo, hi]: a zero step leaves it
        log_f[h] = min(max(log_f[h] + gamma * step[h], lo), hi)
    if fleet:
        for b in range(fleet_log_f.shape[0]):
            for h in range(fleet_log_f.shape[1]):
                fleet_log_f[b, h] = min(max(fleet_log_f[b, h] + fleet_gamma * fleet_step[b, h], fleet_lo), fleet_hi)
    return checked, misses
