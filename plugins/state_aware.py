"""State-aware prediction, the service's default predictor (the paper's claim, §IV–V).

In: the vehicle's ``Track`` and the recognised flight state. Out: a ``PredictedPath``
whose centres are a state- and horizon-dependent weighted combination of a few simple
motion models, and whose ``sigma_m`` is a spread fitted per state, turning phase and
horizon from the vehicle's speed, turn rates and fit residual.

The recognised state chooses the models' parameters and weights them:

* **Kinematics** come from ``plugins.kinematics.estimate_kinematics`` over a window that
  depends on the state (short where a manoeuvre may begin, long in an orbit where a
  steady turn rate is best averaged).
* Horizontal candidates: ``cv`` (straight on), ``ct`` (the current turn rate held: an
  arc), ``ct_fade`` (the turn rate fading with time constant ``fade_s``: a turn that
  will end), ``orbit`` (for an orbit in progress: a circle fitted to the positions of the
  current turning episode once it has turned more than ``orbit_min_turn_deg``, travelled
  at the ground speed the wind gives each course, fitted over the orbit so far, and only
  while the vehicle is on that circle now, ``ORBIT_MAX_OFFSET_M``; otherwise the same as
  ``ct``), and ``ct_rest`` / ``orbit_rest``: the same turn or orbit ended after the turn
  still expected to come given what has been turned so far
  (a fading turn rate whose integral is that angle; the orbit left along its tangent).
  The expected remaining turn is a table learnt from the total turns of the training
  flights' turn and circle manoeuvres (``remaining_table``); the recognised state picks
  the circle's table or the turn's; ``ct_recent``: the turn rate of the newest second
  of the course held; ``ct_now``: the turn rate of now held (``omega_now``: from the
  body rates where the heading turns with the course, which sees a turn begin or end
  before the course does, else the newest second's); ``ct_now_fade`` and
  ``ct_recent_fade``: those two fading within ``QUICK_FADE_S`` (a turn rolling out);
  ``ct_trend``: the turn rate of now heading for ``trend_omega`` (where the roll rate says
  it is going) with the time constant ``TREND_TAU_S``; ``cv_accel``: straight on, braking
  or speeding up at the rate the speeds' slope gives (``along_track_m``: a multicopter
  braking into a waypoint stops).
* Vertical candidates: ``vz`` (the current vertical speed held), ``vz_fade`` (fading
  with ``fade_s``), ``hold`` (level off now), ``vz_sure`` (the vertical speed shrunk by
  its size against ``VZ_NOISE_M_S``, ``vz³ / (vz² + s²)``: a vertical speed within the
  noise is not extrapolated, a real climb is).
* Centre at horizon h: ``Σ_m w_h[state, phase, h, m] c_m(h)`` and likewise vertically,
  with weights summing to one, fitted on training flights (``uavmon train predictors``:
  least mean distance, the metric of formula (26)) per recognised state, turning phase
  (``turning_phase``: straight, turning, a turn ending, a turn starting, told by the turn
  rate the body rates head for against the window's) and horizon (vertically per state
  and horizon only: the turning phase is horizontal), and shipped in
  ``monitor/models/predictors.npz``; without that file, ``DEFAULT_WEIGHTS``
  below (straight goes straight, turns end, orbits orbit).
* Spread: ``sigma(h)² = Σ_j b[state, phase, h, j] x_j`` over ``SIGMA_FEATURES`` (a
  constant, (speed·|ω|)², speed², the fit residual², (speed·|ω_now|)², (speed·|ω_trend −
  ω_now|)², a_long²), with
  non-negative coefficients fitted by least squares to the squared training errors of
  the same cell: a fast vehicle in a sharp turn, whose turn may end anywhere within the
  horizon, gets a wider spread than a slow one in the same state.

``state_aware=False`` uses the weights fitted on every state together (the "without
state recognition" variant measured by ``uavmon evaluate prediction``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from monitor.errors import ModelFileError
from monitor.jit import compiled
from monitor.messages import FLIGHT_STATES
from monitor.protocols import PredictedPath
from monitor.track import Track
from plugins.bpnet import DEFAULT_MODEL_PATH, load_predictor_models
from plugins.kalman import arcs
from plugins.kinematics import MAX_TURN_RATE_DEG_S, Kinematics, estimate_kinematics, track_velocities

H_MODELS = ("cv", "ct", "ct_fade", "orbit", "ct_rest", "orbit_rest", "ct_recent", "ct_now", "ct_now_fade",
            "ct_recent_fade", "ct_trend", "cv_accel")
V_MODELS = ("vz", "vz_fade", "hold", "vz_sure")
WEIGHT_KEYS = FLIGHT_STATES + ("any",)
#: Horizons the weight tables are given at; other horizons are interpolated.
WEIGHT_HORIZONS_S = tuple(round(0.5 * k, 1) for k in range(1, 21))

#: Within each state the weights differ between straight (|ω| below this) and turning.
TURNING_RATE_DEG_S = 3.0
#: Turned-so-far grid (deg) of the expected-remaining-turn tables.
REMAINING_GRID_DEG = np.arange(0.0, 1081.0, 10.0)


def _uniform_remaining(lo: float, hi: float) -> np.ndarray:
    x = REMAINING_GRID_DEG
    return np.maximum(np.where(x < lo, (lo + hi) / 2.0 - x, (hi - x) / 2.0), 10.0)


#: Untrained tables: turns of 30–180°, circles of 1–2.5 revolutions (the state definitions).
DEFAULT_REMAINING = {"turn": _uniform_remaining(30.0, 180.0), "circle": _uniform_remaining(360.0, 900.0)}

#: Kinematics window per state (s).
DEFAULT_WINDOWS_S = {"climb": 2.0, "level": 2.0, "circle": 4.0, "turn": 2.0, "descent": 2.0, "any": 2.5}


def _default_weights() -> tuple[np.ndarray, np.ndarray]:
    """Untrained weights (states + any, phases, H, models)."""
    n_s, n_h = len(WEIGHT_KEYS), len(WEIGHT_HORIZONS_S)
    wh = np.zeros((n_s, N_PHASES, n_h, len(H_MODELS)))
    wv = np.zeros((n_s, N_PHASES, n_h, len(V_MODELS)))
    for i, s in enumerate(WEIGHT_KEYS):
        turning = {"circle": "orbit_rest", "turn": "ct_rest", "any": "ct"}.get(s, "ct_fade")
        for ph, model in enumerate(("cv", turning, "ct_trend", "ct_trend")):
            wh[i, ph, :, H_MODELS.index(model)] = 1.0
        wv[i, :, :, V_MODELS.index("vz_fade" if s in ("climb", "descent", "any") else "vz")] = 1.0
    return wh, wv


PHASES = ("straight", "turning", "ending", "starting")
N_PHASES = len(PHASES)
#: A turn is ending when the turn rate it heads for (``trend_omega``) is less than this share
#: of the window's.
ENDING_RATIO = 0.4
#: A turn is starting when the turn rate it heads for exceeds this while the window's does not.
STARTING_RATE_DEG_S = 6.0
DEFAULT_WEIGHTS = _default_weights()
SIGMA_FEATURES = ("1", "(speed*omega)^2", "speed^2", "resid^2", "(speed*omega_now)^2",
                  "(speed*(omega_trend-omega_now))^2", "a_long^2")
#: Time constant (s) of the quickly fading turns ``ct_now_fade`` and ``ct_recent_fade``.
QUICK_FADE_S = 1.0
#: Vertical speed (m/s) below which ``vz_sure`` mostly holds the altitude: the noise of a
#: vertical speed fitted to GNSS heights over a short window.
VZ_NOISE_M_S = 0.5
#: Time constant (s) with which the turn rate of now goes where its rate of change points: a
#: bank's response to the autopilot (0.3–0.9 s in the simulator's airframes).
TREND_TAU_S = 0.8
#: How far (m) the newest position may lie off the circle fitted to the turning episode
#: for the orbit to be the one the vehicle flies. An episode that began with the capture of
#: an orbit (a tighter turn onto the circle, as a multicopter flying to a loiter point does)
#: fits a circle of the wrong centre and radius within ``max_resid_m``, and the orbit then
#: starts metres off the vehicle; on the training flights 98 % of the accepted fits pass.
ORBIT_MAX_OFFSET_M = 2.0
#: Longest time (s) ``cv_accel`` keeps speeding up at the measured rate.
ACCEL_HOLD_S = 2.0
#: Spread coefficients when no trained table is shipped: an RMS error growing with the
#: horizon, plus the fit residual.
DEFAULT_SIGMA_COEF = np.array([[(0.5 + 0.15 * h + 0.06 * h * h) ** 2, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
                               for h in WEIGHT_HORIZONS_S])


# ------------------------------------------------------------------------- pure core
# Compiled like ``plugins.kinematics`` (numba, cached): loops over a few horizons and
# sub-steps, where numpy calls on arrays that small cost more than the arithmetic.
@compiled
def along_track_m(taus, speed, a_long):
    """Distance flown after ``taus`` at ``speed`` changing at ``a_long``: braking ends in a
    stop, speeding up lasts at most ``ACCEL_HOLD_S``."""
    if a_long < 0.0:
        t = np.minimum(taus, speed / -a_long)
        return speed * t + 0.5 * a_long * t * t
    t = np.minimum(taus, ACCEL_HOLD_S)
    return speed * taus + a_long * t * (taus - 0.5 * t)


@compiled
def fit_circle(points):
    """Algebraic (Kåsa) least-squares circle through (N, 2) points: centre, radius, RMS
    (an infinite radius for collinear points).

    About the points' mean, ``u² + v² ≈ a u + b v + c`` has normal equations whose ``c``
    row decouples (Σu = Σv = 0): a 2×2 solve, ``c`` the mean of ``u² + v²``."""
    n = len(points)
    mx = my = 0.0
    for i in range(n):
        mx += points[i, 0]
        my += points[i, 1]
    mx /= n
    my /= n
    suu = suv = svv = sub = svb = sb = 0.0
    for i in range(n):
        u, v = points[i, 0] - mx, points[i, 1] - my
        b = u * u + v * v
        suu += u * u
        suv += u * v
        svv += v * v
        sub += u * b
        svb += v * b
        sb += b
    det = suu * svv - suv * suv
    if not det > 1e-12 * max(suu * svv, 1e-300):  # collinear (or one) point(s): no circle
        return np.array([mx, my]), math.inf, math.inf
    cx = 0.5 * (svv * sub - suv * svb) / det
    cy = 0.5 * (suu * svb - suv * sub) / det
    r = math.sqrt(max(sb / n + cx * cx + cy * cy, 0.0))
    ss = 0.0
    for i in range(n):
        d = math.hypot(points[i, 0] - mx - cx, points[i, 1] - my - cy) - r
        ss += d * d
    return np.array([cx + mx, cy + my]), r, math.sqrt(ss / n)


@compiled
def fade_integral(taus, fade_s):
    """``∫₀^τ e^{-u/T} du = T(1 - e^{-τ/T})``."""
    return fade_s * (1.0 - np.exp(-taus / fade_s))


@compiled
def fading_arcs(v_h, omegas, taus, fade_s, substeps=4, omega_end=None):
    """(K, H, 2) displacements of a horizontal velocity whose turn rate goes from ω_k to
    ω_end,k (default 0) as ω_end + (ω − ω_end) e^{-τ/T_k}.

    The course is θ(τ) = θ₀ + ω_end τ + (ω − ω_end) T (1 − e^{-τ/T}); positions are
    integrated by the midpoint rule on a grid ``substeps`` times finer than the horizons'
    spacing and interpolated linearly at the horizons."""
    speed = math.hypot(v_h[0], v_h[1])
    theta0 = math.atan2(v_h[1], v_h[0])
    t_max = taus[-1]
    n = max(8, int(math.ceil(t_max / 0.5)) * substeps)
    dt = t_max / n
    out = np.empty((len(fade_s), len(taus), 2))
    en = np.zeros((n + 1, 2))
    for k in range(len(fade_s)):
        w, fade = omegas[k], fade_s[k]
        w_end = 0.0 if omega_end is None else omega_end[k]
        e = nn = 0.0
        for j in range(n):
            mid = (j + 0.5) * dt
            theta = theta0 + w_end * mid + (w - w_end) * (fade * (1.0 - math.exp(-mid / fade)))
            e += speed * dt * math.cos(theta)
            nn += speed * dt * math.sin(theta)
            en[j + 1, 0], en[j + 1, 1] = e, nn
        for h in range(len(taus)):
            x = min(max(taus[h] / dt, 0.0), float(n))
            i = min(int(x), n - 1)
            f = x - i
            for c in range(2):
                out[k, h, c] = en[i, c] * (1.0 - f) + en[i + 1, c] * f
    return out


@compiled
def speed_by_course(speeds, courses):
    """Least-squares ``s(θ) = a + b cos θ + c sin θ`` of ground speed on course.

    In a steady wind a vehicle holding its airspeed flies fastest downwind: to first
    order in wind/airspeed the ground speed is the airspeed plus the wind component along
    the course, so (b, c) estimate the wind (east, north) and a the airspeed. Needs the
    courses to cover a good part of a revolution; returns (a, b, c)."""
    n = float(len(courses))
    sc = ss = scc = scs = sss = y0 = y1 = y2 = 0.0
    for i in range(len(courses)):
        co, si, sp = math.cos(courses[i]), math.sin(courses[i]), speeds[i]
        sc += co
        ss += si
        scc += co * co
        scs += co * si
        sss += si * si
        y0 += sp
        y1 += sp * co
        y2 += sp * si
    # The 3×3 normal equations by Cramer's rule.
    m00, m01, m02 = scc * sss - scs * scs, sc * sss - scs * ss, sc * scs - scc * ss
    det = n * m00 - sc * m01 + ss * m02
    if not abs(det) > 1e-12 * n ** 3:  # all on one course: no wind to see
        return np.array([y0 / max(n, 1.0), 0.0, 0.0])
    a = (y0 * m00 - sc * (y1 * sss - scs * y2) + ss * (y1 * scs - scc * y2)) / det
    b = (n * (y1 * sss - scs * y2) - y0 * m01 + ss * (sc * y2 - y1 * ss)) / det
    c = (n * (scc * y2 - y1 * scs) - sc * (sc * y2 - y1 * ss) + y0 * m02) / det
    return np.array([a, b, c])


@compiled
def _orbit(rows, p0_h, speed_h, omega, taus, span_s, max_resid_m, max_offset_m, step_s, exit_after_rad):
    """``orbit_path``'s arithmetic on the episode's rows: (found, orbit, leave)."""
    empty = np.zeros((0, 2))
    centre, radius, resid = fit_circle(rows[:, 1:3])
    if not (5.0 < radius < 400.0) or resid > max_resid_m:
        return False, empty, empty
    if abs(math.hypot(p0_h[0] - centre[0], p0_h[1] - centre[1]) - radius) > max_offset_m:
        return False, empty, empty
    sense = 1.0 if omega > 0 else -1.0
    phi = math.atan2(p0_h[1] - centre[1], p0_h[0] - centre[0])
    # Speed along the orbit: a + b cos θ + c sin θ, from the episode's velocities.
    vel, _ = track_velocities(rows, True)
    sp = np.hypot(vel[:, 0], vel[:, 1])
    ok = sp > 1.0
    a, b, c = speed_h, 0.0, 0.0
    if ok.sum() >= 12 and span_s * abs(omega) > math.pi:
        coef = speed_by_course(sp[ok], np.arctan2(vel[ok, 1], vel[ok, 0]))
        if math.hypot(coef[1], coef[2]) < 0.8 * coef[0]:
            a, b, c = coef[0], coef[1], coef[2]
    theta_now = phi + sense * math.pi / 2.0
    a += speed_h - (a + b * math.cos(theta_now) + c * math.sin(theta_now))  # anchor to now
    t_max = taus[-1]
    n = max(1, int(math.ceil(t_max / step_s)))
    h = t_max / n
    phis = np.empty(n + 1)
    phis[0] = phi
    for j in range(n):  # midpoint rule on dφ/dτ = sense · s(θ) / R
        th = phi + sense * math.pi / 2.0
        s1 = max(a + b * math.cos(th) + c * math.sin(th), 0.0)
        mid = phi + 0.5 * h * sense * s1 / radius
        th = mid + sense * math.pi / 2.0
        s2 = max(a + b * math.cos(th) + c * math.sin(th), 0.0)
        phi += h * sense * s2 / radius
        phis[j + 1] = phi
    grid = np.arange(n + 1) * h
    phi_h = np.interp(taus, grid, phis)
    orbit = np.empty((len(taus), 2))
    orbit[:, 0] = centre[0] + radius * np.cos(phi_h)
    orbit[:, 1] = centre[1] + radius * np.sin(phi_h)
    leave = orbit.copy()
    turned_ahead = np.abs(phis - phis[0])
    if turned_ahead[-1] > exit_after_rad:
        t_exit = np.interp(exit_after_rad, turned_ahead, grid)
        phi_e = phis[0] + sense * exit_after_rad
        th_e = phi_e + sense * math.pi / 2.0
        s_e = max(a + b * math.cos(th_e) + c * math.sin(th_e), 0.0)
        for i in range(len(taus)):
            if taus[i] > t_exit:
                leave[i, 0] = centre[0] + radius * math.cos(phi_e) + (taus[i] - t_exit) * s_e * math.cos(th_e)
                leave[i, 1] = centre[1] + radius * math.sin(phi_e) + (taus[i] - t_exit) * s_e * math.sin(th_e)
    return True, orbit, leave


def orbit_path(track: Track, k: Kinematics, taus: np.ndarray, min_turn_rad: float,
               max_resid_m: float = 3.0, step_s: float = 0.25,
               exit_after_rad: float = math.inf, omega: float | None = None,
               max_offset_m: float = ORBIT_MAX_OFFSET_M) -> tuple[np.ndarray, np.ndarray] | None:
    """(H, 2) positions along a circle fitted to the current turning episode, or None.

    Used once the vehicle has turned more than ``min_turn_rad`` in one sense: the
    positions of the last ``min(|turned|, 2π)/|ω|`` seconds are fitted by a circle (the
    orbit's fixed ground centre and radius; refused when their RMS residual exceeds
    ``max_resid_m`` or the newest position lies more than ``max_offset_m`` off the circle),
    the ground speed is fitted as a function of the course (``speed_by_course``: the wind
    makes it vary around the orbit, and with it the angular rate), and the vehicle is moved
    along the circle at that speed, anchored to its current speed. Returns the orbit (H, 2)
    and the same orbit left along its tangent (straight, at the speed of the exit point)
    after ``exit_after_rad`` more turn.
    ``omega`` overrides ``k.omega`` (the shrunk rate of ``effective_omega``).
    """
    omega = k.omega if omega is None else omega
    if abs(k.turned) < min_turn_rad or abs(omega) < math.radians(2.0):
        return None
    span_s = min(abs(k.turned), 2.0 * math.pi) / abs(omega)
    rows = track.tail(min(span_s, 60.0))
    if len(rows) < 8:
        return None
    found, orbit, leave = _orbit(rows, k.p0[0:2], k.speed_h, omega, taus, span_s, max_resid_m, max_offset_m,
                                 step_s, exit_after_rad)
    return (orbit, leave) if found else None


def effective_omega(k: Kinematics) -> float:
    """The turn rate shrunk towards zero when it is not clearly above its own uncertainty,
    ``ω·ω²/(ω² + (2·se)²)``: gust wobble in straight flight is not a turn."""
    return k.omega * k.omega ** 2 / (k.omega ** 2 + (2.0 * k.omega_se) ** 2 + 1e-12)


def trend_omega(k: Kinematics) -> float:
    """The turn rate the vehicle is heading for: the turn rate of now plus its rate of change
    (from the roll rate) over ``TREND_TAU_S``, within the course fits' limit
    (``MAX_TURN_RATE_DEG_S``)."""
    w_max = math.radians(MAX_TURN_RATE_DEG_S)
    return min(max(k.omega_now + TREND_TAU_S * k.omega_dot_now, -w_max), w_max)


def turning_phase(k: Kinematics) -> int:
    """Index in ``PHASES``: turning when the window's turn rate, shrunk by its uncertainty
    (``effective_omega``), reaches ``TURNING_RATE_DEG_S`` (the level definition); of a
    turn, *ending* when the turn rate it heads for (``trend_omega``) is less than
    ``ENDING_RATIO`` of that (or the other way); of straight flight, *starting* when it is faster
    than ``STARTING_RATE_DEG_S``. The classifier lags both changes by a window."""
    w, wr = effective_omega(k), trend_omega(k)
    if abs(w) >= math.radians(TURNING_RATE_DEG_S):
        return 2 if (wr * w <= 0.0 or abs(wr) < ENDING_RATIO * abs(w)) else 1
    return 3 if abs(wr) >= math.radians(STARTING_RATE_DEG_S) else 0


def sigma_features(k: Kinematics) -> np.ndarray:
    """The regressors of the spread model (``SIGMA_FEATURES``)."""
    v = k.speed_h
    return np.array([1.0, (v * effective_omega(k)) ** 2, v * v, k.resid ** 2, (v * k.omega_now) ** 2,
                     (v * (trend_omega(k) - k.omega_now)) ** 2, k.a_long ** 2])


def expected_remaining_deg(turned_deg: float, table: np.ndarray) -> float:
    """Expected turn still to come (deg) after ``turned_deg``, from a table on
    ``REMAINING_GRID_DEG`` (the mean of ``total − turned`` over manoeuvres longer than that)."""
    return float(np.interp(abs(turned_deg), REMAINING_GRID_DEG, table))


def remaining_table(totals_deg: np.ndarray, floor_deg: float = 10.0) -> np.ndarray:
    """``expected_remaining_deg``'s table from the total turns of training manoeuvres."""
    totals = np.abs(np.asarray(totals_deg, dtype=float))
    out = np.empty(len(REMAINING_GRID_DEG))
    for i, x in enumerate(REMAINING_GRID_DEG):
        longer = totals[totals > x]
        out[i] = max(float(np.mean(longer - x)), floor_deg) if len(longer) >= 5 else floor_deg
    return out


_NO_ORBIT = np.zeros((0, 2))


def candidates(track: Track, k: Kinematics, taus: np.ndarray, fade_s: float = 4.0,
               orbit_min_turn_deg: float = 200.0, state: str = "level",
               remaining: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal (M_h, H, 2) and vertical (M_v, H) candidate predictions (absolute ENU).

    ``remaining`` holds the expected-remaining-turn tables of turns and circles (learnt);
    the circle's is used in the circle state, the turn's otherwise."""
    rem = remaining or DEFAULT_REMAINING
    omega = effective_omega(k)
    to_come = math.radians(expected_remaining_deg(math.degrees(k.turned),
                                                  rem["circle" if state == "circle" else "turn"]))
    rest_s = min(max(to_come / abs(omega), 0.3), 60.0) if abs(omega) > 1e-3 else fade_s
    orbits = orbit_path(track, k, taus, math.radians(orbit_min_turn_deg), exit_after_rad=to_come, omega=omega)
    orbit, orbit_rest = orbits if orbits is not None else (_NO_ORBIT, _NO_ORBIT)
    return _candidate_paths(k.p0, k.v, k.speed_h, omega, k.omega_recent, k.omega_now, trend_omega(k),
                            k.a_long, taus, fade_s, rest_s, orbit, orbit_rest)



@compiled
def _candidate_paths(p0, v, speed_h, omega, omega_recent, omega_now, omega_trend, a_long, taus, fade_s,
                     rest_s, orbit, orbit_rest):
    """``candidates``' paths, in ``H_MODELS`` and ``V_MODELS`` order (an empty ``orbit``:
    none, the orbits are the turn and the ended turn)."""
    v_h, p = v[0:2], p0[0:2]
    const = arcs(v_h, np.array([0.0, omega, omega_recent, omega_now]), taus)  # cv, ct, ct_recent, ct_now
    fading = fading_arcs(v_h, np.array([omega, omega, omega_now, omega_recent, omega_now]), taus,
                         np.array([fade_s, rest_s, QUICK_FADE_S, QUICK_FADE_S, TREND_TAU_S]), 4,
                         np.array([0.0, 0.0, 0.0, 0.0, omega_trend]))
    n_h = len(taus)
    horiz = np.empty((len(H_MODELS), n_h, 2))
    heading = v_h / speed_h if speed_h > 0.1 else np.zeros(2)
    along = along_track_m(taus, speed_h, a_long)
    for h in range(n_h):
        for c in range(2):
            ct_rest = p[c] + (fading[1, h, c] if abs(omega) > 1e-3 else const[0, h, c])
            horiz[0, h, c] = p[c] + const[0, h, c]
            horiz[1, h, c] = p[c] + const[1, h, c]
            horiz[2, h, c] = p[c] + fading[0, h, c]
            horiz[3, h, c] = orbit[h, c] if len(orbit) else p[c] + const[1, h, c]
            horiz[4, h, c] = ct_rest
            horiz[5, h, c] = orbit_rest[h, c] if len(orbit) else ct_rest
            horiz[6, h, c] = p[c] + const[2, h, c]
            horiz[7, h, c] = p[c] + const[3, h, c]
            horiz[8, h, c] = p[c] + fading[2, h, c]
            horiz[9, h, c] = p[c] + fading[3, h, c]
            horiz[10, h, c] = p[c] + fading[4, h, c]
            horiz[11, h, c] = p[c] + along[h] * heading[c]
    u0, vz = p0[2], v[2]
    vert = np.empty((len(V_MODELS), n_h))
    vert[0] = u0 + vz * taus
    vert[1] = u0 + vz * fade_integral(taus, fade_s)
    vert[2] = u0
    vert[3] = u0 + vz * vz * vz / (vz * vz + VZ_NOISE_M_S * VZ_NOISE_M_S) * taus
    return horiz, vert


@compiled
def combine(horiz, vert, w_h, w_v, sigma_coef, features):
    """(H, 3) centres from candidates and per-horizon weights (H, M_h), (H, M_v), and the
    spread (H,) ``sqrt(max(sigma_coef · features, 0.01))``."""
    n_h = horiz.shape[1]
    centres = np.zeros((n_h, 3))
    sigma = np.empty(n_h)
    for h in range(n_h):
        for m in range(horiz.shape[0]):
            centres[h, 0] += horiz[m, h, 0] * w_h[h, m]
            centres[h, 1] += horiz[m, h, 1] * w_h[h, m]
        for m in range(vert.shape[0]):
            centres[h, 2] += vert[m, h] * w_v[h, m]
        s2 = 0.0
        for j in range(len(features)):
            s2 += sigma_coef[h, j] * features[j]
        sigma[h] = math.sqrt(max(s2, 0.01))
    return centres, sigma


# --------------------------------------------------------------------------- plugin
class StateAwarePredictor:
    """The service's default predictor (see the module docstring)."""

    name = "state_aware"

    def __init__(self, model: str = "", state_aware: bool = True, fade_s: float | None = None,
                 orbit_min_turn_deg: float | None = None, use_reported_velocity: bool = True):
        self.state_aware = state_aware
        self.use_reported_velocity = use_reported_velocity
        w_h, w_v = DEFAULT_WEIGHTS
        self.windows = dict(DEFAULT_WINDOWS_S)
        sig = np.tile(DEFAULT_SIGMA_COEF, (len(WEIGHT_KEYS), N_PHASES, 1, 1))
        self.fade_s, self.orbit_min_turn_deg = 4.0, 200.0
        self.remaining = dict(DEFAULT_REMAINING)
        self.trained = False
        models = None
        if model:
            models = load_predictor_models(model)
        elif Path(DEFAULT_MODEL_PATH).is_file():
            models = load_predictor_models(DEFAULT_MODEL_PATH)
        if models is not None:
            hdr, arrays = models["header"], models["arrays"]
            sa = hdr.get("state_aware")
            if sa:
                try:
                    w_h = arrays["sa__w_h"].astype(float)
                    w_v = arrays["sa__w_v"].astype(float)
                    sig = arrays["sa__sigma_coef"].astype(float)
                except KeyError as e:
                    raise ModelFileError(f"{models['path']}: array {e.args[0]} missing") from e
                want = (len(WEIGHT_KEYS), N_PHASES, len(WEIGHT_HORIZONS_S))
                if (w_h.shape != want + (len(H_MODELS),) or w_v.shape != want + (len(V_MODELS),)
                        or sig.shape != want + (len(SIGMA_FEATURES),)):
                    raise ModelFileError(f"{models['path']}: state-aware weights have the wrong shape")
                self.windows.update({k: float(v) for k, v in sa.get("windows_s", {}).items()})
                for kind in ("turn", "circle"):
                    tab = arrays.get(f"sa__remaining_{kind}_deg")
                    if tab is not None:
                        if tab.shape != REMAINING_GRID_DEG.shape:
                            raise ModelFileError(f"{models['path']}: sa__remaining_{kind}_deg has the wrong shape")
                        self.remaining[kind] = tab.astype(float)
                self.fade_s = float(sa.get("fade_s", self.fade_s))
                self.orbit_min_turn_deg = float(sa.get("orbit_min_turn_deg", self.orbit_min_turn_deg))
                self.trained = True
        if fade_s is not None:
            self.fade_s = fade_s
        if orbit_min_turn_deg is not None:
            self.orbit_min_turn_deg = orbit_min_turn_deg
        self.w_h, self.w_v, self.sigma_coef = w_h, w_v, sig
        self._wh_grid = np.asarray(WEIGHT_HORIZONS_S)
        self._hs_seen, self._hs_on_grid = None, False

    def key(self, state: str) -> str:
        return state if self.state_aware and state in FLIGHT_STATES else "any"

    def kinematics(self, track: Track, state: str) -> Kinematics:
        return estimate_kinematics(track, self.windows[self.key(state)], self.use_reported_velocity,
                                   with_rates=False)

    def _weights_at(self, key: str, phase: int, hs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = WEIGHT_KEYS.index(key)
        w_h, w_v, sig = self.w_h[i, phase], self.w_v[i, phase], self.sigma_coef[i, phase]
        if hs is not self._hs_seen:  # the pipeline passes the same horizons every update
            self._hs_seen, self._hs_on_grid = hs, len(hs) == len(self._wh_grid) and np.array_equal(hs, self._wh_grid)
        if self._hs_on_grid:
            return w_h, w_v, sig
        grid = self._wh_grid

        def interp(table: np.ndarray) -> np.ndarray:
            return np.stack([np.interp(hs, grid, table[:, m]) for m in range(table.shape[1])], axis=1)

        return interp(w_h), interp(w_v), interp(sig)

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        hs = np.asarray(horizons_s, dtype=float)
        key = self.key(state)
        k = self.kinematics(track, state)
        horiz, vert = candidates(track, k, hs, self.fade_s, self.orbit_min_turn_deg, state, self.remaining)
        w_h, w_v, sig = self._weights_at(key, turning_phase(k), hs)
        centres, sigma = combine(horiz, vert, w_h, w_v, sig, sigma_features(k))
        return PredictedPath(hs, centres, sigma)
