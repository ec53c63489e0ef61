"""``uavmon train states``: labelled windows from simulated flights → the DAG-SVM model file.

In: a seed and sizes. Out: ``monitor/models/states.npz`` + ``states.json`` (or ``--out``).

Windows are made by the service's own path: ``monitor.sim.simulate`` → MAVLink bytes →
pymavlink parse and ``monitor.convert.TelemetryFuser`` (``samples_from_mavlink``) →
``StreamingPreprocessor`` → ``FeatureExtractor`` at every update, each labelled with the
simulator's truth state at the newest row's time (nearest truth sample).

Flights vary everything the simulator has: multicopter and fixed-wing vehicles with their
per-vehicle parameters drawn from the ``"train"`` ranges, telemetry rates 2–10 Hz, each
sensor error switched on or off per flight (noise, GPS bias, glitches at 0.5–3 per
minute, dropouts, baro drift, wind), a share of flights with zero reported velocity, and
shares flown without ATTITUDE, with the yaw held or without pressure
(``TRAIN_DEGRADE_SHARE``): another fleet's sensors and attitude conventions differ.
Test flights (``flight_specs(split="test")``) use other seeds and the ``"test"`` ranges.

Label rules (training only):

* a window is used once ``seg_t_s ≥ skip_s`` (default ``WINDOW_S`` + 2 s of response lag)
  after the truth changed state, so it holds the new state only;
* in the first part of a circle (``seg_turned_deg < CIRCLE_FROM_DEG`` = 150°) the window
  is labelled **turn**: a causal monitor cannot tell the start of an orbit from a turn,
  and the ``turned_deg`` feature learns the boundary; turn windows past 150° (turns of
  150–180°) are left out. The boundary sits before half a revolution on purpose: in the
  first half revolution "turn" and "circle" are both right (the scoring rule), so calling
  an orbit from 150° on costs nothing there and lets the hysteresis have switched to
  "circle" by 180°, where only "circle" is right.

Then ``per_state`` windows per state are drawn (seeded), split 80 %/20 % (stratified),
standardised, the paper's 75 reduced by PCA to 85 % of the variance (the extension
feature appended with ``EXTRA_WEIGHT`` × the first component's spread), and the ten
pairwise RBF SVMs are fitted with scikit-learn (``SVC(kernel="rbf")``, numeric ``gamma`` = 1/(K·var)); their
support vectors, dual coefficients, intercepts and gammas, a Platt sigmoid per pair fitted
on the 20 % part, and the scaler and PCA arrays go into the model file.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import ConfigError, TelemetryRejected
from .features import FEATURE_NAMES, WINDOW_S, FeatureExtractor
from .geo import LocalFrame
from .messages import FLIGHT_STATES
from .preprocess import StreamingPreprocessor
from .track import Track

DEFAULT_SEED = 3
DEFAULT_PER_STATE = 1500
DEFAULT_FLIGHTS = 40
DEFAULT_DURATION_S = 600.0
DEFAULT_SKIP_S = WINDOW_S + 2.0
DEFAULT_C = 10.0
#: The extension features join the principal components with this many times the spread
#: of the first component (1 would make them count like it; 2 sharpens the learnt turn /
#: orbit boundary on the turned-heading axis).
EXTRA_WEIGHT = 2.0
VARIANCE_KEPT = 0.85
#: Orbits are taught as "circle" from this heading change on, turns beyond it are left out.
CIRCLE_FROM_DEG = 150.0
RATES_HZ = (2.0, 2.5, 3.0, 4.0, 5.0, 10.0)
TRAIN_SEED_BASE = 10_000
TEST_SEED_BASE = 900_000


# ---------------------------------------------------------------------------------------
# Flights → labelled updates
# ---------------------------------------------------------------------------------------

def flight_specs(n_flights: int, seed: int, split: str = "train", duration_s: float = DEFAULT_DURATION_S):
    """``n_flights`` varied ``SimSpec`` (2–3 vehicles each), reproducible from ``seed``."""
    from .sim import SensorSpec, SimSpec

    rng = np.random.default_rng([seed, 0 if split == "train" else 1])
    base = TRAIN_SEED_BASE if split == "train" else TEST_SEED_BASE
    specs = []
    for k in range(n_flights):
        types = [("multicopter", "fixed_wing"), ("fixed_wing", "multicopter"),
                 ("multicopter",), ("fixed_wing",)][int(rng.integers(4))]
        rate = float(rng.choice(RATES_HZ)) if rng.random() < 0.8 else float(rng.uniform(2.0, 10.0))
        sensors = SensorSpec(
            noise=bool(rng.random() < 0.9), gps_bias=bool(rng.random() < 0.7),
            glitches=bool(rng.random() < 0.7), dropouts=bool(rng.random() < 0.7),
            baro_drift=bool(rng.random() < 0.7), wind=bool(rng.random() < 0.85),
            glitch_rate_per_min=float(rng.uniform(0.5, 3.0)))
        specs.append(SimSpec(
            vehicles=int(rng.integers(2, 4)), seed=base + seed * 1000 + k, duration_s=duration_s,
            rate_hz=round(rate, 2), vehicle_types=types, sensors=sensors,
            zero_velocity=bool(rng.random() < 0.1), param_ranges=split))
    return specs


@dataclass
class Updates:
    """Per-update records of some flights: features and the truth at the update's time."""

    X: np.ndarray                       # (N, F) features
    state: np.ndarray                   # (N,) truth state index
    seg_t_s: np.ndarray
    turned_deg: np.ndarray
    t_s: np.ndarray
    vehicle: np.ndarray                 # (N,) system id
    flight: np.ndarray                  # (N,) flight number
    rate_hz: np.ndarray
    fixed_wing: np.ndarray              # (N,) bool
    predicted: np.ndarray | None = None  # (N,) classifier output (evaluation)
    counts: dict = field(default_factory=dict)

    @staticmethod
    def concat(parts: list["Updates"]) -> "Updates":
        def cat(name):
            return np.concatenate([getattr(p, name) for p in parts])
        counts: dict[str, int] = {}
        for p in parts:
            for k, v in p.counts.items():
                counts[k] = counts.get(k, 0) + v
        pred = cat("predicted") if all(p.predicted is not None for p in parts) else None
        return Updates(cat("X"), cat("state"), cat("seg_t_s"), cat("turned_deg"), cat("t_s"),
                       cat("vehicle"), cat("flight"), cat("rate_hz"), cat("fixed_wing"), pred,
                       counts)


def _truth_at(truth, t: np.ndarray) -> np.ndarray:
    """Index of the truth sample nearest each time in ``t``."""
    tt = truth.t_unix_s
    i = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
    return np.where(np.abs(tt[i - 1] - t) <= np.abs(tt[i] - t), i - 1, i)


#: Telemetry a vehicle may not send (fields set to NaN), or a vehicle that holds its yaw
#: whatever its course (``yaw``: yaw_rad 0, gyro z 0, as many multicopters fly).
DEGRADE_FIELDS = {
    "attitude": ("roll_rad", "pitch_rad", "yaw_rad"),
    "pressure": ("press_hpa",),
    "velocity": ("vn_m_s", "ve_m_s", "vd_m_s"),
    "imu": ("gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s", "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2"),
    "yaw": ("yaw_rad", "gyro_z_rad_s"),
}
#: Share of training flights flown with each degradation (the rest as simulated), so the
#: classifier does not hinge on one sensor model: ATTITUDE missing (formula (4) instead),
#: yaw held, pressure missing.
TRAIN_DEGRADE_SHARE = (("attitude", 0.12), ("yaw", 0.15), ("pressure", 0.08))


def run_flight(spec, flight_no: int = 0, classifier_factory=None,
               preprocess_options: dict | None = None, degrade: tuple[str, ...] = ()) -> Updates:
    """All updates of one simulated flight through the service's path.

    With ``classifier_factory`` (called once per vehicle) its ``classify`` runs at every
    update too and ``Updates.predicted`` holds its answers (evaluation). ``degrade`` names
    ``DEGRADE_FIELDS`` groups removed from every sample (as if never sent).
    """
    from .convert import samples_from_mavlink
    from .sim import simulate

    stream, truths = simulate(spec)
    truth_by_id = {tr.system_id: tr for tr in truths}
    vehicles: dict[int, dict] = {}
    rec_x, rec_t, rec_id, rec_pred = [], [], [], []
    counts: dict[str, int] = {}
    blank = {f: (0.0 if g == "yaw" else math.nan) for g in degrade for f in DEGRADE_FIELDS[g]}
    for sample in samples_from_mavlink(stream, counts):
        if blank:
            sample = replace(sample, **blank)
        v = vehicles.get(sample.vehicle_id)
        if v is None:
            v = vehicles[sample.vehicle_id] = dict(
                frame=LocalFrame(sample.lat_deg, sample.lon_deg, sample.alt_m),
                pre=StreamingPreprocessor(**(preprocess_options or {})), track=Track(600),
                fx=FeatureExtractor(),
                clf=classifier_factory() if classifier_factory else None)
        try:
            added = v["pre"].update(sample, v["frame"], v["track"])
        except TelemetryRejected as e:
            counts[e.reason] = counts.get(e.reason, 0) + 1
            continue
        if not added:
            continue
        track = v["track"]
        if v["clf"] is not None:
            # Every update is scored, including those before a window exists (held state).
            state, _conf = v["clf"].classify(track)
            x = v["clf"].last_features
            if x is None:
                x = np.full(len(FEATURE_NAMES), np.nan)
            rec_pred.append(FLIGHT_STATES.index(state))
        else:
            x = v["fx"].update(track)
            if x is None:
                continue
        rec_x.append(x)
        rec_t.append(track.t[-1])
        rec_id.append(sample.vehicle_id)
    X = np.asarray(rec_x, dtype=float).reshape(-1, len(FEATURE_NAMES))
    t = np.asarray(rec_t, dtype=float)
    ids = np.asarray(rec_id, dtype=int)
    state = np.zeros(len(t), dtype=int)
    seg_t = np.zeros(len(t))
    turned = np.zeros(len(t))
    fw = np.zeros(len(t), dtype=bool)
    for sid, tr in truth_by_id.items():
        m = ids == sid
        if not m.any():
            continue
        j = _truth_at(tr, t[m])
        state[m] = [FLIGHT_STATES.index(str(s)) for s in tr.state[j]]
        seg_t[m] = tr.seg_t_s[j]
        turned[m] = tr.seg_turned_deg[j]
        fw[m] = tr.vehicle_type == "fixed_wing"
    for vv in vehicles.values():
        for k, n in vv["pre"].counts.items():
            counts[f"pre:{k}"] = counts.get(f"pre:{k}", 0) + n
    return Updates(X, state, seg_t, turned, t, ids, np.full(len(t), flight_no),
                   np.full(len(t), spec.rate_hz), fw,
                   np.asarray(rec_pred, dtype=int) if classifier_factory else None, counts)


def _run_flight_args(args):
    spec, k, model_path, options, degrade = args
    if model_path is None:
        return run_flight(spec, k, None, degrade=degrade)
    from plugins.dagsvm import DagSvmClassifier

    return run_flight(spec, k, lambda: DagSvmClassifier(model=model_path, **options), degrade=degrade)


def training_degrades(n_flights: int, seed: int) -> list[tuple[str, ...]]:
    """The degradation of each training flight (``TRAIN_DEGRADE_SHARE``), seeded."""
    rng = np.random.default_rng([seed, 2])
    out = []
    for _ in range(n_flights):
        u, acc, pick = rng.random(), 0.0, ()
        for name, share in TRAIN_DEGRADE_SHARE:
            acc += share
            if u < acc:
                pick = (name,)
                break
        out.append(pick)
    return out


def run_flights(specs, jobs: int = 1, model_path: str | None = None,
                classifier_options: dict | None = None, progress=None,
                degrade: tuple[str, ...] | list[tuple[str, ...]] = ()) -> Updates:
    """``run_flight`` over many specs, on ``jobs`` processes (niced by the caller);
    ``degrade`` is one tuple for all flights or a list with one tuple per flight."""
    per_flight = degrade if isinstance(degrade, list) else [tuple(degrade)] * len(specs)
    work = [(s, k, model_path, classifier_options or {}, tuple(d))
            for k, (s, d) in enumerate(zip(specs, per_flight))]
    parts = []
    if jobs <= 1:
        for w in work:
            parts.append(_run_flight_args(w))
            if progress:
                progress(len(parts), len(work))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for part in pool.map(_run_flight_args, work):
                parts.append(part)
                if progress:
                    progress(len(parts), len(work))
    return Updates.concat(parts)


# ---------------------------------------------------------------------------------------
# Labels, sampling, fitting
# ---------------------------------------------------------------------------------------

def training_labels(u: Updates, skip_s: float = DEFAULT_SKIP_S) -> np.ndarray:
    """Training label per update (state index) or −1 where the update is not used."""
    label = u.state.copy()
    circle, turn = FLIGHT_STATES.index("circle"), FLIGHT_STATES.index("turn")
    label[(label == circle) & (u.turned_deg < CIRCLE_FROM_DEG)] = turn
    label[(u.state == turn) & (u.turned_deg >= CIRCLE_FROM_DEG)] = -1
    label[u.seg_t_s < skip_s] = -1
    bad = ~np.all(np.isfinite(u.X), axis=1)
    label[bad] = -1
    return label


def sample_windows(label: np.ndarray, per_state: int, seed: int) -> tuple[np.ndarray, dict[str, int]]:
    """Indices of ``per_state`` windows per state (all of them when fewer exist)."""
    rng = np.random.default_rng(seed)
    chosen, available = [], {}
    for s, name in enumerate(FLIGHT_STATES):
        idx = np.flatnonzero(label == s)
        available[name] = int(len(idx))
        if len(idx) > per_state:
            idx = rng.choice(idx, per_state, replace=False)
        chosen.append(np.sort(idx))
    return np.concatenate(chosen), available


def split_80_20(y: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Stratified, seeded 80 %/20 % split: (train indices, held-out indices) into ``y``."""
    rng = np.random.default_rng(seed + 1)
    train, held = [], []
    for s in np.unique(y):
        idx = rng.permutation(np.flatnonzero(y == s))
        cut = int(round(0.8 * len(idx)))
        train.append(idx[:cut])
        held.append(idx[cut:])
    return np.sort(np.concatenate(train)), np.sort(np.concatenate(held))


def _platt(f: np.ndarray, positive: np.ndarray) -> tuple[float, float]:
    """Platt sigmoid ``P = 1/(1+exp(A·f+B))`` of decision values by logistic regression."""
    from sklearn.linear_model import LogisticRegression

    if positive.all() or not positive.any():
        return -2.0, 0.0
    lr = LogisticRegression(C=1.0).fit(f.reshape(-1, 1), positive.astype(int))
    a, b = float(-lr.coef_[0, 0]), float(-lr.intercept_[0])
    if a >= 0.0:  # not monotone in the margin (degenerate calibration set): a plain sigmoid
        return -2.0, 0.0
    return a, b


def fit_model(X: np.ndarray, y: np.ndarray, X_cal: np.ndarray, y_cal: np.ndarray,
              seed: int, C: float = DEFAULT_C, variance: float = VARIANCE_KEPT,
              estimators: list | None = None, extra_weight: float = EXTRA_WEIGHT) -> tuple[dict, dict]:
    """Scaler → PCA(variance) → ten pairwise SVCs. Returns (arrays for ``save_model``, info);
    the fitted scikit-learn ``SVC`` of each pair is appended to ``estimators`` if given."""
    from sklearn.decomposition import PCA
    from sklearn.svm import SVC

    from plugins.dagsvm import PAIRS

    from .features import PAPER_FEATURES

    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    n = len(PAPER_FEATURES)
    Z = (X - mean) / scale
    Z_cal = (X_cal - mean) / scale
    pca = PCA(n_components=variance, svd_solver="full", random_state=seed).fit(Z[:, :n])
    # The extension features join the components, scaled to EXTRA_WEIGHT × the first
    # component's spread.
    extra_weights = np.full(Z.shape[1] - n, extra_weight * math.sqrt(float(pca.explained_variance_[0])))
    Y = np.concatenate([pca.transform(Z[:, :n]), Z[:, n:] * extra_weights], axis=1)
    Y_cal = np.concatenate([pca.transform(Z_cal[:, :n]), Z_cal[:, n:] * extra_weights], axis=1)
    k = Y.shape[1]
    gamma = 1.0 / (k * float(Y.var()))
    svs, coefs, intercepts, gammas, platt = [], [], [], [], []
    for i, j in PAIRS:
        m = (y == i) | (y == j)
        svc = SVC(kernel="rbf", C=C, gamma=gamma).fit(Y[m], (y[m] == j).astype(int))
        if estimators is not None:
            estimators.append(svc)
        svs.append(svc.support_vectors_.copy())
        coefs.append(svc.dual_coef_[0].copy())
        intercepts.append(float(svc.intercept_[0]))
        gammas.append(gamma)
        mc = (y_cal == i) | (y_cal == j)
        platt.append(_platt(svc.decision_function(Y_cal[mc]), y_cal[mc] == j))
    arrays = dict(scaler_mean=mean, scaler_scale=scale, pca_mean=pca.mean_,
                  pca_components=pca.components_, extra_weights=extra_weights, pair_svs=svs, pair_coefs=coefs,
                  intercepts=np.array(intercepts), gammas=np.array(gammas), platt=np.array(platt))
    info = dict(n_components=int(pca.n_components_), extra_weights=extra_weights.tolist(),
                explained_variance=float(np.sum(pca.explained_variance_ratio_)),
                gamma=gamma, C=C, support_vectors_per_pair=[int(len(s)) for s in svs])
    return arrays, info


# ---------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainingPlan:
    seed: int = DEFAULT_SEED
    per_state: int = DEFAULT_PER_STATE
    flights: int = DEFAULT_FLIGHTS
    duration_s: float = DEFAULT_DURATION_S
    skip_s: float = DEFAULT_SKIP_S
    C: float = DEFAULT_C

    def command(self, out: str = "") -> str:
        parts = ["uavmon", "train", "states", "--seed", str(self.seed), "--per-state",
                 str(self.per_state), "--flights", str(self.flights)]
        if self.duration_s != DEFAULT_DURATION_S:
            parts += ["--duration", f"{self.duration_s:g}"]
        if self.skip_s != DEFAULT_SKIP_S:
            parts += ["--skip", f"{self.skip_s:g}"]
        if self.C != DEFAULT_C:
            parts += ["--C", f"{self.C:g}"]
        if out:
            parts += ["--out", out]
        return " ".join(parts)


def training_windows(plan: TrainingPlan, jobs: int = 1, progress=None):
    """Everything ``train`` and ``evaluate`` need from the training flights:
    (updates, labels, chosen indices, train/held-out positions within chosen, availability)."""
    specs = flight_specs(plan.flights, plan.seed, "train", plan.duration_s)
    updates = run_flights(specs, jobs=jobs, progress=progress,
                          degrade=training_degrades(plan.flights, plan.seed))
    labels = training_labels(updates, plan.skip_s)
    chosen, available = sample_windows(labels, plan.per_state, plan.seed)
    tr, held = split_80_20(labels[chosen], plan.seed)
    return updates, labels, chosen, tr, held, available


def train(plan: TrainingPlan, out: str = "", jobs: int = 1, log=print) -> dict:
    from plugins.dagsvm import default_model_path, save_model

    t0 = time.perf_counter()

    def progress(done, total):
        if done == total or done % 5 == 0:
            log(f"  flights {done}/{total} ({time.perf_counter() - t0:.0f} s)")

    log(f"simulating {plan.flights} training flights (seed {plan.seed}) ...")
    updates, labels, chosen, tr, held, available = training_windows(plan, jobs, progress)
    short = [f"{k} ({v})" for k, v in available.items() if v < plan.per_state]
    if short:
        log(f"  warning: fewer than {plan.per_state} windows for {', '.join(short)}")
    X, y = updates.X[chosen], labels[chosen]
    log(f"  {len(updates.X)} updates, eligible per state {available}; "
        f"using {len(chosen)} windows ({len(tr)} train / {len(held)} held out)")
    arrays, info = fit_model(X[tr], y[tr], X[held], y[held], plan.seed, plan.C)
    log(f"  PCA keeps {info['n_components']} components "
        f"({100 * info['explained_variance']:.1f} % of the variance); "
        f"support vectors per pair {info['support_vectors_per_pair']}")
    path = out or str(default_model_path())
    header = dict(
        window_s=WINDOW_S, seed=plan.seed, command=plan.command(out),
        training=dict(per_state=plan.per_state, flights=plan.flights, duration_s=plan.duration_s,
                      skip_s=plan.skip_s, label_rules=f"seg_t_s >= skip_s; circle before {CIRCLE_FROM_DEG:g} deg -> turn; "
                                  f"turn past {CIRCLE_FROM_DEG:g} deg left out",
                      windows_available=available, windows_train=int(len(tr)),
                      windows_held_out=int(len(held)), updates=int(len(updates.X))),
        **info,
    )
    header = save_model(path, header, **arrays)
    size = os.path.getsize(path)
    log(f"wrote {path} ({size / 1024:.0f} KiB, {header['n_support_vectors']} support vectors) "
        f"in {time.perf_counter() - t0:.0f} s")
    return header


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="", help="model file to write (.npz; default: the shipped model)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--per-state", type=int, default=DEFAULT_PER_STATE,
                        help="labelled windows per state (paper: 1000)")
    parser.add_argument("--flights", type=int, default=DEFAULT_FLIGHTS,
                        help="simulated training flights (2-3 vehicles each)")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="seconds per flight")
    parser.add_argument("--skip", type=float, default=DEFAULT_SKIP_S,
                        help="seconds after a change of state before windows are used")
    parser.add_argument("--C", type=float, default=DEFAULT_C, help="SVM regularisation")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                        help="processes simulating flights (does not change the result)")


def run(args: argparse.Namespace) -> int:
    if args.per_state < 10 or args.flights < 1 or args.duration < 60 or args.C <= 0:
        raise ConfigError("train states: need --per-state >= 10, --flights >= 1, "
                          "--duration >= 60 and --C > 0")
    if args.out and not args.out.endswith(".npz"):
        raise ConfigError(f"train states: --out must name a .npz file, got {args.out!r}")
    plan = TrainingPlan(seed=args.seed, per_state=args.per_state, flights=args.flights,
                        duration_s=args.duration, skip_s=args.skip, C=args.C)
    train(plan, args.out, max(1, args.jobs))
    return 0
