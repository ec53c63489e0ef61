"""Sensors and the link: the true path in, what each message would carry out.

In: a vehicle's true path (``KinTrack`` with gusts), its ``Dynamics``, its
``VehicleParams``, the ``SimSpec`` and seeded generators. Out: ``Streams`` — for every
message type the measurement times (seconds since flight start), the field values as
the autopilot would send them (already in MAVLink units and integer types), which
messages the link loses, and which carry a deliberately bad field.

Error models (magnitudes per vehicle, see ``spec``): GPS position = truth + Gauss-Markov
bias (shared by GLOBAL_POSITION_INT and GPS_RAW_INT) + white noise (smaller in the fused
GLOBAL_POSITION_INT) + glitches (a jump of 15–60 m held 0.2–2 s, in both, while the
reported velocity stays true); fused altitude = truth + barometer drift (random walk) +
noise; velocity, attitude, gyro, accelerometer and pressure with white noise. Losses:
isolated messages (Bernoulli), multi-second silences (Poisson starts, 1–5 s), and the
spec's outage (and the reboot's silence, after which the boot clock restarts from
zero). Each stream has its own random phase and ±2 ms scheduling jitter. Every switch only zeroes its own effect: the random draws are the same
whatever is switched, so a flight with noise off is the same flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from .kinematics import Dynamics, KinTrack
from .spec import SensorSpec, SimSpec, VehicleParams

M_PER_HPA = 8.3          # near sea level, for converting baro errors to altitude
GEOID_M = 48.0           # ellipsoid − MSL at the default home (Zurich)
MAG_NED_MGAUSS = (210.0, 15.0, 430.0)
REBOOT_SILENCE_S = 6.0   # a rebooting autopilot sends nothing for this long
STREAM_RATES = ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SCALED_PRESSURE",
                "SCALED_IMU", "GPS_RAW_INT", "VFR_HUD")


def stream_rates_hz(rate_hz: float) -> dict[str, float]:
    """Rate of each message type for a position rate of ``rate_hz``."""
    return {
        "HEARTBEAT": 1.0,
        "GLOBAL_POSITION_INT": rate_hz,
        "ATTITUDE": rate_hz,
        "SCALED_PRESSURE": rate_hz,
        "SCALED_IMU": rate_hz,
        "GPS_RAW_INT": min(5.0, rate_hz),
        "VFR_HUD": min(4.0, rate_hz),
    }


@dataclass
class Stream:
    """One message type of one vehicle: times, field columns, losses and bad fields."""

    name: str
    t_s: np.ndarray                      # measurement time since flight start
    fields: dict[str, np.ndarray]
    sent: np.ndarray                     # bool: reaches the link
    bad: np.ndarray                      # int: 0 clean, k > 0 corruption variant k
    component: int = 1


@dataclass
class Streams:
    streams: list[Stream] = field(default_factory=list)


def _times(duration_s: float, rate_hz: float, rng: np.random.Generator) -> np.ndarray:
    """Scheduled measurement times: a random phase, the nominal period, and the few
    milliseconds of scheduling jitter a real autopilot's streams show."""
    period = 1.0 / rate_hz
    phase = rng.uniform(0.0, period)
    t = np.arange(phase, duration_s, period)
    jitter = min(0.002, 0.1 * period)
    t = t + rng.uniform(-jitter, jitter, len(t))
    return np.clip(t, 0.0, duration_s - 1e-6)


def _gauss_markov(rng: np.random.Generator, t: np.ndarray, sigma: float, tau_s: float,
                  step_s: float = 1.0) -> np.ndarray:
    """A stationary first-order Gauss-Markov process (σ, τ) sampled at ``t``."""
    grid = np.arange(0.0, (t[-1] if len(t) else 0.0) + 2 * step_s, step_s)
    w = rng.standard_normal(len(grid))
    a = math.exp(-step_s / tau_s)
    x = np.empty(len(grid))
    x[0] = sigma * w[0]
    # x_k = a x_{k-1} + σ √(1 − a²) w_k on a coarse grid, interpolated: the bias is smooth.
    x[1:] = lfilter([sigma * math.sqrt(1 - a * a)], [1.0, -a], w[1:], zi=[a * x[0]])[0]
    return np.interp(t, grid, x)


def _random_walk(rng: np.random.Generator, t: np.ndarray, sigma_10min: float,
                 step_s: float = 1.0) -> np.ndarray:
    grid = np.arange(0.0, (t[-1] if len(t) else 0.0) + 2 * step_s, step_s)
    steps = rng.standard_normal(len(grid)) * sigma_10min * math.sqrt(step_s / 600.0)
    steps[0] = 0.0
    return np.interp(t, grid, np.cumsum(steps))


def _windows_mask(t: np.ndarray, windows: list[tuple[float, float]]) -> np.ndarray:
    mask = np.zeros(len(t), dtype=bool)
    for start, length in windows:
        mask |= (t >= start) & (t < start + length)
    return mask


def _interp(track: KinTrack, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.interp(t, track.t_s, values)


def isa_pressure_hpa(alt_amsl_m: np.ndarray, qnh_hpa: float) -> np.ndarray:
    """ISA pressure at an altitude for a sea-level pressure ``qnh_hpa``."""
    return qnh_hpa * (1.0 - 2.25577e-5 * np.asarray(alt_amsl_m)) ** 5.25588


def _wrap_2pi(a: np.ndarray) -> np.ndarray:
    return np.mod(a, 2.0 * math.pi)


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def build_streams(index: int, spec: SimSpec, params: VehicleParams, track: KinTrack,
                  dyn: Dynamics, lat_lon, rngs: dict[str, np.random.Generator]) -> Streams:
    """Every message of one vehicle, as field columns, with its losses and bad fields.

    ``lat_lon(e, n)`` converts local metres to degrees; ``rngs`` holds independent
    generators ``sensors``, ``link`` and ``faults``.
    """
    sens: SensorSpec = spec.sensors
    r_s, r_l, r_f = rngs["sensors"], rngs["link"], rngs["faults"]
    dur = spec.duration_s
    rates = stream_rates_hz(spec.rate_hz)
    times = {name: _times(dur, rates[name], r_l) for name in STREAM_RATES}
    noise = 1.0 if sens.noise else 0.0
    home_alt = spec.home[2]
    boot = params.boot_offset_s

    # --- errors shared between messages -------------------------------------------------
    t_fine = np.arange(0.0, dur + 1.0, 1.0)
    bias_e = _gauss_markov(r_s, t_fine, params.gps_bias_sigma_m, params.gps_bias_tau_s)
    bias_n = _gauss_markov(r_s, t_fine, params.gps_bias_sigma_m, params.gps_bias_tau_s)
    bias_u = _gauss_markov(r_s, t_fine, 1.5 * params.gps_bias_sigma_m, params.gps_bias_tau_s)
    if not (sens.noise and sens.gps_bias):
        bias_e[:] = bias_n[:] = bias_u[:] = 0.0
    baro_drift = _random_walk(r_s, t_fine, params.baro_drift_hpa)
    if not sens.baro_drift:
        baro_drift[:] = 0.0
    n_glitch = int(r_s.poisson(params.glitch_rate_per_min * dur / 60.0))
    g_start = r_s.uniform(0.0, dur, n_glitch)
    g_len = r_s.uniform(0.2, 2.0, n_glitch)
    g_mag = r_s.uniform(15.0, 60.0, n_glitch)
    g_dir = r_s.uniform(0.0, 2 * math.pi, n_glitch)
    g_up = r_s.uniform(-0.3, 0.3, n_glitch) * g_mag
    if not sens.glitches:
        n_glitch = 0

    def glitch_offsets(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        oe, on, ou = np.zeros(len(t)), np.zeros(len(t)), np.zeros(len(t))
        for k in range(n_glitch):
            m = (t >= g_start[k]) & (t < g_start[k] + g_len[k])
            oe[m] += g_mag[k] * math.sin(g_dir[k])
            on[m] += g_mag[k] * math.cos(g_dir[k])
            ou[m] += g_up[k]
        return oe, on, ou

    # --- link losses ------------------------------------------------------------------
    n_burst = int(r_l.poisson(params.burst_rate_per_min * dur / 60.0))
    bursts = list(zip(r_l.uniform(0.0, dur, n_burst).tolist(),
                      r_l.uniform(1.0, 5.0, n_burst).tolist()))
    if not sens.dropouts:
        bursts = []
    silences = list(bursts)
    if index == 0 and spec.outage is not None:
        silences.append((float(spec.outage[0]), float(spec.outage[1])))
    no_fix = [(float(spec.gps_no_fix[0]), float(spec.gps_no_fix[1]))] \
        if (index == 0 and spec.gps_no_fix is not None) else []

    def sent_mask(t: np.ndarray) -> np.ndarray:
        lost = r_l.random(len(t)) < params.drop_prob
        if not sens.dropouts:
            lost[:] = False
        return ~(lost | _windows_mask(t, silences))

    def bad_mask(t: np.ndarray, variants: int) -> np.ndarray:
        hit = r_f.random(len(t)) < spec.bad_field_rate
        kind = r_f.integers(1, variants + 1, len(t))
        return np.where(hit, kind, 0)

    out = Streams()
    reboot = spec.reboot_s if index == 0 else None
    if reboot is not None:
        # The autopilot is silent while it boots, then its clock starts again from zero.
        silences.append((float(reboot), REBOOT_SILENCE_S))

    def boot_s(t: np.ndarray) -> np.ndarray:
        if reboot is None:
            return t + boot
        return np.where(t < reboot, t + boot, t - reboot)

    ms = lambda t: np.round(boot_s(t) * 1000.0).astype(np.int64)  # noqa: E731
    qnh = params.qnh_hpa

    # --- GLOBAL_POSITION_INT ----------------------------------------------------------
    t = times["GLOBAL_POSITION_INT"]
    e, n, u = (_interp(track, t, a) for a in (track.e_m, track.n_m, track.u_m))
    ve, vn, vu = (_interp(track, t, a) for a in (track.ve_m_s, track.vn_m_s, track.vu_m_s))
    ge, gn, _gu = glitch_offsets(t)
    w = params.gpi_white_m * noise
    pe = e + np.interp(t, t_fine, bias_e) + ge + w * r_s.standard_normal(len(t))
    pn = n + np.interp(t, t_fine, bias_n) + gn + w * r_s.standard_normal(len(t))
    alt_err = (np.interp(t, t_fine, baro_drift) * M_PER_HPA
               + noise * params.baro_noise_hpa * M_PER_HPA * r_s.standard_normal(len(t)))
    lat, lon = lat_lon(pe, pn)
    vnoise = params.vel_noise_m_s * noise
    vx = vn + vnoise * r_s.standard_normal(len(t))
    vy = ve + vnoise * r_s.standard_normal(len(t))
    vz = -vu + 0.7 * vnoise * r_s.standard_normal(len(t))
    yaw = _interp(track, t, dyn.yaw_rad)
    lat_i = np.round(lat * 1e7).astype(np.int64)
    lon_i = np.round(lon * 1e7).astype(np.int64)
    nf = _windows_mask(t, no_fix)
    lat_i[nf] = 0
    lon_i[nf] = 0
    vel = np.round(np.column_stack([vx, vy, vz]) * 100.0).clip(-32767, 32767).astype(np.int64)
    if spec.zero_velocity:
        vel[:] = 0
    gpi = Stream("GLOBAL_POSITION_INT", t, {
        "time_boot_ms": ms(t), "lat": lat_i, "lon": lon_i,
        "alt": np.round((u + home_alt + alt_err) * 1000.0).astype(np.int64),
        "relative_alt": np.round((u + alt_err) * 1000.0).astype(np.int64),
        "vx": vel[:, 0], "vy": vel[:, 1], "vz": vel[:, 2],
        "hdg": (np.round(np.degrees(_wrap_2pi(yaw)) * 100.0).astype(np.int64) % 36000),
    }, sent_mask(t), bad_mask(t, 4))
    gpi.fields["no_fix"] = nf
    out.streams.append(gpi)

    # --- GPS_RAW_INT ------------------------------------------------------------------
    t = times["GPS_RAW_INT"]
    e, n, u = (_interp(track, t, a) for a in (track.e_m, track.n_m, track.u_m))
    ve, vn = (_interp(track, t, a) for a in (track.ve_m_s, track.vn_m_s))
    ge, gn, gu = glitch_offsets(t)
    w = params.gps_white_m * noise
    pe = e + np.interp(t, t_fine, bias_e) + ge + w * r_s.standard_normal(len(t))
    pn = n + np.interp(t, t_fine, bias_n) + gn + w * r_s.standard_normal(len(t))
    pu = u + np.interp(t, t_fine, bias_u) + gu + 1.5 * w * r_s.standard_normal(len(t))
    lat, lon = lat_lon(pe, pn)
    gve = ve + vnoise * r_s.standard_normal(len(t))
    gvn = vn + vnoise * r_s.standard_normal(len(t))
    speed = np.hypot(gve, gvn)
    cog = np.degrees(_wrap_2pi(np.arctan2(gve, gvn)))
    sats = np.clip(np.round(13 + 2.5 * np.sin(t / 97.0 + params.boot_offset_s)
                            + noise * 0.4 * r_s.standard_normal(len(t))), 6, 22)
    eph = np.round(100.0 * (0.6 + 0.4 * params.gps_white_m) * 12.0 / sats)
    nf = _windows_mask(t, no_fix)
    lat_i = np.round(lat * 1e7).astype(np.int64)
    lon_i = np.round(lon * 1e7).astype(np.int64)
    lat_i[nf] = 0
    lon_i[nf] = 0
    alt_mm = np.round((pu + home_alt) * 1000.0).astype(np.int64)
    out.streams.append(Stream("GPS_RAW_INT", t, {
        "time_usec": np.round(boot_s(t) * 1e6).astype(np.int64),
        "fix_type": np.where(nf, 1, 3), "lat": lat_i, "lon": lon_i, "alt": alt_mm,
        "eph": eph.astype(np.int64), "epv": np.round(1.6 * eph).astype(np.int64),
        "vel": np.round(speed * 100.0).astype(np.int64),
        "cog": np.round(cog * 100.0).astype(np.int64) % 36000,
        "satellites_visible": np.where(nf, 3, sats).astype(np.int64),
        "alt_ellipsoid": alt_mm + int(GEOID_M * 1000),
        "h_acc": np.round(eph * 10.0 * 1.2).astype(np.int64),
        "v_acc": np.round(eph * 16.0 * 1.2).astype(np.int64),
        "vel_acc": np.full(len(t), int(max(params.vel_noise_m_s, 0.05) * 1000), np.int64),
    }, sent_mask(t), bad_mask(t, 1)))

    # --- ATTITUDE ---------------------------------------------------------------------
    t = times["ATTITUDE"]
    an = params.att_noise_rad * noise
    gn_ = params.gyro_noise_rad_s * noise
    att_bias = r_s.normal(0.0, 0.5, 3) * an  # small constant misalignment
    roll = _interp(track, t, dyn.roll_rad) + att_bias[0] + an * r_s.standard_normal(len(t))
    pitch = _interp(track, t, dyn.pitch_rad) + att_bias[1] + an * r_s.standard_normal(len(t))
    yaw = _interp(track, t, dyn.yaw_rad) + 2 * att_bias[2] + 2 * an * r_s.standard_normal(len(t))
    out.streams.append(Stream("ATTITUDE", t, {
        "time_boot_ms": ms(t), "roll": roll, "pitch": pitch, "yaw": _wrap_pi(yaw),
        "rollspeed": _interp(track, t, dyn.p_rad_s) + gn_ * r_s.standard_normal(len(t)),
        "pitchspeed": _interp(track, t, dyn.q_rad_s) + gn_ * r_s.standard_normal(len(t)),
        "yawspeed": _interp(track, t, dyn.r_rad_s) + gn_ * r_s.standard_normal(len(t)),
    }, sent_mask(t), bad_mask(t, 4)))

    # --- SCALED_PRESSURE --------------------------------------------------------------
    t = times["SCALED_PRESSURE"]
    u = _interp(track, t, track.u_m)
    airspeed = _interp(track, t, dyn.airspeed_m_s)
    press = (isa_pressure_hpa(u + home_alt, qnh) + np.interp(t, t_fine, baro_drift)
             + params.baro_noise_hpa * noise * r_s.standard_normal(len(t)))
    q_hpa = 0.5 * 1.225 * airspeed ** 2 / 100.0 if params.vehicle_type == "fixed_wing" \
        else np.zeros(len(t))
    q_hpa = q_hpa + 0.02 * noise * r_s.standard_normal(len(t))
    temp_c = params.temperature_c - 0.0065 * u + 0.05 * noise * r_s.standard_normal(len(t))
    out.streams.append(Stream("SCALED_PRESSURE", t, {
        "time_boot_ms": ms(t), "press_abs": press, "press_diff": q_hpa,
        "temperature": np.round(temp_c * 100.0).astype(np.int64),
        "temperature_press_diff": np.zeros(len(t), np.int64),
    }, sent_mask(t), bad_mask(t, 2)))

    # --- SCALED_IMU -------------------------------------------------------------------
    t = times["SCALED_IMU"]
    acc_n = params.acc_noise_m_s2 * noise
    to_mg = 1000.0 / 9.80665
    fx, fy, fz = (_interp(track, t, a) for a in (dyn.fx_m_s2, dyn.fy_m_s2, dyn.fz_m_s2))
    p, q, r = (_interp(track, t, a) for a in (dyn.p_rad_s, dyn.q_rad_s, dyn.r_rad_s))
    roll_t, pitch_t, yaw_t = (_interp(track, t, a) for a in
                              (dyn.roll_rad, dyn.pitch_rad, dyn.yaw_rad))
    mx, my, mz = _mag_body(roll_t, pitch_t, yaw_t)

    def i16(x: np.ndarray) -> np.ndarray:
        return np.round(x).clip(-32767, 32767).astype(np.int64)

    out.streams.append(Stream("SCALED_IMU", t, {
        "time_boot_ms": ms(t),
        "xacc": i16((fx + acc_n * r_s.standard_normal(len(t))) * to_mg),
        "yacc": i16((fy + acc_n * r_s.standard_normal(len(t))) * to_mg),
        "zacc": i16((fz + acc_n * r_s.standard_normal(len(t))) * to_mg),
        "xgyro": i16((p + gn_ * r_s.standard_normal(len(t))) * 1000.0),
        "ygyro": i16((q + gn_ * r_s.standard_normal(len(t))) * 1000.0),
        "zgyro": i16((r + gn_ * r_s.standard_normal(len(t))) * 1000.0),
        "xmag": i16(mx + 3.0 * noise * r_s.standard_normal(len(t))),
        "ymag": i16(my + 3.0 * noise * r_s.standard_normal(len(t))),
        "zmag": i16(mz + 3.0 * noise * r_s.standard_normal(len(t))),
        "temperature": np.round((params.temperature_c + 12.0) * 100.0
                                + np.zeros(len(t))).astype(np.int64),
    }, sent_mask(t), bad_mask(t, 1)))

    # --- VFR_HUD ----------------------------------------------------------------------
    t = times["VFR_HUD"]
    u = _interp(track, t, track.u_m)
    vu = _interp(track, t, track.vu_m_s)
    gs = np.hypot(_interp(track, t, track.ve_m_s), _interp(track, t, track.vn_m_s))
    airspeed = _interp(track, t, dyn.airspeed_m_s)
    yaw = _interp(track, t, dyn.yaw_rad)
    alt_err = np.interp(t, t_fine, baro_drift) * M_PER_HPA
    out.streams.append(Stream("VFR_HUD", t, {
        "airspeed": airspeed + 0.3 * noise * r_s.standard_normal(len(t)),
        "groundspeed": gs + vnoise * r_s.standard_normal(len(t)),
        "heading": np.round(np.degrees(_wrap_2pi(yaw))).astype(np.int64) % 360,
        "throttle": np.round(_interp(track, t, dyn.throttle_pct)).astype(np.int64),
        "alt": u + home_alt + alt_err,
        "climb": vu + 0.7 * vnoise * r_s.standard_normal(len(t)),
    }, sent_mask(t), bad_mask(t, 1)))

    # --- HEARTBEAT (autopilot, and the companion radio if asked) ----------------------
    t = times["HEARTBEAT"]
    out.streams.append(Stream("HEARTBEAT", t, {}, sent_mask(t), np.zeros(len(t), np.int64)))
    t_c = _times(dur, 1.0, r_l)
    comp_sent = sent_mask(t_c)
    if spec.companion:
        out.streams.append(Stream("HEARTBEAT", t_c, {}, comp_sent,
                                  np.zeros(len(t_c), np.int64), component=68))
    return out


def _mag_body(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray):
    """The earth's field (NED, mGauss) in body axes."""
    mn, me, md = MAG_NED_MGAUSS
    cy, sy = np.cos(yaw), np.sin(yaw)
    x1 = cy * mn + sy * me
    y1 = -sy * mn + cy * me
    z1 = md
    cp, sp = np.cos(pitch), np.sin(pitch)
    x2 = cp * x1 - sp * z1
    z2 = sp * x1 + cp * z1
    cr, sr = np.cos(roll), np.sin(roll)
    return x2, cr * y1 + sr * z2, -sr * y1 + cr * z2
