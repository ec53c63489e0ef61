"""Waypoint flights: a guidance law chasing random waypoints, a second way to make the path.

In: a vehicle's ``VehicleParams``, a seeded generator and a duration. Out:
``fly_waypoints`` — a ``KinTrack`` like the one ``kinematics.fly`` makes, so that
everything downstream (gusts, ``attitude_and_imu``, sensors, MAVLink, truth) is reused
unchanged. It is the simulator's ``waypoints`` scenario.

Why: ``kinematics.fly`` flies commanded segments (constant-rate turns, circles about a
fixed centre, first-order lags) and the predictors were tuned on its flights. Here the
motion comes from an autopilot's guidance law instead, with its own dynamics and gains
drawn per flight, so an evaluation on these flights shows whether a predictor is tuned to
one simulator. No state is commanded: the truth labels are read off the path afterwards
(``label_runs``).

Waypoints (``WaypointMaker``): legs of 200–1500 m (fixed-wing) or 80–600 m
(multicopter), each turning 10–170° (either way) from the previous leg; the altitude kept
(45 %) or drawn in [min + 10, max − 10] m of the type; a leg that would end beyond the
type's home distance (``max_home_m``) is pointed back towards home (±20°, still a 10–170°
turn). Per waypoint a speed, 0.8–1.2 × cruise (air, fixed-wing, ≥ 13 m/s) or 0.6–1.1 ×
cruise (ground, multicopter); 1 in 5 (fixed-wing) or 1 in 6 (multicopter) waypoints is a
level loiter / orbit, and 1 in 4 other multicopter waypoints a stop with a 1–4 s hover.

Fixed-wing (``_fly_fixed_wing``, gains ``FixedWingGains``):

* lateral: L1 guidance (Park, Deyst & How 2004, as in PX4's L1 controller) along the line
  between consecutive waypoints, ``a = 2 V_g² sin η / L1`` with ``L1 = T ζ V_g / π``
  (period T 16–26 s, ζ = 1/√2), ``η = η₁ + η₂``: ``η₂`` the angle from the ground velocity
  to the track, ``η₁ = asin(−x / L1)`` (x the cross-track error, ``|sin η₁| ≤ √½``),
  ``|η| ≤ π/2``; the next leg starts within ``min(L1, R_turn tan(Δχ/2))`` of the waypoint;
* loiter: 1–2.5 turns about the waypoint at a radius 40–120 m, the airspeed lowered (not
  below 13 m/s nor 1/0.6 of the wind) and the radius raised until
  ``(V_a + |w|)² / R ≤ g tan(0.75 φ_max)``; PX4's loiter law: L1 capture towards the
  centre while outside and asking less, else ``a = d (k_x (r − R) + k_v ṙ + v_t² /
  max(R/2, r))`` with ``k_x = ω²``, ``k_v = 2ζω``, ``ω = 2π/T``; the turns are counted
  from when the aircraft is on the circle going its way round;
* bank: ``φ_cmd = atan(a/g)`` clipped to ``params.bank_max_rad``, followed through a
  second-order response ``φ̈ = ω_n² (φ_cmd − φ) − 2 ζ_φ ω_n φ̇`` with lag
  ``2 ζ_φ / ω_n = τ_φ`` 0.4–1.2 s (ζ_φ 0.6–0.9) and a roll-rate limit of 40–80 °/s; the
  air-relative heading turns at ``g tan φ / V_a``; the ground velocity is the horizontal
  air velocity plus ``params.wind_en_m_s``;
* height and speed, TECS-like: ``ḣ_dem = clip((h_wp − h) / τ_h, −descent, +climb)``
  (τ_h 4–7 s, the rates of ``params``), followed through a 0.6–1.2 s lag;
  ``V̇_a = clip((V_wp − V_a) / τ_V, ±1 m/s²)`` (τ_V 2–5 s), cut where the specific total
  energy rate ``g ḣ + V_a V̇_a`` would leave ``[−1.1 g descent, 1.1 g climb]`` (the speed
  gives way to the climb).

Multicopter (``_fly_multicopter``, gains ``MulticopterGains``): a position controller. The
velocity demand points along the leg (the cross-track error pulled back at 0.4–0.8 /s),
limited to the leg's speed and, towards the waypoint, to the braking curve
``√(v_c² + 2 · 0.6 a_max · d)`` (corner speed ``v_c = 0.8 V cos(Δχ/2)``, 0 before a
hover); the acceleration demand ``(v_dem − v) / τ_v`` (τ_v 0.4–0.9 s) is limited to a_max
2–4 m/s² and reached through a jerk limit of 3–8 m/s³. Vertically
``ḣ_dem = ±min(rate, |Δh| / τ_h, √(1.4 a_z |Δh|))`` (τ_h 2–4 s), reached at a_z
1.5–3 m/s². Orbits: 1–2 turns at a radius 15–60 m and ``min(V, √(0.6 a_max R))``; the
velocity demand along the tangent plus a radial pull, the centripetal acceleration fed
forward. The yaw (the track's ``course_rad``, which ``attitude_and_imu`` takes as the
multicopter's heading) follows the course of the velocity, or while hovering the bearing
of the next leg, at ≤ 45–90 °/s.

Everything is integrated at ``kinematics.DT_S``; the number of random draws per waypoint
is fixed.

Truth labels (``label_runs``), from the path alone and consistent with ``mission``'s
definitions of the five states:

1. the course is that of the horizontal velocity (held where the ground speed is below
   1 m/s, so that a hover does not turn), its rate ω a central difference;
2. climb where vz ≥ +1 m/s, descent where vz ≤ −1 m/s;
3. elsewhere, runs of one sign with |ω| ≥ 3 °/s are manoeuvres; a gap between two runs of
   the same sign is bridged when it is shorter than 1 s, or keeps turning that way at
   ≥ 1 °/s (the upwind side of an orbit in wind). A manoeuvre that turns ≥ 360° is a
   circle, 30–359° a turn, less (a correction) stays level;
4. everything else is level;
5. smoothing: runs shorter than 1 s are merged into a neighbour (into the neighbours'
   label when both agree, else into the longer), shortest first, until none is left.

Each run of the label becomes one ``Segment`` of that state (a turn one way straight into
a turn the other way is two); ``seg_index``, ``seg_start_s``, ``seg_t_s`` and
``seg_turned_deg`` (the track's course turned since the run began) are filled as
``kinematics.fly`` fills them for commanded segments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics import DT_S, G_M_S2, KinTrack, Segment, start_state, wrap_pi
from .spec import STATE_CODE, VehicleParams

_TWO_PI = 2.0 * math.pi
_SQRT_HALF = math.sqrt(0.5)

#: Label rules (see the module docstring).
CLIMB_VZ_M_S = 1.0
TURN_RATE_MIN_DEG_S = 3.0
TURN_RATE_BRIDGE_DEG_S = 1.0
TURN_MIN_DEG = 30.0
CIRCLE_MIN_DEG = 360.0
MIN_RUN_S = 1.0
BRIDGE_GAP_S = 1.0
HOLD_COURSE_BELOW_M_S = 1.0

#: Waypoint geometry by type: leg length (m), loiter radius (m), loiter turns, loiter share.
LEG_M = {"fixed_wing": (200.0, 1500.0), "multicopter": (80.0, 600.0)}
LOITER_RADIUS_M = {"fixed_wing": (40.0, 120.0), "multicopter": (15.0, 60.0)}
LOITER_TURNS = {"fixed_wing": (1.0, 2.5), "multicopter": (1.0, 2.0)}
LOITER_SHARE = {"fixed_wing": 1.0 / 5.0, "multicopter": 1.0 / 6.0}
SPEED_FACTOR = {"fixed_wing": (0.8, 1.2), "multicopter": (0.6, 1.1)}
TURN_DEG = (10.0, 170.0)
HOVER_SHARE = 0.25
HOVER_S = (1.0, 4.0)
KEEP_ALT_SHARE = 0.45
ALT_MARGIN_M = 10.0
FW_MIN_AIRSPEED_M_S = 13.0


def _cross_right(ae: float, an: float, be: float, bn: float) -> float:
    """z-component of a × b in (east, north), positive when b lies clockwise of a."""
    return an * be - ae * bn


# ------------------------------------------------------------------------------ waypoints

@dataclass(frozen=True)
class Waypoint:
    """One random waypoint, and what to do there."""

    e_m: float
    n_m: float
    u_m: float
    speed_m_s: float              # air (fixed-wing) or ground (multicopter) speed on the leg
    turn_deg: float               # course change from the previous leg (signed)
    loiter_turns: float = 0.0     # > 0: orbit this waypoint so many times
    loiter_radius_m: float = 0.0
    loiter_direction: int = 1     # +1 clockwise seen from above, −1 counter-clockwise
    hover_s: float = 0.0          # multicopter: stop and hover this long (0: fly through)


class WaypointMaker:
    """Draws the waypoints of one flight (a fixed number of draws per waypoint)."""

    def __init__(self, params: VehicleParams, rng: np.random.Generator):
        self.p = params
        self.rng = rng
        self.kind = params.vehicle_type

    def next(self, from_e_m: float, from_n_m: float, from_u_m: float,
             bearing_rad: float) -> Waypoint:
        """The waypoint after one at (from_e_m, from_n_m) reached along ``bearing_rad``."""
        p, r, kind = self.p, self.rng, self.kind
        turn = r.uniform(*TURN_DEG)
        sign = 1.0 if r.random() < 0.5 else -1.0
        length = r.uniform(*LEG_M[kind])
        keep_alt = r.random() < KEEP_ALT_SHARE
        alt = r.uniform(p.min_alt_m + ALT_MARGIN_M, p.max_alt_m - ALT_MARGIN_M)
        speed = p.cruise_speed_m_s * r.uniform(*SPEED_FACTOR[kind])
        loiter = r.random() < LOITER_SHARE[kind]
        turns = r.uniform(*LOITER_TURNS[kind])
        radius = r.uniform(*LOITER_RADIUS_M[kind])
        direction = 1 if r.random() < 0.5 else -1
        hover = r.random() < HOVER_SHARE
        hover_s = r.uniform(*HOVER_S)
        jitter = r.uniform(-20.0, 20.0)

        heading = bearing_rad + sign * math.radians(turn)
        end_e = from_e_m + length * math.sin(heading)
        end_n = from_n_m + length * math.cos(heading)
        if math.hypot(end_e, end_n) > p.max_home_m:
            home = math.atan2(-from_e_m, -from_n_m)
            diff = math.degrees(wrap_pi(home - bearing_rad)) + jitter
            sign = 1.0 if diff >= 0.0 else -1.0
            turn = min(TURN_DEG[1], max(TURN_DEG[0], abs(diff)))
            heading = bearing_rad + sign * math.radians(turn)
            end_e = from_e_m + length * math.sin(heading)
            end_n = from_n_m + length * math.cos(heading)
        if kind == "fixed_wing":
            speed = max(FW_MIN_AIRSPEED_M_S, speed)
        if keep_alt or loiter:       # loiters are flown level
            alt = from_u_m
        return Waypoint(end_e, end_n, alt, speed, sign * turn,
                        turns if loiter else 0.0, radius if loiter else 0.0, direction,
                        hover_s if (hover and kind == "multicopter" and not loiter) else 0.0)


# ------------------------------------------------------------------------ guidance laws

def l1_lateral_accel(pos_e_m: float, pos_n_m: float, vel_e_m_s: float, vel_n_m_s: float,
                     a_e_m: float, a_n_m: float, b_e_m: float, b_n_m: float,
                     l1_m: float) -> float:
    """L1 guidance towards the line A→B: lateral acceleration (m/s², positive right).

    ``a = 2 V² sin η / L1``, ``η = η₁ + η₂`` (module docstring); from behind A, more than
    L1 away and facing away from the leg, the vehicle flies to A first.
    """
    ab_e, ab_n = b_e_m - a_e_m, b_n_m - a_n_m
    length = math.hypot(ab_e, ab_n)
    if length < 1e-6:
        return 0.0
    ue, un = ab_e / length, ab_n / length
    ap_e, ap_n = pos_e_m - a_e_m, pos_n_m - a_n_m
    dist_a = math.hypot(ap_e, ap_n)
    v2 = vel_e_m_s * vel_e_m_s + vel_n_m_s * vel_n_m_s
    along = ap_e * ue + ap_n * un
    if dist_a > l1_m and along / max(dist_a, 1.0) < -_SQRT_HALF:
        eta = math.atan2(_cross_right(vel_e_m_s, vel_n_m_s, -ap_e, -ap_n),
                         -(vel_e_m_s * ap_e + vel_n_m_s * ap_n))
    else:
        eta2 = math.atan2(_cross_right(vel_e_m_s, vel_n_m_s, ue, un),
                          vel_e_m_s * ue + vel_n_m_s * un)
        cross_track = ap_e * un - ap_n * ue            # right of the track positive
        sin_eta1 = max(-_SQRT_HALF, min(_SQRT_HALF, -cross_track / max(l1_m, 0.1)))
        eta = math.asin(sin_eta1) + eta2
    eta = max(-math.pi / 2, min(math.pi / 2, eta))
    return 2.0 * v2 * math.sin(eta) / max(l1_m, 0.1)


def loiter_lateral_accel(pos_e_m: float, pos_n_m: float, vel_e_m_s: float, vel_n_m_s: float,
                         centre_e_m: float, centre_n_m: float, radius_m: float,
                         direction: int, l1_m: float, omega_rad_s: float,
                         zeta: float) -> tuple[float, bool]:
    """PX4-style loiter: (lateral acceleration, positive right; True in circle mode)."""
    re, rn = pos_e_m - centre_e_m, pos_n_m - centre_n_m
    r = max(math.hypot(re, rn), 0.1)
    pe, pn = re / r, rn / r
    v2 = vel_e_m_s * vel_e_m_s + vel_n_m_s * vel_n_m_s
    eta = math.atan2(_cross_right(vel_e_m_s, vel_n_m_s, -pe, -pn),
                     -(vel_e_m_s * pe + vel_n_m_s * pn))
    eta = max(-math.pi / 2, min(math.pi / 2, eta))
    a_centre = 2.0 * v2 * math.sin(eta) / max(l1_m, 0.1)
    v_radial = vel_e_m_s * pe + vel_n_m_s * pn
    err = r - radius_m
    pd = err * omega_rad_s ** 2 + v_radial * 2.0 * zeta * omega_rad_s
    v_tangent = direction * (vel_e_m_s * pn - vel_n_m_s * pe)
    if v_tangent < 0.0:
        pd = max(pd, 0.0)
    centripetal = v_tangent * v_tangent / max(0.5 * radius_m, r)
    a_circle = direction * (pd + centripetal)
    if err > 0.0 and direction * a_centre < direction * a_circle:
        return a_centre, False
    return a_circle, True


# --------------------------------------------------------------------------- fixed-wing

@dataclass(frozen=True)
class FixedWingGains:
    """Per-flight autopilot gains of the fixed-wing (ranges in the module docstring)."""

    l1_period_s: float
    bank_tau_s: float
    bank_zeta: float
    roll_rate_max_rad_s: float
    height_tau_s: float
    climb_angle_tau_s: float
    speed_tau_s: float


def draw_fixed_wing_gains(rng: np.random.Generator) -> FixedWingGains:
    return FixedWingGains(
        l1_period_s=rng.uniform(16.0, 26.0), bank_tau_s=rng.uniform(0.4, 1.2),
        bank_zeta=rng.uniform(0.6, 0.9), roll_rate_max_rad_s=math.radians(rng.uniform(40.0, 80.0)),
        height_tau_s=rng.uniform(4.0, 7.0), climb_angle_tau_s=rng.uniform(0.6, 1.2),
        speed_tau_s=rng.uniform(2.0, 5.0))


def _fly_fixed_wing(params: VehicleParams, rng: np.random.Generator, steps: int,
                    start: tuple[float, float, float, float]) -> np.ndarray:
    g = draw_fixed_wing_gains(rng)
    maker = WaypointMaker(params, rng)
    dt = DT_S
    we, wn = params.wind_en_m_s
    wind = math.hypot(we, wn)
    bank_max = params.bank_max_rad
    k_bank_loiter = G_M_S2 * math.tan(0.75 * bank_max)
    k_bank_turn = G_M_S2 * math.tan(0.9 * bank_max)
    l1_ratio = g.l1_period_s * _SQRT_HALF / math.pi
    omega = _TWO_PI / g.l1_period_s
    omega_bank = 2.0 * g.bank_zeta / g.bank_tau_s     # lag 2ζ/ω_n = τ_φ
    k_climb = 1.0 - math.exp(-dt / g.climb_angle_tau_s)
    p_max = 1.1 * G_M_S2 * params.climb_rate_m_s
    p_min = -1.1 * G_M_S2 * params.descent_rate_m_s
    sin, cos, sqrt, atan, tan, atan2, hypot = (math.sin, math.cos, math.sqrt, math.atan,
                                               math.tan, math.atan2, math.hypot)

    e, n, u, hdg = start
    va, vz, phi, phid = params.cruise_speed_m_s, 0.0, 0.0, 0.0
    a_e, a_n = e, n
    wp = maker.next(e, n, u, hdg)
    after = maker.next(wp.e_m, wp.n_m, wp.u_m, atan2(wp.e_m - e, wp.n_m - n))
    mode = "leg"
    loiter_turned = loiter_time = 0.0
    captured = False
    alt_target, speed_target = wp.u_m, wp.speed_m_s
    course_prev = None
    course_unwrapped = 0.0
    rows = np.empty((steps, 9))
    for step in range(steps):
        va_h = sqrt(max(va * va - vz * vz, 1.0))
        ve, vn = va_h * sin(hdg) + we, va_h * cos(hdg) + wn
        vg = hypot(ve, vn)
        course = atan2(ve, vn)
        if course_prev is None:
            course_unwrapped, dcourse = course, 0.0
        else:
            dcourse = wrap_pi(course - course_prev)
            course_unwrapped += dcourse
        course_prev = course
        rows[step] = (e, n, u, ve, vn, vz, course_unwrapped, vg, phi)

        l1 = max(l1_ratio * vg, 10.0)
        if mode == "leg":
            accel = l1_lateral_accel(e, n, ve, vn, a_e, a_n, wp.e_m, wp.n_m, l1)
            dist = hypot(wp.e_m - e, wp.n_m - n)
            leg_len = hypot(wp.e_m - a_e, wp.n_m - a_n)
            along_left = ((wp.e_m - e) * (wp.e_m - a_e) + (wp.n_m - n) * (wp.n_m - a_n)) \
                / max(leg_len, 1e-6)
            if wp.loiter_turns > 0.0:
                if dist < wp.loiter_radius_m + l1:
                    mode = "loiter"
                    loiter_turned = loiter_time = 0.0
                    captured = False
                    radius = wp.loiter_radius_m
                    va_loiter = min(wp.speed_m_s, max(FW_MIN_AIRSPEED_M_S, wind / 0.6,
                                                      sqrt(k_bank_loiter * radius) - wind))
                    radius = max(radius, (va_loiter + wind) ** 2 / k_bank_loiter)
                    speed_target = va_loiter
            else:
                r_turn = (vg * vg) / k_bank_turn
                half = math.radians(min(abs(after.turn_deg), 175.0)) / 2.0
                switch = max(min(l1, r_turn * tan(half)), 5.0)
                if dist < switch or along_left < 0.0:
                    a_e, a_n = wp.e_m, wp.n_m
                    wp = after
                    after = maker.next(wp.e_m, wp.n_m, wp.u_m,
                                       atan2(wp.e_m - a_e, wp.n_m - a_n))
                    alt_target, speed_target = wp.u_m, wp.speed_m_s
        if mode == "loiter":
            accel, circle_mode = loiter_lateral_accel(e, n, ve, vn, wp.e_m, wp.n_m, radius,
                                                      wp.loiter_direction, l1, omega, _SQRT_HALF)
            loiter_time += dt
            if not captured and circle_mode \
                    and abs(hypot(e - wp.e_m, n - wp.n_m) - radius) < 0.25 * radius + 5.0:
                # On the circle and already going round it the loiter's way.
                re, rn = (e - wp.e_m) / radius, (n - wp.n_m) / radius
                captured = wp.loiter_direction * (ve * rn - vn * re) > 0.7 * vg
            if captured:
                loiter_turned = max(0.0, loiter_turned + wp.loiter_direction * dcourse)
            cap = (wp.loiter_turns + 1.5) * _TWO_PI * radius / max(va - wind, 3.0) + 60.0
            if (captured and loiter_turned >= wp.loiter_turns * _TWO_PI) or loiter_time > cap:
                mode = "leg"
                a_e, a_n = e, n
                wp = after
                after = maker.next(wp.e_m, wp.n_m, wp.u_m, atan2(wp.e_m - a_e, wp.n_m - a_n))
                alt_target, speed_target = wp.u_m, wp.speed_m_s

        phi_cmd = atan(accel / G_M_S2)
        phi_cmd = max(-bank_max, min(bank_max, phi_cmd))
        phidd = omega_bank ** 2 * (phi_cmd - phi) - 2.0 * g.bank_zeta * omega_bank * phid
        phid += phidd * dt
        phid = max(-g.roll_rate_max_rad_s, min(g.roll_rate_max_rad_s, phid))
        phi += phid * dt
        if phi > bank_max:
            phi, phid = bank_max, min(phid, 0.0)
        elif phi < -bank_max:
            phi, phid = -bank_max, max(phid, 0.0)
        hdg_rate = G_M_S2 * tan(phi) / va_h
        hdg += hdg_rate * dt

        # TECS-like height and speed.
        vz_dem = (alt_target - u) / g.height_tau_s
        vz_dem = max(-params.descent_rate_m_s, min(params.climb_rate_m_s, vz_dem))
        vz += (vz_dem - vz) * k_climb
        vdot = max(-1.0, min(1.0, (speed_target - va) / g.speed_tau_s))
        energy = G_M_S2 * vz + va * vdot
        if energy > p_max:
            vdot = (p_max - G_M_S2 * vz) / va
        elif energy < p_min:
            vdot = (p_min - G_M_S2 * vz) / va
        va = max(FW_MIN_AIRSPEED_M_S * 0.9, va + vdot * dt)

        e += ve * dt
        n += vn * dt
        u += vz * dt
    return rows


# -------------------------------------------------------------------------- multicopter

@dataclass(frozen=True)
class MulticopterGains:
    """Per-flight position-controller gains of the multicopter."""

    accel_max_m_s2: float
    jerk_max_m_s3: float
    velocity_tau_s: float
    cross_track_gain_per_s: float
    height_tau_s: float
    accel_z_max_m_s2: float
    yaw_rate_max_rad_s: float


def draw_multicopter_gains(rng: np.random.Generator) -> MulticopterGains:
    return MulticopterGains(
        accel_max_m_s2=rng.uniform(2.0, 4.0), jerk_max_m_s3=rng.uniform(3.0, 8.0),
        velocity_tau_s=rng.uniform(0.4, 0.9), cross_track_gain_per_s=rng.uniform(0.4, 0.8),
        height_tau_s=rng.uniform(2.0, 4.0), accel_z_max_m_s2=rng.uniform(1.5, 3.0),
        yaw_rate_max_rad_s=math.radians(rng.uniform(45.0, 90.0)))


def _clip_norm(x: float, y: float, limit: float) -> tuple[float, float]:
    norm = math.hypot(x, y)
    if norm > limit:
        k = limit / norm
        return x * k, y * k
    return x, y


def _fly_multicopter(params: VehicleParams, rng: np.random.Generator, steps: int,
                     start: tuple[float, float, float, float]) -> np.ndarray:
    g = draw_multicopter_gains(rng)
    maker = WaypointMaker(params, rng)
    dt = DT_S
    a_max, k_v = g.accel_max_m_s2, 1.0 / g.velocity_tau_s
    a_brake = 0.6 * a_max
    jerk_step = g.jerk_max_m_s3 * dt
    yaw_step = g.yaw_rate_max_rad_s * dt
    sin, cos, sqrt, atan2, hypot = math.sin, math.cos, math.sqrt, math.atan2, math.hypot

    e, n, u, yaw = start
    ve = vn = vz = 0.0
    speed0 = params.cruise_speed_m_s * 0.8
    ve, vn = speed0 * sin(yaw), speed0 * cos(yaw)
    acc_e = acc_n = 0.0
    a_e, a_n = e, n
    wp = maker.next(e, n, u, yaw)
    after = maker.next(wp.e_m, wp.n_m, wp.u_m, atan2(wp.e_m - e, wp.n_m - n))
    mode = "leg"
    hover_left = hover_wait = orbit_turned = orbit_time = 0.0
    captured = False
    alt_target = wp.u_m
    orbit_speed = orbit_radius = 0.0
    gamma_prev = 0.0
    rows = np.empty((steps, 9))

    def advance(from_e: float, from_n: float) -> None:
        nonlocal a_e, a_n, wp, after, alt_target, mode
        a_e, a_n = from_e, from_n
        wp = after
        after = maker.next(wp.e_m, wp.n_m, wp.u_m, atan2(wp.e_m - a_e, wp.n_m - a_n))
        alt_target = wp.u_m
        mode = "leg"

    for step in range(steps):
        vg = hypot(ve, vn)
        rows[step] = (e, n, u, ve, vn, vz, yaw, vg, 0.0)
        ff_e = ff_n = 0.0
        yaw_target = atan2(ve, vn) if vg > HOLD_COURSE_BELOW_M_S else yaw
        if mode == "leg":
            ab_e, ab_n = wp.e_m - a_e, wp.n_m - a_n
            length = max(hypot(ab_e, ab_n), 1e-6)
            ue, un = ab_e / length, ab_n / length
            left = (wp.e_m - e) * ue + (wp.n_m - n) * un
            cross = (e - a_e) * un - (n - a_n) * ue
            v_leg = wp.speed_m_s
            if wp.loiter_turns > 0.0:
                orbit_radius = wp.loiter_radius_m
                orbit_speed = max(2.0, min(v_leg, sqrt(0.6 * a_max * orbit_radius)))
                v_corner, switch = orbit_speed, orbit_radius
            elif wp.hover_s > 0.0:
                v_corner, switch = 0.0, 0.0
            else:
                turn = math.radians(min(abs(after.turn_deg), 150.0))
                v_corner = min(v_leg, after.speed_m_s) * cos(turn / 2.0) * 0.8
                r_corner = v_corner * v_corner / (0.7 * a_max)
                switch = max(1.5, r_corner * math.tan(turn / 2.0))
            s = min(v_leg, sqrt(v_corner * v_corner + 2.0 * a_brake * max(left - switch, 0.0)))
            c = max(-0.5 * v_leg, min(0.5 * v_leg, -g.cross_track_gain_per_s * cross))
            vd_e, vd_n = _clip_norm(s * ue + c * un, s * un - c * ue, v_leg)
            if wp.loiter_turns > 0.0 and hypot(wp.e_m - e, wp.n_m - n) < orbit_radius + 1.0:
                mode = "orbit"
                orbit_turned = orbit_time = 0.0
                captured = False
                gamma_prev = atan2(e - wp.e_m, n - wp.n_m)
            elif wp.hover_s > 0.0:
                if left < 3.0:
                    mode = "hover"
                    hover_left, hover_wait = wp.hover_s, 0.0
            elif left < switch:
                advance(wp.e_m, wp.n_m)
        if mode == "hover":
            # Position hold; the hover time runs once the vehicle has stopped there.
            vd_e, vd_n = _clip_norm(0.8 * (wp.e_m - e), 0.8 * (wp.n_m - n), 2.0)
            hover_wait += dt
            if hypot(wp.e_m - e, wp.n_m - n) < 1.5 and vg < 0.5:
                yaw_target = atan2(after.e_m - wp.e_m, after.n_m - wp.n_m)
                hover_left -= dt
            if hover_left <= 0.0 or hover_wait > wp.hover_s + 15.0:
                advance(wp.e_m, wp.n_m)
        elif mode == "orbit":
            re, rn = e - wp.e_m, n - wp.n_m
            r = max(hypot(re, rn), 0.1)
            pe, pn = re / r, rn / r
            d = wp.loiter_direction
            te, tn = d * pn, -d * pe
            pull = max(-0.5 * orbit_speed, min(0.5 * orbit_speed, 0.6 * (orbit_radius - r)))
            vd_e, vd_n = orbit_speed * te + pull * pe, orbit_speed * tn + pull * pn
            cent = orbit_speed * orbit_speed / max(r, 0.5 * orbit_radius)
            ff_e, ff_n = -cent * pe, -cent * pn
            gamma = atan2(re, rn)
            if abs(r - orbit_radius) < 0.2 * orbit_radius + 2.0:
                captured = True
            if captured:
                orbit_turned = max(0.0, orbit_turned + d * wrap_pi(gamma - gamma_prev))
            gamma_prev = gamma
            orbit_time += dt
            cap = (wp.loiter_turns + 1.5) * _TWO_PI * orbit_radius / orbit_speed + 60.0
            if (captured and orbit_turned >= wp.loiter_turns * _TWO_PI) or orbit_time > cap:
                advance(e, n)

        at_e, at_n = _clip_norm(k_v * (vd_e - ve) + ff_e, k_v * (vd_n - vn) + ff_n, a_max)
        de, dn = _clip_norm(at_e - acc_e, at_n - acc_n, jerk_step)
        acc_e += de
        acc_n += dn

        dh = alt_target - u
        rate = params.climb_rate_m_s if dh > 0.0 else params.descent_rate_m_s
        vz_dem = math.copysign(min(rate, abs(dh) / g.height_tau_s,
                                   sqrt(1.4 * g.accel_z_max_m_s2 * abs(dh))), dh)
        az = max(-g.accel_z_max_m_s2, min(g.accel_z_max_m_s2, (vz_dem - vz) / 0.3))
        yaw += max(-yaw_step, min(yaw_step, wrap_pi(yaw_target - yaw) / 0.3 * dt))

        e += ve * dt + 0.5 * acc_e * dt * dt
        n += vn * dt + 0.5 * acc_n * dt * dt
        ve += acc_e * dt
        vn += acc_n * dt
        u += vz * dt
        vz += az * dt
    return rows


# ------------------------------------------------------------------------------ labels

def path_course(ve_m_s: np.ndarray, vn_m_s: np.ndarray,
                hold_below_m_s: float = HOLD_COURSE_BELOW_M_S) -> np.ndarray:
    """Unwrapped course of the horizontal velocity, held where the speed is below the limit."""
    course = np.arctan2(ve_m_s, vn_m_s)
    moving = np.hypot(ve_m_s, vn_m_s) >= hold_below_m_s
    if not moving.any():
        return np.zeros(len(course))
    idx = np.where(moving, np.arange(len(course)), 0)
    np.maximum.accumulate(idx, out=idx)
    idx[: int(np.argmax(moving))] = int(np.argmax(moving))
    return np.unwrap(course[idx])


def runs(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of equal values."""
    if len(values) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(values)]])
    return starts, ends


def merge_short_runs(labels: np.ndarray, min_len: int) -> np.ndarray:
    """``labels`` with every run shorter than ``min_len`` merged into a neighbour.

    Shortest run first; into the neighbours' label when both agree, else the longer one's.
    """
    starts, ends = runs(labels)
    vals = [int(v) for v in labels[starts]]
    lengths = [int(b - a) for a, b in zip(starts, ends)]
    while len(vals) > 1:
        i = min(range(len(vals)), key=lambda k: lengths[k])
        if lengths[i] >= min_len:
            break
        left = vals[i - 1] if i > 0 else None
        right = vals[i + 1] if i + 1 < len(vals) else None
        if left is None or (right is not None and (lengths[i + 1] > lengths[i - 1]
                                                   and left != right)):
            target = i + 1
        else:
            target = i - 1
        lengths[target] += lengths[i]
        del vals[i], lengths[i]
        # Neighbours that now carry the same label become one run.
        j = target if target < i else target - 1
        for k in (j, j - 1):
            if 0 <= k < len(vals) - 1 and vals[k] == vals[k + 1]:
                lengths[k] += lengths[k + 1]
                del vals[k + 1], lengths[k + 1]
    return np.repeat(np.array(vals, dtype=labels.dtype), lengths)


def label_runs(course_rad: np.ndarray, vz_m_s: np.ndarray, dt: float = DT_S) -> np.ndarray:
    """Per step a run key: the state code (``spec.STATE_CODE``), plus ``10 · direction``
    (±1) for turns and circles, so that a turn one way followed at once by a turn the other
    way stays two runs. Rules as in the module docstring; ``key % 10`` is the state code.
    """
    count = len(course_rad)
    level = STATE_CODE["level"]
    key = np.full(count, level, dtype=np.int16)
    if count == 0:
        return key
    rate = np.gradient(course_rad, dt) if count > 1 else np.zeros(count)
    climb, descent = vz_m_s >= CLIMB_VZ_M_S, vz_m_s <= -CLIMB_VZ_M_S
    flat = ~(climb | descent)
    sign = np.sign(rate).astype(np.int8)
    strong = flat & (np.abs(rate) >= math.radians(TURN_RATE_MIN_DEG_S))
    weak = flat & (np.abs(rate) >= math.radians(TURN_RATE_BRIDGE_DEG_S))
    turning = np.where(strong, sign, 0).astype(np.int8)
    # Bridge gaps between manoeuvre runs of one sign: short level gaps, and slow stretches
    # that keep turning the same way (the upwind part of an orbit in wind).
    starts, ends = runs(turning)
    gap = int(round(BRIDGE_GAP_S / dt))
    for k in range(1, len(starts) - 1):
        a, b = starts[k], ends[k]
        side = turning[a - 1]
        if turning[a] != 0 or side == 0 or turning[b] != side:
            continue
        if (b - a < gap and flat[a:b].all()) or (weak[a:b] & (sign[a:b] == side)).all():
            turning[a:b] = side
    starts, ends = runs(turning)
    for a, b in zip(starts, ends):
        if turning[a] == 0:
            continue
        turned = abs(math.degrees(course_rad[b - 1] - course_rad[a]))
        if turned >= CIRCLE_MIN_DEG:
            key[a:b] = STATE_CODE["circle"] + 10 * int(turning[a])
        elif turned >= TURN_MIN_DEG:
            key[a:b] = STATE_CODE["turn"] + 10 * int(turning[a])
    key[climb] = STATE_CODE["climb"]
    key[descent] = STATE_CODE["descent"]
    return merge_short_runs(key, max(1, int(round(MIN_RUN_S / dt))))


def label_states(course_rad: np.ndarray, vz_m_s: np.ndarray, dt: float = DT_S) -> np.ndarray:
    """State codes (``spec.STATE_CODE``) of every step (module docstring)."""
    return (label_runs(course_rad, vz_m_s, dt) % 10).astype(np.int8)


def segments_from_runs(key: np.ndarray, course_rad: np.ndarray, speed_m_s: np.ndarray,
                       vz_m_s: np.ndarray, groundspeed_m_s: np.ndarray, dt: float = DT_S,
                       ) -> tuple[list[Segment], np.ndarray]:
    """One ``Segment`` per run of ``key`` (what was flown, as a segment would command it),
    and the first step of each."""
    states = {v: k for k, v in STATE_CODE.items()}
    starts, ends = runs(key)
    segs = []
    for a, b in zip(starts, ends):
        state = states[int(key[a]) % 10]
        duration = (b - a) * dt
        speed = float(np.mean(speed_m_s[a:b]))
        vz = float(np.mean(vz_m_s[a:b]))
        turned = float(course_rad[b - 1] - course_rad[a])
        rate = turned / max(duration - dt, dt)
        if state == "turn":
            segs.append(Segment(state, speed, vz, duration, abs(math.degrees(turned)), rate))
        elif state == "circle":
            radius = float(np.mean(groundspeed_m_s[a:b])) / max(abs(rate), 1e-6)
            segs.append(Segment(state, speed, vz, duration, abs(math.degrees(turned)), 0.0,
                                radius, 1 if turned >= 0.0 else -1))
        else:
            segs.append(Segment(state, speed, vz, duration))
    return segs, starts


# --------------------------------------------------------------------------------- flight

def fly_waypoints(params: VehicleParams, rng: np.random.Generator,
                  duration_s: float) -> KinTrack:
    """One vehicle's flight chasing random waypoints from near home, ``duration_s`` long."""
    fixed_wing = params.vehicle_type == "fixed_wing"
    s = start_state(params, rng)
    start = (s.e_m, s.n_m, s.u_m, s.course_rad)
    dt = DT_S
    steps = int(math.ceil(duration_s / dt)) + 1
    fly = _fly_fixed_wing if fixed_wing else _fly_multicopter
    arr = fly(params, rng, steps, start)
    e, n, u, ve, vn, vz, course_rad, vg, bank = (arr[:, k].copy() for k in range(9))
    # The fixed-wing's track course is its ground course; the multicopter's is its yaw,
    # so its labels use the course of the velocity.
    label_course = course_rad if fixed_wing else path_course(ve, vn)
    key = label_runs(label_course, vz, dt)
    code = (key % 10).astype(np.int8)
    if fixed_wing:
        we, wn = params.wind_en_m_s
        speed = np.hypot(ve - we, vn - wn)
    else:
        speed = vg
    segments, starts = segments_from_runs(key, label_course, speed, vz, vg, dt)
    seg_index = (np.searchsorted(starts, np.arange(steps), side="right") - 1).astype(np.int32)
    return KinTrack(
        t_s=np.arange(steps) * dt, e_m=e, n_m=n, u_m=u, ve_m_s=ve, vn_m_s=vn, vu_m_s=vz,
        course_rad=course_rad, groundspeed_m_s=vg, bank_rad=bank, seg_index=seg_index,
        state_code=code, seg_t_s=(np.arange(steps) - starts[seg_index]) * dt,
        seg_turned_deg=np.degrees(np.abs(course_rad - course_rad[starts[seg_index]])),
        wind_en_m_s=params.wind_en_m_s,
        segments=tuple(segments), seg_start_s=starts * dt)
