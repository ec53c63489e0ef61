"""Streaming preprocessing of one vehicle's telemetry (paper §II-B): reject, repair, smooth.

In: ``TelemetrySample`` (already range-checked by ``monitor.convert``), the vehicle's
``LocalFrame`` and its ``Track``. Out: cleaned rows appended to the track on a uniform
time grid (columns ``monitor.track.COLUMNS``); ``TelemetryRejected`` for a refused sample.

The three steps of §II-B, each a pure function below, chained by ``StreamingPreprocessor``
(whose streaming versions of them are one compiled call per sample, ``_advance``):

1. **Outlier rejection by the 3σ rule** (``sigma_bounds``, ``reject_3sigma``). The rule is
   applied to *kinematic residuals*, where a glitch shows and a manoeuvre does not: the
   position increment minus the reported velocity × dt (trapezoid of the two samples'
   velocities; when the velocity is absent or disagrees with the positions, minus the
   velocity of a position-only α-β tracker), the barometric altitude increment minus the
   vertical velocity × dt, and the attitude increments. The mean and σ come from a sliding
   window of *accepted* residuals only, so a glitch cannot widen its own interval, and
   every later sample of a glitch is compared with the last accepted one propagated to its
   time: a GPS jump lasting 0.2–2 s is rejected for its whole duration. A rejection streak
   longer than ``reacquire_s`` means the position really moved: the window restarts there;
   for ``SHADOW_KEEP_S`` afterwards the abandoned track is dead-reckoned by the velocity
   (the reported one if it was trusted then, else the tracker's), and a sample back on it
   restarts there at once (overlapping glitches that outlasted
   ``reacquire_s``).
   A position outlier refuses the whole sample (``TelemetryRejected("gps_jump")``); a
   pressure or attitude outlier only blanks that channel, which is then repaired (two
   pressure outliers in a row that agree with each other move the reference instead: the
   odd one was the reference, e.g. a pressure held over a dropout, and the fused altitude
   takes no barometric step across it). The reported velocity
   is trusted while it agrees with the α-β tracker (smoothed mismatch < 3 m/s + 30 %);
   a vehicle that sends zeros (some autopilots do) falls back to the tracker.
2. **Repair by Newton interpolation** (``newton_divided_differences``, ``newton_eval``): a
   cubic through four accepted samples (third-order divided-difference table) evaluated on
   the grid, causally (grid points up to the newest sample only). Across a gap the nodes
   are chosen spaced like the gap (the two samples around it and two earlier ones about a
   gap-length apart), so a cubic fitted to closely spaced noisy points is never stretched
   over seconds. A gap longer than ``max_gap_s`` is not invented: the track restarts.
3. **Adaptive smoothing**, formula (1) ``Y(n) = m·X(n) + (1 − m)·Y(n − 1)``
   (``adaptive_coefficient``, ``adaptive_smooth``). For positions ``Y(n − 1)`` is first
   propagated to the new time by the velocity (``predictive_smooth_step``), i.e. formula (1)
   acts on the deviation from the kinematic prediction: a constant-velocity motion passes
   without lag (predictors extrapolate from the newest rows, a lagging smoother would cost
   them accuracy), and noise is averaged with time constant ``smooth_tau_s``. ``m`` rises
   from its steady value towards 1 once the deviation exceeds ``smooth_threshold_sigma``
   noise standard deviations, so an unpredicted manoeuvre is followed at once.

The altitude column ``u_m`` fuses the pressure altitude of formula (2)
(``pressure_altitude_m``) with the GPS altitude in a complementary filter
(``complementary_altitude``): barometric increments carry the short-term changes, the GPS
altitude pulls the level with time constant ``baro_tau_s``, which removes baro drift and
the unknown sea-level pressure. Without pressure the vertical velocity (or the α-β
tracker) propagates it instead.

The grid step is ``grid_step_s`` (0.1 s) or, when the link is slower, the median interval
of the last ``RATE_WINDOW`` samples rounded to a multiple of it (0.5 s at 2 Hz): the rate is
measured from the samples themselves, and a lasting change of rate restarts the track on
the new grid. The grid is anchored at the first sample after each (re)start, so on a steady
link grid points fall on the samples. With ``vehicle_clock`` the sample times are taken from
the vehicle's boot clock placed on the arrival times by their running minimum offset
(arrival jitter removed; a reboot or a clock jump resynchronises and restarts).

``counts`` (by reason): ``accepted``, ``rows``, ``repaired`` (interpolated rows), rejected
samples by the reason raised (``gps_jump``, ``out_of_order``), blanked channels
(``pressure_outlier``, ``attitude_outlier``), ``gaps`` (restarts after a gap longer than
``max_gap_s``), ``reacquired`` (restarts after a rejection streak), ``rate_changes`` and
``clock_resync``; ``restarts`` is their total.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .errors import ConfigError, TelemetryRejected
from .geo import LocalFrame
from .jit import compiled
from .messages import TelemetrySample
from .track import COLUMNS, Track

#: Samples whose intervals give the link rate (median).
RATE_WINDOW = 15
#: Accepted samples searched for interpolation nodes (gap-spaced nodes reach back ~2 gaps).
NODE_HISTORY = 60
#: Accepted residuals in the 3σ window.
SIGMA_WINDOW = 50
#: Seconds the baseline abandoned by a re-acquisition is dead-reckoned and may be returned to.
SHADOW_KEEP_S = 6.0
#: Residuals needed before the window's σ is trusted (before: the floors alone).
SIGMA_MIN_COUNT = 8

#: Channels of an accepted sample before the grid: e, n, u, velocity (3), attitude (3),
#: pressure, gyro (3), accelerometer (3); its groups are the spans of ``_interpolate``.
_RAW_WIDTH = 16


# ---------------------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------------------

def pressure_altitude_m(press_hpa, p_ref_hpa: float = 1013.25):
    """Pressure altitude, formula (2): ``z = 4.43·10⁴ · (1 − (P / P₀)^(1/5.256))``.

    The paper writes ``9.87·10⁻⁶·P`` for ``P / P₀`` (P in Pa, P₀ = 101 325 Pa); the
    reference ``p_ref_hpa`` defaults to the standard atmosphere. Only increments of this
    altitude are used (the level comes from GPS), so the reference hardly matters.
    """
    p = np.asarray(press_hpa, dtype=float)
    return 4.43e4 * (1.0 - (p / p_ref_hpa) ** (1.0 / 5.256))


def sigma_bounds(window, k: float = 3.0, floor: float = 0.0):
    """The 3σ interval ``(EX − kσ, EX + kσ)`` of a window of values (§II-B.1).

    ``window`` is (N,) or (N, C); the half-width is never below ``floor`` (sensor
    quantisation: a noise-free channel must not reject everything). Returns (low, high).
    """
    w = np.asarray(window, dtype=float)
    mean = w.mean(axis=0)
    half = np.maximum(k * w.std(axis=0), floor)
    return mean - half, mean + half


def reject_3sigma(values, k: float = 3.0, floor: float = 0.0) -> np.ndarray:
    """Batch 3σ rule: True where a value lies outside ``(EX − kσ, EX + kσ)`` of the set.

    For (N, C) values a row is an outlier when any of its columns is.
    """
    v = np.asarray(values, dtype=float)
    low, high = sigma_bounds(v, k, floor)
    out = (v < low) | (v > high)
    return out if out.ndim == 1 else out.any(axis=1)


def newton_divided_differences(t, y) -> np.ndarray:
    """Top row of Newton's divided-difference table through the nodes ``(t_i, y_i)``.

    ``y`` is (n,) or (n, C); returns coefficients ``c`` of the same shape with
    ``p(x) = c₀ + c₁(x − t₀) + c₂(x − t₀)(x − t₁) + …``; four nodes give the paper's
    third-order table (§II-B.2).
    """
    t = np.asarray(t, dtype=float)
    coef = np.array(y, dtype=float, copy=True)
    n = len(t)
    for order in range(1, n):
        denom = t[order:] - t[:n - order]
        if coef.ndim > 1:
            denom = denom[:, None]
        coef[order:] = (coef[order:] - coef[order - 1:n - 1]) / denom
    return coef


def newton_eval(t_nodes, coef, x):
    """Evaluate the Newton polynomial of ``coef`` (nodes ``t_nodes``) at ``x`` (Horner form).

    ``x`` scalar or (M,); ``coef`` (n,) or (n, C). Returns shape ``x.shape + coef.shape[1:]``.
    """
    t_nodes = np.asarray(t_nodes, dtype=float)
    coef = np.asarray(coef, dtype=float)
    x = np.asarray(x, dtype=float)
    xs = x.reshape(x.shape + (1,) * (coef.ndim - 1))
    result = np.broadcast_to(coef[-1], x.shape + coef.shape[1:]).copy()
    for i in range(len(t_nodes) - 2, -1, -1):
        result = result * (xs - t_nodes[i]) + coef[i]
    return result


def adaptive_coefficient(deviation, threshold: float, m_min: float, m_max: float = 1.0):
    """The filter coefficient ``m`` of formula (1) for a deviation ``|X(n) − Ŷ(n)|``.

    ``m = m_min`` while the deviation is within ``threshold`` (steady signal); beyond it
    ``m = m_min + (m_max − m_min)·(1 − threshold/|d|)``, rising smoothly towards ``m_max``
    (half-way at twice the threshold), so a real change is followed without lag.
    """
    d = np.abs(np.asarray(deviation, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        ramp = np.where(d > threshold, 1.0 - threshold / np.maximum(d, 1e-300), 0.0)
    return m_min + (m_max - m_min) * ramp


def adaptive_smooth(x, threshold: float, m_min: float, m_max: float = 1.0) -> np.ndarray:
    """Formula (1) over a series: ``Y(n) = m·X(n) + (1 − m)·Y(n − 1)`` with adaptive ``m``.

    ``Y(0) = X(0)``; ``m`` from ``adaptive_coefficient(X(n) − Y(n − 1), ...)``.
    """
    x = np.asarray(x, dtype=float)
    y = np.empty_like(x)
    y[0] = x[0]
    for i in range(1, len(x)):
        m = adaptive_coefficient(x[i] - y[i - 1], threshold, m_min, m_max)
        y[i] = m * x[i] + (1.0 - m) * y[i - 1]
    return y


def predictive_smooth_step(y_prev, velocity, dt: float, x, threshold: float,
                           m_min: float, m_max: float = 1.0):
    """One step of formula (1) about the kinematic prediction ``Ŷ = Y(n − 1) + v·dt``.

    Returns ``(Y(n), m)`` with ``Y(n) = m·X(n) + (1 − m)·Ŷ`` and ``m`` adapted to
    ``|X(n) − Ŷ|`` (the norm over the components when vectors are given).
    """
    pred = np.asarray(y_prev, dtype=float) + np.asarray(velocity, dtype=float) * dt
    dev = np.asarray(x, dtype=float) - pred
    m = float(adaptive_coefficient(float(np.sqrt(np.sum(dev * dev))), threshold, m_min, m_max))
    return pred + m * dev, m


def complementary_altitude(u_prev: float, dz_baro: float, u_gps: float, gain: float) -> float:
    """Fused altitude: ``u = (u_prev + Δz_baro) + gain·(u_gps − (u_prev + Δz_baro))``.

    Barometric increments (formula (2)) carry short-term changes; the GPS altitude pulls
    the level with ``gain = 1 − exp(−dt/τ)``, removing baro drift.
    """
    pred = u_prev + dz_baro
    return pred + gain * (u_gps - pred)


def wrap_pi(angle):
    """Wrap radians into [-π, π)."""
    return (np.asarray(angle) + math.pi) % (2.0 * math.pi) - math.pi


def choose_nodes(times: list[float], newest: int, count: int = 4) -> list[int]:
    """Indices (newest first) of up to ``count`` interpolation nodes ending at ``newest``.

    The second node is the sample before ``newest``; each earlier node is the latest
    sample at least the newest interval ``H`` before the previous node, so the nodes are
    consecutive on a steady link and spaced like the gap after one.
    """
    if newest < 0:
        return []
    idx = np.empty(count, dtype=np.int64)
    return idx[:_nodes(np.asarray(times, dtype=float), 0, newest, count, idx)].tolist()


# ---------------------------------------------------------------------------------------
# The streaming kernel
# ---------------------------------------------------------------------------------------
# ``StreamingPreprocessor`` keeps its state in a few arrays and hands each sample to one
# compiled call (``_advance``), which does everything between the sample's time and the
# grid rows: the gates, the restarts, the tracker and the rows. Its arithmetic is the
# plain-Python version's, in the same order.

#: ``counts`` keys; the integer state ``_I`` holds them first, in this order.
COUNT_KEYS = ("accepted", "rows", "repaired", "gps_jump", "out_of_order", "pressure_outlier",
              "attitude_outlier", "gaps", "reacquired", "rate_changes", "clock_resync", "restarts")
(_C_ACCEPTED, _C_ROWS, _C_REPAIRED, _C_GPS_JUMP, _C_OUT_OF_ORDER, _C_PRESSURE, _C_ATTITUDE,
 _C_GAPS, _C_REACQUIRED, _C_RATE, _C_CLOCK, _C_RESTARTS) = range(len(COUNT_KEYS))
_I_N = len(COUNT_KEYS)      # accepted samples held in _T / _R
_I_RESET = _I_N + 1         # set by a restart: reset the track before appending the rows
_I_WIN = _I_N + 2           # per 3σ window (position, pressure, attitude): size, oldest, appended
_NI = _I_WIN + 9
_W_POS, _W_PRESS, _W_ATT = 0, 1, 2

# Float state ``_S``: the segment (reset by a restart) first, then what outlives restarts.
_S_GRID_NEXT, _S_LAST_ACCEPT, _S_REJECTED, _S_VEL_TRUSTED, _S_VEL_MISMATCH = 0, 1, 2, 3, 4
_S_HAS_AB, _S_AB_POS, _S_AB_VEL = 5, 6, 9        # α-β tracker: position (3), velocity (3)
_S_HAS_Y, _S_Y, _S_U, _S_ZB_PREV = 12, 13, 15, 16  # smoothed e, n (2); fused altitude; last baro
_S_HAS_ATT, _S_ATT = 17, 18                      # smoothed attitude (3)
_S_HAS_ROW = 21
_S_PRESS_REJ = 22                                # has, t, press, vu of the last pressure outlier
_S_SEGMENT = 26
_S_SHADOW = 26                                   # how carried, t, position (3), velocity (3), since
#: ``S[_S_SHADOW]``: no shadow, or one carried on by the tracker's velocity or the reported one.
_NO_SHADOW, _SHADOW_BY_TRACKER, _SHADOW_BY_REPORTED = 0.0, 1.0, 2.0
_S_GRID_STEP = 35
_NS = 36

# Options ``_P`` (the grid step is state: ``_S_GRID_STEP``).
(_P_MAX_GAP, _P_SIGMA_K, _P_POS_FLOOR, _P_ALT_FLOOR, _P_ACCEL_SLACK,
 _P_REACQUIRE, _P_SMOOTH_TAU, _P_SMOOTH_THRESHOLD, _P_BARO_TAU) = range(9)

#: Accepted samples kept (trimmed by TRIM_SAMPLES beyond KEEP_SAMPLES: ≥ 2·max_gap at 10 Hz
#: plus room for node selection).
KEEP_SAMPLES = 120
TRIM_SAMPLES = 40
_TWO_PI = 2.0 * math.pi


@compiled
def _newton_rows(tn, rows, xs):
    """``newton_eval(tn, newton_divided_differences(tn, rows), x)`` for each ``x`` in ``xs``
    ((n,) nodes, (n, C) values, (M,) points → (M, C)): the same operations in the same
    order, compiled (``monitor.jit``), without numpy's per-call cost on a 4 × 16 table."""
    n, n_c = rows.shape
    coef = rows.copy()
    for order in range(1, n):
        for i in range(n - 1, order - 1, -1):
            d = tn[i] - tn[i - order]
            for j in range(n_c):
                coef[i, j] = (coef[i, j] - coef[i - 1, j]) / d
    out = np.empty((len(xs), n_c))
    for k in range(len(xs)):
        for j in range(n_c):
            r = coef[n - 1, j]
            for i in range(n - 2, -1, -1):
                r = r * (xs[k] - tn[i]) + coef[i, j]
            out[k, j] = r
    return out


@compiled
def _reset_segment(S, I, WS):
    I[_I_N] = 0
    for w in range(3):
        I[_I_WIN + 3 * w] = 0
        I[_I_WIN + 3 * w + 1] = 0
        I[_I_WIN + 3 * w + 2] = 0
    WS[:] = 0.0
    S[:_S_SEGMENT] = 0.0
    S[_S_GRID_NEXT] = math.nan
    S[_S_LAST_ACCEPT] = -math.inf
    S[_S_VEL_TRUSTED] = 1.0       # until the positions disagree with the velocity
    S[_S_VEL_MISMATCH] = math.nan
    S[_S_U] = math.nan
    S[_S_ZB_PREV] = math.nan


@compiled
def _restart(S, I, WS, reason):
    I[reason] += 1
    I[_C_RESTARTS] += 1
    I[_I_RESET] = 1
    _reset_segment(S, I, WS)


@compiled
def _win_append(I, WV, WS, w, value, width):
    """Append to 3σ window ``w`` (running sums, O(1); the sums are taken again from the
    values every SIGMA_WINDOW appends to shed accumulated rounding)."""
    b = _I_WIN + 3 * w
    n, head = I[b], I[b + 1]
    slot = (head + n) % SIGMA_WINDOW
    full = n == SIGMA_WINDOW
    old = WV[w, slot].copy()
    for i in range(width):
        WS[w, 0, i] += value[i]
        WS[w, 1, i] += value[i] * value[i]
        WV[w, slot, i] = value[i]
    if not full:
        I[b] = n + 1
        return
    for i in range(width):
        WS[w, 0, i] -= old[i]
        WS[w, 1, i] -= old[i] * old[i]
    I[b + 1] = (head + 1) % SIGMA_WINDOW
    I[b + 2] += 1
    if I[b + 2] % SIGMA_WINDOW == 0:
        for i in range(width):
            s, q = 0.0, 0.0
            for j in range(SIGMA_WINDOW):
                v = WV[w, (head + 1 + j) % SIGMA_WINDOW, i]
                s += v
                q += v * v
            WS[w, 0, i], WS[w, 1, i] = s, q


@compiled
def _win_bounds(I, WS, w, k, floor, width, low, high):
    """The window's ``sigma_bounds`` with a half-width of at least ``floor`` (the floors
    alone, doubled, while it holds fewer than SIGMA_MIN_COUNT values)."""
    n = I[_I_WIN + 3 * w]
    for i in range(width):
        f = floor[i]
        if n < SIGMA_MIN_COUNT:
            low[i], high[i] = -f * 2.0, f * 2.0
            continue
        mean = WS[w, 0, i] / n
        var = WS[w, 1, i] / n - mean * mean
        half = k * math.sqrt(var if var > 0.0 else 0.0)
        if f > half:
            half = f
        low[i], high[i] = mean - half, mean + half


@compiled
def _inside(values, low, high, width, slack):
    """Every value within ``[low − slack, high + slack]`` (False for NaN)."""
    for i in range(width):
        if not (values[i] >= low[i] - slack and values[i] <= high[i] + slack):
            return False
    return True


@compiled
def _all_finite(a, lo, hi):
    for i in range(lo, hi):
        if not math.isfinite(a[i]):
            return False
    return True


@compiled
def _baro(press_hpa):
    """Scalar ``pressure_altitude_m`` (formula (2))."""
    return 4.43e4 * (1.0 - (press_hpa / 1013.25) ** (1.0 / 5.256))


@compiled
def _coefficient(d, threshold, m_min):
    """Scalar ``adaptive_coefficient`` with ``m_max`` 1."""
    if d <= threshold:
        return m_min
    return m_min + (1.0 - m_min) * (1.0 - threshold / d)


@compiled
def _at_least(x, floor):
    """``max(x, floor)`` as Python has it: ``x`` unless ``floor`` is larger (NaN stays)."""
    return floor if floor > x else x


@compiled
def _last_valid(R, n, a, b):
    """Index of the newest of the last 8 accepted samples whose channels a:b are finite."""
    for j in range(n - 1, max(-1, n - 9), -1):
        if _all_finite(R[j], a, b):
            return j
    return -1


@compiled
def _nodes(T, lo, newest, count, idx):
    """``choose_nodes`` over ``T[lo:]``: their number, absolute indices into ``idx``."""
    idx[0] = newest
    if newest == lo or count == 1:
        return 1
    idx[1] = newest - 1
    m = 2
    spacing = T[newest] - T[newest - 1]
    j = newest - 2
    while m < count and j >= lo:
        if T[idx[m - 1]] - T[j] >= 0.999 * spacing:
            idx[m] = j
            m += 1
        j -= 1
    return m


@compiled
def _gate_position(S, I, T, R, WS, P, raw, t, resid):
    """Whether the position is inside its 3σ interval; its residual into ``resid``."""
    n = I[_I_N]
    dt = t - T[n - 1]
    floor = np.array([P[_P_POS_FLOOR], P[_P_POS_FLOOR], P[_P_ALT_FLOOR]])
    low, high = np.empty(3), np.empty(3)
    _win_bounds(I, WS, _W_POS, P[_P_SIGMA_K], floor, 3, low, high)
    # A trapezoid of reported velocities is exact for constant acceleration, so only a
    # little slack is needed with them; the α-β fallback lags a manoeuvre.
    v_rep = S[_S_VEL_TRUSTED] != 0.0 and _all_finite(R[n - 1], 3, 6) and _all_finite(raw, 3, 6)
    accel = 0.5 if v_rep else P[_P_ACCEL_SLACK]
    for i in range(3):
        v = 0.5 * (R[n - 1, 3 + i] + raw[3 + i]) if v_rep else S[_S_AB_VEL + i]
        resid[i] = raw[i] - (R[n - 1, i] + v * dt)
    ok = _inside(resid, low, high, 3, accel * dt * dt)
    if not ok and n < 10:
        # Warm-up: whether the reported velocity can be trusted is not known yet.
        if n < 3:
            for i in range(3):
                resid[i] = resid[i] * 0.0
            return True
        alt = np.empty(3)
        for i in range(3):
            alt[i] = raw[i] - (R[n - 1, i] + S[_S_AB_VEL + i] * dt)
        if _inside(alt, low, high, 3, P[_P_ACCEL_SLACK] * dt * dt):
            resid[:] = alt
            return True
    return ok


@compiled
def _gate_channels(S, I, T, R, WV, WS, P, raw, t):
    """Blank a pressure or attitude value outside its 3σ interval (then repaired)."""
    n = I[_I_N]
    k = P[_P_SIGMA_K]
    a_slack = P[_P_ACCEL_SLACK]
    low, high, r = np.empty(3), np.empty(3), np.empty(3)
    j = _last_valid(R, n, 9, 10)
    if math.isfinite(raw[9]) and j >= 0:
        dt = t - T[j]
        dz = _baro(raw[9]) - _baro(R[j, 9])
        vu = raw[5] if math.isfinite(raw[5]) and S[_S_VEL_TRUSTED] != 0.0 else S[_S_AB_VEL + 2]
        r[0] = dz - vu * dt
        _win_bounds(I, WS, _W_PRESS, k, np.array([2.0]), 1, low, high)
        slack = a_slack * dt * dt
        if r[0] < low[0] - slack or r[0] > high[0] + slack:
            consistent = False
            if S[_S_PRESS_REJ] != 0.0:
                dt0 = t - S[_S_PRESS_REJ + 1]
                r0 = _baro(raw[9]) - _baro(S[_S_PRESS_REJ + 2]) - S[_S_PRESS_REJ + 3] * dt0
                s0 = a_slack * dt0 * dt0
                consistent = low[0] - s0 <= r0 <= high[0] + s0
            if consistent:
                # Two outliers in a row that agree with each other: the reference was
                # the odd one (e.g. a pressure held over from before a dropout). It is
                # blanked, and the fused altitude takes no increment across it.
                S[_S_PRESS_REJ] = 0.0
                R[j, 9] = math.nan
                S[_S_ZB_PREV] = math.nan
            else:
                S[_S_PRESS_REJ], S[_S_PRESS_REJ + 1] = 1.0, t
                S[_S_PRESS_REJ + 2], S[_S_PRESS_REJ + 3] = raw[9], vu
                raw[9] = math.nan
                I[_C_PRESSURE] += 1
        else:
            S[_S_PRESS_REJ] = 0.0
            _win_append(I, WV, WS, _W_PRESS, r, 1)
    j = _last_valid(R, n, 6, 9)
    if j >= 0 and _all_finite(raw, 6, 9):
        dt = t - T[j]
        for i in range(3):
            r[i] = (raw[6 + i] - R[j, 6 + i] + math.pi) % _TWO_PI - math.pi  # wrap_pi
        f = 0.3 + 1.5 * dt
        _win_bounds(I, WS, _W_ATT, k, np.array([f, f, f]), 3, low, high)
        if not _inside(r, low, high, 3, 0.0):
            raw[6:9] = math.nan
            I[_C_ATTITUDE] += 1
        else:
            _win_append(I, WV, WS, _W_ATT, r, 3)


@compiled
def _shadow_from_baseline(S, T, R, n, t):
    """The baseline a re-acquisition abandons, dead-reckoned to ``t`` by the reported
    velocity when it is trusted (which may then carry it on), else by the tracker's."""
    trusted = S[_S_VEL_TRUSTED] != 0.0 and _all_finite(R[n - 1], 3, 6)
    S[_S_SHADOW] = _SHADOW_BY_REPORTED if trusted else _SHADOW_BY_TRACKER
    S[_S_SHADOW + 1], S[_S_SHADOW + 8] = t, t
    for i in range(3):
        v = R[n - 1, 3 + i] if trusted else S[_S_AB_VEL + i]
        S[_S_SHADOW + 2 + i] = R[n - 1, i] + v * (t - T[n - 1])
        S[_S_SHADOW + 5 + i] = v


@compiled
def _velocity_tolerance(ve, vn):
    """How far (m/s) a reported velocity may be from the tracker's and still be trusted."""
    return 3.0 + 0.3 * math.sqrt(ve * ve + vn * vn)


@compiled
def _advance_shadow(S, raw, t):
    if S[_S_SHADOW] == _NO_SHADOW:
        return
    t0, since = S[_S_SHADOW + 1], S[_S_SHADOW + 8]
    if t - since > SHADOW_KEEP_S:
        S[_S_SHADOW] = _NO_SHADOW
        return
    # The reported velocity carries it on only if it was trusted when the baseline was
    # abandoned (not the new segment's trust: a vehicle that reports zeros would stop it)
    # and still agrees with the shadow's own.
    use = S[_S_SHADOW] == _SHADOW_BY_REPORTED and _all_finite(raw, 3, 6)
    if use:
        de, dn = raw[3] - S[_S_SHADOW + 5], raw[4] - S[_S_SHADOW + 6]
        use = math.sqrt(de * de + dn * dn) < _velocity_tolerance(S[_S_SHADOW + 5], S[_S_SHADOW + 6])
    for i in range(3):
        v = S[_S_SHADOW + 5 + i]
        v1 = raw[3 + i] if use else v
        S[_S_SHADOW + 2 + i] += 0.5 * (v + v1) * (t - t0)
        S[_S_SHADOW + 5 + i] = v1
    S[_S_SHADOW + 1] = t


@compiled
def _shadow_fits(S, P, raw):
    """The position is back on the abandoned baseline (its height only when a reported
    velocity carried it: the tracker's vertical speed is GNSS height noise over a step)."""
    return (S[_S_SHADOW] != _NO_SHADOW and abs(raw[0] - S[_S_SHADOW + 2]) < P[_P_POS_FLOOR]
            and abs(raw[1] - S[_S_SHADOW + 3]) < P[_P_POS_FLOOR]
            and (S[_S_SHADOW] != _SHADOW_BY_REPORTED or abs(raw[2] - S[_S_SHADOW + 4]) < P[_P_ALT_FLOOR]))


@compiled
def _update_tracker(S, raw, dt, n):
    """The position-only α-β tracker, and whether the reported velocity agrees with it."""
    if S[_S_HAS_AB] == 0.0:
        S[_S_HAS_AB] = 1.0
        S[_S_AB_POS:_S_AB_POS + 3] = raw[0:3]
        return
    alpha, beta = 0.5, 0.15
    gain = beta / _at_least(dt, 1e-3)
    for i in range(3):
        pred = S[_S_AB_POS + i] + S[_S_AB_VEL + i] * dt
        innov = raw[i] - pred
        S[_S_AB_POS + i] = pred + alpha * innov
        S[_S_AB_VEL + i] = S[_S_AB_VEL + i] + gain * innov
    if _all_finite(raw, 3, 6):
        ve, vn = S[_S_AB_VEL], S[_S_AB_VEL + 1]
        de, dn = raw[3] - ve, raw[4] - vn
        mismatch = math.sqrt(de * de + dn * dn)
        tol = _velocity_tolerance(ve, vn)
        g = 1.0 - math.exp(-dt / 2.0)
        m = S[_S_VEL_MISMATCH]
        m = mismatch if not math.isfinite(m) else m + g * (mismatch - m)
        S[_S_VEL_MISMATCH] = m
        S[_S_VEL_TRUSTED] = 1.0 if (n < 10 or m < tol) else 0.0
    else:
        S[_S_VEL_TRUSTED] = 0.0
        S[_S_VEL_MISMATCH] = math.nan


@compiled
def _interpolate(T, R, n, grid_t, k, max_gap, rows):
    """Raw channels at ``grid_t[:k]`` by Newton cubics (§II-B.2) through accepted samples.

    Fast path: one table over all channels on the common nodes. A group with a blank
    value among those nodes (a channel outlier, a message not sent) gets its own nodes
    among its valid samples; a group silent for longer than ``max_gap_s`` stays NaN.
    """
    newest = n - 1
    if k == 1 and abs(grid_t[0] - T[newest]) < 1e-4:
        rows[0, :_RAW_WIDTH] = R[newest]
        return
    lo = max(0, newest - NODE_HISTORY)
    idx = np.empty(4, np.int64)
    m = _nodes(T, lo, newest, 4, idx)
    yn = np.empty((m, _RAW_WIDTH))
    tn = np.empty(m)
    for i in range(m):
        yn[i] = R[idx[i]]
        tn[i] = T[idx[i]]
    xs = np.empty(k)
    for i in range(k):
        xs[i] = grid_t[i] if grid_t[i] < tn[0] else tn[0]  # held, never extrapolated
    if m == 1:
        for i in range(k):
            rows[i, :_RAW_WIDTH] = yn[0]
    else:
        rows[:k, :_RAW_WIDTH] = _newton_rows(tn, yn, xs)
    if np.isfinite(yn).all():
        return  # no blank value among the nodes (the usual case)
    valid = np.empty(n - lo, np.int64)
    vt = np.empty(n - lo)
    for a, b in ((0, 3), (3, 6), (6, 9), (9, 10), (10, 13), (13, 16)):
        n_finite = 0
        for i in range(m):
            if math.isfinite(yn[i, a]):
                n_finite += 1
        if n_finite == m or n_finite == 0:
            continue  # all valid, or absent from every node (stays NaN)
        nv = 0
        for i in range(lo, n):
            if math.isfinite(R[i, a]):
                valid[nv], vt[nv] = i, T[i]
                nv += 1
        if nv == 0 or T[newest] - T[valid[nv - 1]] > max_gap:
            rows[:k, a:b] = math.nan
            continue
        gm = _nodes(vt, 0, nv - 1, 4, idx)
        gt = np.empty(gm)
        gy = np.empty((gm, b - a))
        for i in range(gm):
            gt[i] = vt[idx[i]]
            gy[i] = R[valid[idx[i]], a:b]
        if gm == 1:
            for i in range(k):
                rows[i, a:b] = gy[0]
            continue
        for i in range(k):
            xs[i] = grid_t[i] if grid_t[i] < gt[0] else gt[0]
        rows[:k, a:b] = _newton_rows(gt, gy, xs)


@compiled
def _fuse_altitude(S, P, row, step, vel_ok):
    u_gps = row[2]
    if math.isfinite(row[9]) and math.isfinite(S[_S_ZB_PREV]):
        gain = 1.0 - math.exp(-step / P[_P_BARO_TAU])
        pred = S[_S_U] + (_baro(row[9]) - S[_S_ZB_PREV])  # complementary_altitude
        return pred + gain * (u_gps - pred)
    vu = row[5] if vel_ok else S[_S_AB_VEL + 2]
    m_min = 1.0 - math.exp(-step / _at_least(P[_P_SMOOTH_TAU], 1e-3))
    pred = S[_S_U] + vu * step
    m = _coefficient(abs(u_gps - pred), 3.0, m_min)
    return pred + m * (u_gps - pred)


@compiled
def _smooth_row(S, I, WS, P, g, row, step, repaired):
    """Formula (1) on positions (about the velocity prediction), the fused altitude,
    light adaptive smoothing of the attitude; other channels as interpolated. ``row``
    holds the raw channels on entry (``_RAW_WIDTH``) and the track row on return."""
    e, n, u = row[0], row[1], row[2]
    ve, vn, vu = row[3], row[4], row[5]
    press = row[9]
    vel_ok = (S[_S_VEL_TRUSTED] != 0.0 and math.isfinite(ve) and math.isfinite(vn)
              and math.isfinite(vu))
    if S[_S_HAS_ROW] == 0.0:
        S[_S_Y], S[_S_Y + 1], S[_S_U] = e, n, u
    else:
        if I[_I_WIN] >= SIGMA_MIN_COUNT:  # the position window's RMS
            cnt = I[_I_WIN]
            r0 = math.sqrt(_at_least(WS[_W_POS, 1, 0] / cnt, 0.0))
            r1 = math.sqrt(_at_least(WS[_W_POS, 1, 1] / cnt, 0.0))
            noise_h = (r0 + r1) * 0.5 / math.sqrt(2.0)
        else:
            noise_h = 1.0
        noise_h = _at_least(noise_h, 0.2)  # residual of increments → per-sample σ
        tau = P[_P_SMOOTH_TAU]
        m_min = 1.0 - math.exp(-step / tau) if tau > 0 else 1.0
        if vel_ok:
            vpe, vpn = ve, vn
        else:
            vpe, vpn = S[_S_AB_VEL], S[_S_AB_VEL + 1]
            m_min = _at_least(m_min, 0.35)
        pe, pn = S[_S_Y] + vpe * step, S[_S_Y + 1] + vpn * step
        de, dn = e - pe, n - pn
        m = _coefficient(math.hypot(de, dn), P[_P_SMOOTH_THRESHOLD] * noise_h, m_min)
        S[_S_Y], S[_S_Y + 1] = pe + m * de, pn + m * dn
        S[_S_U] = _fuse_altitude(S, P, row, step, vel_ok)
    if math.isfinite(press):
        S[_S_ZB_PREV] = _baro(press)
    raw = row[:_RAW_WIDTH].copy()
    row[0], row[1], row[2], row[3] = g, S[_S_Y], S[_S_Y + 1], S[_S_U]
    row[4], row[5], row[6] = ve, vn, vu
    if _all_finite(raw, 6, 9):
        if S[_S_HAS_ATT] != 0.0:
            m_att = 1.0 - math.exp(-step / 0.15)
            for i in range(3):
                a, y = raw[6 + i], S[_S_ATT + i]
                S[_S_ATT + i] = y + _coefficient(abs(a - y), 0.05, m_att) * (a - y)
        else:
            S[_S_ATT:_S_ATT + 3] = raw[6:9]
        S[_S_HAS_ATT] = 1.0
        row[7], row[8] = S[_S_ATT], S[_S_ATT + 1]
        row[9] = (S[_S_ATT + 2] + math.pi) % _TWO_PI - math.pi
    else:
        row[7:10] = math.nan
    row[10:17] = raw[9:16]
    row[17] = 1.0 if repaired else 0.0
    S[_S_HAS_ROW] = 1.0


@compiled
def _emit(S, I, T, R, WS, P, t, gap_repaired, out):
    """Grid rows up to ``t`` into ``out``; their number."""
    step = S[_S_GRID_STEP]
    tol = 0.05 * step
    if S[_S_GRID_NEXT] > t + tol:
        return 0
    k = int(math.floor((t + tol - S[_S_GRID_NEXT]) / step)) + 1
    if k > out.shape[0]:
        raise ValueError("preprocess: more grid rows than the gap allows")
    grid_t = np.empty(k)
    for i in range(k):
        grid_t[i] = S[_S_GRID_NEXT] + step * i
    S[_S_GRID_NEXT] = grid_t[k - 1] + step
    _interpolate(T, R, I[_I_N], grid_t, k, P[_P_MAX_GAP], out)
    bridged = 0
    for i in range(k):
        # Only rows strictly inside the interval that was bridged are repaired.
        inside = grid_t[i] < t - tol
        bridged += inside
        _smooth_row(S, I, WS, P, grid_t[i], out[i], step, gap_repaired and inside)
    I[_C_ROWS] += k
    if gap_repaired:
        I[_C_REPAIRED] += bridged
    return k


@compiled
def _advance(S, I, T, R, WV, WS, P, sample, t, n_intervals, nominal, measured_step, out, resid):
    """One sample (raw channels ``sample``, time ``t``) through the gates into the grid:
    the number of rows written to ``out``, or −1 for a position outside its 3σ interval
    (its residual in ``resid``). A restart sets ``I[_I_RESET]``."""
    raw = sample.copy()
    n = I[_I_N]
    if n > 0 and math.isfinite(raw[8]) and math.isfinite(R[n - 1, 8]):
        prev = R[n - 1, 8]
        raw[8] = prev + ((raw[8] - prev + math.pi) % _TWO_PI - math.pi)  # yaw unwrapped
    if n > 0 and t - T[n - 1] > P[_P_MAX_GAP]:
        _restart(S, I, WS, _C_GAPS)
        raw[:] = sample
    elif n > 0:
        ok = _gate_position(S, I, T, R, WS, P, raw, t, resid)
        _advance_shadow(S, raw, t)
        if not ok:
            if _shadow_fits(S, P, raw):
                # The last re-acquisition had locked onto a long glitch: the position
                # is back on the track dead-reckoned from before it.
                S[_S_SHADOW] = _NO_SHADOW
                _restart(S, I, WS, _C_REACQUIRED)
                raw[:] = sample
            elif t - S[_S_LAST_ACCEPT] > P[_P_REACQUIRE]:
                _shadow_from_baseline(S, T, R, n, t)
                _restart(S, I, WS, _C_REACQUIRED)
                raw[:] = sample
            else:
                S[_S_REJECTED] = 1.0
                I[_C_GPS_JUMP] += 1
                return -1
        else:
            _win_append(I, WV, WS, _W_POS, resid, 3)
            _gate_channels(S, I, T, R, WV, WS, P, raw, t)
    # A lasting change of link rate: the median interval is more than 30 % away from the
    # grid step and rounds to another step (jitter around 3 Hz does not flap).
    step = S[_S_GRID_STEP]
    if (n_intervals >= 5 and not math.isnan(S[_S_GRID_NEXT]) and I[_I_N] > 0
            and abs(nominal - step) > 0.3 * step and abs(measured_step - step) > 1e-9):
        S[_S_GRID_STEP] = measured_step
        _restart(S, I, WS, _C_RATE)
        raw[:] = sample

    n = I[_I_N]
    dt_prev = t - T[n - 1] if n > 0 else 0.0
    gap_repaired = S[_S_REJECTED] != 0.0 or (n > 0 and dt_prev > 1.5 * _at_least(nominal, 1e-9))
    T[n], R[n] = t, raw
    n += 1
    if n > KEEP_SAMPLES:
        for i in range(n - TRIM_SAMPLES):
            T[i] = T[i + TRIM_SAMPLES]
            R[i] = R[i + TRIM_SAMPLES]
        n -= TRIM_SAMPLES
    I[_I_N] = n
    S[_S_LAST_ACCEPT] = t
    S[_S_REJECTED] = 0.0
    I[_C_ACCEPTED] += 1
    _update_tracker(S, raw, dt_prev, n)

    if math.isnan(S[_S_GRID_NEXT]):
        if n_intervals < 3 and I[_C_RESTARTS] == 0:
            return 0  # the link's rate is not known yet
        if n_intervals >= 3 and abs(measured_step - S[_S_GRID_STEP]) > 1e-9:
            S[_S_GRID_STEP] = measured_step
        S[_S_GRID_NEXT] = T[0]
    return _emit(S, I, T, R, WS, P, t, gap_repaired, out)


class StreamingPreprocessor:
    """Reject (3σ), repair (Newton), smooth (formula (1)) one vehicle's samples onto a grid.

    Options (all keyword, all in the config's ``[pipeline.options.preprocess]``):
    ``grid_step_s`` base grid step; ``max_gap_s`` longest gap repaired (longer: restart);
    ``sigma_k`` the k of the kσ rule; ``position_floor_m`` / ``altitude_floor_m`` the
    smallest half-width of the position-residual interval (horizontal per axis, vertical);
    ``accel_slack_m_s2`` widening of that interval by ``a·dt²`` for manoeuvres between
    samples; ``reacquire_s`` rejection streak after which the position is taken as moved;
    ``smooth_tau_s`` time constant of the steady position smoothing; ``smooth_threshold_sigma``
    deviation (in noise σ) beyond which ``m`` rises; ``baro_tau_s`` time constant pulling the
    fused altitude to GPS; ``vehicle_clock`` use the vehicle's boot clock for sample times.

    The link's rate and the sample clock are kept here; everything else is the state
    arrays of the compiled ``_advance`` above.
    """

    def __init__(self, grid_step_s: float = 0.1, max_gap_s: float = 3.0, sigma_k: float = 3.0,
                 position_floor_m: float = 6.0, altitude_floor_m: float = 8.0,
                 accel_slack_m_s2: float = 3.0, reacquire_s: float = 2.5,
                 smooth_tau_s: float = 1.0, smooth_threshold_sigma: float = 3.0,
                 baro_tau_s: float = 5.0, vehicle_clock: bool = True):
        if not grid_step_s > 0 or not max_gap_s > grid_step_s:
            raise ConfigError(f"preprocess: need 0 < grid_step_s < max_gap_s, got "
                              f"{grid_step_s} and {max_gap_s}")
        if not sigma_k > 0 or not reacquire_s > 0 or not smooth_tau_s >= 0 or not baro_tau_s > 0:
            raise ConfigError("preprocess: sigma_k, reacquire_s, baro_tau_s must be > 0 and "
                              "smooth_tau_s >= 0")
        self.base_step_s = float(grid_step_s)
        self.max_gap_s = float(max_gap_s)
        self.vehicle_clock = bool(vehicle_clock)
        self._p = np.array([max_gap_s, sigma_k, position_floor_m, altitude_floor_m,
                            accel_slack_m_s2, reacquire_s, smooth_tau_s, smooth_threshold_sigma,
                            baro_tau_s], dtype=float)
        self._s = np.zeros(_NS)
        self._s[_S_GRID_STEP] = self.base_step_s
        self._i = np.zeros(_NI, dtype=np.int64)
        self._t = np.zeros(KEEP_SAMPLES + 1)
        self._r = np.zeros((KEEP_SAMPLES + 1, _RAW_WIDTH))
        self._wv = np.zeros((3, SIGMA_WINDOW, 3))
        self._ws = np.zeros((3, 2, 3))
        # Rows one sample can add: a grid row per base step over the longest gap repaired, or
        # over the three intervals that may pass before the grid starts (a slow link's rate
        # is measured first), and some.
        self._out = np.empty((3 * int(math.ceil(self.max_gap_s / self.base_step_s)) + 4, len(COLUMNS)))
        self._resid = np.zeros(3)
        _reset_segment(self._s, self._i, self._ws)
        self._intervals: deque[float] = deque(maxlen=RATE_WINDOW)
        self._last_rx_t = -math.inf
        self._clock_offset = math.nan
        self._last_boot = math.nan
        self._frame: LocalFrame | None = None
        self._scale = (1.0, 1.0)
        self._nominal = math.nan

    @property
    def counts(self) -> dict[str, int]:
        """What was done and refused so far, by reason (only reasons that occurred)."""
        return {k: int(c) for k, c in zip(COUNT_KEYS, self._i[:len(COUNT_KEYS)].tolist()) if c}

    @property
    def grid_step_s(self) -> float:
        return float(self._s[_S_GRID_STEP])

    def _restart(self, track: Track, reason: int) -> None:
        self._i[reason] += 1
        self._i[_C_RESTARTS] += 1
        _reset_segment(self._s, self._i, self._ws)  # compiled by __init__ for these types
        track.reset()

    # -- time ----------------------------------------------------------------------------
    def _sample_time(self, sample: TelemetrySample, track: Track) -> float:
        t_rx = float(sample.t_s)
        boot = float(sample.time_boot_s)
        if not self.vehicle_clock or not math.isfinite(boot):
            return t_rx
        if boot < self._last_boot and self._last_boot - boot < 2.0:
            return boot + self._clock_offset  # a late or repeated packet: out of order
        if (not math.isfinite(self._clock_offset) or boot < self._last_boot
                or abs(t_rx - (boot + self._clock_offset)) > 2.0):
            # First sample, a reboot (the boot clock jumped back) or a clock jump.
            if math.isfinite(self._clock_offset) and self._i[_I_N]:
                self._restart(track, _C_CLOCK)
            self._clock_offset = t_rx - boot
        else:
            # Running minimum of arrival − vehicle time, allowed to creep up 1 ms/s so a
            # slowly drifting clock or a lasting latency change settles again.
            dboot = max(0.0, boot - self._last_boot)
            self._clock_offset = min(self._clock_offset + 1e-3 * dboot, t_rx - boot)
        self._last_boot = boot
        return boot + self._clock_offset

    def _update_rate(self, t: float) -> None:
        if math.isfinite(self._last_rx_t):
            dt = t - self._last_rx_t
            if 0 < dt <= self.max_gap_s:
                self._intervals.append(dt)
                if len(self._intervals) < RATE_WINDOW or self._i[_C_ACCEPTED] % 5 == 0:
                    self._nominal = _median(self._intervals)
        self._last_rx_t = t

    def _measured_step(self) -> float:
        nominal = self._nominal
        if math.isnan(nominal):
            return math.nan
        return self.base_step_s * max(1, round(nominal / self.base_step_s))

    @property
    def nominal_interval_s(self) -> float:
        """Median interval between the last samples (the link's period)."""
        return self._nominal

    # -- the raw vector of a sample -------------------------------------------------------
    def _enu(self, frame: LocalFrame, lat: float, lon: float, alt: float):
        # The tangent-plane projection is linear in degrees: scale factors once per frame.
        if self._frame is not frame:
            e1, n1, _ = frame.to_enu(frame.lat0_deg + 1.0, frame.lon0_deg + 1.0, frame.alt0_m)
            self._frame, self._scale = frame, (float(e1), float(n1))
        dlon = (lon - frame.lon0_deg + 180.0) % 360.0 - 180.0
        return dlon * self._scale[0], (lat - frame.lat0_deg) * self._scale[1], alt - frame.alt0_m

    # -- update ---------------------------------------------------------------------------
    def update(self, sample: TelemetrySample, frame: LocalFrame, track: Track) -> int:
        """Clean one sample into ``track``; return the number of grid rows appended.

        Raises ``TelemetryRejected("out_of_order")`` for a sample not newer than the last,
        ``TelemetryRejected("gps_jump")`` for a position outside its 3σ interval.
        """
        t = self._sample_time(sample, track)
        held = int(self._i[_I_N])
        if held and t <= self._t[held - 1] + 1e-6:
            self._i[_C_OUT_OF_ORDER] += 1
            raise TelemetryRejected("out_of_order", f"t={t:.3f} after {self._t[held - 1]:.3f}")
        self._update_rate(t)
        s = sample
        e, n, u = self._enu(frame, s.lat_deg, s.lon_deg, s.alt_m)
        raw = np.array([
            e, n, u, s.ve_m_s, s.vn_m_s, -s.vd_m_s, s.roll_rad, s.pitch_rad, s.yaw_rad,
            s.press_hpa, s.gyro_x_rad_s, s.gyro_y_rad_s, s.gyro_z_rad_s,
            s.acc_x_m_s2, s.acc_y_m_s2, s.acc_z_m_s2,
        ], dtype=float)
        k = _advance(self._s, self._i, self._t, self._r, self._wv, self._ws, self._p, raw, t,
                     len(self._intervals), self._nominal, self._measured_step(), self._out,
                     self._resid)
        if self._i[_I_RESET]:
            self._i[_I_RESET] = 0
            track.reset()
        if k < 0:
            raise TelemetryRejected(
                "gps_jump", f"position residual {np.round(self._resid, 1).tolist()} m")
        for row in self._out[:k]:
            track.append(row)
        return k


def _median(values) -> float:
    """``np.median`` of a few floats (the middle one, or the mean of the two middle ones)."""
    v = sorted(values)
    n = len(v)
    mid = n // 2
    return float(v[mid]) if n % 2 else (v[mid - 1] + v[mid]) / 2
