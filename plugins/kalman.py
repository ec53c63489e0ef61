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
rejected (GPS glitch); after ``max_rejections`` in a row the filter restarts on the
measurement. Every prediction at t uses rows up to t only.

Pure numeric core first (transition and noise matrices, arc displacement), then the
classes, like filterpy itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import IMMEstimator, KalmanFilter

from monitor.features import G_M_S2
from monitor.protocols import PredictedPath
from monitor.track import COL, Track

_VEL = slice(COL["ve_m_s"], COL["vu_m_s"] + 1)
_POS = slice(COL["e_m"], COL["u_m"] + 1)
_REPAIRED = COL["repaired"]

#: The "recent" turn rate of ``Kinematics`` is fitted over this many newest seconds.
RECENT_OMEGA_S = 1.0

#: Margin for comparing UNIX times (float64 resolves ~2e-7 s at 1.7e9 s).
TIME_EPS_S = 1e-5

#: chi-square 99.9 % gates for 3 and 6 measured components.
GATE_NIS = {3: 16.27, 6: 22.46}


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


def arc_matrix(omega: float, tau: float) -> np.ndarray:
    """(2, 2) ``∫₀^τ R(ω u) du``: the E–N displacement of a velocity turning at ω for τ s."""
    x = omega * tau
    if abs(x) < 1e-4:
        a, b = tau * (1.0 - x * x / 6.0), tau * x / 2.0
    else:
        a, b = math.sin(x) / omega, (1.0 - math.cos(x)) / omega
    return np.array([[a, -b], [b, a]])


def unwrap(p: np.ndarray) -> np.ndarray:
    """``np.unwrap`` (period 2π) of a 1-D array: the same arithmetic without its generality,
    which costs more than the work on the few dozen angles of a window."""
    if len(p) < 2:
        return np.array(p, dtype=float)
    dd = np.diff(p)
    ddmod = np.mod(dd + math.pi, 2.0 * math.pi) - math.pi
    ddmod[(ddmod == -math.pi) & (dd > 0)] = math.pi
    corr = ddmod - dd
    corr[np.abs(dd) < math.pi] = 0.0
    out = np.array(p, dtype=float)
    out[1:] += np.cumsum(corr)
    return out


#: Largest turn rate (°/s) the course fits report.
MAX_TURN_RATE_DEG_S = 40.0


def arcs(v_h: np.ndarray, omegas: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """(K, H, 2) E–N displacements after ``taus`` of horizontal velocity ``v_h`` turning at
    each of the rates ω_k (ω = 0: straight on)."""
    omegas = np.asarray(omegas, dtype=float)[:, None]
    x = omegas * taus[None, :]
    small = np.abs(x) < 1e-4
    safe = np.where(small, 1.0, omegas)
    a = np.where(small, taus * (1.0 - x * x / 6.0), np.sin(x) / safe)
    b = np.where(small, taus * x / 2.0, (1.0 - np.cos(x)) / safe)
    return np.stack([a * v_h[0] - b * v_h[1], b * v_h[0] + a * v_h[1]], axis=-1)


def arc_displacements(v_h: np.ndarray, omega: float, taus: np.ndarray) -> np.ndarray:
    """(H, 2) E–N displacements after ``taus`` of horizontal velocity ``v_h`` turning at ω."""
    return arcs(v_h, np.array([omega]), taus)[0]


def _arc_columns(tau: np.ndarray, w: float) -> tuple[np.ndarray, np.ndarray]:
    """``∫₀^τ R(wu) du = [[a, −b], [b, a]]``: the columns a, b (series near w = 0)."""
    wt = w * tau
    if abs(w) < 1e-3:
        return tau * (1.0 - wt * wt / 6.0), tau * wt / 2.0
    return np.sin(wt) / w, (1.0 - np.cos(wt)) / w


def arc_fit(tc: np.ndarray, pos_h: np.ndarray, omega: float, iterations: int = 3,
            max_turn_rate: float = math.radians(MAX_TURN_RATE_DEG_S),
            ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Least-squares constant-turn arc through (N, 2) E–N positions at times ``tc`` (≤ 0,
    newest last): ``p(τ) = p₀ + ∫₀^τ R(ωu) du · v₀``, solved for the newest position p₀,
    velocity v₀ and turn rate ω by Gauss–Newton from ``omega``. Returns (p₀, v₀, ω, RMS).

    Its velocity is steadier than a quadratic's end slope (one parameter fewer per axis
    pair) and, unlike a line's, does not lag in a steady turn."""
    tau = np.asarray(tc, dtype=float)
    e, n = pos_h[:, 0], pos_h[:, 1]
    w = float(omega)
    a, b = _arc_columns(tau, w)
    # The linear problem at the given ω: p₀ and v₀ from the 4×4 normal equations.
    jac = np.zeros((2, len(tau), 5))
    jac[0, :, 0] = 1.0
    jac[1, :, 1] = 1.0
    y = np.concatenate([e, n])
    x = np.zeros(5)
    for it in range(iterations + 1):
        jac[0, :, 2], jac[0, :, 3] = a, -b
        jac[1, :, 2], jac[1, :, 3] = b, a
        if it == 0:
            j4 = jac[:, :, :4].reshape(-1, 4)
            x[:4] = np.linalg.solve(j4.T @ j4 + 1e-9 * np.eye(4), j4.T @ y)
            x[4] = w
            continue
        wt = w * tau
        if abs(w) < 1e-3:
            da, db = -w * tau ** 3 / 3.0, tau * tau / 2.0 - w * w * tau ** 4 / 8.0
        else:
            da, db = (tau * np.cos(wt) - a) / w, (tau * np.sin(wt) - b) / w
        jac[0, :, 4] = da * x[2] - db * x[3]
        jac[1, :, 4] = db * x[2] + da * x[3]
        j5 = jac.reshape(-1, 5)
        r = y - j5[:, :4] @ x[:4]
        step = np.linalg.solve(j5.T @ j5 + 1e-9 * np.eye(5), j5.T @ r)
        x += step
        w = x[4] = float(np.clip(x[4], -max_turn_rate, max_turn_rate))
        a, b = _arc_columns(tau, w)
        if abs(step[4]) < 1e-5:
            break
    fe = x[0] + a * x[2] - b * x[3] - e
    fn = x[1] + b * x[2] + a * x[3] - n
    return x[0:2].copy(), x[2:4].copy(), w, float(np.sqrt(np.mean(fe * fe + fn * fn)))


#: Span (s) of body rates averaged for the turn rate of now.
BODY_RATE_S = 0.35
_ROLL, _PITCH = COL["roll_rad"], COL["pitch_rad"]
_GYRO_X, _GYRO_Y, _GYRO_Z = COL["gyro_x_rad_s"], COL["gyro_y_rad_s"], COL["gyro_z_rad_s"]


def body_turn_rate(rows: np.ndarray, tc: np.ndarray, omega: float, speed_m_s: float = 0.0
                   ) -> tuple[float, float] | None:
    """Turn rate now (rad/s, counter-clockwise) and its rate of change (rad/s²) from the
    body rates and attitude of the newest ``BODY_RATE_S`` (at least the newest row).

    The turn rate is the Euler yaw rate ``ψ̇ = (q sin φ + r cos φ)/cos θ``, negated (ψ is
    clockwise). It has none of the lag of a rate fitted to the course. Its rate of change
    comes from the roll rate ``φ̇ = p + (q sin φ + r cos φ) tan θ`` through the banked turn
    ``ω = −g tan φ / v``: ``ω̇ = −g φ̇ / (v cos² φ)``, which sees a turn start or roll out
    while the yaw rate has barely moved (0 without a roll gyro or below 3 m/s).

    The heading is not the course: it only stands for it when, over the window, the
    heading turned like the course (``omega``) did, as when the vehicle faces where it
    flies (a fixed-wing, a multicopter whose yaw follows its course). Otherwise — a
    camera drone yawing on its own, no IMU — None."""
    att = rows[:, [_ROLL, _PITCH, _GYRO_Y, _GYRO_Z]]
    ok = np.isfinite(att).all(axis=1) & (np.abs(att[:, 1]) < 1.2)
    if ok.sum() < 3:
        return None
    phi, th, q, r = att[ok].T
    yaw_rate = -(q * np.sin(phi) + r * np.cos(phi)) / np.cos(th)
    if abs(float(np.mean(yaw_rate)) - omega) > max(math.radians(6.0), 0.5 * abs(omega)):
        return None
    t_ok = tc[ok]
    newest = t_ok >= min(-BODY_RATE_S, float(t_ok[-1]))  # at a low rate, the newest row alone
    omega_dot = 0.0
    p = rows[ok, _GYRO_X][newest]
    if speed_m_s > 3.0 and np.isfinite(p).all():
        ph, tn = phi[newest], th[newest]
        roll_rate = p + (q[newest] * np.sin(ph) + r[newest] * np.cos(ph)) * np.tan(tn)
        omega_dot = float(np.mean(-G_M_S2 * roll_rate / np.cos(ph) ** 2)) / speed_m_s
    return float(np.mean(yaw_rate[newest])), omega_dot


def fitted_velocity(t: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, float]:
    """Slope of a least-squares line through positions and the RMS residual (m)."""
    if len(t) < 3:
        return np.zeros(3), 1.0
    tc = t - t.mean()
    sxx = float(tc @ tc)
    if not sxx > 0:
        return np.zeros(3), 1.0
    mean = pos.mean(axis=0)
    slope = tc @ (pos - mean) / sxx
    r = pos - mean - np.outer(tc, slope)
    return slope, float(np.sqrt(np.sum(r * r) / len(t)))


def velocity_consistent(v_rep: np.ndarray, v_fit: np.ndarray, tolerance_m_s: float = 2.0) -> bool:
    """Whether a reported velocity agrees with the positions (same rule as the CV baseline)."""
    return bool(np.all(np.isfinite(v_rep))
                and np.linalg.norm(v_rep - v_fit) <= tolerance_m_s + 0.25 * np.linalg.norm(v_fit))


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
    """Decides per row whether the reported velocity agrees with the recent positions."""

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
        while self._t and self._t[0] < t - self.window_s:
            self._t.pop(0)
            self._p.pop(0)
        v_rep = row[_VEL]
        if len(self._t) < 4 or not np.all(np.isfinite(v_rep)):
            return None
        v_fit, _ = fitted_velocity(np.asarray(self._t), np.asarray(self._p))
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


class _KalmanBase(_Noise):
    """Shared machinery of the single-model filters: cursor, gating, restart."""

    name = "kalman"
    dim_x = 6

    def __init__(self, pos_std_m: float = 1.5, alt_std_m: float = 2.0, vel_std_m_s: float = 0.4,
                 q_h: float = 1.0, q_v: float = 0.3, max_gap_s: float = 3.0,
                 max_rejections: int = 15, use_reported_velocity: bool = True):
        self.pos_std_m, self.alt_std_m, self.vel_std_m_s = pos_std_m, alt_std_m, vel_std_m_s
        self.q_h, self.q_v = q_h, q_v
        self.max_rejections = max_rejections
        self.use_reported_velocity = use_reported_velocity
        self.cursor = TrackCursor(max_gap_s)
        self.vcheck = _RowVelocityCheck()
        self.kf: KalmanFilter | None = None
        self.t_filter = -math.inf
        self.rejections = 0
        self.rejected_total = 0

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
        self.rejections = 0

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
        y = z - h @ self.kf.x
        s = h @ self.kf.P @ h.T + r
        nis = float(y @ np.linalg.solve(s, y))
        if nis > GATE_NIS[len(z)]:
            self.rejections += 1
            self.rejected_total += 1
            if self.rejections > self.max_rejections:
                self._start(row, v)
            return
        self.rejections = 0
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


@dataclass
class Kinematics:
    """What the learnt and state-aware predictors read off the newest seconds of a track.

    ``theta`` is the course angle ``atan2(v_n, v_e)`` (counter-clockwise from east, so a
    positive ``omega`` is a left turn), ``turned`` the heading change (rad, signed) of the
    current turning episode."""

    p0: np.ndarray  # (3,) smoothed newest position
    v: np.ndarray  # (3,) velocity
    acc: np.ndarray  # (3,) acceleration
    speed_h: float
    theta: float
    omega: float
    a_long: float
    omega_dot: float
    turned: float
    resid: float
    dt: float
    omega_se: float = 0.0  # standard error of omega (rad/s) from the heading fit's residuals
    omega_recent: float = 0.0  # turn rate over the newest RECENT_OMEGA_S only (responsive, noisier)
    omega_now: float = 0.0  # the body rates' turn rate of the newest BODY_RATE_S (else omega_recent)
    omega_dot_now: float = 0.0  # its rate of change from the roll rate (rad/s², 0 without body rates)


def local_slope_velocity(t: np.ndarray, pos: np.ndarray, half_window: int = 4) -> np.ndarray:
    """(N, 3) velocities: the slope of a least-squares line through the rows within
    ±``half_window`` of each row (fewer at the ends, so the newest uses only the past)."""
    n = len(t)
    idx = np.arange(n)
    lo = np.maximum(idx - half_window, 0)
    hi = np.minimum(idx + half_window + 1, n)
    tc = t - t[-1]

    def window_sum(values: np.ndarray) -> np.ndarray:
        c = np.concatenate([np.zeros((1,) + values.shape[1:]), np.cumsum(values, axis=0)])
        return c[hi] - c[lo]

    m = (hi - lo).astype(float)
    st, stt = window_sum(tc), window_sum(tc * tc)
    sx, stx = window_sum(pos), window_sum(tc[:, None] * pos)
    den = m * stt - st * st
    ok = den > 1e-12
    v = np.zeros((n, 3))
    v[ok] = (m[ok, None] * stx[ok] - st[ok, None] * sx[ok]) / den[ok, None]
    return v


def track_velocities(rows: np.ndarray, use_reported_velocity: bool = True) -> tuple[np.ndarray, bool]:
    """(N, 3) velocities of ``rows``: the reported ones when the newest agrees with the
    positions (rows without one take the position slope), else local position slopes.
    Also whether the reported velocity was used."""
    t, pos, vel = rows[:, 0], rows[:, 1:4], rows[:, 4:7]

    def slopes() -> np.ndarray:
        step = float(t[-1] - t[-2]) if len(t) > 1 else 0.1
        half = max(2, int(round(0.5 / max(step, 1e-3))))
        return local_slope_velocity(t, pos, half)

    if use_reported_velocity and len(rows) >= 3:
        v_fit, _ = fitted_velocity(t[-20:], pos[-20:])
        if velocity_consistent(vel[-1], v_fit):
            good = np.isfinite(vel).all(axis=1)
            if good.all():
                return vel, True
            return np.where(good[:, None], vel, slopes()), True
    return slopes(), False


def weighted_polyfit(x: np.ndarray, y: np.ndarray, w: np.ndarray, degree: int) -> np.ndarray:
    """Coefficients (lowest order first) of a weighted least-squares polynomial (normal
    equations: the degrees used here are 1 and 2 on a few dozen points)."""
    if degree == 1:
        sw = float(np.sum(w))
        mx, my = float(w @ x) / sw, float(w @ y) / sw
        dx = x - mx
        sxx = float(w @ (dx * dx))
        b = float(w @ (dx * (y - my))) / sxx if sxx > 0 else 0.0
        return np.array([my - b * mx, b])
    a = np.vander(x, degree + 1, increasing=True)
    aw = a * w[:, None]
    return np.linalg.solve(aw.T @ a + 1e-12 * np.eye(degree + 1), aw.T @ y)


#: Fewest rows the kinematics fits use: ``window_s`` stretches to hold them on a slow link.
MIN_FIT_ROWS = 6
#: Positions whose newest second moves this little from row to row beyond a smooth path
#: (RMS horizontal second difference, m) are precise (motion capture, RTK): GNSS positions
#: in the simulator's flights give 0.18 m and more, motion-capture tracks 0.08 m and less.
PRECISE_SECOND_DIFF_M = 0.12
#: ... judged on a 10 Hz grid only (ten rows in the newest second): on slower links too
#: few differences, and smoothed over longer steps, let GNSS noise pass for precise.
PRECISE_MIN_ROWS = 10
#: The position-only arc of precise positions spans only the newest this many seconds: it
#: need not average noise away, and a longer arc lags a change of speed or turn.
PRECISE_ARC_WINDOW_S = 0.6
#: Slowest ground speed (m/s) whose course the turn-rate fits and the arc use: below it GNSS
#: noise swamps the course; precise positions define it down to a slow indoor drone's.
COURSE_MIN_SPEED_M_S = 1.0
PRECISE_MIN_SPEED_M_S = 0.3


def precise_positions(rows: np.ndarray, tc: np.ndarray) -> bool:
    """Whether the track's newest second of positions is precise (``PRECISE_SECOND_DIFF_M``,
    ``PRECISE_MIN_ROWS``); never across a repaired (interpolated, hence smooth) row."""
    newest = rows[tc >= -1.0 - 1e-9]
    pos = newest[:, 1:3]
    if len(pos) < PRECISE_MIN_ROWS or np.any(newest[:, _REPAIRED] > 0):
        return False
    d2 = pos[2:] - 2.0 * pos[1:-1] + pos[:-2]
    return float(np.sqrt(np.mean(np.sum(d2 * d2, axis=1)))) < PRECISE_SECOND_DIFF_M


def estimate_kinematics(track: Track, window_s: float = 3.0, use_reported_velocity: bool = True,
                        turn_window_s: float = 60.0, max_turn_rate_deg_s: float = MAX_TURN_RATE_DEG_S,
                        with_rates: bool = True) -> Kinematics:
    """Position, velocity, course, turn rate and their rates over the last ``window_s``.

    Position: a robust (glitch rejecting) quadratic fit at the newest row. Velocity: the
    reported one when it agrees with the positions; else position, velocity and turn rate
    come from ``arc_fit`` through the kept positions (the newest ``PRECISE_ARC_WINDOW_S`` of
    them when they are ``precise_positions``, which also define the course down to
    ``PRECISE_MIN_SPEED_M_S`` instead of ``COURSE_MIN_SPEED_M_S``). Turn rate: the slope
    of a speed-weighted line through the course angles of the window's velocities
    (unbiased for a steady turn, unlike the curvature of a position quadratic); its
    rate ``omega_dot`` from the curvature of a quadratic through them (``with_rates``;
    otherwise 0, which saves a fit). ``a_long``: the slope of a line through the speeds.
    ``omega_now``, ``omega_dot_now``: ``body_turn_rate``, else ``omega_recent`` and 0.
    """
    rows = track.tail(window_s)
    if len(rows) < MIN_FIT_ROWS:  # a slow link (1 Hz): the window stretches to enough rows
        rows = track.data[-MIN_FIT_ROWS:]
    n = len(rows)
    dt = float(rows[-1, 0] - rows[0, 0]) / (n - 1) if n >= 2 else 0.1  # the mean grid step
    if n < 5:
        p = rows[-1, 1:4].copy() if n else np.zeros(3)
        v, resid = fitted_velocity(rows[:, 0], rows[:, 1:4]) if n >= 3 else (np.zeros(3), 2.0)
        sp = float(math.hypot(v[0], v[1]))
        return Kinematics(p, v, np.zeros(3), sp, math.atan2(v[1], v[0]), 0.0, 0.0, 0.0, 0.0,
                          max(resid, 1.0), dt)
    tc = rows[:, 0] - rows[-1, 0]
    coef, keep, resid = robust_poly_fit(tc, rows[:, 1:4], 2)
    p0, v, acc = coef[:, 0].copy(), coef[:, 1].copy(), 2.0 * coef[:, 2]
    vels, reported = track_velocities(rows, use_reported_velocity)
    if reported:
        v = vels[-1].copy()
    sp_series = np.hypot(vels[:, 0], vels[:, 1])
    sp = float(math.hypot(v[0], v[1]))
    precise = not reported and precise_positions(rows, tc)
    min_speed = PRECISE_MIN_SPEED_M_S if precise else COURSE_MIN_SPEED_M_S
    wmax = math.radians(max_turn_rate_deg_s)
    omega = omega_dot = a_long = omega_se = omega_recent = 0.0
    theta = math.atan2(v[1], v[0])
    use = keep & (sp_series > min_speed)
    if sp > min_speed and use.sum() >= 4:
        heading = unwrap(np.arctan2(vels[use, 1], vels[use, 0]))
        tu = tc[use]
        w = sp_series[use]
        # np.polynomial's polyfit weights the residuals by w (least squares of w·r), i.e.
        # w² here: keep that weighting.
        w2 = w * w
        hc = weighted_polyfit(tu, heading, w2, 1)
        omega = float(np.clip(hc[1], -wmax, wmax))
        r = heading - hc[0] - hc[1] * tu
        sxx = float(np.sum(w2 * (tu - np.sum(w2 * tu) / np.sum(w2)) ** 2))
        if len(tu) > 2 and sxx > 0:
            # Residual wobble (gusts, noise) as the slope's standard error; rows are
            # correlated at high rates, so count one independent sample per 0.5 s.
            n_eff = max(3.0, min(len(tu), (tu[-1] - tu[0]) / 0.5 + 1))
            omega_se = math.sqrt(float(np.sum(w2 * r * r)) / float(np.sum(w2)) / max(n_eff - 2, 1)
                                 * float(np.sum(w2)) / sxx)
        recent = tu >= -RECENT_OMEGA_S
        if recent.sum() >= 3:
            omega_recent = float(np.clip(weighted_polyfit(tu[recent], heading[recent], w2[recent], 1)[1],
                                         -wmax, wmax))
        else:
            omega_recent = omega
        if with_rates and use.sum() >= 12:
            hc2 = weighted_polyfit(tu, heading, w2, 2)
            omega_dot = float(np.clip(2.0 * hc2[2], -0.2, 0.2))
        a_long = float(weighted_polyfit(tu, sp_series[use], np.ones(len(tu)), 1)[1])
    if not reported and keep.sum() >= 5 and sp > min_speed:
        # No usable reported velocity: a turning arc through the positions (five parameters
        # where a quadratic has six, so a steadier end slope; a line's lags in a turn), over
        # the newest PRECISE_ARC_WINDOW_S only when the positions are precise.
        arc = keep
        if precise:
            short = keep & (tc >= -PRECISE_ARC_WINDOW_S - 1e-9)
            arc = short if short.sum() >= 5 else keep
        p0[0:2], v[0:2], omega, _ = arc_fit(tc[arc], rows[arc, 1:3], omega, max_turn_rate=wmax)
        sp = float(math.hypot(v[0], v[1]))
        theta = math.atan2(v[1], v[0])
    now = body_turn_rate(rows, tc, omega, sp)
    omega_now, omega_dot_now = now if now is not None else (omega_recent, 0.0)
    turned = turning_episode(track, omega, turn_window_s) if abs(omega) > math.radians(2.0) else 0.0
    return Kinematics(p0, v, acc, sp, theta, omega, a_long, omega_dot, turned, resid, dt, omega_se,
                      omega_recent, omega_now, omega_dot_now)


def turning_episode(track: Track, omega: float, window_s: float = 40.0,
                    min_rate_deg_s: float = 2.0, step_s: float = 1.0, baseline_s: float = 2.0) -> float:
    """Heading change (rad, signed) since the current turn in the sense of ``omega`` began.

    Headings from ``baseline_s`` position differences every ``step_s``; walking back from the newest,
    the episode ends where the heading rate falls below ``min_rate_deg_s`` or turns the
    other way."""
    rows = track.tail(window_s)
    if len(rows) < 4:
        return 0.0
    t = rows[:, 0]
    grid = np.arange(t[-1], t[0] + baseline_s, -step_s)[::-1]
    if len(grid) < 3:
        return 0.0
    e = np.interp(grid, t, rows[:, 1])
    nn = np.interp(grid, t, rows[:, 2])
    e0 = np.interp(grid - baseline_s, t, rows[:, 1])
    n0 = np.interp(grid - baseline_s, t, rows[:, 2])
    heading = unwrap(np.arctan2(nn - n0, e - e0))
    moving = np.hypot(e - e0, nn - n0) > 0.5
    rate = np.diff(heading) / step_s
    sign = 1.0 if omega > 0 else -1.0
    ok = (sign * rate > math.radians(min_rate_deg_s)) & moving[1:] & moving[:-1]
    k = len(ok)
    while k > 0 and ok[k - 1]:
        k -= 1
    # The newest difference lags the present by half the baseline: add that much turn.
    lag = omega * baseline_s / 2.0
    return float(heading[-1] - heading[k] + lag) if k < len(ok) else float(lag)


#: Least-squares solvers of recent designs, by (rows, degree, first time): the track is on a
#: uniform grid, so successive windows share one design and its solver.
_DESIGNS: dict[tuple[int, int, float], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _design(t: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """The Vandermonde matrix of ``t`` and the solver ``(AᵀA + εI)⁻¹Aᵀ`` (cached)."""
    key = (len(t), degree, round(float(t[0]), 3))
    hit = _DESIGNS.get(key)
    if hit is not None and float(np.max(np.abs(hit[0] - t))) <= 1e-6:
        return hit[1], hit[2]
    a = np.vander(t, degree + 1, increasing=True)
    solver = np.linalg.solve(a.T @ a + 1e-12 * np.eye(degree + 1), a.T)
    if len(_DESIGNS) > 256:
        _DESIGNS.clear()
    _DESIGNS[key] = (t.copy(), a, solver)
    return a, solver


def robust_poly_fit(t: np.ndarray, pos: np.ndarray, degree: int = 2, min_threshold_m: float = 3.0,
                    passes: int = 2) -> tuple[np.ndarray, np.ndarray, float]:
    """Polynomial least squares of positions on time with glitch rejection (see
    ``robust_quadratic_fit``); coefficients (3, degree + 1), lowest order first."""
    keep = np.ones(len(t), dtype=bool)
    a, solver = _design(t, degree)
    coef = np.zeros((degree + 1, 3))
    resid = 1.0
    eye = 1e-12 * np.eye(degree + 1)
    for _ in range(passes + 1):
        if keep.sum() < degree + 2:
            break
        if keep.all():
            coef = solver @ pos
        else:
            ak, pk = a[keep], pos[keep]
            coef = np.linalg.solve(ak.T @ ak + eye, ak.T @ pk)
        d = a @ coef - pos
        r = np.sqrt(np.einsum("ij,ij->i", d, d))
        rk = r[keep]
        resid = float(np.sqrt(np.mean(rk * rk)))
        if keep.all() and float(rk.max()) <= min_threshold_m:
            break  # the usual case: nothing near a glitch, no need for the medians
        med = float(np.median(rk))
        threshold = max(min_threshold_m, med + 3.0 * 1.4826 * float(np.median(np.abs(rk - med))))
        if rk.max() <= threshold and keep.all():
            break
        new_keep = r <= threshold
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return coef.T, keep, resid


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
                 max_rejections: int = 15, use_reported_velocity: bool = True):
        self.omega = math.radians(turn_rate_deg_s)
        self.stay = stay_probability
        self.pos_std_m, self.alt_std_m, self.vel_std_m_s = pos_std_m, alt_std_m, vel_std_m_s
        self.q = (q_cv, q_ca, q_ct, q_ct)
        self.max_rejections = max_rejections
        self.use_reported_velocity = use_reported_velocity
        self.cursor = TrackCursor(max_gap_s)
        self.vcheck = _RowVelocityCheck()
        self.imm: IMMEstimator | None = None
        self.t_filter = -math.inf
        self.rejections = 0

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
        self.rejections = 0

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
        y = z - h @ self.imm.x
        s = h @ self.imm.P @ h.T + r
        if float(y @ np.linalg.solve(s, y)) > GATE_NIS[len(z)]:
            self.rejections += 1
            if self.rejections > self.max_rejections:
                self._start(row, v)
            return
        self.rejections = 0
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
