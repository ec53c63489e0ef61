"""Trajectory features of one vehicle over a sliding window (paper §III-A, Table II).

In: the vehicle's cleaned ``Track`` (uniform grid, ``monitor.preprocess``). Out: one
feature vector per update, ``FEATURE_NAMES`` in order: 15 signals × {mean, variance,
maximum, minimum, peak-to-valley} = the paper's 75 features, plus ``EXTRA_FEATURES``.

Signals, from the rows ``k``, ``k − L`` and ``k − 2L`` with ``T`` the grid step and ``L`` the
steps in ``BASELINE_S`` (1 s; differences over one grid step would amplify the position
noise by 1/T and make the features depend on the telemetry rate):

====  ===================  ==========================================================
 #    name                 definition
====  ===================  ==========================================================
 1    x_along_m            position along the window's chord (first → newest row)
 2    y_cross_m            \\|position across that chord\\| (bulges in a turn)
 3    z_rel_m              fused altitude (formula (2) + GPS) relative to the window start
 4    v_h_m_s              horizontal speed, first differences (3) over L steps
 5    v_z_m_s              vertical speed, first difference (3) of the fused altitude
 6    course_rate_deg_s    \\|rate of the direction of the (3) velocity\\| (heading *rate*)
 7    roll_abs_deg         \\|roll\\| (ATTITUDE; formula (4) integrating the gyro without it,
                           roll and pitch leaking to level with τ = 10 s)
 8    pitch_deg            pitch (same sources)
 9    yaw_rate_deg_s       \\|rate of the attitude yaw\\| (never the yaw itself)
10    a_along_m_s2         second differences (5) projected on the velocity
11    a_lat_m_s2           \\|second differences (5) across the velocity\\|
12    a_z_m_s2             vertical second difference (5)
13    curvature_1_m        \\|curvature (6)\\| of the points k, k − L, k − 2L (0 when hovering)
14    speed_m_s            resultant (3-D) speed
15    accel_m_s2           resultant (3-D) acceleration
====  ===================  ==========================================================

Signals 1–3 are the paper's positions made relative to the window and to its direction,
6 and 9 replace the absolute heading by its rate, 7, 11 and 13 are taken as magnitudes: the
features do not depend on where the flight happened, on its heading or on the turn's
direction.

Extension beyond the paper (deliberate): ``turned_deg``, the net course change of the
current turning episode (``TurnEpisode``: the course of the velocity over 4 s; an episode
starts when it changed by more than 6° in 3 s and ends when it changed by less than 5° in
5 s for 1.5 s, or reversed; a track restart after a gap of under 10 s continues it),
capped at ``TURNED_CAP_DEG``. A causal monitor cannot tell a turn from the start of an
orbit until the heading has turned half a revolution; with this feature an orbit is
recognised once past 180° although the 4 s window alone looks the same (and a slow orbit
in wind, whose ground course rate falls below a level flight's 3°/s on its upwind side,
stays an orbit). It does not go through the PCA (which would discard one feature
uncorrelated with the 75 others): the classifier appends it, standardised and weighted, to
the principal components.

Window: ``WINDOW_S`` = 4 s of signals (40 rows at 10 Hz, 8 at 2 Hz); a vector is produced
once ``MIN_WINDOW_S`` of signals exist after a (re)start of the track. Per update only the
new rows' signals are computed (``FeatureExtractor``); the batch functions
(``row_signal``, ``position_signals``, ``window_stats``) define the same numbers for tests and training.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .jit import compiled
from .track import COL, Track

WINDOW_S = 4.0
MIN_WINDOW_S = 2.0
BASELINE_S = 1.0
MIN_SPEED_M_S = 1.0          # below: course, course rate and curvature are 0 (hover)
CURVATURE_CAP_1_M = 0.2
TURN_START_DEG = 6.0
TURN_START_S = 3.0
TURN_END_DEG = 5.0
TURN_END_S = 5.0
TURN_END_HOLD_S = 1.5
#: Baseline of the velocity whose course the episode follows (long: low noise at low speed).
TURN_BASELINE_S = 4.0
#: A track restart after a gap shorter than this keeps the turning episode going.
TURN_BRIDGE_S = 10.0
TURNED_CAP_DEG = 400.0
G_M_S2 = 9.80665
#: Roll/pitch integrated from the gyro (formula (4), no ATTITUDE) leak to level with this τ.
GYRO_LEAK_TAU_S = 10.0

SIGNALS: tuple[str, ...] = (
    "x_along_m", "y_cross_m", "z_rel_m",
    "v_h_m_s", "v_z_m_s", "course_rate_deg_s",
    "roll_abs_deg", "pitch_deg", "yaw_rate_deg_s",
    "a_along_m_s2", "a_lat_m_s2", "a_z_m_s2",
    "curvature_1_m", "speed_m_s", "accel_m_s2",
)
#: Signals computed per row (the positional ones 1–3 depend on the window).
ROW_SIGNALS: tuple[str, ...] = SIGNALS[3:]
STATS: tuple[str, ...] = ("mean", "var", "max", "min", "ptp")
EXTRA_FEATURES: tuple[str, ...] = ("turned_deg",)
#: The paper's 75 window statistics (these go through the PCA).
PAPER_FEATURES: tuple[str, ...] = tuple(f"{s}_{st}" for s in SIGNALS for st in STATS)
FEATURE_NAMES: tuple[str, ...] = PAPER_FEATURES + EXTRA_FEATURES


def baseline_steps(step_s: float) -> int:
    """Grid steps ``L`` in the differencing baseline (≥ 1)."""
    return max(1, int(round(BASELINE_S / step_s)))


def curvature_three_points(p1, p2, p3) -> float:
    """Formula (6): ``k = 2·(x₁y₂ + x₂y₃ + x₃y₁ − y₁x₂ − y₂x₃ − y₃x₁) / (a·b·c)``.

    Signed (positive counter-clockwise) curvature of the circle through three points,
    ``a``, ``b``, ``c`` the triangle's sides; 0 for coincident points.
    """
    (x1, y1), (x2, y2), (x3, y3) = p1, p2, p3
    a = math.hypot(x2 - x1, y2 - y1)
    b = math.hypot(x3 - x2, y3 - y2)
    c = math.hypot(x1 - x3, y1 - y3)
    if a * b * c < 1e-9:
        return 0.0
    return 2.0 * (x1 * y2 + x2 * y3 + x3 * y1 - (y1 * x2 + y2 * x3 + y3 * x1)) / (a * b * c)


def integrate_gyro(theta0, rates, step_s: float) -> np.ndarray:
    """Formula (4): ``θ(n) = θ(0) + Σ ω(i)·T`` (attitude when ATTITUDE is missing).

    ``rates`` (N, 3) body rates in rad/s; returns (N, 3) angles after each step.
    """
    return np.asarray(theta0, dtype=float) + np.cumsum(np.asarray(rates, dtype=float) * step_s, axis=0)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def row_signal(cur, mid, old, step_s: float, lag: int) -> list[float]:
    """Signals 4–15 of one row from rows ``k`` (cur), ``k − L`` (mid), ``k − 2L`` (old).

    Rows are full track rows (``monitor.track.COLUMNS``). Attitude entries that are NaN
    give NaN here; ``FeatureExtractor`` fills them by formula (4) first.
    """
    T = lag * step_s
    e0, n0, u0 = cur[1], cur[2], cur[3]
    e1, n1, u1 = mid[1], mid[2], mid[3]
    e2, n2, u2 = old[1], old[2], old[3]
    ve, vn, vz = (e0 - e1) / T, (n0 - n1) / T, (u0 - u1) / T            # (3)
    pve, pvn = (e1 - e2) / T, (n1 - n2) / T
    ae, an, az = (e0 - 2 * e1 + e2) / T ** 2, (n0 - 2 * n1 + n2) / T ** 2, (u0 - 2 * u1 + u2) / T ** 2  # (5)
    vh = math.hypot(ve, vn)
    # Along/across the mean velocity of the two differences (the second difference is
    # centred at k − L, between them).
    me, mn = 0.5 * (ve + pve), 0.5 * (vn + pvn)
    mh = math.hypot(me, mn)
    if mh > 1e-6:
        a_along = (ae * me + an * mn) / mh
        a_lat = abs(an * me - ae * mn) / mh
    else:
        a_along, a_lat = 0.0, math.hypot(ae, an)
    if vh >= MIN_SPEED_M_S and math.hypot(pve, pvn) >= MIN_SPEED_M_S:
        dchi = _wrap_deg(math.degrees(math.atan2(ve, vn) - math.atan2(pve, pvn)))
        course_rate = abs(dchi) / T
        kappa = min(abs(curvature_three_points((e2, n2), (e1, n1), (e0, n0))), CURVATURE_CAP_1_M)
    else:
        course_rate, kappa = 0.0, 0.0
    yaw_rate = abs(_wrap_deg(math.degrees(cur[COL["yaw_rad"]] - mid[COL["yaw_rad"]]))) / T
    return [
        vh, vz, course_rate,
        abs(math.degrees(cur[COL["roll_rad"]])), math.degrees(cur[COL["pitch_rad"]]), yaw_rate,
        a_along, a_lat, az,
        kappa, math.sqrt(ve * ve + vn * vn + vz * vz), math.sqrt(ae * ae + an * an + az * az),
    ]


def position_signals(pos: np.ndarray, velocity_hint=None) -> np.ndarray:
    """Signals 1–3 over a window of positions (W, 3): along / |across| the chord, rel. altitude.

    The chord runs from the first to the newest row; when shorter than 1 m (hover, an
    orbit closing on itself) the direction of ``velocity_hint`` (or east) is used.
    """
    rel = pos - pos[0]
    d = rel[-1, :2]
    length = math.hypot(d[0], d[1])
    if length < 1.0:
        d = np.asarray(velocity_hint if velocity_hint is not None else (1.0, 0.0), dtype=float)[:2]
        length = math.hypot(d[0], d[1])
        if length < 1e-6:
            d, length = np.array([1.0, 0.0]), 1.0
    ux, uy = d[0] / length, d[1] / length
    along = rel[:, 0] * ux + rel[:, 1] * uy
    across = np.abs(rel[:, 1] * ux - rel[:, 0] * uy)
    return np.stack([along, across, rel[:, 2]], axis=1)


def _first_after(t: np.ndarray, value: float) -> int:
    """``np.searchsorted(t, value, side="right")`` for a sorted ``t`` whose tail is usually
    the only part after ``value`` (a few new rows per update)."""
    i = len(t)
    stop = max(0, i - 8)
    while i > stop and t[i - 1] > value:
        i -= 1
    if i == stop and i > 0 and t[i - 1] > value:
        return int(np.searchsorted(t, value, side="right"))
    return i


@compiled
def _window_features(block, out):
    """``window_stats`` of ``position_signals(pos, pos[-1] - pos[-2])`` beside the row
    signals, for a window ``block`` of ring rows ``[t, e, n, u, 12 row signals]`` (W, 16),
    written into ``out[:75]`` (compiled: the same arithmetic, in one pass)."""
    w = block.shape[0]
    n_sig = block.shape[1] - 1
    e0, n0, u0 = block[0, 1], block[0, 2], block[0, 3]
    d0, d1 = block[w - 1, 1] - e0, block[w - 1, 2] - n0
    length = math.hypot(d0, d1)
    if length < 1.0:
        if w > 1:
            d0, d1 = block[w - 1, 1] - block[w - 2, 1], block[w - 1, 2] - block[w - 2, 2]
        else:
            d0, d1 = 1.0, 0.0
        length = math.hypot(d0, d1)
        if length < 1e-6:
            d0, d1, length = 1.0, 0.0, 1.0
    ux, uy = d0 / length, d1 / length
    sig = np.empty((w, n_sig))
    for i in range(w):
        e, n = block[i, 1] - e0, block[i, 2] - n0
        sig[i, 0] = e * ux + n * uy
        sig[i, 1] = abs(n * ux - e * uy)
        sig[i, 2] = block[i, 3] - u0
        for j in range(3, n_sig):
            sig[i, j] = block[i, j + 1]
    for j in range(n_sig):
        total, mx, mn = 0.0, sig[0, j], sig[0, j]
        for i in range(w):
            v = sig[i, j]
            total += v
            if not v <= mx:  # larger, or NaN (which then stays, as in np.maximum)
                mx = v if mx == mx else mx
            if not v >= mn:
                mn = v if mn == mn else mn
        mean = total / w
        ss = 0.0
        for i in range(w):
            c = sig[i, j] - mean
            ss += c * c
        out[5 * j] = mean
        out[5 * j + 1] = ss / w
        out[5 * j + 2] = mx
        out[5 * j + 3] = mn
        out[5 * j + 4] = mx - mn


def window_stats(signals: np.ndarray) -> np.ndarray:
    """Mean, variance, maximum, minimum, peak-to-valley of each column, signal-major.

    ``signals`` (W, S) → (5·S,) ordered ``s0_mean, s0_var, …, s0_ptp, s1_mean, …``.
    """
    mx = signals.max(axis=0)
    mn = signals.min(axis=0)
    mean = signals.mean(axis=0)
    centred = signals - mean
    var = np.einsum("ij,ij->j", centred, centred) / len(signals)
    return np.stack([mean, var, mx, mn, mx - mn], axis=1).reshape(-1)


class TurnEpisode:
    """Net course change of the current turning episode (the ``turned_deg`` extension).

    Fed one row at a time with the velocity over ``TURN_BASELINE_S`` (first differences
    (3); a long baseline keeps the course steady at low ground speed). An episode
    starts when the course has changed by more than ``TURN_START_DEG`` over the last
    ``TURN_START_S`` (counted from there), and ends when it has changed by less than
    ``TURN_END_DEG`` over the last ``TURN_END_S`` for ``TURN_END_HOLD_S`` (straight again)
    or by more than twice that the other way (a reversal). Deliberately the *net* change over windows, not a rate threshold: a slow
    orbit in wind, whose ground course rate swings, stays one episode, and noise on a
    straight leg does not accumulate. Below ``MIN_SPEED_M_S`` the course is undefined and
    is held.
    """

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self._last_raw = math.nan
        self._course = math.nan
        self._straight_since = math.nan
        self._change_short = 0.0
        self._rate = 0.0
        self._last_course_t = math.nan
        self._short: deque[tuple[float, float]] = deque()   # (t, course) of the last TURN_START_S
        self._long: deque[tuple[float, float]] = deque()    # ... of the last TURN_END_S
        self.start_deg = math.nan
        self.sign = 0

    @property
    def turned_deg(self) -> float:
        """Net change since the episode began, plus the change the velocity over
        ``TURN_BASELINE_S`` has not seen yet (it describes the course of half that ago)."""
        if self.sign == 0:
            return 0.0
        lead = max(0.0, self.sign * self._change_short) * (0.5 * TURN_BASELINE_S / TURN_START_S)
        return min(abs(self._course - self.start_deg) + lead, TURNED_CAP_DEG)

    def update(self, t: float, ve: float, vn: float) -> float:
        """Fold in the velocity at time ``t`` (s); returns ``turned_deg``."""
        if math.hypot(ve, vn) >= MIN_SPEED_M_S:
            raw = math.degrees(math.atan2(ve, vn))
            if math.isnan(self._last_raw):
                self._course = raw
            else:
                # Across a gap, unwrap about the change the last course rate predicts.
                gap = t - self._last_course_t
                expect = self._rate * gap if gap > 1.0 else 0.0
                self._course += expect + _wrap_deg(raw - self._last_raw - expect)
            self._last_raw = raw
            self._last_course_t = t
        if math.isnan(self._course):
            return 0.0
        for q, horizon in ((self._short, TURN_START_S), (self._long, TURN_END_S)):
            q.append((t, self._course))
            while q[0][0] < t - horizon - 1e-9:
                q.popleft()
        # A window judges only once it spans (nearly) its length, e.g. not right after a gap.
        short_full = t - self._short[0][0] >= 0.8 * TURN_START_S
        long_full = t - self._long[0][0] >= 0.8 * TURN_END_S
        change_short = self._course - self._short[0][1]
        self._change_short = change_short if short_full else 0.0
        if short_full:
            self._rate = change_short / max(t - self._short[0][0], 1e-6)
        change_long = self._course - self._long[0][1]
        if self.sign == 0:
            if short_full and abs(change_short) > TURN_START_DEG:
                self.sign = 1 if change_short > 0 else -1
                self.start_deg = self._short[0][1]
                self._straight_since = math.nan
        elif not long_full:
            self._straight_since = math.nan
        elif change_long * self.sign < -2.0 * TURN_END_DEG:
            self.sign, self.start_deg = 0, math.nan          # reversed
        elif abs(change_long) < TURN_END_DEG:
            if math.isnan(self._straight_since):
                self._straight_since = t
            elif t - self._straight_since >= TURN_END_HOLD_S:
                self.sign, self.start_deg = 0, math.nan      # straight again
        else:
            self._straight_since = math.nan
        return self.turned_deg


#: Rows of the signal ring (a 4 s window at up to 20 Hz, moved to the front when full).
_RING_ROWS = 512


class FeatureExtractor:
    """Incremental features of one vehicle's track: ``update(track)`` after each append.

    Keeps the per-row signals of the last ``WINDOW_S`` in a ring; a track restart (its
    newest processed row no longer present) restarts the window.
    """

    def __init__(self, window_s: float = WINDOW_S, min_window_s: float = MIN_WINDOW_S):
        self.window_s = float(window_s)
        self.min_window_s = float(min_window_s)
        self.reset()

    def reset(self) -> None:
        self._last_t = math.nan
        # Ring of per-row values [t, e, n, u, 12 row signals], kept contiguous: rows are
        # written at ``_end`` and the block is moved to the front when the buffer is full.
        self._buf = np.empty((_RING_ROWS, 4 + len(ROW_SIGNALS)))
        self._begin = 0
        self._end = 0
        self._turn = TurnEpisode()
        self._att_est = None      # formula (4) state
        self._att_hist: deque[np.ndarray] = deque(maxlen=64)
        self._att_missing = False

    def _attitude(self, row: np.ndarray, step_s: float) -> np.ndarray:
        """Row with its missing attitude filled by formula (4), integrating the gyro from
        the last known attitude (zero when none was ever seen). Roll and pitch leak back
        towards level with ``GYRO_LEAK_TAU_S``: without an accelerometer correction a pure
        sum of noisy rates drifts without bound (only their changes are informative)."""
        row = row.copy()
        gyro = row[COL["gyro_x_rad_s"]:COL["gyro_z_rad_s"] + 1]
        if self._att_est is None:
            self._att_est = np.zeros(3)
        est = np.asarray(self._att_est, dtype=float)
        if np.all(np.isfinite(gyro)):
            est = integrate_gyro(est, gyro[None, :], step_s)[0]
            est[:2] *= 1.0 - min(1.0, step_s / GYRO_LEAK_TAU_S)
        self._att_est = est
        row[COL["roll_rad"]:COL["yaw_rad"] + 1] = est
        return row

    def update(self, track: Track) -> np.ndarray | None:
        """The feature vector at the newest row, or None while the window is too short."""
        data = track.data
        n = len(data)
        if n == 0:
            self.reset()
            return None
        t = data[:, 0]
        if math.isnan(self._last_t):
            start = 0
        else:
            start = _first_after(t, self._last_t)
            if start == 0 or t[start - 1] != self._last_t:
                # The track restarted: a new window, but a short gap keeps the turn going.
                keep_turn = self._turn if 0 < t[0] - self._last_t < TURN_BRIDGE_S else None
                self.reset()
                if keep_turn is not None:
                    self._turn = keep_turn
                start = 0
        if n < 2:
            self._last_t = float(t[-1])
            return None
        step = round(float(t[-1] - t[-2]), 6)  # grid steps are exact; UNIX floats are not
        lag = baseline_steps(step)
        turn_lag = max(1, int(round(TURN_BASELINE_S / step)))
        att0, att1 = COL["roll_rad"], COL["yaw_rad"] + 1
        buf = self._buf
        for k in range(start, n):
            cur = data[k]
            r, p, y = cur[att0:att1].tolist()
            if not (math.isfinite(r) and math.isfinite(p) and math.isfinite(y)):
                cur = self._attitude(cur, step)
                self._att_missing = True
            else:
                self._att_est = (r, p, y)
            self._att_hist.append(cur[att0:att1])
            if k < 2 * lag:
                continue
            mid = data[k - lag]
            if self._att_missing and not np.all(np.isfinite(mid[att0:att1])) \
                    and len(self._att_hist) > lag:
                mid = mid.copy()
                mid[att0:att1] = self._att_hist[-1 - lag]
            # Python floats: the same arithmetic as on numpy scalars, several times faster.
            cur_l = cur.tolist()
            sig = row_signal(cur_l, mid.tolist(), data[k - 2 * lag].tolist(), step, lag)
            back = min(k, turn_lag)
            if self._end == _RING_ROWS:
                keep = self._end - self._begin
                buf[:keep] = buf[self._begin:self._end]
                self._begin, self._end = 0, keep
            buf[self._end] = [cur_l[0], cur_l[1], cur_l[2], cur_l[3], *sig]
            self._end += 1
            far = data[k - back, 1:3].tolist()
            Tb = back * step
            self._turn.update(cur_l[0], (cur_l[1] - far[0]) / Tb, (cur_l[2] - far[1]) / Tb)
        self._last_t = float(t[-1])
        horizon = self._last_t - self.window_s + 1e-6
        # First row at or after the horizon (np.searchsorted 'left'); usually one step on.
        begin, end = self._begin, self._end
        while begin < end and buf[begin, 0] < horizon:
            begin += 1
        self._begin = begin
        if end - begin < 2 or buf[end - 1, 0] - buf[begin, 0] < self.min_window_s - 1e-6:
            return None
        return self._vector()

    def _vector(self) -> np.ndarray:
        """``window_stats`` of ``position_signals`` beside the row signals, plus ``turned_deg``."""
        out = np.empty(len(FEATURE_NAMES))
        _window_features(self._buf[self._begin:self._end], out)
        out[len(PAPER_FEATURES)] = self._turn.turned_deg
        return out

    @property
    def turned_deg(self) -> float:
        return self._turn.turned_deg


def features_of_track(data: np.ndarray, window_s: float = WINDOW_S,
                      min_window_s: float = MIN_WINDOW_S) -> np.ndarray:
    """Batch: the feature vector after each row of ``data`` (N, len(COLUMNS)); rows that
    have none yet are NaN. Runs ``FeatureExtractor`` over a growing track (tests, tools)."""
    track = Track(len(data) + 1)
    fx = FeatureExtractor(window_s, min_window_s)
    out = np.full((len(data), len(FEATURE_NAMES)), np.nan)
    for i, row in enumerate(data):
        track.append(row)
        v = fx.update(track)
        if v is not None:
            out[i] = v
    return out
