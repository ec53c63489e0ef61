"""Streaming preprocessing of one vehicle's telemetry (paper §II-B): reject, repair, smooth.

In: ``TelemetrySample`` (already range-checked by ``monitor.convert``), the vehicle's
``LocalFrame`` and its ``Track``. Out: cleaned rows appended to the track on a uniform
time grid (columns ``monitor.track.COLUMNS``); ``TelemetryRejected`` for a refused sample.

The three steps of §II-B, each a pure function below, chained by ``StreamingPreprocessor``:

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
   for ``SHADOW_KEEP_S`` afterwards the abandoned track is dead-reckoned by the velocity,
   and a sample back on it restarts there at once (overlapping glitches that outlasted
   ``reacquire_s``).
   A position outlier refuses the whole sample (``TelemetryRejected("gps_jump")``); a
   pressure or attitude outlier only blanks that channel, which is then repaired (two
   pressure outliers in a row that agree with each other move the reference instead: the
   odd one was the reference, e.g. a pressure held over a dropout). The reported velocity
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
from .track import Track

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

# Raw channel layout of an accepted sample (before the grid).
_E, _N, _U = 0, 1, 2
_GROUPS = {  # name: (first, stop) in the raw vector
    "pos": (0, 3), "vel": (3, 6), "att": (6, 9), "press": (9, 10),
    "gyro": (10, 13), "acc": (13, 16),
}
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
    nodes = [newest]
    if newest == 0 or count == 1:
        return nodes
    nodes.append(newest - 1)
    spacing = times[newest] - times[newest - 1]
    j = newest - 2
    while len(nodes) < count and j >= 0:
        if times[nodes[-1]] - times[j] >= 0.999 * spacing:
            nodes.append(j)
        j -= 1
    return nodes


# ---------------------------------------------------------------------------------------
# The streaming class
# ---------------------------------------------------------------------------------------

class _Window:
    """Sliding window of accepted residual vectors for the 3σ rule (running sums, O(1)).

    Values are sequences of ``width`` floats; the sums are kept as Python floats (the same
    element-wise additions as numpy's, without its per-call cost on 3-element arrays)."""

    def __init__(self, width: int):
        self.values: deque = deque()
        self.width = width
        self._sum = [0.0] * width
        self._sq = [0.0] * width
        self._appended = 0

    def append(self, value) -> None:
        self.values.append(value)
        s, q = self._sum, self._sq
        for i, v in enumerate(value):
            s[i] += v
            q[i] += v * v
        if len(self.values) > SIGMA_WINDOW:
            old = self.values.popleft()
            for i, v in enumerate(old):
                s[i] -= v
                q[i] -= v * v
            self._appended += 1
            if self._appended % SIGMA_WINDOW == 0:  # shed accumulated rounding
                arr = np.asarray(self.values, dtype=float)
                self._sum, self._sq = arr.sum(axis=0).tolist(), (arr * arr).sum(axis=0).tolist()

    def bounds(self, k: float, floor):
        """``sigma_bounds`` of the window (the floors alone, doubled, while it fills), as
        lists ``(low, high)``; ``floor`` holds one half-width floor per component."""
        n = len(self.values)
        if n < SIGMA_MIN_COUNT:
            return [-f * 2.0 for f in floor], [f * 2.0 for f in floor]
        low, high = [], []
        for s, q, f in zip(self._sum, self._sq, floor):
            mean = s / n
            half = max(k * math.sqrt(max(q / n - mean * mean, 0.0)), f)
            low.append(mean - half)
            high.append(mean + half)
        return low, high

    def rms(self) -> list[float]:
        n = len(self.values)
        if n < SIGMA_MIN_COUNT:
            return [math.nan] * self.width
        return [math.sqrt(max(q / n, 0.0)) for q in self._sq]


def _inside(values, low, high, slack: float) -> bool:
    """Every value within ``[low − slack, high + slack]`` (False for NaN)."""
    for v, lo, hi in zip(values, low, high):
        if not (v >= lo - slack and v <= hi + slack):
            return False
    return True


def _finite(values) -> bool:
    for v in values:
        if not math.isfinite(v):
            return False
    return True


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
        self.sigma_k = float(sigma_k)
        self.position_floor_m = float(position_floor_m)
        self.altitude_floor_m = float(altitude_floor_m)
        self.accel_slack_m_s2 = float(accel_slack_m_s2)
        self.reacquire_s = float(reacquire_s)
        self.smooth_tau_s = float(smooth_tau_s)
        self.smooth_threshold_sigma = float(smooth_threshold_sigma)
        self.baro_tau_s = float(baro_tau_s)
        self.vehicle_clock = bool(vehicle_clock)
        self.counts: dict[str, int] = {}
        self.grid_step_s = self.base_step_s
        self._intervals: deque[float] = deque(maxlen=RATE_WINDOW)
        self._last_rx_t = -math.inf
        self._clock_offset = math.nan
        self._last_boot = math.nan
        self._frame: LocalFrame | None = None
        self._shadow: list | None = None   # baseline abandoned by the last re-acquisition
        self._scale = (1.0, 1.0)
        self._nominal = math.nan
        self._restart_state()

    # -- bookkeeping ---------------------------------------------------------------------
    def _count(self, key: str, n: int = 1) -> None:
        self.counts[key] = self.counts.get(key, 0) + n

    def _restart_state(self) -> None:
        self._times: list[float] = []
        self._raw: list[np.ndarray] = []
        self._grid_next = math.nan
        self._last_accept_t = -math.inf
        self._rejected_since_accept = False
        self._pos_window = _Window(3)
        self._press_window = _Window(1)
        self._press_rejected: tuple[float, float, float] | None = None
        self._att_window = _Window(3)
        self._vel_trusted = True     # until the positions disagree with the velocity
        self._vel_mismatch = math.nan
        self._ab_pos = None          # position-only α-β tracker (trust check, fallback)
        self._ab_vel = [0.0, 0.0, 0.0]
        self._y = None               # smoothed e, n
        self._u = math.nan           # fused altitude
        self._zb_prev = math.nan
        self._att_y = None
        self._last_row = None

    def _restart(self, track: Track, reason: str) -> None:
        self._count(reason)
        self._count("restarts")
        track.reset()
        self._restart_state()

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
            if math.isfinite(self._clock_offset) and self._times:
                self._restart(track, "clock_resync")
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
                if len(self._intervals) < RATE_WINDOW or self.counts.get("accepted", 0) % 5 == 0:
                    self._nominal = _median(self._intervals)
        self._last_rx_t = t

    def _measured_step(self) -> float:
        nominal = self._nominal
        if math.isnan(nominal):
            return math.nan
        return self.base_step_s * max(1, round(nominal / self.base_step_s))

    def _rate_changed(self) -> bool:
        """A lasting change of link rate: the median interval is more than 30 % away from
        the grid step and rounds to another step (jitter around 3 Hz does not flap)."""
        if len(self._intervals) < 5 or math.isnan(self._grid_next):
            return False
        nominal = self.nominal_interval_s
        step = self._measured_step()
        return abs(nominal - self.grid_step_s) > 0.3 * self.grid_step_s and \
            abs(step - self.grid_step_s) > 1e-9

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

    def _raw_vector(self, s: TelemetrySample, frame: LocalFrame) -> np.ndarray:
        e, n, u = self._enu(frame, s.lat_deg, s.lon_deg, s.alt_m)
        yaw = s.yaw_rad
        if self._raw and math.isfinite(yaw):
            prev = float(self._raw[-1][8])
            if math.isfinite(prev):
                yaw = prev + ((yaw - prev + math.pi) % (2.0 * math.pi) - math.pi)  # wrap_pi
        return np.array([
            float(e), float(n), float(u),
            s.ve_m_s, s.vn_m_s, -s.vd_m_s,
            s.roll_rad, s.pitch_rad, yaw,
            s.press_hpa,
            s.gyro_x_rad_s, s.gyro_y_rad_s, s.gyro_z_rad_s,
            s.acc_x_m_s2, s.acc_y_m_s2, s.acc_z_m_s2,
        ], dtype=float)

    # -- 3σ gates -----------------------------------------------------------------------
    def _velocity_for(self, raw: np.ndarray) -> list[float] | None:
        """Trapezoid velocity between the last accepted sample and ``raw`` (trusted only)."""
        if not self._vel_trusted:
            return None
        v0, v1 = self._raw[-1][3:6].tolist(), raw[3:6].tolist()
        if not (_finite(v0) and _finite(v1)):
            return None
        return [0.5 * (a + b) for a, b in zip(v0, v1)]

    def _position_residual(self, raw: np.ndarray, t: float, velocity) -> list[float]:
        dt = t - self._times[-1]
        v = self._ab_vel if velocity is None else velocity
        return [p - (p0 + vi * dt)
                for p, p0, vi in zip(raw[0:3].tolist(), self._raw[-1][0:3].tolist(), v)]

    def _gate_position(self, raw: np.ndarray, t: float) -> tuple[bool, list[float]]:
        dt = t - self._times[-1]
        floor = (self.position_floor_m, self.position_floor_m, self.altitude_floor_m)
        low, high = self._pos_window.bounds(self.sigma_k, floor)
        v_rep = self._velocity_for(raw)
        # A trapezoid of reported velocities is exact for constant acceleration, so only a
        # little slack is needed with them; the α-β fallback lags a manoeuvre.
        accel = 0.5 if v_rep is not None else self.accel_slack_m_s2
        slack = accel * dt * dt
        resid = self._position_residual(raw, t, v_rep)
        ok = _inside(resid, low, high, slack)
        if not ok and len(self._times) < 10:
            # Warm-up: whether the reported velocity can be trusted is not known yet.
            if len(self._times) < 3:
                return True, [r * 0.0 for r in resid]
            alt = self._position_residual(raw, t, None)
            slack = self.accel_slack_m_s2 * dt * dt
            if _inside(alt, low, high, slack):
                return True, alt
        return ok, resid

    def _gate_channels(self, raw: np.ndarray, t: float) -> None:
        """Blank a pressure or attitude value outside its 3σ interval (then repaired)."""
        j = self._last_valid(_GROUPS["press"])
        if math.isfinite(raw[9]) and j is not None:
            prev, dt = self._raw[j], t - self._times[j]
            dz = _baro_altitude(float(raw[9])) - _baro_altitude(float(prev[9]))
            vu = float(raw[5]) if math.isfinite(raw[5]) and self._vel_trusted else self._ab_vel[2]
            r = dz - vu * dt
            low, high = self._press_window.bounds(self.sigma_k, (2.0,))
            slack = self.accel_slack_m_s2 * dt * dt
            if r < low[0] - slack or r > high[0] + slack:
                if self._press_consistent(raw, t, low, high):
                    # Two outliers in a row that agree with each other: the reference was
                    # the odd one (e.g. a pressure held over from before a dropout).
                    self._press_rejected = None
                else:
                    self._press_rejected = (t, float(raw[9]), float(vu))
                    raw[9] = math.nan
                    self._count("pressure_outlier")
            else:
                self._press_rejected = None
                self._press_window.append((r,))
        j = self._last_valid(_GROUPS["att"])
        att = raw[6:9].tolist()
        if j is not None and _finite(att):
            prev, dt = self._raw[j][6:9].tolist(), t - self._times[j]
            two_pi = 2.0 * math.pi
            r = [(a - b + math.pi) % two_pi - math.pi for a, b in zip(att, prev)]  # wrap_pi
            f = 0.3 + 1.5 * dt
            low, high = self._att_window.bounds(self.sigma_k, (f, f, f))
            if not _inside(r, low, high, 0.0):
                raw[6:9] = math.nan
                self._count("attitude_outlier")
            else:
                self._att_window.append(r)

    # -- re-acquisition shadow -------------------------------------------------------------
    def _shadow_from_baseline(self, t: float):
        """The abandoned baseline dead-reckoned to ``t``: (t, position, velocity)."""
        v = self._raw[-1][3:6] if (self._vel_trusted and np.all(np.isfinite(self._raw[-1][3:6]))) \
            else self._ab_vel
        v = np.asarray(v, dtype=float)
        return [t, self._raw[-1][0:3] + v * (t - self._times[-1]), v.copy(), t]

    def _advance_shadow(self, raw: np.ndarray, t: float) -> None:
        if self._shadow is None:
            return
        t0, pos, v, since = self._shadow
        if t - since > SHADOW_KEEP_S:
            self._shadow = None
            return
        v1 = raw[3:6] if (self._vel_trusted and np.all(np.isfinite(raw[3:6]))) else v
        self._shadow = [t, pos + 0.5 * (v + v1) * (t - t0), np.asarray(v1, float).copy(), since]

    def _shadow_fits(self, raw: np.ndarray) -> bool:
        if self._shadow is None:
            return False
        d = raw[0:3] - self._shadow[1]
        return bool(abs(d[0]) < self.position_floor_m and abs(d[1]) < self.position_floor_m
                    and abs(d[2]) < self.altitude_floor_m)

    def _press_consistent(self, raw: np.ndarray, t: float, low, high) -> bool:
        if self._press_rejected is None:
            return False
        t0, p0, vu0 = self._press_rejected
        dt = t - t0
        r = _baro_altitude(float(raw[9])) - _baro_altitude(p0) - vu0 * dt
        return bool(low[0] - self.accel_slack_m_s2 * dt * dt <= r <= high[0] + self.accel_slack_m_s2 * dt * dt)

    def _last_valid(self, group: tuple[int, int]) -> int | None:
        """Index of the newest of the last 8 accepted samples whose ``group`` is finite."""
        a, b = group
        for j in range(len(self._raw) - 1, max(-1, len(self._raw) - 9), -1):
            if _finite(self._raw[j][a:b].tolist()):
                return j
        return None

    # -- velocity trust / α-β tracker ------------------------------------------------------
    def _update_tracker(self, raw: np.ndarray, dt: float) -> None:
        vals = raw[0:6].tolist()
        pos = vals[0:3]
        if self._ab_pos is None:
            self._ab_pos = pos
            return
        alpha, beta = 0.5, 0.15
        gain = beta / max(dt, 1e-3)
        ab_pos, ab_vel = [], []
        for p, p0, v0 in zip(pos, self._ab_pos, self._ab_vel):
            pred = p0 + v0 * dt
            innov = p - pred
            ab_pos.append(pred + alpha * innov)
            ab_vel.append(v0 + gain * innov)
        self._ab_pos, self._ab_vel = ab_pos, ab_vel
        vrep = vals[3:6]
        if _finite(vrep):
            de, dn = vrep[0] - ab_vel[0], vrep[1] - ab_vel[1]
            mismatch = math.sqrt(de * de + dn * dn)
            speed = math.sqrt(ab_vel[0] * ab_vel[0] + ab_vel[1] * ab_vel[1])
            tol = 3.0 + 0.3 * speed
            g = 1.0 - math.exp(-dt / 2.0)
            self._vel_mismatch = mismatch if not math.isfinite(self._vel_mismatch) else (
                self._vel_mismatch + g * (mismatch - self._vel_mismatch))
            if len(self._times) >= 10:
                self._vel_trusted = self._vel_mismatch < tol
            else:
                self._vel_trusted = True
        else:
            self._vel_trusted = False
            self._vel_mismatch = math.nan

    # -- update ---------------------------------------------------------------------------
    def update(self, sample: TelemetrySample, frame: LocalFrame, track: Track) -> int:
        """Clean one sample into ``track``; return the number of grid rows appended.

        Raises ``TelemetryRejected("out_of_order")`` for a sample not newer than the last,
        ``TelemetryRejected("gps_jump")`` for a position outside its 3σ interval.
        """
        t = self._sample_time(sample, track)
        if self._times and t <= self._times[-1] + 1e-6:
            self._count("out_of_order")
            raise TelemetryRejected("out_of_order", f"t={t:.3f} after {self._times[-1]:.3f}")
        self._update_rate(t)
        raw = self._raw_vector(sample, frame)

        if self._times and t - self._times[-1] > self.max_gap_s:
            self._restart(track, "gaps")
            raw = self._raw_vector(sample, frame)
        elif self._times:
            ok, resid = self._gate_position(raw, t)
            self._advance_shadow(raw, t)
            if not ok:
                if self._shadow_fits(raw):
                    # The last re-acquisition had locked onto a long glitch: the position
                    # is back on the track dead-reckoned from before it.
                    self._shadow = None
                    self._restart(track, "reacquired")
                    raw = self._raw_vector(sample, frame)
                elif t - self._last_accept_t > self.reacquire_s:
                    self._shadow = self._shadow_from_baseline(t)
                    self._restart(track, "reacquired")
                    raw = self._raw_vector(sample, frame)
                else:
                    self._rejected_since_accept = True
                    self._count("gps_jump")
                    raise TelemetryRejected(
                        "gps_jump", f"position residual {np.round(resid, 1).tolist()} m")
            else:
                self._pos_window.append(resid)
                self._gate_channels(raw, t)

        if self._rate_changed() and self._times:
            self.grid_step_s = self._measured_step()
            self._restart(track, "rate_changes")
            raw = self._raw_vector(sample, frame)

        dt_prev = t - self._times[-1] if self._times else 0.0
        gap_repaired = self._rejected_since_accept or (
            bool(self._times) and dt_prev > 1.5 * max(self.nominal_interval_s, 1e-9))
        self._times.append(t)
        self._raw.append(raw)
        if len(self._times) > 120:  # ≥ 2·max_gap at 10 Hz plus room for node selection
            del self._times[:40], self._raw[:40]
        self._last_accept_t = t
        self._rejected_since_accept = False
        self._count("accepted")
        self._update_tracker(raw, dt_prev)

        if math.isnan(self._grid_next):
            if len(self._intervals) < 3 and not self.counts.get("restarts"):
                return 0  # the link's rate is not known yet
            if len(self._intervals) >= 3 and abs(self._measured_step() - self.grid_step_s) > 1e-9:
                self.grid_step_s = self._measured_step()
            self._grid_next = self._times[0]
        return self._emit(t, track, gap_repaired)

    # -- grid -----------------------------------------------------------------------------
    def _interpolate(self, grid_t: list[float]) -> list[list[float]]:
        """Raw channels at ``grid_t`` by Newton cubics (§II-B.2) through accepted samples.

        Fast path: one table over all channels on the common nodes. A group with a blank
        value among those nodes (a channel outlier, a message not sent) gets its own nodes
        among its valid samples; a group silent for longer than ``max_gap_s`` stays NaN.
        """
        times, raws = self._times, self._raw
        newest = len(times) - 1
        if len(grid_t) == 1 and abs(grid_t[0] - times[newest]) < 1e-4:
            return [raws[newest].tolist()]
        lo = max(0, newest - NODE_HISTORY)
        idx = [lo + i for i in choose_nodes(times[lo:], newest - lo, 4)]
        yn = np.array([raws[i] for i in idx])
        if len(idx) == 1:
            out = [yn[0].tolist() for _ in grid_t]
        else:
            t0 = times[idx[0]]
            out = _newton_rows(np.array([times[i] for i in idx]), yn,
                               np.array([g if g < t0 else t0 for g in grid_t])).tolist()
        if np.isfinite(yn).all():
            return out  # no blank value among the nodes (the usual case)
        for a, b in _GROUPS.values():
            n_finite = sum(1 for y in yn if math.isfinite(y[a]))
            if n_finite == len(yn) or n_finite == 0:
                continue  # all valid, or absent from every node (stays NaN)
            for row, part in zip(out, self._interpolate_group(a, b, np.asarray(grid_t), lo).tolist()):
                row[a:b] = part
        return out

    def _interpolate_group(self, a: int, b: int, grid_t: np.ndarray, lo: int) -> np.ndarray:
        times = self._times
        valid = [i for i in range(lo, len(times)) if math.isfinite(self._raw[i][a])]
        if not valid or times[-1] - times[valid[-1]] > self.max_gap_s:
            return np.full((len(grid_t), b - a), np.nan)
        vt = [times[i] for i in valid]
        idx = [valid[i] for i in choose_nodes(vt, len(valid) - 1, 4)]
        tn = np.array([times[i] for i in idx])
        yn = np.array([self._raw[i][a:b] for i in idx])
        if len(idx) == 1:
            return np.repeat(yn[:1], len(grid_t), axis=0)
        # Beyond the group's newest valid sample the value is held, never extrapolated.
        return newton_eval(tn, newton_divided_differences(tn, yn), np.minimum(grid_t, tn[0]))

    def _emit(self, t: float, track: Track, gap_repaired: bool) -> int:
        step = self.grid_step_s
        tol = 0.05 * step
        if self._grid_next > t + tol:
            return 0
        k = int(math.floor((t + tol - self._grid_next) / step)) + 1
        g0 = self._grid_next
        grid_t = [g0 + step * i for i in range(k)]
        self._grid_next = grid_t[-1] + step
        raw_rows = self._interpolate(grid_t)
        for g, raw in zip(grid_t, raw_rows):
            # Only rows strictly inside the interval that was bridged are repaired.
            repaired = gap_repaired and g < t - tol
            track.append(self._smooth_row(g, raw, step, repaired))
        self._count("rows", k)
        if gap_repaired:
            self._count("repaired", sum(1 for g in grid_t if g < t - tol))
        return k

    def _smooth_row(self, t: float, raw: list[float], step: float, repaired: bool) -> list[float]:
        """Formula (1) on positions (about the velocity prediction), the fused altitude,
        light adaptive smoothing of the attitude; other channels as interpolated. The row
        (``COLUMNS``) is a list of floats; ``Track.append`` stores it."""
        vals = raw
        e, n = vals[0], vals[1]
        ve, vn = vals[3], vals[4]
        vel_ok = self._vel_trusted and math.isfinite(ve) and math.isfinite(vn) and math.isfinite(vals[5])
        if self._last_row is None:
            self._y = [e, n]
            self._u = vals[2]
        else:
            rms = self._pos_window.rms()
            noise_h = float(rms[0] + rms[1]) * 0.5 / math.sqrt(2.0) if math.isfinite(rms[0]) else 1.0
            noise_h = max(noise_h, 0.2)  # residual of increments → per-sample σ
            m_min = 1.0 - math.exp(-step / self.smooth_tau_s) if self.smooth_tau_s > 0 else 1.0
            if vel_ok:
                vpe, vpn = ve, vn
            else:
                vpe, vpn = float(self._ab_vel[0]), float(self._ab_vel[1])
                m_min = max(m_min, 0.35)
            pe, pn = self._y[0] + vpe * step, self._y[1] + vpn * step
            de, dn = e - pe, n - pn
            m = _coefficient(math.hypot(de, dn), self.smooth_threshold_sigma * noise_h, m_min)
            self._y = [pe + m * de, pn + m * dn]
            self._u = self._fuse_altitude(vals, step, vel_ok)
        if math.isfinite(vals[9]):
            self._zb_prev = _baro_altitude(vals[9])
        row = [t, self._y[0], self._y[1], self._u, vals[3], vals[4], vals[5]]
        att = vals[6:9]
        if all(math.isfinite(a) for a in att):
            if self._att_y is not None:
                m_att = 1.0 - math.exp(-step / 0.15)
                att = [y + _coefficient(abs(a - y), 0.05, m_att) * (a - y)
                       for a, y in zip(att, self._att_y)]
            self._att_y = att
            row += (att[0], att[1], (att[2] + math.pi) % (2.0 * math.pi) - math.pi)
        else:
            row += (math.nan, math.nan, math.nan)
        row += vals[9:16]
        row.append(1.0 if repaired else 0.0)
        self._last_row = row
        return row

    def _fuse_altitude(self, vals: list[float], step: float, vel_ok: bool) -> float:
        u_gps = vals[2]
        if math.isfinite(vals[9]) and math.isfinite(self._zb_prev):
            gain = 1.0 - math.exp(-step / self.baro_tau_s)
            return complementary_altitude(self._u, _baro_altitude(vals[9]) - self._zb_prev,
                                          u_gps, gain)
        vu = vals[5] if vel_ok else float(self._ab_vel[2])
        m_min = 1.0 - math.exp(-step / max(self.smooth_tau_s, 1e-3))
        pred = self._u + vu * step
        m = _coefficient(abs(u_gps - pred), 3.0, m_min)
        return pred + m * (u_gps - pred)


def _median(values) -> float:
    """``np.median`` of a few floats (the middle one, or the mean of the two middle ones)."""
    v = sorted(values)
    n = len(v)
    mid = n // 2
    return float(v[mid]) if n % 2 else (v[mid - 1] + v[mid]) / 2


def _coefficient(d: float, threshold: float, m_min: float, m_max: float = 1.0) -> float:
    """Scalar ``adaptive_coefficient`` (the per-row hot path)."""
    if d <= threshold:
        return m_min
    return m_min + (m_max - m_min) * (1.0 - threshold / d)


def _baro_altitude(press_hpa: float) -> float:
    """Scalar ``pressure_altitude_m`` (formula (2))."""
    return 4.43e4 * (1.0 - (press_hpa / 1013.25) ** (1.0 / 5.256))
