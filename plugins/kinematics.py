"""Kinematics stage of the learnt predictors: what the newest seconds of a track say now.

In: a ``Track`` (rows on the uniform grid, ``monitor.track.COLUMNS``). Out: ``Kinematics``
(smoothed position, velocity, course, turn rates and their rates, the fit residual) for
the state-aware predictor, the BP network and the training that fits them; the fits it is
made of (``robust_poly_fit``, ``arc_fit``, ``track_velocities``, ...) serve the baselines.

Compiled: every function below but ``estimate_kinematics`` is a numba kernel
(``monitor.jit``). In numpy, on windows of a few dozen rows, the calls cost more than the
arithmetic: ``estimate_kinematics`` took 278 µs per update, compiled 38 µs (side by side
on one simulated flight). The kernels are plain loops over the rows, with the small normal
equations solved by ``_solve`` (Gaussian elimination with partial pivoting).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from monitor.features import G_M_S2
from monitor.jit import compiled
from monitor.track import COL, Track

_REPAIRED = COL["repaired"]
_ROLL, _PITCH = COL["roll_rad"], COL["pitch_rad"]
_GYRO_X, _GYRO_Y, _GYRO_Z = COL["gyro_x_rad_s"], COL["gyro_y_rad_s"], COL["gyro_z_rad_s"]

#: Largest turn rate (°/s) the course fits report.
MAX_TURN_RATE_DEG_S = 40.0
#: The "recent" turn rate of ``Kinematics`` is fitted over this many newest seconds.
RECENT_OMEGA_S = 1.0
#: Span (s) of body rates averaged for the turn rate of now.
BODY_RATE_S = 0.35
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
#: A reported velocity of exactly zero (GLOBAL_POSITION_INT's cm/s, on all three axes) while
#: the positions move faster than this (m/s) is an autopilot that leaves the field unfilled,
#: not a hover. The tolerance of ``velocity_consistent`` alone accepted it below 2.7 m/s, so
#: such a vehicle setting off from a hover, or climbing straight up, was predicted to stay.
ZERO_REPORT_MAX_SPEED_M_S = 0.5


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


# ---------------------------------------------------------------------------- algebra
@compiled
def _solve(g, b):
    """``g⁻¹ b`` for a small (k, k) ``g`` and (k, m) ``b``, by Gaussian elimination with
    partial pivoting (copies; a singular ``g`` gives non-finite values)."""
    a = g.copy()
    x = b.copy()
    k = a.shape[0]
    for c in range(k):
        p = c
        for r in range(c + 1, k):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if p != c:
            for j in range(k):
                a[c, j], a[p, j] = a[p, j], a[c, j]
            for j in range(x.shape[1]):
                x[c, j], x[p, j] = x[p, j], x[c, j]
        for r in range(c + 1, k):
            f = a[r, c] / a[c, c]
            for j in range(c, k):
                a[r, j] -= f * a[c, j]
            for j in range(x.shape[1]):
                x[r, j] -= f * x[c, j]
    for c in range(k - 1, -1, -1):
        for j in range(x.shape[1]):
            s = x[c, j]
            for r in range(c + 1, k):
                s -= a[c, r] * x[r, j]
            x[c, j] = s / a[c, c]
    return x


@compiled
def _vander(x, k):
    """(n, k) design ``[1, x, x², …]`` of ``x``."""
    a = np.empty((len(x), k))
    for i in range(len(x)):
        pw = 1.0
        for j in range(k):
            a[i, j] = pw
            pw *= x[i]
    return a


@compiled
def _normal_equations(a, w, y, ridge):
    """``(AᵀWA + ridge·I, AᵀWy)`` of an (n, k) design ``a``, weights (n,) (rows of weight 0
    are skipped) and (n, m) targets ``y``."""
    n, k = a.shape
    g = np.zeros((k, k))
    rhs = np.zeros((k, y.shape[1]))
    for i in range(n):
        if w[i] == 0.0:
            continue
        for p in range(k):
            wa = w[i] * a[i, p]
            for q in range(k):
                g[p, q] += wa * a[i, q]
            for c in range(y.shape[1]):
                rhs[p, c] += wa * y[i, c]
    for p in range(k):
        g[p, p] += ridge
    return g, rhs


@compiled
def unwrap(p):
    """``np.unwrap`` (period 2π) of a 1-D array."""
    out = p.astype(np.float64)
    corr = 0.0
    for i in range(1, len(p)):
        dd = p[i] - p[i - 1]
        ddmod = (dd + math.pi) % (2.0 * math.pi) - math.pi
        if ddmod == -math.pi and dd > 0:
            ddmod = math.pi
        if abs(dd) >= math.pi:
            corr += ddmod - dd
        out[i] = p[i] + corr
    return out


@compiled
def weighted_polyfit(x, y, w, degree):
    """Coefficients (lowest order first) of a weighted least-squares polynomial of
    ``degree`` 1 or 2 (normal equations)."""
    if degree == 1:
        sw = 0.0
        sx = 0.0
        sy = 0.0
        for i in range(len(x)):
            sw += w[i]
            sx += w[i] * x[i]
            sy += w[i] * y[i]
        mx, my = sx / sw, sy / sw
        sxx = 0.0
        sxy = 0.0
        for i in range(len(x)):
            dx = x[i] - mx
            sxx += w[i] * dx * dx
            sxy += w[i] * dx * (y[i] - my)
        b = sxy / sxx if sxx > 0 else 0.0
        return np.array([my - b * mx, b])
    y2 = np.empty((len(y), 1))
    y2[:, 0] = y
    g, rhs = _normal_equations(_vander(x, degree + 1), w, y2, 1e-12)
    return _solve(g, rhs)[:, 0].copy()


# ----------------------------------------------------------------------- position fits
@compiled
def robust_poly_fit(t, pos, degree=2, min_threshold_m=3.0, passes=2):
    """Polynomial least squares of (N, 3) positions on time ``t`` (relative to the newest
    row) with glitch rejection: points whose residual exceeds ``max(min_threshold_m,
    median + 3·1.4826·MAD)`` are dropped and the fit repeated. Returns the coefficients
    (3, degree + 1), lowest order first (``p(τ) = c0 + c1 τ + c2 τ²``), the kept mask and
    the RMS radial residual of the kept points."""
    n = len(t)
    k = degree + 1
    a = _vander(t, k)
    keep = np.ones(n, dtype=np.bool_)
    coef = np.zeros((k, 3))
    resid = 1.0
    r = np.empty(n)
    for _ in range(passes + 1):
        nk = 0
        for i in range(n):
            if keep[i]:
                nk += 1
        if nk < degree + 2:
            break
        g, rhs = _normal_equations(a, keep.astype(np.float64), pos, 1e-12)
        coef = _solve(g, rhs)
        all_kept = nk == n
        rk = np.empty(nk)
        m = 0
        ss = 0.0
        for i in range(n):
            d2 = 0.0
            for c in range(3):
                f = -pos[i, c]
                for p in range(k):
                    f += a[i, p] * coef[p, c]
                d2 += f * f
            r[i] = math.sqrt(d2)
            if keep[i]:
                rk[m] = r[i]
                ss += d2
                m += 1
        resid = math.sqrt(ss / nk)
        r_max = rk.max()
        if all_kept and r_max <= min_threshold_m:
            break  # the usual case: nothing near a glitch, no need for the medians
        med = np.median(rk)
        threshold = max(min_threshold_m, med + 3.0 * 1.4826 * np.median(np.abs(rk - med)))
        if r_max <= threshold and all_kept:
            break
        changed = False
        for i in range(n):
            new = r[i] <= threshold
            if new != keep[i]:
                changed = True
                keep[i] = new
        if not changed:
            break
    return coef.T.copy(), keep, resid


@compiled
def fitted_velocity(t, pos):
    """Slope of a least-squares line through (N, 3) positions, and the RMS residual (m)."""
    n = len(t)
    if n < 3:
        return np.zeros(3), 1.0
    tm = t.mean()
    sxx = 0.0
    for i in range(n):
        sxx += (t[i] - tm) ** 2
    if not sxx > 0:
        return np.zeros(3), 1.0
    mean = np.zeros(3)
    for i in range(n):
        for c in range(3):
            mean[c] += pos[i, c]
    mean /= n
    slope = np.zeros(3)
    for i in range(n):
        for c in range(3):
            slope[c] += (t[i] - tm) * (pos[i, c] - mean[c])
    slope /= sxx
    ss = 0.0
    for i in range(n):
        for c in range(3):
            e = pos[i, c] - mean[c] - (t[i] - tm) * slope[c]
            ss += e * e
    return slope, math.sqrt(ss / n)


@compiled
def velocity_consistent(v_rep, v_fit, tolerance_m_s=2.0):
    """Whether a reported velocity agrees with the positions' ``v_fit``: within
    ``tolerance_m_s`` plus a quarter of the speed, and not exactly zero while they move
    (``ZERO_REPORT_MAX_SPEED_M_S``)."""
    d2 = 0.0
    f2 = 0.0
    zero = True
    for c in range(3):
        if not math.isfinite(v_rep[c]):
            return False
        d2 += (v_rep[c] - v_fit[c]) ** 2
        f2 += v_fit[c] ** 2
        zero = zero and v_rep[c] == 0.0
    if zero and f2 > ZERO_REPORT_MAX_SPEED_M_S ** 2:
        return False
    return math.sqrt(d2) <= tolerance_m_s + 0.25 * math.sqrt(f2)


@compiled
def local_slope_velocity(t, pos, half_window=4):
    """(N, 3) velocities: the slope of a least-squares line through the rows within
    ±``half_window`` of each row (fewer at the ends, so the newest uses only the past)."""
    n = len(t)
    v = np.zeros((n, 3))
    t_end = t[n - 1]
    for i in range(n):
        lo, hi = max(i - half_window, 0), min(i + half_window + 1, n)
        m = float(hi - lo)
        st = stt = 0.0
        sx = np.zeros(3)
        stx = np.zeros(3)
        for j in range(lo, hi):
            tc = t[j] - t_end
            st += tc
            stt += tc * tc
            for c in range(3):
                sx[c] += pos[j, c]
                stx[c] += tc * pos[j, c]
        den = m * stt - st * st
        if den > 1e-12:
            for c in range(3):
                v[i, c] = (m * stx[c] - st * sx[c]) / den
    return v


#: The newest rows the reported velocity is checked against.
CHECK_ROWS = 20


@compiled
def track_velocities(rows, use_reported_velocity=True):
    """(N, 3) velocities of ``rows``: the reported ones when the newest agrees with the
    positions (rows without one take the position slope), else local position slopes.
    Also whether the reported velocity was used."""
    n = len(rows)
    if not (use_reported_velocity and n >= 3):
        return velocities_against(rows, None)
    first = max(n - CHECK_ROWS, 0)
    t, pos = rows[first:, 0], rows[first:, 1:4]
    if n - first >= 5:
        return velocities_against(rows, tangent_velocity(t, pos))
    return velocities_against(rows, fitted_velocity(t, pos)[0])


@compiled
def tangent_velocity(t, pos):
    """The velocity at the newest of (N >= 4, 3) positions: the end slope of a robust
    quadratic through them (a line's slope is the chord's, off in a turn)."""
    coef, _, _ = robust_poly_fit(t - t[-1], pos, 2, 3.0, 2)
    return coef[:, 1].copy()


@compiled
def velocities_against(rows, v_positions):
    """``track_velocities`` given the positions' velocity at the newest row
    (``v_positions``; None: do not use the reported velocities)."""
    n = len(rows)
    t = rows[:, 0]
    pos = rows[:, 1:4]
    step = t[n - 1] - t[n - 2] if n > 1 else 0.1
    half = max(2, int(round(0.5 / max(step, 1e-3))))
    if v_positions is not None and velocity_consistent(rows[n - 1, 4:7], v_positions, 2.0):
        vel = rows[:, 4:7].copy()
        good = np.ones(n, dtype=np.bool_)
        all_good = True
        for i in range(n):
            for c in range(3):
                if not math.isfinite(vel[i, c]):
                    good[i] = False
                    all_good = False
        if not all_good:
            slopes = local_slope_velocity(t, pos, half)
            for i in range(n):
                if not good[i]:
                    vel[i] = slopes[i]
        return vel, True
    return local_slope_velocity(t, pos, half), False


@compiled
def _arc_columns(tau, w):
    """``∫₀^τ R(wu) du = [[a, −b], [b, a]]``: the columns a, b (series near w = 0)."""
    wt = w * tau
    if abs(w) < 1e-3:
        return tau * (1.0 - wt * wt / 6.0), tau * wt / 2.0
    return np.sin(wt) / w, (1.0 - np.cos(wt)) / w


@compiled
def arc_fit(tc, pos_h, omega, iterations=3, max_turn_rate=math.radians(MAX_TURN_RATE_DEG_S)):
    """Least-squares constant-turn arc through (N, 2) E–N positions at times ``tc`` (≤ 0,
    newest last): ``p(τ) = p₀ + ∫₀^τ R(ωu) du · v₀``, solved for the newest position p₀,
    velocity v₀ and turn rate ω by Gauss–Newton from ``omega``. Returns (p₀, v₀, ω, RMS).

    Its velocity is steadier than a quadratic's end slope (one parameter fewer per axis
    pair) and, unlike a line's, does not lag in a steady turn."""
    n = len(tc)
    e, nn = pos_h[:, 0], pos_h[:, 1]
    w = omega
    a, b = _arc_columns(tc, w)
    x = np.zeros(5)
    jac = np.zeros((2 * n, 5))
    y = np.empty(2 * n)
    resid = np.empty((2 * n, 1))
    ones = np.ones(2 * n)
    for i in range(n):
        jac[i, 0] = 1.0
        jac[n + i, 1] = 1.0
        y[i], y[n + i] = e[i], nn[i]
    for it in range(iterations + 1):
        for i in range(n):
            jac[i, 2], jac[i, 3] = a[i], -b[i]
            jac[n + i, 2], jac[n + i, 3] = b[i], a[i]
        k = 4 if it == 0 else 5
        if it > 0:
            wt = w * tc
            if abs(w) < 1e-3:
                da, db = -w * tc ** 3 / 3.0, tc * tc / 2.0 - w * w * tc ** 4 / 8.0
            else:
                da, db = (tc * np.cos(wt) - a) / w, (tc * np.sin(wt) - b) / w
            for i in range(n):
                jac[i, 4] = da[i] * x[2] - db[i] * x[3]
                jac[n + i, 4] = db[i] * x[2] + da[i] * x[3]
        # Normal equations of the linear problem (p₀, v₀ at this ω; it 0) or of the
        # Gauss–Newton step in all five (the residual of the linear part at x).
        for i in range(2 * n):
            ri = y[i]
            if it > 0:
                for p in range(4):
                    ri -= jac[i, p] * x[p]
            resid[i, 0] = ri
        g, rhs = _normal_equations(jac[:, :k], ones, resid, 1e-9)
        sol = _solve(g, rhs)[:, 0]
        if it == 0:
            x[:4] = sol
            x[4] = w
            continue
        x += sol
        x[4] = min(max(x[4], -max_turn_rate), max_turn_rate)
        w = x[4]
        a, b = _arc_columns(tc, w)
        if abs(sol[4]) < 1e-5:
            break
    ss = 0.0
    for i in range(n):
        fe = x[0] + a[i] * x[2] - b[i] * x[3] - e[i]
        fn = x[1] + b[i] * x[2] + a[i] * x[3] - nn[i]
        ss += fe * fe + fn * fn
    return x[0:2].copy(), x[2:4].copy(), w, math.sqrt(ss / n)


# -------------------------------------------------------------------------- turn rates
@compiled
def body_turn_rate(rows, tc, omega, speed_m_s=0.0):
    """Whether the body rates tell the turn rate now, that rate (rad/s, counter-clockwise)
    and its rate of change (rad/s²), from the body rates and attitude of the newest
    ``BODY_RATE_S`` (at least the newest row).

    The turn rate is the Euler yaw rate ``ψ̇ = (q sin φ + r cos φ)/cos θ``, negated (ψ is
    clockwise). It has none of the lag of a rate fitted to the course. Its rate of change
    comes from the roll rate ``φ̇ = p + (q sin φ + r cos φ) tan θ`` through the banked turn
    ``ω = −g tan φ / v``: ``ω̇ = −g φ̇ / (v cos² φ)``, which sees a turn start or roll out
    while the yaw rate has barely moved (0 without a roll gyro or below 3 m/s).

    The heading is not the course: it only stands for it when, over the window, the
    heading turned like the course (``omega``) did, as when the vehicle faces where it
    flies (a fixed-wing, a multicopter whose yaw follows its course). Otherwise — a
    camera drone yawing on its own, no IMU — False."""
    n = len(rows)
    idx = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        phi, th, q, r = rows[i, _ROLL], rows[i, _PITCH], rows[i, _GYRO_Y], rows[i, _GYRO_Z]
        if (math.isfinite(phi) and math.isfinite(th) and math.isfinite(q) and math.isfinite(r)
                and abs(th) < 1.2):
            idx[m] = i
            m += 1
    if m < 3:
        return False, 0.0, 0.0
    yaw_rate = np.empty(m)
    total = 0.0
    for j in range(m):
        i = idx[j]
        phi = rows[i, _ROLL]
        yaw_rate[j] = -(rows[i, _GYRO_Y] * math.sin(phi) + rows[i, _GYRO_Z] * math.cos(phi)) / math.cos(rows[i, _PITCH])
        total += yaw_rate[j]
    if abs(total / m - omega) > max(math.radians(6.0), 0.5 * abs(omega)):
        return False, 0.0, 0.0
    since = min(-BODY_RATE_S, tc[idx[m - 1]])  # at a low rate, the newest row alone
    now = 0.0
    count = 0
    roll_finite = True
    for j in range(m):
        if tc[idx[j]] >= since:
            now += yaw_rate[j]
            count += 1
            roll_finite = roll_finite and math.isfinite(rows[idx[j], _GYRO_X])
    omega_dot = 0.0
    if speed_m_s > 3.0 and roll_finite:
        s = 0.0
        for j in range(m):
            i = idx[j]
            if tc[i] >= since:
                ph, tn = rows[i, _ROLL], rows[i, _PITCH]
                roll_rate = rows[i, _GYRO_X] + (rows[i, _GYRO_Y] * math.sin(ph)
                                                + rows[i, _GYRO_Z] * math.cos(ph)) * math.tan(tn)
                s += -G_M_S2 * roll_rate / math.cos(ph) ** 2
        omega_dot = s / count / speed_m_s
    return True, now / count, omega_dot


@compiled
def turning_episode(rows, omega, min_rate_deg_s=2.0, step_s=1.0, baseline_s=2.0):
    """Heading change (rad, signed) since the current turn in the sense of ``omega`` began,
    over ``rows`` (the track's last ``window_s``).

    Headings from ``baseline_s`` position differences every ``step_s``; walking back from the newest,
    the episode ends where the heading rate falls below ``min_rate_deg_s`` or turns the
    other way."""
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
    sign = 1.0 if omega > 0 else -1.0
    k = len(grid) - 1
    while k > 0:
        rate = (heading[k] - heading[k - 1]) / step_s
        if not (sign * rate > math.radians(min_rate_deg_s) and moving[k] and moving[k - 1]):
            break
        k -= 1
    # The newest difference lags the present by half the baseline: add that much turn.
    lag = omega * baseline_s / 2.0
    return heading[-1] - heading[k] + lag if k < len(grid) - 1 else lag


# ------------------------------------------------------------------------- kinematics
@compiled
def precise_positions(rows, tc):
    """Whether the track's newest second of positions is precise (``PRECISE_SECOND_DIFF_M``,
    ``PRECISE_MIN_ROWS``); never across a repaired (interpolated, hence smooth) row."""
    n = len(rows)
    first = n
    while first > 0 and tc[first - 1] >= -1.0 - 1e-9:
        first -= 1
    if n - first < PRECISE_MIN_ROWS:
        return False
    ss = 0.0
    for i in range(first, n):
        if rows[i, _REPAIRED] > 0:
            return False
        if i >= first + 2:
            for c in (1, 2):
                d2 = rows[i, c] - 2.0 * rows[i - 1, c] + rows[i - 2, c]
                ss += d2 * d2
    return math.sqrt(ss / (n - first - 2)) < PRECISE_SECOND_DIFF_M


@compiled
def _kinematics(rows, use_reported_velocity, wmax, with_rates, long_rows):
    n = len(rows)
    dt = (rows[-1, 0] - rows[0, 0]) / (n - 1) if n >= 2 else 0.1  # the mean grid step
    zeros = np.zeros(3)
    if n < 5:
        p = rows[-1, 1:4].copy() if n else np.zeros(3)
        if n >= 3:
            v, resid = fitted_velocity(rows[:, 0], rows[:, 1:4])
        else:
            v, resid = np.zeros(3), 2.0
        sp = math.hypot(v[0], v[1])
        return (p, v, zeros, sp, math.atan2(v[1], v[0]), 0.0, 0.0, 0.0, 0.0, max(resid, 1.0), dt,
                0.0, 0.0, 0.0, 0.0)
    tc = rows[:, 0] - rows[-1, 0]
    coef, keep, resid = robust_poly_fit(tc, rows[:, 1:4], 2, 3.0, 2)
    p0, v, acc = coef[:, 0].copy(), coef[:, 1].copy(), 2.0 * coef[:, 2]
    if use_reported_velocity and n <= CHECK_ROWS:  # the check's own fit: the one just made
        vels, reported = velocities_against(rows, v.copy())
    else:
        vels, reported = track_velocities(rows, use_reported_velocity)
    if reported:
        v = vels[-1].copy()
    sp_series = np.hypot(vels[:, 0], vels[:, 1])
    sp = math.hypot(v[0], v[1])
    precise = (not reported) and precise_positions(rows, tc)
    min_speed = PRECISE_MIN_SPEED_M_S if precise else COURSE_MIN_SPEED_M_S
    omega = omega_dot = a_long = omega_se = omega_recent = 0.0
    theta = math.atan2(v[1], v[0])
    use = keep & (sp_series > min_speed)
    n_use = use.sum()
    if sp > min_speed and n_use >= 4:
        tu = tc[use]
        heading = unwrap(np.arctan2(vels[use, 1], vels[use, 0]))
        w = sp_series[use]
        # np.polynomial's polyfit weights the residuals by w (least squares of w·r), i.e.
        # w² here: keep that weighting.
        w2 = w * w
        hc = weighted_polyfit(tu, heading, w2, 1)
        omega = min(max(hc[1], -wmax), wmax)
        sw2 = w2.sum()
        sxx = (w2 * (tu - (w2 * tu).sum() / sw2) ** 2).sum()
        if n_use > 2 and sxx > 0:
            # Residual wobble (gusts, noise) as the slope's standard error; rows are
            # correlated at high rates, so count one independent sample per 0.5 s.
            r = heading - hc[0] - hc[1] * tu
            n_eff = max(3.0, min(n_use, (tu[-1] - tu[0]) / 0.5 + 1))
            omega_se = math.sqrt((w2 * r * r).sum() / sw2 / max(n_eff - 2, 1) * sw2 / sxx)
        recent = tu >= -RECENT_OMEGA_S
        if recent.sum() >= 3:
            omega_recent = min(max(weighted_polyfit(tu[recent], heading[recent], w2[recent], 1)[1], -wmax), wmax)
        else:
            omega_recent = omega
        if with_rates and n_use >= 12:
            hc2 = weighted_polyfit(tu, heading, w2, 2)
            omega_dot = min(max(2.0 * hc2[2], -0.2), 0.2)
        a_long = weighted_polyfit(tu, sp_series[use], np.ones(n_use), 1)[1]
    if (not reported) and keep.sum() >= 5 and sp > min_speed:
        # No usable reported velocity: a turning arc through the positions (five parameters
        # where a quadratic has six, so a steadier end slope; a line's lags in a turn), over
        # the newest PRECISE_ARC_WINDOW_S only when the positions are precise.
        arc = keep
        if precise:
            short = keep & (tc >= -PRECISE_ARC_WINDOW_S - 1e-9)
            if short.sum() >= 5:
                arc = short
        pa, va, omega, _ = arc_fit(tc[arc], rows[arc, 1:3], omega, 3, wmax)
        p0[0:2] = pa
        v[0:2] = va
        sp = math.hypot(v[0], v[1])
        theta = math.atan2(v[1], v[0])
    known, omega_now, omega_dot_now = body_turn_rate(rows, tc, omega, sp)
    if not known:
        omega_now, omega_dot_now = omega_recent, 0.0
    turned = turning_episode(long_rows, omega, 2.0, 1.0, 2.0) if abs(omega) > math.radians(2.0) else 0.0
    return (p0, v, acc, sp, theta, omega, a_long, omega_dot, turned, resid, dt, omega_se,
            omega_recent, omega_now, omega_dot_now)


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
    ``turned``: ``turning_episode`` over the last ``turn_window_s``.
    """
    rows = track.tail(window_s)
    if len(rows) < MIN_FIT_ROWS:  # a slow link (1 Hz): the window stretches to enough rows
        rows = track.data[-MIN_FIT_ROWS:]
    out = _kinematics(rows, use_reported_velocity, math.radians(max_turn_rate_deg_s), with_rates,
                      track.tail(turn_window_s))
    return Kinematics(*out)
