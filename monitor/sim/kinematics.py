"""Vehicle kinematics: commanded segments in, a true flight path at 50 Hz out.

In: a vehicle's ``VehicleParams``, a start ``KinState``, and a planner giving the next
``Segment`` (commanded state, speed, vertical speed, turn rate or circle) whenever one
ends. Out: ``KinTrack`` — time, ENU position and velocity, course, ground speed,
airspeed, bank, and for every step the commanded segment's index, state, time since it
began and heading turned within it.

The model is an autopilot following ground-track commands through first-order lags:

* speed ``V̇ = (V_cmd − V)/τ_v`` (ground speed for a multicopter, airspeed for a
  fixed-wing, whose ground speed then follows the wind triangle
  ``V_g = w_∥ + √(V_a² − w_⊥²)`` along its course), within the segment's
  ``accel_max_m_s2`` if it sets one;
* vertical speed ``ż̇ = (vz_cmd − vz)/τ_z``;
* turning: a multicopter's course rate lags its command, ``ω̇ = (ω_cmd − ω)/τ_ω``; a
  fixed-wing banks, ``φ̇ = (φ_cmd − φ)/τ_φ`` with ``φ_cmd = atan(V_g ω_cmd / g)`` clipped
  to its bank limit, and turns at ``ω = g tan φ / V_g`` (coordinated turn);
* a circle tracks a fixed ground centre (placed a radius to the side of the vehicle when
  the circle begins) with feed-forward ``V_g/R`` plus a course correction towards the
  circle, so the orbit stays round in wind.

The integration is a plain loop at ``DT_S`` (a few µs per step, so one hour takes about a
second); gusts are added afterwards, vectorised, as a band-limited Gauss-Markov
displacement that the autopilot pulls back (``add_gusts``). ``attitude_and_imu`` derives
roll, pitch, yaw, body rates and specific force from the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.signal import lfilter

from .spec import STATE_CODE, VehicleParams

DT_S = 0.02
G_M_S2 = 9.80665
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Segment:
    """One commanded piece of a mission.

    ``duration_s`` ends level/climb/descent segments (and caps the others); a turn ends
    when ``turn_deg`` has been turned, a circle after ``turn_deg`` (revolutions × 360).
    ``turn_rate_rad_s`` is signed, positive clockwise seen from above (course increasing).
    """

    state: str
    speed_m_s: float
    vz_m_s: float = 0.0
    duration_s: float = math.inf
    turn_deg: float = 0.0
    turn_rate_rad_s: float = 0.0
    radius_m: float = 0.0
    direction: int = 1  # circle: +1 clockwise, -1 counter-clockwise
    #: Limit on the speed's rate of change (m/s²) on the way to ``speed_m_s`` (a braking
    #: multicopter's); unlimited: the first-order response alone.
    accel_max_m_s2: float = math.inf


@dataclass
class KinState:
    """The kinematic state handed to the planner (and the start of a flight)."""

    t_s: float
    e_m: float
    n_m: float
    u_m: float
    course_rad: float
    speed_m_s: float
    vz_m_s: float = 0.0
    turn_rate_rad_s: float = 0.0
    bank_rad: float = 0.0


class Planner(Protocol):
    def next(self, state: KinState) -> Segment | None:
        """The segment to fly from ``state`` on; None ends the flight."""


@dataclass(frozen=True, eq=False)
class KinTrack:
    """The true path at ``DT_S`` steps (arrays of equal length)."""

    t_s: np.ndarray
    e_m: np.ndarray
    n_m: np.ndarray
    u_m: np.ndarray
    ve_m_s: np.ndarray
    vn_m_s: np.ndarray
    vu_m_s: np.ndarray
    course_rad: np.ndarray       # unwrapped, clockwise from north
    groundspeed_m_s: np.ndarray
    bank_rad: np.ndarray         # fixed-wing bank (multicopter: 0)
    seg_index: np.ndarray
    state_code: np.ndarray
    seg_t_s: np.ndarray
    seg_turned_deg: np.ndarray
    wind_en_m_s: tuple[float, float]
    segments: tuple[Segment, ...]
    seg_start_s: np.ndarray      # start time of each segment

    def at(self, i: int) -> KinState:
        return KinState(float(self.t_s[i]), float(self.e_m[i]), float(self.n_m[i]),
                        float(self.u_m[i]), float(self.course_rad[i]),
                        float(self.groundspeed_m_s[i]))


def wrap_pi(a: float) -> float:
    """An angle (rad) wrapped into [-π, π)."""
    return (a + math.pi) % _TWO_PI - math.pi


def fly(params: VehicleParams, start: KinState, planner: Planner, duration_s: float,
        wind_en_m_s: tuple[float, float] | None = None) -> KinTrack:
    """Integrate the flight from ``start`` for ``duration_s`` (or until the planner stops)."""
    fixed_wing = params.vehicle_type == "fixed_wing"
    we, wn = wind_en_m_s if wind_en_m_s is not None else params.wind_en_m_s
    dt = DT_S
    k_v = 1.0 - math.exp(-dt / params.tau_speed_s)
    k_z = 1.0 - math.exp(-dt / params.tau_vz_s)
    k_w = 1.0 - math.exp(-dt / params.tau_turn_s)
    bank_max = params.bank_max_rad
    sin, cos, sqrt, atan, tan = math.sin, math.cos, math.sqrt, math.atan, math.tan
    atan2 = math.atan2
    half_pi = math.pi / 2

    t0 = start.t_s
    e, n, u = start.e_m, start.n_m, start.u_m
    psi, v, vz = start.course_rad, start.speed_m_s, start.vz_m_s
    omega, phi = start.turn_rate_rad_s, start.bank_rad

    rows: list[tuple[float, ...]] = []
    append = rows.append
    segments: list[Segment] = []
    seg_steps: list[int] = []
    steps = int(math.ceil(duration_s / dt)) + 1
    step = 0
    while step < steps:
        seg = planner.next(KinState(t0 + step * dt, e, n, u, psi, v, vz, omega, phi))
        if seg is None:
            break
        segments.append(seg)
        seg_steps.append(step)
        psi0 = psi
        is_circle = seg.state == "circle"
        is_turn = seg.state == "turn"
        sgn = seg.direction if is_circle else (1 if seg.turn_rate_rad_s >= 0 else -1)
        goal = math.radians(seg.turn_deg)
        last = steps if not math.isfinite(seg.duration_s) else \
            min(steps, step + max(1, int(math.ceil(seg.duration_s / dt - 1e-6))))
        v_cmd, vz_cmd, rate_cmd = seg.speed_m_s, seg.vz_m_s, seg.turn_rate_rad_s
        dv_max = seg.accel_max_m_s2 * dt
        if is_circle:
            side = psi + sgn * half_pi
            ce, cn = e + seg.radius_m * sin(side), n + seg.radius_m * cos(side)
            radius = seg.radius_m
            soft = 0.5 * radius + 10.0
        while step < last:
            sp, cp = sin(psi), cos(psi)
            if fixed_wing:
                w_perp = we * cp - wn * sp
                vg = we * sp + wn * cp + sqrt(max(v * v - w_perp * w_perp, 1.0))
            else:
                vg = v
            append((e, n, u, psi, vg, vz, phi))
            if is_circle:
                re, rn = e - ce, n - cn
                r = sqrt(re * re + rn * rn)
                desired = atan2(re, rn) + sgn * (half_pi + atan((r - radius) / soft))
                err = (desired - psi + math.pi) % (2.0 * math.pi) - math.pi
                omega_cmd = sgn * vg / radius + 0.6 * err
            elif is_turn:
                omega_cmd = rate_cmd
            else:
                omega_cmd = 0.0
            if fixed_wing:
                phi_cmd = atan(vg * omega_cmd / G_M_S2)
                if phi_cmd > bank_max:
                    phi_cmd = bank_max
                elif phi_cmd < -bank_max:
                    phi_cmd = -bank_max
                phi += (phi_cmd - phi) * k_w
                omega = G_M_S2 * tan(phi) / (vg if vg > 1.0 else 1.0)
            else:
                omega += (omega_cmd - omega) * k_w
            dv = (v_cmd - v) * k_v
            v += dv if -dv_max <= dv <= dv_max else math.copysign(dv_max, dv)
            vz += (vz_cmd - vz) * k_z
            e += vg * sp * dt
            n += vg * cp * dt
            u += vz * dt
            psi += omega * dt
            step += 1
            if (is_circle or is_turn) and sgn * (psi - psi0) >= goal:
                break

    arr = np.array(rows, dtype=float).reshape(-1, 7)
    count = len(arr)
    t_s = t0 + np.arange(count) * dt
    starts = np.array(seg_steps, dtype=np.int64)
    seg_index = (np.searchsorted(starts, np.arange(count), side="right") - 1).astype(np.int32)
    codes = np.array([STATE_CODE[sg.state] for sg in segments], dtype=np.int8)
    psi_a, vg_a = arr[:, 3], arr[:, 4]
    return KinTrack(
        t_s=t_s, e_m=arr[:, 0].copy(), n_m=arr[:, 1].copy(), u_m=arr[:, 2].copy(),
        ve_m_s=vg_a * np.sin(psi_a), vn_m_s=vg_a * np.cos(psi_a), vu_m_s=arr[:, 5].copy(),
        course_rad=psi_a.copy(), groundspeed_m_s=vg_a.copy(), bank_rad=arr[:, 6].copy(),
        seg_index=seg_index, state_code=codes[seg_index] if count else codes[:0],
        seg_t_s=(np.arange(count) - starts[seg_index]) * dt if count else np.zeros(0),
        seg_turned_deg=np.degrees(np.abs(psi_a - psi_a[starts[seg_index]])) if count
        else np.zeros(0),
        wind_en_m_s=(we, wn), segments=tuple(segments), seg_start_s=t0 + starts * dt,
    )


def start_state(params: VehicleParams, rng: np.random.Generator, near_home_m: float = 200.0,
                ) -> KinState:
    """Where a flight starts: within ``near_home_m`` of home, a random course, 10–60 m above
    the type's minimum altitude, at cruise speed."""
    radius = near_home_m * math.sqrt(rng.random())
    ang = rng.uniform(0.0, 2.0 * math.pi)
    course = rng.uniform(-math.pi, math.pi)
    alt = rng.uniform(params.min_alt_m + 10.0, params.min_alt_m + 60.0)
    speed = params.cruise_speed_m_s
    return KinState(0.0, radius * math.sin(ang), radius * math.cos(ang), alt, course, speed)


def transform(track: KinTrack, rotate_rad: float, shift_en_m: tuple[float, float]) -> KinTrack:
    """The same flight rotated by ``rotate_rad`` (course increases by it) and shifted."""
    c, s = math.cos(rotate_rad), math.sin(rotate_rad)
    e = track.e_m * c + track.n_m * s + shift_en_m[0]
    n = -track.e_m * s + track.n_m * c + shift_en_m[1]
    ve = track.ve_m_s * c + track.vn_m_s * s
    vn = -track.ve_m_s * s + track.vn_m_s * c
    we, wn = track.wind_en_m_s
    wind = (we * c + wn * s, -we * s + wn * c)
    return KinTrack(
        t_s=track.t_s, e_m=e, n_m=n, u_m=track.u_m, ve_m_s=ve, vn_m_s=vn,
        vu_m_s=track.vu_m_s, course_rad=track.course_rad + rotate_rad,
        groundspeed_m_s=track.groundspeed_m_s, bank_rad=track.bank_rad,
        seg_index=track.seg_index, state_code=track.state_code, seg_t_s=track.seg_t_s,
        seg_turned_deg=track.seg_turned_deg, wind_en_m_s=wind, segments=track.segments,
        seg_start_s=track.seg_start_s)


def _first_order(x: np.ndarray, tau_s: float, dt: float) -> np.ndarray:
    a = math.exp(-dt / tau_s)
    y, _ = lfilter([1.0 - a], [1.0, -a], x, zi=[a * x[0]])
    return y


def gust_displacement(rng: np.random.Generator, n: int, sigma_m_s: float, vertical: bool,
                      dt: float = DT_S) -> tuple[np.ndarray, np.ndarray]:
    """A gust's displacement of the path and its velocity, one axis.

    The gust velocity is a Gauss-Markov process (correlation 4 s) smoothed by a 2.5 s lag;
    the position controller pulls the displacement back with a 4 s time constant:
    ``δ̇ = g − δ/τ_p``. The number of random draws depends on ``n`` only.
    """
    white = rng.standard_normal(n)
    if sigma_m_s <= 0.0 or n < 2:
        return np.zeros(n), np.zeros(n)
    tau_g, tau_smooth, tau_pull = (6.0, 3.0, 4.0) if vertical else (4.0, 2.5, 4.0)
    a = math.exp(-dt / tau_g)
    gust, _ = lfilter([sigma_m_s * math.sqrt(1 - a * a)], [1.0, -a], white,
                      zi=[a * sigma_m_s * white[0]])
    gust = _first_order(gust, tau_smooth, dt)
    gust -= gust[0]  # start from the undisturbed path
    b = 1.0 - dt / tau_pull
    disp, _ = lfilter([dt], [1.0, -b], gust, zi=[0.0])
    vel = np.empty(n)
    vel[1:] = np.diff(disp) / dt
    vel[0] = vel[1]
    return disp, vel


def add_gusts(track: KinTrack, rng: np.random.Generator, sigma_m_s: float) -> KinTrack:
    """The path with gust displacements added on all three axes."""
    n = len(track.t_s)
    de, dve = gust_displacement(rng, n, sigma_m_s, False)
    dn, dvn = gust_displacement(rng, n, sigma_m_s, False)
    du, dvu = gust_displacement(rng, n, min(0.3 * sigma_m_s, 0.06), True)
    return KinTrack(
        t_s=track.t_s, e_m=track.e_m + de, n_m=track.n_m + dn, u_m=track.u_m + du,
        ve_m_s=track.ve_m_s + dve, vn_m_s=track.vn_m_s + dvn, vu_m_s=track.vu_m_s + dvu,
        course_rad=track.course_rad, groundspeed_m_s=track.groundspeed_m_s,
        bank_rad=track.bank_rad, seg_index=track.seg_index, state_code=track.state_code,
        seg_t_s=track.seg_t_s, seg_turned_deg=track.seg_turned_deg,
        wind_en_m_s=track.wind_en_m_s, segments=track.segments,
        seg_start_s=track.seg_start_s)


@dataclass(frozen=True, eq=False)
class Dynamics:
    """Attitude, body rates, specific force and air data along a ``KinTrack``."""

    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray          # unwrapped, clockwise from north
    p_rad_s: np.ndarray
    q_rad_s: np.ndarray
    r_rad_s: np.ndarray
    fx_m_s2: np.ndarray          # specific force, body FRD axes
    fy_m_s2: np.ndarray
    fz_m_s2: np.ndarray
    airspeed_m_s: np.ndarray
    throttle_pct: np.ndarray


def attitude_and_imu(track: KinTrack, params: VehicleParams) -> Dynamics:
    """Derive attitude and IMU quantities from the path (vectorised).

    Multicopter: the thrust vector balances gravity, the path's acceleration and a linear
    drag on the air-relative velocity, and the yaw follows the course. Fixed-wing: roll is
    the bank of the kinematics, yaw the air-relative heading (crab into the wind), pitch
    the air-relative flight-path angle plus the angle of attack.
    """
    dt = DT_S
    ve, vn, vu = track.ve_m_s, track.vn_m_s, track.vu_m_s
    # Smooth accelerations a little: a real airframe does not jerk step to step.
    ae = _first_order(np.gradient(ve, dt), 0.15, dt)
    an = _first_order(np.gradient(vn, dt), 0.15, dt)
    au = _first_order(np.gradient(vu, dt), 0.15, dt)
    we, wn = track.wind_en_m_s
    va_e, va_n, va_u = ve - we, vn - wn, vu
    airspeed = np.sqrt(va_e ** 2 + va_n ** 2 + va_u ** 2)
    if params.vehicle_type == "fixed_wing":
        yaw = np.unwrap(np.arctan2(va_e, va_n))
        roll = track.bank_rad.copy()
        pitch = np.arctan2(va_u, np.hypot(va_e, va_n)) + params.alpha_rad
        throttle = np.clip(45.0 + 8.0 * vu + 1.5 * (airspeed - params.cruise_speed_m_s),
                           0.0, 100.0)
    else:
        yaw = track.course_rad.copy()
        k = params.drag_per_s
        # Thrust per unit mass (ENU) = a + drag·v_air + g·ẑ; express in NED.
        f_n = an + k * va_n
        f_e = ae + k * va_e
        f_d = -(au + k * va_u + G_M_S2)
        cy, sy = np.cos(yaw), np.sin(yaw)
        f_x = cy * f_n + sy * f_e
        f_y = -sy * f_n + cy * f_e
        norm = np.sqrt(f_x ** 2 + f_y ** 2 + f_d ** 2)
        roll = np.arcsin(np.clip(f_y / norm, -1.0, 1.0))
        pitch = np.arctan2(-f_x, -f_d)
        throttle = np.clip(100.0 * norm / (2.0 * G_M_S2), 0.0, 100.0)
    droll, dpitch, dyaw = (np.gradient(a, dt) for a in (roll, pitch, yaw))
    sr, cr = np.sin(roll), np.cos(roll)
    sp, cp = np.sin(pitch), np.cos(pitch)
    p = droll - dyaw * sp
    q = dpitch * cr + dyaw * cp * sr
    r = -dpitch * sr + dyaw * cp * cr
    # Specific force (a − g) in NED, then into body axes with R = Rz(ψ)Ry(θ)Rx(φ).
    s_n, s_e, s_d = an, ae, -au - G_M_S2
    cy, sy = np.cos(yaw), np.sin(yaw)
    x1 = cy * s_n + sy * s_e           # undo yaw
    y1 = -sy * s_n + cy * s_e
    z1 = s_d
    x2 = cp * x1 - sp * z1             # undo pitch
    z2 = sp * x1 + cp * z1
    fx = x2
    fy = cr * y1 + sr * z2             # undo roll
    fz = -sr * y1 + cr * z2
    return Dynamics(roll, pitch, yaw, p, q, r, fx, fy, fz, airspeed, throttle)
