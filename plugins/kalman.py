"""Baseline predictors a reviewer asks for: Kalman CV and CA, coordinated turn, and an IMM.

In: the vehicle's ``Track`` (positions on the uniform grid; the reported ENU velocity
where the vehicle sends one that agrees with its positions). Out: a ``PredictedPath``
(centres (H, 3) ENU m at the newest row's time + horizons, ``sigma_m`` (H,) the radial RMS
spread from the propagated covariance or the fit residuals).

* ``KalmanCVPredictor`` – filterpy ``KalmanFilter``, state (p, v), white-noise acceleration.
* ``KalmanCAPredictor`` – state (p, v, a), white-noise jerk.
* ``CoordinatedTurnPredictor`` – a fitted-turn-rate extrapolation: a robust (glitch
  rejecting) quadratic fit of the last seconds of positions gives position, velocity and
  the turn rate ``ω = (v × a)_z / |v_h|²``; the horizontal velocity then turns at ω
  (an arc), the vertical speed stays.
* ``IMMPredictor`` – filterpy ``IMMEstimator`` over CV, CA and two coordinated-turn
  models of fixed rate ±ω₀ (all in the 9-state (p, v, a) space so they can be mixed).

The filters are stateful: each keeps its estimate in ``self`` and consumes only the
track rows it has not seen (``TrackCursor``); a track reset, rewind or a gap longer than
``max_gap_s`` restarts it. A measurement whose normalised innovation exceeds the gate is
rejected (GPS glitch); when rejections in a row span more than ``max_coast_s`` the
filter restarts on the measurement (``_Gate``). Every prediction at t uses rows up to t
only.

Pure numeric core first (transition and noise matrices, arc displacement), then the
classes, like filterpy itself.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import IMMEstimator, KalmanFilter

from monitor.protocols import PredictedPath
from monitor.track import COL, Track
from monitor.jit import compiled
from plugins.kinematics import (COURSE_MIN_SPEED_M_S, MAX_TURN_RATE_DEG_S, MIN_FIT_ROWS,
                                fitted_velocity, robust_poly_fit, tangent_velocity,
                                velocity_consistent)

_VEL = slice(COL["ve_m_s"], COL["vu_m_s"] + 1)
_POS = slice(COL["e_m"], COL["u_m"] + 1)
_REPAIRED = COL["repaired"]

#: Margin for comparing UNIX times (float64 resolves ~2e-7 s at 1.7e9 s).
TIME_EPS_S = 1e-5

#: chi-square 99.9 % gate of a fix's three position components.
GATE_NIS = 16.27
#: Updates a filter takes ungated after it starts: its velocity is still unknown then, and
#: on a slow link the first fixes lie further from it than the gate allows.
SETTLE_UPDATES = 3


# ------------------------------------------------------------------------- pure core
def cv_transition(dt: float) -> np.ndarray:
    """(6, 6) constant-velocity transition of state (p, v)."""
    f = np.eye(6)
    f[0:3, 3:6] = dt * np.eye(3)
    return f


def cv_noise(dt: float, q_h: float, q_v: float) -> np.ndarray:
    """(6, 6) discrete white-noise-acceleration covariance (spectral densities q_h, q_v m²/s³)."""
    q = np.zeros((6, 6))
    for k, qk in enumerate((q_h, q_h, q_v)):
        q[k, k] = qk * dt ** 3 / 3.0
        q[k, k + 3] = q[k + 3, k] = qk * dt ** 2 / 2.0
        q[k + 3, k + 3] = qk * dt
    return q


def ca_transition(dt: float) -> np.ndarray:
    """(9, 9) constant-acceleration transition of state (p, v, a)."""
    f = np.eye(9)
    f[0:3, 3:6] = dt * np.eye(3)
    f[0:3, 6:9] = 0.5 * dt * dt * np.eye(3)
    f[3:6, 6:9] = dt * np.eye(3)
    return f


def ca_noise(dt: float, q_h: float, q_v: float) -> np.ndarray:
    """(9, 9) discrete white-noise-jerk covariance (spectral densities q_h, q_v m²/s⁵)."""
    q = np.zeros((9, 9))
    blk = np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6],
                    [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                    [dt ** 3 / 6, dt ** 2 / 2, dt]])
    for k, qk in enumerate((q_h, q_h, q_v)):
        idx = [k, k + 3, k + 6]
        q[np.ix_(idx, idx)] = qk * blk
    return q


def cv9_transition(dt: float, acc_decay_s: float = 0.5) -> np.ndarray:
    """(9, 9) constant velocity in the (p, v, a) space: the acceleration decays away."""
    f = np.eye(9)
    f[0:3, 3:6] = dt * np.eye(3)
    f[6:9, 6:9] = math.exp(-dt / acc_decay_s) * np.eye(3)
    return f


def ct9_transition(dt: float, omega: float) -> np.ndarray:
    """(9, 9) coordinated turn at a fixed rate ``omega`` (rad/s, counter-clockwise in E–N)
    in the (p, v, a) space; the vertical axis keeps its velocity, the acceleration decays."""
    f = cv9_transition(dt)
    disp = arc_matrix(omega, dt)
    rot = rotation2(omega * dt)
    f[0:2, 3:5] = disp
    f[3:5, 3:5] = rot
    return f


def rotation2(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


@compiled
def arc_ab(omega, tau):
    """``∫₀^τ R(ω u) du = [[a, −b], [b, a]]`` as (a, b), by its series near ωτ = 0."""
    x = omega * tau
    if abs(x) < 1e-4:
        return tau * (1.0 - x * x / 6.0), tau * x / 2.0
    return math.sin(x) / omega, (1.0 - math.cos(x)) / omega


def arc_matrix(omega: float, tau: float) -> np.ndarray:
    """(2, 2) ``∫₀^τ R(ω u) du``: the E–N displacement of a velocity turning at ω for τ s."""
    a, b = arc_ab(float(omega), float(tau))
    return np.array([[a, -b], [b, a]])


@compiled
def arcs(v_h, omegas, taus):
    """(K, H, 2) E–N displacements after ``taus`` of horizontal velocity ``v_h`` turning at
    each of the rates ω_k (ω = 0: straight on)."""
    out = np.empty((len(omegas), len(taus), 2))
    for k in range(len(omegas)):
        w = omegas[k]
        for h in range(len(taus)):
            a, b = arc_ab(w, taus[h])
            out[k, h, 0] = a * v_h[0] - b * v_h[1]
            out[k, h, 1] = b * v_h[0] + a * v_h[1]
    return out


def arc_displacements(v_h: np.ndarray, omega: float, taus: np.ndarray) -> np.ndarray:
    """(H, 2) E–N displacements after ``taus`` of horizontal velocity ``v_h`` turning at ω."""
    return arcs(v_h, np.array([omega]), taus)[0]


def propagate(x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman prediction step ``x, P = F x, F P Fᵀ + Q`` as a pure function."""
    return f @ x, f @ p @ f.T + q


def radial_sigma(p_pos: np.ndarray) -> float:
    """Radial RMS spread ``sqrt(trace P_pos)`` (formula (17) over the three axes)."""
    return float(math.sqrt(max(float(np.trace(p_pos)), 0.0)))


# ------------------------------------------------------------------- incremental reads
class TrackCursor:
    """Which track rows a stateful predictor has not consumed yet, and when to restart."""

    def __init__(self, max_gap_s: float = 3.0):
        self.max_gap_s = max_gap_s
        self.last_t = -math.inf

    def new_rows(self, track: Track) -> tuple[np.ndarray, bool]:
        """Rows after the last one seen, and whether the consumer must restart first."""
        data = track.data
        if not len(data):
            return data, False
        t = data[:, 0]
        # Times are UNIX seconds (~1.7e9, resolution ~2e-7 s): compare with a µs margin.
        restart = (self.last_t == -math.inf or t[0] > self.last_t + TIME_EPS_S
                   or t[-1] < self.last_t - TIME_EPS_S)
        if restart:
            rows = data
        else:
            rows = data[np.searchsorted(t, self.last_t + TIME_EPS_S, side="left"):]
            if len(rows) and rows[0, 0] - self.last_t > self.max_gap_s:
                restart = True
        if restart and len(rows):
            # After a gap restart only from the rows that follow it.
            gaps = np.nonzero(np.diff(rows[:, 0]) > self.max_gap_s)[0]
            if len(gaps):
                rows = rows[gaps[-1] + 1:]
        if len(rows):
            self.last_t = float(rows[-1, 0])
        return rows, restart


class _RowVelocityCheck:
    """Decides per row whether the reported velocity agrees with the recent positions: the
    slope of a line through the rows of the last ``window_s``. On a slow link (1 Hz), where
    those are fewer than four, the end slope of a robust quadratic through the newest
    ``MIN_FIT_ROWS`` (over their longer span a line's slope would be a turn's chord)."""

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._t: list[float] = []
        self._p: list[np.ndarray] = []

    def reset(self) -> None:
        self._t.clear()
        self._p.clear()

    def push(self, row: np.ndarray) -> np.ndarray | None:
        """The row's reported velocity if it is trustworthy, else None."""
        t = float(row[0])
        self._t.append(t)
        self._p.append(row[_POS].copy())
        while len(self._t) > MIN_FIT_ROWS and self._t[0] < t - self.window_s:
            self._t.pop(0)
            self._p.pop(0)
        v_rep = row[_VEL]
        if len(self._t) < 4 or not np.all(np.isfinite(v_rep)):
            return None
        times, pos = np.asarray(self._t), np.asarray(self._p)
        recent = times >= t - self.window_s
        if recent.sum() >= 4:
            v_fit = fitted_velocity(times[recent], pos[recent])[0]
        else:
            v_fit = tangent_velocity(times, pos)
        return v_rep.copy() if velocity_consistent(v_rep, v_fit) else None


# --------------------------------------------------------------------------- filters
class _Noise:
    """The measurement and start-up noise every filter here shares (position std ``pos_std_m``
    horizontally, ``alt_std_m`` vertically, reported velocity ``vel_std_m_s``)."""

    pos_std_m: float
    alt_std_m: float
    vel_std_m_s: float

    def measurement(self, dim_x: int, with_vel: bool, repaired: bool) -> tuple[np.ndarray, np.ndarray]:
        """``H`` and ``R`` for a position fix (and the reported velocity when it is used);
        a repaired (interpolated) row counts as four times less certain."""
        k = 4.0 if repaired else 1.0
        r_pos = [self.pos_std_m ** 2 * k] * 2 + [self.alt_std_m ** 2 * k]
        h = np.zeros((6 if with_vel else 3, dim_x))
        h[0:3, 0:3] = np.eye(3)
        if with_vel:
            h[3:6, 3:6] = np.eye(3)
            return h, np.diag(r_pos + [self.vel_std_m_s ** 2] * 3)
        return h, np.diag(r_pos)

    def initial(self, dim_x: int, row: np.ndarray, v: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """State and covariance of a filter started on ``row`` (velocity ``v`` if known)."""
        x = np.zeros(dim_x)
        x[0:3] = row[_POS]
        p = np.zeros((dim_x, dim_x))
        p[0:3, 0:3] = np.diag([self.pos_std_m ** 2] * 2 + [self.alt_std_m ** 2])
        p[3:6, 3:6] = np.eye(3) * (self.vel_std_m_s ** 2 * 4 if v is not None else 25.0)
        if v is not None:
            x[3:6] = v
        if dim_x == 9:
            p[6:9, 6:9] = np.eye(3) * 4.0
        return x, p


class _Gate:
    """The glitch gate both kinds of filter share. A fix whose position lies beyond
    ``GATE_NIS`` of the prediction is refused; when refusals in a row span more than
    ``max_coast_s`` the filter restarts on the newest (a jump or a manoeuvre the model
    cannot follow: coasting longer only drifts further). The reported velocity is not gated
    (``_RowVelocityCheck`` has checked it against the positions): gated, it refused every
    update of a turn on a 1 Hz link, where a second's turn moves the velocity far beyond the
    process noise. The first ``SETTLE_UPDATES`` after a start are taken ungated."""

    def __init__(self, max_coast_s: float):
        self.max_coast_s = max_coast_s
        self.refused_total = 0
        self.start()

    def start(self) -> None:
        self.settling = SETTLE_UPDATES
        self.refused_since = math.nan

    def verdict(self, t: float, z: np.ndarray, h: np.ndarray, r: np.ndarray,
                x: np.ndarray, p: np.ndarray) -> str:
        """``"take"``, ``"refuse"`` or ``"restart"`` for the fix ``z`` at ``t``."""
        if self.settling:
            self.settling -= 1
            return "take"
        y = z[:3] - h[:3] @ x
        s = h[:3] @ p @ h[:3].T + r[:3, :3]
        if float(y @ np.linalg.solve(s, y)) <= GATE_NIS:
            self.refused_since = math.nan
            return "take"
        self.refused_total += 1
        if math.isnan(self.refused_since):
            self.refused_since = t
        return "restart" if t - self.refused_since > self.max_coast_s else "refuse"


class _KalmanBase(_Noise):
    """Shared machinery of the single-model filters: cursor, gating, restart."""

    name = "kalman"
    dim_x = 6

    def __init__(self, pos_std_m: float = 1.5, alt_std_m: float = 2.0, vel_std_m_s: float = 0.4,
                 q_h: float = 1.0, q_v: float = 0.3, max_gap_s: float = 3.0,
                 max_coast_s: float = 1.5, use_reported_velocity: bool = True):
        self.pos_std_m, self.alt_std_m, self.vel_std_m_s = pos_std_m, alt_std_m, vel_std_m_s
        self.q_h, self.q_v = q_h, q_v
        self.use_reported_velocity = use_reported_velocity
        self.cursor = TrackCursor(max_gap_s)
        self.vcheck = _RowVelocityCheck()
        self.gate = _Gate(max_coast_s)
        self.kf: KalmanFilter | None = None
        self.t_filter = -math.inf

    # model hooks
    def transition(self, dt: float) -> np.ndarray:
        return cv_transition(dt)

    def noise(self, dt: float) -> np.ndarray:
        return cv_noise(dt, self.q_h, self.q_v)

    def _start(self, row: np.ndarray, v: np.ndarray | None) -> None:
        kf = KalmanFilter(dim_x=self.dim_x, dim_z=3)
        kf.x, kf.P = self.initial(self.dim_x, row, v)
        self.kf = kf
        self.t_filter = float(row[0])
        self.gate.start()

    def _step(self, row: np.ndarray) -> None:
        v = self.vcheck.push(row) if self.use_reported_velocity else None
        if self.kf is None:
            self._start(row, v)
            return
        dt = float(row[0]) - self.t_filter
        if dt > 0:
            self.kf.predict(F=self.transition(dt), Q=self.noise(dt))
            self.t_filter = float(row[0])
        z = row[_POS] if v is None else np.concatenate([row[_POS], v])
        h, r = self.measurement(self.dim_x, v is not None, bool(row[_REPAIRED] == 1.0))
        verdict = self.gate.verdict(float(row[0]), z, h, r, self.kf.x, self.kf.P)
        if verdict != "take":
            if verdict == "restart":
                self._start(row, v)
            return
        self.kf.dim_z = len(z)
        self.kf.update(z, R=r, H=h)

    def _consume(self, track: Track) -> None:
        rows, restart = self.cursor.new_rows(track)
        if restart:
            self.kf = None
            self.vcheck.reset()
        for row in rows:
            self._step(row)

    def _horizon_state(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        return propagate(self.kf.x, self.kf.P, self.transition(h), self.noise(h))

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        self._consume(track)
        hs = np.asarray(horizons_s, dtype=float)
        centres = np.empty((len(hs), 3))
        sigma = np.empty(len(hs))
        if self.kf is None:  # empty track: nothing to say but "here"
            centres[:] = 0.0
            sigma[:] = 10.0
            return PredictedPath(hs, centres, sigma)
        lag = track.t[-1] - self.t_filter  # normally 0
        for i, h in enumerate(hs):
            x, p = self._horizon_state(h + lag)
            centres[i] = x[0:3]
            sigma[i] = radial_sigma(p[0:3, 0:3])
        return PredictedPath(hs, centres, sigma)


class KalmanCVPredictor(_KalmanBase):
    """Kalman filter with a constant-velocity model (state p, v; filterpy)."""

    name = "kf_cv"
    dim_x = 6


class KalmanCAPredictor(_KalmanBase):
    """Kalman filter with a constant-acceleration model (state p, v, a; filterpy).

    Acceleration extrapolated over 10 s runs away, so the prediction lets it decay with
    ``acc_horizon_s`` (the filter itself keeps the pure CA model)."""

    name = "kf_ca"
    dim_x = 9

    def __init__(self, q_h: float = 0.5, q_v: float = 0.2, acc_horizon_s: float = 2.0, **kw):
        super().__init__(q_h=q_h, q_v=q_v, **kw)
        self.acc_horizon_s = acc_horizon_s

    def transition(self, dt: float) -> np.ndarray:
        return ca_transition(dt)

    def noise(self, dt: float) -> np.ndarray:
        return ca_noise(dt, self.q_h, self.q_v)

    def _horizon_state(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        # Exponentially fading acceleration: effective ∫∫ a e^{-u/T} = a·T·(h - T(1 - e^{-h/T})).
        tau = self.acc_horizon_s
        f = ca_transition(h)
        fade = tau * (h - tau * (1.0 - math.exp(-h / tau)))
        f[0:3, 6:9] = fade * np.eye(3)
        f[3:6, 6:9] = tau * (1.0 - math.exp(-h / tau)) * np.eye(3)
        q = np.zeros((9, 9))
        q[0:6, 0:6] = cv_noise(h, self.q_h, self.q_v)
        return propagate(self.kf.x, self.kf.P, f, q)


# -------------------------------------------------------------------- coordinated turn
def robust_quadratic_fit(t: np.ndarray, pos: np.ndarray, min_threshold_m: float = 3.0,
                         passes: int = 2) -> tuple[np.ndarray, np.ndarray, float]:
    """Quadratic least squares of positions on time (t relative to the newest row).

    Points whose residual exceeds ``max(min_threshold_m, median + 3·1.4826·MAD)`` are
    dropped and the fit repeated (GPS glitch rejection). Returns coefficients (3, 3)
    [c0, c1, c2] per axis (``p(τ) = c0 + c1 τ + c2 τ²``), the kept mask and the RMS radial
    residual.
    """
    return robust_poly_fit(t, pos, 2, min_threshold_m, passes)


class CoordinatedTurnPredictor:
    """Fitted-turn-rate extrapolation (stateless, glitch rejecting).

    Over the last ``window_s``: a robust quadratic fit of the positions gives the smoothed
    position ``p0``, velocity ``v`` and acceleration ``a`` at the newest row; the reported
    velocity replaces ``v`` when it agrees with the positions. The turn rate is
    ``ω = (v_e a_n − v_n a_e) / |v_h|²`` (0 below ``min_speed_m_s``), clipped to
    ``max_turn_rate_deg_s``; the prediction is the arc ``p0 + ∫ R(ωu) v_h du`` with a
    constant vertical speed.
    """

    name = "coordinated_turn"

    def __init__(self, window_s: float = 3.0, min_speed_m_s: float = COURSE_MIN_SPEED_M_S,
                 max_turn_rate_deg_s: float = MAX_TURN_RATE_DEG_S, use_reported_velocity: bool = True):
        self.window_s = window_s
        self.min_speed_m_s = min_speed_m_s
        self.max_turn_rate = math.radians(max_turn_rate_deg_s)
        self.use_reported_velocity = use_reported_velocity

    def estimate(self, track: Track) -> tuple[np.ndarray, np.ndarray, float, float]:
        """Smoothed position, velocity, turn rate (rad/s) and fit residual (m)."""
        rows = track.tail(self.window_s)
        if len(rows) < 2:
            # Too few rows to fit: hold still.
            p = rows[-1, 1:4].copy() if len(rows) else np.zeros(3)
            return p, np.zeros(3), 0.0, 2.0
        if len(rows) < 5:
            v, resid = fitted_velocity(rows[:, 0], rows[:, 1:4])
            return rows[-1, 1:4].copy(), v, 0.0, max(resid, 1.0)
        tc = rows[:, 0] - rows[-1, 0]
        coef, keep, resid = robust_quadratic_fit(tc, rows[:, 1:4])
        p0, v, acc = coef[:, 0], coef[:, 1], 2.0 * coef[:, 2]
        if self.use_reported_velocity:
            v_rep = rows[-1, 4:7]
            if velocity_consistent(v_rep, v):
                v = v_rep.copy()
        speed2 = float(v[0] ** 2 + v[1] ** 2)
        omega = 0.0
        if speed2 > self.min_speed_m_s ** 2:
            omega = float(np.clip((v[0] * acc[1] - v[1] * acc[0]) / speed2,
                                  -self.max_turn_rate, self.max_turn_rate))
        return p0, v, omega, resid

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        hs = np.asarray(horizons_s, dtype=float)
        p0, v, omega, resid = self.estimate(track)
        centres = np.empty((len(hs), 3))
        centres[:, 0:2] = p0[0:2] + arc_displacements(v[0:2], omega, hs)
        centres[:, 2] = p0[2] + v[2] * hs
        speed = float(np.linalg.norm(v))
        sigma = np.sqrt(resid ** 2 + (0.3 * hs) ** 2 + (0.05 * speed * hs) ** 2
                        + (0.02 * speed * hs * hs) ** 2)
        return PredictedPath(hs, centres, sigma)


# ------------------------------------------------------------------------------- IMM
class IMMPredictor(_Noise):
    """filterpy ``IMMEstimator`` over CV, CA and coordinated turns at ±``turn_rate_deg_s``.

    All four models share the (p, v, a) state; the horizon prediction propagates each
    model's estimate with its own transition and mixes them with the mode probabilities
    (the spread includes the spread between the models)."""

    name = "imm"

    def __init__(self, turn_rate_deg_s: float = 12.0, stay_probability: float = 0.95,
                 pos_std_m: float = 1.5, alt_std_m: float = 2.0, vel_std_m_s: float = 0.4,
                 q_cv: float = 0.5, q_ca: float = 0.5, q_ct: float = 0.5, max_gap_s: float = 3.0,
                 max_coast_s: float = 1.5, use_reported_velocity: bool = True):
        self.omega = math.radians(turn_rate_deg_s)
        self.stay = stay_probability
        self.pos_std_m, self.alt_std_m, self.vel_std_m_s = pos_std_m, alt_std_m, vel_std_m_s
        self.q = (q_cv, q_ca, q_ct, q_ct)
        self.use_reported_velocity = use_reported_velocity
        self.cursor = TrackCursor(max_gap_s)
        self.vcheck = _RowVelocityCheck()
        self.gate = _Gate(max_coast_s)
        self.imm: IMMEstimator | None = None
        self.t_filter = -math.inf

    def transitions(self, dt: float) -> list[np.ndarray]:
        return [cv9_transition(dt), ca_transition(dt),
                ct9_transition(dt, self.omega), ct9_transition(dt, -self.omega)]

    def noises(self, dt: float) -> list[np.ndarray]:
        out = []
        for k, q in enumerate(self.q):
            if k == 1:
                out.append(ca_noise(dt, q, 0.3 * q))
            else:
                n = np.zeros((9, 9))
                n[0:6, 0:6] = cv_noise(dt, q, 0.3 * q)
                n[6:9, 6:9] = np.eye(3) * 0.01 * dt
                out.append(n)
        return out

    def _start(self, row: np.ndarray, v: np.ndarray | None) -> None:
        x, p = self.initial(9, row, v)
        filters = []
        for _ in range(4):
            kf = KalmanFilter(dim_x=9, dim_z=3)
            kf.x, kf.P = x.copy(), p.copy()
            filters.append(kf)
        switch = (1.0 - self.stay) / 3.0
        m = np.full((4, 4), switch) + np.eye(4) * (self.stay - switch)
        self.imm = IMMEstimator(filters, np.array([0.4, 0.2, 0.2, 0.2]), m)
        self.t_filter = float(row[0])
        self.gate.start()

    def _step(self, row: np.ndarray) -> None:
        v = self.vcheck.push(row) if self.use_reported_velocity else None
        if self.imm is None:
            self._start(row, v)
            return
        dt = float(row[0]) - self.t_filter
        if dt > 0:
            for kf, f, q in zip(self.imm.filters, self.transitions(dt), self.noises(dt)):
                kf.F, kf.Q = f, q
            self.imm.predict()
            self.t_filter = float(row[0])
        z = row[_POS] if v is None else np.concatenate([row[_POS], v])
        h, r = self.measurement(9, v is not None, bool(row[_REPAIRED] == 1.0))
        verdict = self.gate.verdict(float(row[0]), z, h, r, self.imm.x, self.imm.P)
        if verdict != "take":
            if verdict == "restart":
                self._start(row, v)
            return
        for kf in self.imm.filters:
            kf.H, kf.R, kf.dim_z = h, r, len(z)
        self.imm.update(z)
        if not np.all(np.isfinite(self.imm.mu)) or not np.all(np.isfinite(self.imm.x)):
            self._start(row, v)

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        rows, restart = self.cursor.new_rows(track)
        if restart:
            self.imm = None
            self.vcheck.reset()
        for row in rows:
            self._step(row)
        hs = np.asarray(horizons_s, dtype=float)
        centres = np.zeros((len(hs), 3))
        sigma = np.full(len(hs), 10.0)
        if self.imm is None:
            return PredictedPath(hs, centres, sigma)
        mu = self.imm.mu @ self.imm.M  # mode probabilities one step on
        lag = track.t[-1] - self.t_filter
        for i, h in enumerate(hs):
            xs, ps = [], []
            for kf, f, q in zip(self.imm.filters, self.transitions(h + lag), self.noises(h + lag)):
                x, p = propagate(kf.x, kf.P, f, q)
                xs.append(x[0:3])
                ps.append(p[0:3, 0:3])
            xs_a = np.asarray(xs)
            mean = mu @ xs_a
            spread = sum(m * (pk + np.outer(xk - mean, xk - mean)) for m, xk, pk in zip(mu, xs_a, ps))
            centres[i] = mean
            sigma[i] = radial_sigma(spread)
        return PredictedPath(hs, centres, sigma)
