"""Missions: random sequences of the five flight states, and the geofence scenarios.

In: a vehicle's ``VehicleParams``, a seeded generator, the parameter set (train/test)
and for scenarios the exclusion zone ``(e_m, n_m, radius_m)`` about home. Out: planners
(``RandomPlanner``, ``ScriptedPlanner``) that hand ``kinematics.fly`` its segments, and
``plan_flight`` which returns the finished ``KinTrack`` of one vehicle.

The states, as the classifier is scored against them (their commanded segments):
climb vz ≥ +1 m/s on a straight track (commanded ≥ 1.2 m/s); descent vz ≤ −1 m/s;
level |vz| < 0.3 m/s, straight; turn: level, 30–180° (drawn 35–170°) at 5–30°/s between
straight legs; circle: level, ≥ 1 revolution (drawn 1.05–2.5) about a fixed centre,
radius 10–100 m. A turn or circle is always preceded and followed by a straight segment;
climb and descent never follow each other directly. Random missions stay between the
type's minimum and maximum altitude (≥ 30 m AGL for multicopters, 60 m for fixed-wing) and
turn back towards home beyond 1.2 km (multicopter) or 2 km (fixed-wing).

Scenarios (each vehicle approaches the zone from its own random bearing, the flight
starting at least 15 s of flight from the zone; after the scripted part the random
mission continues but keeps ≥ 40 m from the zone's edge):

* ``breach``: a level approach (straight, or with a 40–120° turn on the way) crossing the
  zone along a chord at a lateral offset of up to 0.6 R, entering 20–35 s after the final
  leg begins, then out the other side.
* ``nearmiss``: passes 18–36 m outside the edge: straight, after a turn, or circling beside
  the zone (the closest point of the orbit 18–36 m outside the edge).
* ``return``: a straight approach towards the zone, then a 150–180° turn back whose
  closest point is 6–12 m outside the edge, and away.
* ``level``: one straight level leg for the whole flight.
* ``stopgo``: a random mission in which multicopters also fly as they do between
  waypoints: most turns are flown slowly after braking to 15–60 % of the cruise speed,
  and half the level legs end in a stop and a 2–6 s hover; braking and speeding up again
  are limited to 50–90 % of the airframe's horizontal acceleration. Fixed-wings fly the
  plain random mission. ``uavmon train predictors`` flies it beside ``random``.
* ``waypoints``: no segments at all: ``waypoints.fly_waypoints`` flies a guidance law
  chasing random waypoints (an independent way of making the path; its truth labels are
  read off the path).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .kinematics import G_M_S2, KinState, KinTrack, Segment, fly, start_state, transform, wrap_pi
from .spec import RANGES, TURN_RATE_DEG_S, VehicleParams, draw
from .waypoints import fly_waypoints

#: Margin the random part of a scenario flight keeps from the zone's edge (m).
KEEP_OUT_MARGIN_M = 40.0


class SegmentMaker:
    """Draws the segments of one vehicle (turn rates and radii split train/test)."""

    def __init__(self, params: VehicleParams, rng: np.random.Generator, split: str):
        self.p = params
        self.rng = rng
        self.split = split
        self.fixed_wing = params.vehicle_type == "fixed_wing"
        self.wind_m_s = math.hypot(*params.wind_en_m_s)

    def cruise(self) -> float:
        p, r = self.p, self.rng
        if self.fixed_wing:
            return max(13.0, p.cruise_speed_m_s * r.uniform(0.92, 1.08))
        return min(16.0, max(4.5, p.cruise_speed_m_s * r.uniform(0.85, 1.12)))

    def level(self, duration_s: float | None = None, speed: float | None = None,
              accel_max_m_s2: float = math.inf) -> Segment:
        d = self.rng.uniform(5.0, 30.0) if duration_s is None else duration_s
        s = self.cruise() if speed is None else speed
        return Segment("level", s, 0.0, d, accel_max_m_s2=accel_max_m_s2)

    def braked(self, speed: float, stop: bool) -> list[Segment]:
        """A multicopter's slow corner (brake, turn at the slow speed) or its stop and
        hover (``stop``), then back to ``speed``, within part of its horizontal acceleration."""
        r, tau = self.rng, self.p.tau_speed_s
        a_max = self.p.lat_accel_max_m_s2 * r.uniform(0.5, 0.9)
        slow = 0.0 if stop else max(1.0, speed * r.uniform(0.15, 0.6))
        hold = r.uniform(2.0, 6.0 if stop else 2.0)
        brake = self.level((speed - slow) / a_max + 2.0 * tau + hold, slow, a_max)
        away = self.level((speed - slow) / a_max + r.uniform(3.0, 10.0), speed, a_max)
        return [brake, away] if stop else [brake, self.turn(slow), away]

    def vertical(self, up: bool, headroom_m: float, speed: float) -> Segment | None:
        p, r = self.p, self.rng
        rate = (p.climb_rate_m_s if up else p.descent_rate_m_s) * r.uniform(0.8, 1.0)
        rate = max(rate, 1.2)
        low = max(10.0, 8.0 * rate)
        dh = r.uniform(low, max(low, 60.0))
        if headroom_m < low:
            return None
        dh = min(dh, headroom_m)
        return Segment("climb" if up else "descent", speed, rate if up else -rate, dh / rate)

    def max_turn_rate(self, speed: float) -> float:
        """Largest course rate (rad/s) the vehicle flies at ``speed`` (ground or air)."""
        if self.fixed_wing:
            vg_max = speed + self.wind_m_s
            return G_M_S2 * math.tan(0.85 * self.p.bank_max_rad) / vg_max
        return self.p.lat_accel_max_m_s2 / max(speed, 1.0)

    def turn_rate(self, speed: float) -> float:
        lo, hi = TURN_RATE_DEG_S
        hi = min(hi, math.degrees(self.max_turn_rate(speed)))
        return math.radians(draw(self.rng, lo, max(hi, lo + 0.5), self.split))

    def turn(self, speed: float, angle_deg: float | None = None, sign: int | None = None,
             ) -> Segment:
        r = self.rng
        angle = r.uniform(35.0, 170.0) if angle_deg is None else angle_deg
        sgn = (1 if r.random() < 0.5 else -1) if sign is None else sign
        rate = self.turn_rate(speed)
        return Segment("turn", speed, 0.0, 2.0 * math.radians(angle) / rate + 10.0,
                       angle, sgn * rate)

    def circle_pair(self, direction: int | None = None, revs: float | None = None,
                    ) -> tuple[Segment, Segment]:
        """A level run-in at the orbit's speed, then the circle."""
        p, r = self.p, self.rng
        revs = r.uniform(1.05, 2.5) if revs is None else revs
        direction = (1 if r.random() < 0.5 else -1) if direction is None else direction
        if self.fixed_wing:
            k = G_M_S2 * math.tan(0.8 * p.bank_max_rad)
            va = max(13.0, p.cruise_speed_m_s * r.uniform(0.8, 1.0))
            r_min = (va + self.wind_m_s) ** 2 / k
            hi = RANGES["fixed_wing"]["radius"][1]
            if r_min > hi - 5.0:
                va = max(13.0, math.sqrt(k * (hi - 5.0)) - self.wind_m_s)
                r_min = (va + self.wind_m_s) ** 2 / k
            lo = min(max(r_min, RANGES["fixed_wing"]["radius"][0]), hi - 5.0)
            radius = draw(r, lo, hi, self.split)
            speed = va
            vg_min = max(va - self.wind_m_s, 3.0)
        else:
            lo, hi = RANGES["multicopter"]["radius"]
            radius = draw(r, lo, hi, self.split)
            speed = max(3.0, min(self.cruise(), math.sqrt(0.8 * p.lat_accel_max_m_s2 * radius)))
            vg_min = speed
        run_in = Segment("level", speed, 0.0, max(4.0, 3.0 * p.tau_speed_s + 1.0))
        cap = 1.5 * revs * 2.0 * math.pi * radius / vg_min + 30.0
        circle = Segment("circle", speed, 0.0, cap, 360.0 * revs, 0.0, radius, direction)
        return run_in, circle


class RandomPlanner:
    """A random mission of the five states (see the module docstring for its rules).

    ``keep_out`` = (e_m, n_m, radius_m) is a disk the mission stays out of: every
    candidate segment's nominal path (straight line, arc or orbit, ignoring lags) is
    checked against it, straight legs are shortened to stop before it, and when no
    random candidate is clear a turn away from it is flown.
    """

    def __init__(self, params: VehicleParams, rng: np.random.Generator, split: str,
                 keep_out: tuple[float, float, float] | None = None, home_return: bool = True,
                 stops: bool = False):
        self.maker = SegmentMaker(params, rng, split)
        self.stops = stops and params.vehicle_type == "multicopter"
        self.p = params
        self.rng = rng
        self.keep_out = keep_out
        self.home_return = home_return
        self.prev: str | None = None
        self.pending: deque[Segment] = deque()

    def _emit(self, seg: Segment) -> Segment:
        self.prev = seg.state
        return seg

    # --- geometry of a candidate, for the keep-out check ---------------------------
    def _vg_max(self, speed: float) -> float:
        return speed + (self.maker.wind_m_s if self.maker.fixed_wing else 0.0)

    def _path(self, st: KinState, segs: list[Segment]) -> np.ndarray:
        """Nominal (E, N) points of the segments flown from ``st`` (no lags)."""
        e, n, psi = st.e_m, st.n_m, st.course_rad
        pts = [(e, n)]
        for seg in segs:
            vg = self._vg_max(seg.speed_m_s)
            if seg.state == "turn":
                rho = vg / max(abs(seg.turn_rate_rad_s), 1e-3)
                sgn = 1 if seg.turn_rate_rad_s >= 0 else -1
                ce, cn = e + sgn * rho * math.cos(psi), n - sgn * rho * math.sin(psi)
                for a in np.linspace(0.0, math.radians(seg.turn_deg), 12):
                    h = psi + sgn * a
                    pts.append((ce - sgn * rho * math.cos(h), cn + sgn * rho * math.sin(h)))
                psi += sgn * math.radians(seg.turn_deg)
                e, n = pts[-1]
            elif seg.state == "circle":
                sgn = seg.direction
                ce = e + sgn * seg.radius_m * math.cos(psi)
                cn = n - sgn * seg.radius_m * math.sin(psi)
                for a in np.linspace(0.0, 2 * math.pi, 24):
                    pts.append((ce + seg.radius_m * math.sin(a), cn + seg.radius_m * math.cos(a)))
            else:
                length = vg * seg.duration_s + 30.0
                for f in np.linspace(0.0, 1.0, 12)[1:]:
                    pts.append((e + f * length * math.sin(psi), n + f * length * math.cos(psi)))
                e, n = e + (length - 30.0) * math.sin(psi), n + (length - 30.0) * math.cos(psi)
        return np.array(pts)

    def _clearance(self, st: KinState, segs: list[Segment]) -> float:
        """How far the candidate stays outside the keep-out disk (negative: it enters)."""
        if self.keep_out is None:
            return math.inf
        ce, cn, radius = self.keep_out
        pts = self._path(st, segs)
        here = math.hypot(st.e_m - ce, st.n_m - cn)
        # Already within the margin (just after the scripted part): only do not go closer.
        limit = min(radius, here - 1.0)
        return float(np.min(np.hypot(pts[:, 0] - ce, pts[:, 1] - cn))) - limit

    def _shorten(self, st: KinState, seg: Segment, min_s: float) -> Segment:
        """A straight segment cut so that it stops before the keep-out disk."""
        if self.keep_out is None or seg.state in ("turn", "circle"):
            return seg
        duration = seg.duration_s
        while duration > min_s and self._clearance(st, [_with_duration(seg, duration)]) < 0:
            duration = max(min_s, duration * 0.7)
        return _with_duration(seg, duration)

    def _escape(self, st: KinState, speed: float) -> list[Segment]:
        """The clearest turn (after a straight leg) or short level leg (after a turn)."""
        m = self.maker
        if self.prev in ("turn", "circle"):
            return [m.level(5.0, speed)]
        best, best_c = None, -math.inf
        for angle in (60.0, 90.0, 120.0, 150.0, 170.0):
            for sign in (1, -1):
                seg = m.turn(speed, angle, sign)
                c = self._clearance(st, [seg, m.level(5.0, speed)])
                if c > best_c:
                    best, best_c = seg, c
        return [best]  # type: ignore[list-item]

    # --- choosing the next segment ------------------------------------------------
    def _candidate(self, st: KinState, speed: float) -> list[Segment]:
        m, r, p = self.maker, self.rng, self.p
        prev = self.prev
        if prev in ("turn", "circle", None):
            choices, weights = ["level", "climb", "descent"], [0.5, 0.25, 0.25]
        elif prev in ("climb", "descent"):
            choices, weights = ["level", "turn", "circle"], [0.5, 0.3, 0.2]
        else:
            choices, weights = ["climb", "descent", "turn", "circle"], [0.2, 0.2, 0.3, 0.3]
        pick = choices[int(r.choice(len(choices), p=np.array(weights) / sum(weights)))]
        straight_prev = prev in ("level", "climb", "descent")
        # Head for home when far out (only from a straight leg: turns need straight legs).
        if self.home_return and straight_prev and math.hypot(st.e_m, st.n_m) > p.max_home_m:
            bearing = math.atan2(-st.e_m, -st.n_m)
            diff = wrap_pi(bearing - st.course_rad)
            if abs(math.degrees(diff)) > 30.0:
                angle = min(170.0, max(35.0, abs(math.degrees(diff))))
                return [m.turn(speed, angle, 1 if diff >= 0 else -1)]
            pick = "level"
        if pick == "circle":
            return list(m.circle_pair())
        if pick == "turn":
            if self.stops and r.random() < 0.7:
                return m.braked(speed, stop=False)
            return [m.turn(speed)]
        if self.stops and pick == "level" and r.random() < 0.5:
            return [m.level(speed=speed)] + m.braked(speed, stop=True)
        seg: Segment | None = None
        if pick == "climb":
            seg = m.vertical(True, p.max_alt_m - st.u_m, speed)
        elif pick == "descent":
            seg = m.vertical(False, st.u_m - p.min_alt_m, speed)
        if seg is None:
            seg = m.level(speed=speed)
        return [self._shorten(st, seg, 8.0 if seg.state != "level" else 5.0)]

    def next(self, st: KinState) -> Segment | None:
        if self.pending:
            return self._emit(self.pending.popleft())
        speed = self.maker.cruise()
        for _ in range(12):
            segs = self._candidate(st, speed)
            if self._clearance(st, segs) >= 0.0:
                break
        else:
            segs = self._escape(st, speed)
        self.pending.extend(segs[1:])
        return self._emit(segs[0])


def _with_duration(seg: Segment, duration_s: float) -> Segment:
    return Segment(seg.state, seg.speed_m_s, seg.vz_m_s, duration_s, seg.turn_deg,
                   seg.turn_rate_rad_s, seg.radius_m, seg.direction)


class ScriptedPlanner:
    """A fixed list of segments, then (optionally) another planner."""

    def __init__(self, segments: list[Segment], then: RandomPlanner | None = None):
        self.segments = deque(segments)
        self.then = then

    def next(self, st: KinState) -> Segment | None:
        if self.segments:
            seg = self.segments.popleft()
            if self.then is not None:
                self.then.prev = seg.state
            return seg
        return self.then.next(st) if self.then is not None else None


# --------------------------------------------------------------------------- scenarios

@dataclass
class _Script:
    segments: list[Segment]
    anchor_seg: int          # index of the segment the placement refers to
    anchor_offset_s: float   # time into that segment of the reference point
    kind: str                # breach | pass | circle | return
    distance_m: float        # target closest distance outside the edge (pass/circle/return)
    lateral_frac: float      # breach chord offset / return lateral offset, × R


def _script(kind: str, m: SegmentMaker, zone_r: float) -> _Script:
    r = m.rng
    speed = m.cruise()
    if kind == "breach":
        segs: list[Segment] = []
        if r.random() < 0.5:
            segs += [m.level(r.uniform(8.0, 15.0), speed),
                     m.turn(speed, r.uniform(40.0, 120.0))]
        pre = r.uniform(20.0, 35.0)
        vg = max(speed - m.wind_m_s, 3.0)
        cross = (2.0 * zone_r + 40.0) / vg
        segs.append(m.level(pre + cross + 15.0, speed))
        return _Script(segs, len(segs) - 1, pre, "breach", 0.0, r.uniform(-0.6, 0.6))
    if kind == "nearmiss":
        variant = r.choice(3, p=[0.4, 0.3, 0.3])
        d = r.uniform(18.0, 36.0)
        if variant == 2:
            run_in, circle = m.circle_pair(revs=r.uniform(1.05, 2.0))
            segs = [m.level(r.uniform(20.0, 30.0), speed), run_in, circle,
                    m.level(r.uniform(20.0, 30.0), speed)]
            return _Script(segs, 2, 0.0, "circle", d, 0.0)
        segs = []
        if variant == 1:
            segs += [m.level(r.uniform(8.0, 15.0), speed),
                     m.turn(speed, r.uniform(40.0, 120.0))]
        pre = r.uniform(25.0, 40.0)
        segs.append(m.level(pre + 30.0, speed))
        return _Script(segs, len(segs) - 1, pre, "pass", d, 1.0 if r.random() < 0.5 else -1.0)
    if kind == "return":
        pre = r.uniform(25.0, 40.0)
        segs = [m.level(pre, speed), m.turn(speed, r.uniform(150.0, 170.0)),
                m.level(r.uniform(20.0, 30.0), speed)]
        return _Script(segs, 1, 0.0, "return", r.uniform(6.0, 12.0), r.uniform(-0.3, 0.3))
    raise ConfigError(f"sim: unknown scenario {kind!r}")


def _fit_circle(e: np.ndarray, n: np.ndarray) -> tuple[float, float, float]:
    """Least-squares (Kåsa) circle through points: centre e, centre n, radius."""
    a = np.column_stack([2 * e, 2 * n, np.ones_like(e)])
    sol, *_ = np.linalg.lstsq(a, e ** 2 + n ** 2, rcond=None)
    ce, cn, c = sol
    return float(ce), float(cn), float(math.sqrt(c + ce ** 2 + cn ** 2))


def _min_dist(track: KinTrack, ce: float, cn: float, stop: int | None = None) -> float:
    e, n = track.e_m[:stop], track.n_m[:stop]
    return float(np.min(np.hypot(e - ce, n - cn)))


def _place(script: _Script, track: KinTrack, zone: tuple[float, float, float],
           rng: np.random.Generator) -> tuple[float, tuple[float, float]] | None:
    """A rotation and shift that put the scripted flight where the scenario wants it."""
    ce, cn, zr = zone
    seg_start = track.seg_start_s[script.anchor_seg]
    i_ref = int(np.searchsorted(track.t_s, seg_start + script.anchor_offset_s))
    i_ref = min(i_ref, len(track.t_s) - 1)
    for _ in range(60):
        bearing = rng.uniform(-math.pi, math.pi)   # course of the reference leg, placed
        rot = wrap_pi(bearing - float(track.course_rad[i_ref]))
        rotated = transform(track, rot, (0.0, 0.0))
        ue, un = math.sin(bearing), math.cos(bearing)       # along the reference leg
        ne, nn = un, -ue                                      # to its right
        qe, qn = float(rotated.e_m[i_ref]), float(rotated.n_m[i_ref])
        if script.kind == "breach":
            b = script.lateral_frac * zr
            back = math.sqrt(zr * zr - b * b)
            # The reference point lands on the zone edge, at the chord's entry.
            te, tn = ce - back * ue + b * ne, cn - back * un + b * nn
            shift = (te - qe, tn - qn)
            placed = transform(track, rot, shift)
            inside = np.hypot(placed.e_m[:i_ref] - ce, placed.n_m[:i_ref] - cn) < zr - 0.01
            if inside.any():
                continue
        else:
            if script.kind == "circle":
                i0 = int(np.searchsorted(track.t_s, seg_start + 6.0))
                i1 = int(np.searchsorted(track.t_s, track.seg_start_s[script.anchor_seg + 1]))
                qe, qn, _ = _fit_circle(rotated.e_m[i0:i1], rotated.n_m[i0:i1])
                ang = rng.uniform(-math.pi, math.pi)
                de, dn = math.sin(ang), math.cos(ang)
                base_e, base_n = ce, cn
            elif script.kind == "pass":
                de, dn = script.lateral_frac * ne, script.lateral_frac * nn
                base_e, base_n = ce, cn
            else:  # return: come in along the leg, offset laterally
                de, dn = -ue, -un
                b = script.lateral_frac * zr
                base_e, base_n = ce + b * ne, cn + b * nn
            target = zr + script.distance_m

            def gap(dist: float) -> float:
                sh = (base_e + dist * de - qe, base_n + dist * dn - qn)
                return _min_dist(transform(rotated, 0.0, sh), ce, cn) - target

            lo, hi = 0.0, 4000.0
            if gap(hi) < 0.0:
                continue
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if gap(mid) < 0.0:
                    lo = mid
                else:
                    hi = mid
            shift_r = (base_e + hi * de - qe, base_n + hi * dn - qn)
            placed = transform(rotated, 0.0, shift_r)
            shift = shift_r
            # The closest approach must be the scripted event itself (not, say, the end of
            # a departure leg pointing at the zone), and the script must end well away.
            gaps = np.hypot(placed.e_m - ce, placed.n_m - cn) - zr
            closest_seg = int(placed.seg_index[int(np.argmin(gaps))])
            if closest_seg != script.anchor_seg or gaps[-1] < KEEP_OUT_MARGIN_M + 20.0:
                continue
        start_gap = math.hypot(placed.e_m[0] - ce, placed.n_m[0] - cn) - zr
        if start_gap < 15.0 * max(float(track.groundspeed_m_s[0]), 1.0):
            continue
        if math.hypot(placed.e_m[0], placed.n_m[0]) > 4000.0:
            continue
        return rot, shift
    return None


def plan_flight(params: VehicleParams, rng: np.random.Generator, split: str,
                scenario: str, duration_s: float,
                zone: tuple[float, float, float]) -> tuple[KinTrack, dict]:
    """Fly one vehicle's mission; returns its true path (before gusts) and a summary."""
    end_s = duration_s + 1.0
    if scenario == "waypoints":
        return fly_waypoints(params, rng, end_s), {}
    start = start_state(params, rng)
    if scenario in ("random", "stopgo"):
        planner = RandomPlanner(params, rng, split, stops=scenario == "stopgo")
        return fly(params, start, planner, end_s), {}
    maker = SegmentMaker(params, rng, split)
    if scenario == "level":
        seg = Segment("level", maker.cruise(), 0.0, math.inf)
        return fly(params, start, ScriptedPlanner([seg]), end_s), {}
    ce, cn, zr = zone
    for _attempt in range(8):
        script = _script(scenario, maker, zr)
        scripted = fly(params, KinState(0.0, 0.0, 0.0, start.u_m, 0.0, start.speed_m_s),
                       ScriptedPlanner(list(script.segments)), end_s + 600.0)
        placement = _place(script, scripted, zone, rng)
        if placement is not None:
            break
    else:
        raise ConfigError(f"sim: cannot place a {scenario} flight for zone {zone!r}")
    rot, shift = placement
    # The scripted run started at the origin heading north: placed, it starts at the shift.
    placed_start = KinState(0.0, shift[0], shift[1], start.u_m, rot, start.speed_m_s)
    wind = _placed_wind(params, rot)
    keep_out = (ce, cn, zr + KEEP_OUT_MARGIN_M + 20.0)
    n_script = len(script.segments)
    best = None
    for attempt in range(6):
        suffix_rng = np.random.default_rng([int(rng.integers(2 ** 31)), attempt])
        suffix = RandomPlanner(params, suffix_rng, split, keep_out=keep_out)
        track = fly(params, placed_start, ScriptedPlanner(list(script.segments), suffix),
                    end_s, wind_en_m_s=wind)
        after = track.seg_index >= n_script
        gap = np.hypot(track.e_m[after] - ce, track.n_m[after] - cn) - zr
        # The random part keeps its margin, or at least does not come closer than where
        # the scripted part left it.
        ok = not after.any() or float(gap.min()) >= min(KEEP_OUT_MARGIN_M - 5.0,
                                                        float(gap[0]) - 2.0)
        if ok:
            best = track
            break
        if best is None:
            best = track
    assert best is not None
    scripted_end = (float(best.seg_start_s[n_script]) if len(best.seg_start_s) > n_script
                    else float(best.t_s[-1]))
    return best, {"scripted_end_s": scripted_end, "rotation_rad": rot}


def _placed_wind(params: VehicleParams, rot: float) -> tuple[float, float]:
    """The wind, rotated with the placement, so that the placed flight equals the
    scripted one moved rigidly (the wind triangle turns with the path)."""
    we, wn = params.wind_en_m_s
    c, s = math.cos(rot), math.sin(rot)
    return (we * c + wn * s, -we * s + wn * c)
