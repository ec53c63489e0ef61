"""Predictors on exact synthetic motions, causality on a real pipeline run, model files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from monitor import registry
from monitor.errors import ModelFileError
from monitor.protocols import PredictedPath, Predictor
from monitor.track import COL, COLUMNS, Track
from plugins.adams import AdamsPredictor, adams_integrate
from plugins.bpnet import DEFAULT_MODEL_PATH, BPNetPredictor, rollout
from plugins.kalman import (CoordinatedTurnPredictor, IMMPredictor, KalmanCAPredictor,
                            KalmanCVPredictor, TrackCursor, arc_displacements, cv_transition,
                            propagate)
from plugins.kinematics import estimate_kinematics
from plugins.state_aware import StateAwarePredictor, fit_circle, orbit_path

HORIZONS = np.arange(0.5, 10.01, 0.5)
T0 = 1_700_000_000.0


def motion(kind: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True position and velocity (ENU) of exact motions."""
    if kind == "line":
        v = np.array([3.0, 4.0, 0.0])
        return np.outer(t, v) + [10.0, -5.0, 50.0], np.broadcast_to(v, (len(t), 3))
    if kind == "climb":
        v = np.array([-2.0, 6.0, 2.5])
        return np.outer(t, v) + [0.0, 0.0, 30.0], np.broadcast_to(v, (len(t), 3))
    if kind == "circle":  # radius 50 m, 0.2 rad/s (11.5 deg/s), left turn
        w, r = 0.2, 50.0
        a = w * t
        pos = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, 60.0)], axis=1)
        vel = np.stack([-r * w * np.sin(a), r * w * np.cos(a), np.zeros_like(a)], axis=1)
        return pos, vel
    if kind == "spiral":  # the circle, climbing at 2.5 m/s (a fixed-wing's loiter to altitude)
        pos, vel = motion("circle", t)
        return pos + np.outer(t, [0.0, 0.0, 2.5]), vel + [0.0, 0.0, 2.5]
    if kind == "lift":  # a multicopter climbing straight up
        v = np.array([0.0, 0.0, 2.0])
        return np.outer(t, v) + [5.0, 5.0, 10.0], np.broadcast_to(v, (len(t), 3))
    if kind == "capture":
        return captured_orbit(t)
    raise ValueError(kind)


def make_track(kind: str, seconds: float = 40.0, dt: float = 0.1, reported: bool = True,
               zero_velocity: bool = False) -> Track:
    """A track of ``motion(kind)``, its velocity reported, absent or (``zero_velocity``) zero."""
    t = np.arange(0.0, seconds + 1e-9, dt)
    pos, vel = motion(kind, t)
    track = Track(600)
    for i in range(len(t)):
        row = np.full(len(COLUMNS), np.nan)
        row[0], row[1:4], row[-1] = T0 + t[i], pos[i], 0.0
        if reported:
            row[4:7] = 0.0 if zero_velocity else vel[i]
        track.append(row)
    return track


def truth_after(kind: str, track: Track, hs: np.ndarray) -> np.ndarray:
    return motion(kind, track.t[-1] - T0 + hs)[0]


STATELESS = {
    "constant_velocity": lambda: registry.create("uavmon.predictors", "constant_velocity"),
    "kf_cv": KalmanCVPredictor,
    "kf_ca": KalmanCAPredictor,
    "coordinated_turn": CoordinatedTurnPredictor,
    "adams": AdamsPredictor,
    "adams_nostate": lambda: AdamsPredictor(state_aware=False),
    "state_aware": StateAwarePredictor,
    "state_aware_nostate": lambda: StateAwarePredictor(state_aware=False),
}
STATE_OF = {"line": "level", "climb": "climb", "circle": "circle"}


@pytest.mark.parametrize("name", list(STATELESS))
@pytest.mark.parametrize("kind", ["line", "climb"])
@pytest.mark.parametrize("reported", [True, False], ids=["reported_v", "positions_only"])
def test_straight_motions_are_predicted_exactly(name, kind, reported):
    track = make_track(kind, reported=reported)
    path = STATELESS[name]().predict(track, STATE_OF[kind], HORIZONS)
    truth = truth_after(kind, track, HORIZONS)
    if name.startswith("state_aware") and kind == "climb":
        # The state-aware weights expect a climb to end (a blend of holding, fading and
        # keeping the climb rate, learnt per horizon): exact horizontally, vertically
        # between levelling off now and climbing on (within a tenth of the climb).
        assert np.abs(path.centres_enu_m[:, :2] - truth[:, :2]).max() < 0.05
        u0 = track.pos[-1, 2]
        climbed = truth[:, 2] - u0
        assert np.all(path.centres_enu_m[:, 2] >= u0 - 0.05)
        assert np.all(path.centres_enu_m[:, 2] <= truth[:, 2] + 0.1 * climbed + 0.05)
        return
    err = np.linalg.norm(path.centres_enu_m - truth, axis=1)
    assert err.max() < 0.05, err


def test_imm_on_a_straight_line_stays_close():
    """The IMM mixes turn models in at their mode probability: close, not exact."""
    track = make_track("line")
    path = IMMPredictor().predict(track, "level", HORIZONS)
    err = np.linalg.norm(path.centres_enu_m - truth_after("line", track, HORIZONS), axis=1)
    assert err[HORIZONS <= 5].max() < 1.5 and err.max() < 6.0


@pytest.mark.parametrize("name,tolerance_5s,tolerance_10s", [
    ("coordinated_turn", 3.0, 15.0),  # a position quadratic underestimates the rate
    ("state_aware", 1.0, 10.0),     # orbit fitted to the turning episode (it expects an exit)
    ("adams", 25.0, 100.0),         # the paper's quadratic field: a local model only
    ("constant_velocity", 30.0, 100.0),
])
def test_a_perfect_circle(name, tolerance_5s, tolerance_10s):
    track = make_track("circle")
    predictor = STATELESS[name]()
    path = predictor.predict(track, "circle", HORIZONS)
    err = np.linalg.norm(path.centres_enu_m - truth_after("circle", track, HORIZONS), axis=1)
    assert err[HORIZONS == 5.0][0] < tolerance_5s and err[-1] < tolerance_10s, err[[1, 9, 19]]


def test_state_aware_beats_constant_velocity_on_the_circle_and_adams_state_helps():
    track = make_track("circle")
    truth = truth_after("circle", track, HORIZONS)

    def err(p):
        return np.linalg.norm(p.predict(track, "circle", HORIZONS).centres_enu_m - truth, axis=1)[9]

    assert err(StateAwarePredictor()) < 0.1 * err(STATELESS["constant_velocity"]())
    assert err(AdamsPredictor()) <= err(AdamsPredictor(state_aware=False)) + 1e-9


@pytest.mark.parametrize("name", ["kf_cv", "kf_ca", "imm", "coordinated_turn", "state_aware", "adams"])
def test_every_predictor_returns_the_contract_shapes(name):
    p = registry.create("uavmon.predictors", {"state_aware": "default"}.get(name, name))
    assert isinstance(p, Predictor)
    hs = np.array([1.0, 3.0, 5.0])
    path = p.predict(make_track("line", 5.0), "level", hs)
    assert isinstance(path, PredictedPath)
    assert path.centres_enu_m.shape == (3, 3) and path.sigma_m.shape == (3,)
    assert np.all(np.isfinite(path.centres_enu_m)) and np.all(path.sigma_m > 0)


@pytest.mark.parametrize("rows", [1, 2, 4])
def test_predictors_survive_a_nearly_empty_track(rows):
    track = Track(10)
    for i in range(rows):
        row = np.full(len(COLUMNS), np.nan)
        row[0], row[1:4], row[-1] = T0 + 0.1 * i, [1.0, 2.0, 3.0], 0.0
        track.append(row)
    for factory in list(STATELESS.values()) + [IMMPredictor]:
        path = factory().predict(track, "level", HORIZONS)
        assert np.all(np.isfinite(path.centres_enu_m)) and np.all(np.isfinite(path.sigma_m))


def test_kalman_filters_restart_after_a_track_reset():
    p = KalmanCVPredictor()
    track = make_track("line", 10.0)
    p.predict(track, "level", HORIZONS)
    track.reset()
    for i in range(30):  # the vehicle reappears far away, earlier clock (a new replay)
        row = np.full(len(COLUMNS), np.nan)
        row[0], row[1:4], row[-1] = T0 - 100 + 0.1 * i, [500.0 + i, 0.0, 10.0], 0.0
        track.append(row)
    path = p.predict(track, "level", HORIZONS)
    assert np.linalg.norm(path.centres_enu_m[0] - [529.0 + 5.0, 0.0, 10.0]) < 2.0


def test_track_cursor_reads_only_new_rows_and_detects_resets_and_gaps():
    cur = TrackCursor(max_gap_s=2.0)
    track = make_track("line", 1.0)
    rows, restart = cur.new_rows(track)
    assert restart and len(rows) == len(track)
    rows, restart = cur.new_rows(track)
    assert not restart and len(rows) == 0
    row = track.data[-1].copy()
    row[0] += 0.1
    track.append(row)
    rows, restart = cur.new_rows(track)
    assert not restart and len(rows) == 1
    row = row.copy()
    row[0] += 5.0  # a gap
    track.append(row)
    rows, restart = cur.new_rows(track)
    assert restart and len(rows) == 1


def test_kalman_pure_functions_match_the_filter_step():
    x, p = np.arange(6.0), np.eye(6)
    f = cv_transition(0.5)
    x2, p2 = propagate(x, p, f, np.zeros((6, 6)))
    assert np.allclose(x2[:3], x[:3] + 0.5 * x[3:])
    assert np.allclose(p2, f @ f.T)


def test_arc_displacement_is_the_chord_of_a_circle():
    v = np.array([10.0, 0.0])
    d = arc_displacements(v, 0.5, np.array([math.pi / 0.5]))  # half a revolution, R = 20 m
    assert np.allclose(d[0], [0.0, 40.0], atol=1e-9)
    assert np.allclose(arc_displacements(v, 0.0, np.array([2.0]))[0], [20.0, 0.0])


def test_kinematics_of_a_steady_turn():
    k = estimate_kinematics(make_track("circle"), 3.0)
    assert k.omega == pytest.approx(0.2, abs=1e-3)
    assert k.speed_h == pytest.approx(10.0, abs=1e-3)
    assert k.turned > math.radians(300)


def test_kinematics_without_reported_velocity_fit_the_arc():
    """Positions only, with noise: the arc fit finds the turn's velocity and rate, and
    its velocity is steadier than the end slope of a quadratic through the same points."""
    rng = np.random.default_rng(3)
    errs_arc, errs_quad, omegas = [], [], []
    for _ in range(30):
        track = make_track("circle", seconds=20.0, reported=False)
        rows = track.tail(40.0)
        rows[:, 1:3] += rng.normal(0.0, 0.4, (len(rows), 2))
        noisy = Track(600)
        for row in rows:
            noisy.append(row)
        k = estimate_kinematics(noisy, 2.0)
        true_v = motion("circle", np.array([20.0]))[1][0, :2]
        errs_arc.append(np.linalg.norm(k.v[:2] - true_v))
        tail = noisy.tail(2.0)
        coef = np.polynomial.polynomial.polyfit(tail[:, 0] - tail[-1, 0], tail[:, 1:3], 2)
        errs_quad.append(np.linalg.norm(coef[1] - true_v))
        omegas.append(k.omega)
    assert np.mean(errs_arc) < 0.8 * np.mean(errs_quad)
    assert np.mean(omegas) == pytest.approx(0.2, abs=0.02)


def _with_body_rates(track: Track, yaw_rate: float, roll: float = 0.0, roll_rate: float = math.nan) -> Track:
    """The same track with the given roll, no pitch, and gyro rates for a (clockwise) yaw
    rate and a roll rate (none: NaN, no roll gyro)."""
    out = Track(600)
    for row in track.tail(1e9):
        row = row.copy()
        row[[COL["pitch_rad"], COL["gyro_y_rad_s"]]] = 0.0
        row[COL["roll_rad"]] = roll
        row[COL["gyro_z_rad_s"]] = yaw_rate / math.cos(roll)
        row[COL["gyro_x_rad_s"]] = roll_rate
        out.append(row)
    return out


def test_turn_rate_of_now_comes_from_the_body_rates_only_when_the_heading_follows_the_course():
    circle = make_track("circle")
    follows = estimate_kinematics(_with_body_rates(circle, -0.21), 3.0)  # ψ is clockwise
    assert follows.omega_now == pytest.approx(0.21)
    fixed_yaw = estimate_kinematics(_with_body_rates(circle, 0.0), 3.0)  # a camera drone holding its yaw
    assert fixed_yaw.omega_now == pytest.approx(fixed_yaw.omega_recent)
    no_imu = estimate_kinematics(circle, 3.0)
    assert no_imu.omega_now == pytest.approx(no_imu.omega_recent)
    assert follows.omega_dot_now == 0.0 and no_imu.omega_dot_now == 0.0  # no roll gyro, no trend


def test_rolling_out_of_a_banked_turn_points_the_turn_rate_to_zero():
    """A 10 m/s, 0.2 rad/s left turn banked at the coordinated angle, the roll rate taking
    the bank off: the turn rate's rate of change is −g φ̇ / (v cos² φ), against the turn,
    and the phase says the turn is ending while the yaw rate still says turning."""
    from plugins.state_aware import PHASES, trend_omega, turning_phase

    circle = make_track("circle")
    bank = math.atan(-0.2 * 10.0 / 9.80665)  # a left turn: left wing down
    held = estimate_kinematics(_with_body_rates(circle, -0.2, bank, 0.0), 3.0)
    rolling = estimate_kinematics(_with_body_rates(circle, -0.2, bank, 0.25), 3.0)
    assert held.omega_dot_now == pytest.approx(0.0, abs=1e-9)
    assert rolling.omega_dot_now == pytest.approx(-9.80665 * 0.25 / (10.0 * math.cos(bank) ** 2), rel=1e-3)
    assert PHASES[turning_phase(held)] == "turning"
    assert trend_omega(rolling) < 0.4 * rolling.omega
    assert PHASES[turning_phase(rolling)] == "ending"


def test_adams_integrator_is_fourth_order():
    errs = []
    for h in (0.1, 0.05):
        xs = adams_integrate(lambda t, x: (x[0], -x[1], math.cos(t)), (1.0, 1.0, 0.0), h, int(round(2 / h)))
        errs.append(abs(xs[-1][0] - math.exp(2.0)))
    assert errs[0] / errs[1] > 8.0  # 2^3 at least; 2^4 asymptotically


def test_fading_arcs_go_from_one_turn_rate_to_another():
    from plugins.kalman import arcs
    from plugins.state_aware import fading_arcs

    v, taus = np.array([12.0, 5.0]), np.arange(0.5, 10.01, 0.5)
    same = fading_arcs(v, np.array([0.15]), taus, np.array([0.8]), omega_end=np.array([0.15]))
    np.testing.assert_allclose(same[0], arcs(v, np.array([0.15]), taus)[0], atol=0.05)  # a held turn
    to_zero = fading_arcs(v, np.array([0.15]), taus, np.array([0.8]))
    np.testing.assert_array_equal(to_zero, fading_arcs(v, np.array([0.15]), taus, np.array([0.8]),
                                                       omega_end=np.array([0.0])))
    onset = fading_arcs(v, np.array([0.0]), taus, np.array([0.8]), omega_end=np.array([0.2]))[0]
    heading = np.unwrap(np.arctan2(*np.diff(onset, axis=0).T[::-1]))
    assert np.diff(heading)[-1] / 0.5 == pytest.approx(0.2, abs=2e-3)  # settled at the new rate


def test_along_track_brakes_to_a_stop_and_speeds_up_for_a_while():
    from plugins.state_aware import ACCEL_HOLD_S, along_track_m

    taus = np.arange(0.5, 10.01, 0.5)
    braking = along_track_m(taus, 8.0, -2.0)  # stops after 4 s, 16 m on
    np.testing.assert_allclose(braking[taus >= 4.0], 16.0)
    assert np.all(np.diff(braking[taus <= 4.0]) > 0)
    np.testing.assert_allclose(along_track_m(taus, 8.0, 0.0), 8.0 * taus)
    speeding = along_track_m(taus, 8.0, 1.0)
    late = taus > ACCEL_HOLD_S
    np.testing.assert_allclose(np.diff(speeding[late]) / 0.5, 8.0 + ACCEL_HOLD_S)  # then held


def test_a_braking_track_gets_a_braking_candidate():
    from plugins.state_aware import H_MODELS, candidates

    t = np.arange(0.0, 3.01, 0.1)
    speed = 10.0 - 2.0 * t  # braking at 2 m/s² heading east
    rows = np.zeros((len(t), len(COL)))
    rows[:, COL["t_s"]], rows[:, COL["e_m"]] = t, 10.0 * t - t * t
    rows[:, COL["ve_m_s"]], rows[:, COL["u_m"]] = speed, 50.0
    track = Track(64)
    for r in rows:
        track.append(r)
    k = estimate_kinematics(track, 2.0, with_rates=False)
    assert k.a_long == pytest.approx(-2.0, abs=0.05)
    horiz, _ = candidates(track, k, np.array([1.0, 2.0, 5.0]), state="level")
    stop_e = 21.0 + 4.0 ** 2 / 4.0  # now at 21 m, 4 m/s: 4 m to a stop
    np.testing.assert_allclose(horiz[H_MODELS.index("cv_accel"), -1], [stop_e, 0.0], atol=0.3)


def test_a_1_hz_track_stretches_the_window_and_keeps_the_reported_velocity():
    from plugins.kinematics import MIN_FIT_ROWS

    t = np.arange(0.0, 20.01, 1.0)
    rows = np.zeros((len(t), len(COL)))
    rows[:, COL["t_s"]], rows[:, COL["e_m"]], rows[:, COL["u_m"]] = t, 10.0 * t, 50.0
    rows[:, COL["ve_m_s"]] = 10.0
    rows[-1, COL["ve_m_s"]] = 10.3  # reported, within what the positions allow
    track = Track(64)
    for r in rows:
        track.append(r)
    assert len(track.tail(2.0)) < MIN_FIT_ROWS
    k = estimate_kinematics(track, 2.0, with_rates=False)
    assert k.v[0] == pytest.approx(10.3)  # the reported velocity, not a 3-point fit's
    assert k.speed_h == pytest.approx(10.3)


def loiter_row(t: float, reported: bool = True, speed: float = 25.0, w: float = 0.3) -> np.ndarray:
    """A row of a fixed-wing loitering at ``speed`` m/s and ``w`` rad/s, 60 m up (its true
    velocity reported, or zero)."""
    r = speed / w
    row = np.zeros(len(COL))
    row[COL["t_s"]], row[COL["u_m"]] = t, 60.0
    row[COL["e_m"]], row[COL["n_m"]] = r * math.cos(w * t), r * math.sin(w * t)
    if reported:
        row[COL["ve_m_s"]], row[COL["vn_m_s"]] = -speed * math.sin(w * t), speed * math.cos(w * t)
    return row


@pytest.mark.parametrize("reported, used", [("true", True), ("zero", False)])
def test_reported_velocity_in_a_tight_slow_link_turn_is_checked_against_the_tangent(reported, used):
    """A fixed-wing loitering at 25 m/s, 0.3 rad/s, at 4 Hz: over a 2.75 s window a line
    through the positions follows the chord, 24 deg (10 m/s) off the true velocity, beyond
    the check's tolerance; the quadratic's end slope is the tangent. A zero velocity is
    still refused."""
    from plugins.kinematics import track_velocities

    rows = np.array([loiter_row(t, reported == "true") for t in np.arange(0.0, 10.01, 0.25)])
    vel, was_used = track_velocities(rows[-12:], True)
    assert was_used == used
    if used:
        assert np.allclose(vel[-1, :2], rows[-1, [COL["ve_m_s"], COL["vn_m_s"]]])


@pytest.mark.parametrize("name", ["state_aware", "constant_velocity", "kf_cv"])
def test_a_velocity_left_at_zero_is_not_taken_for_a_hover(name):
    """An autopilot that leaves GLOBAL_POSITION_INT's velocity at zero, on a multicopter
    climbing straight up at 2 m/s: the check's tolerance alone took the zero (within 2 m/s
    of the positions' velocity), and the climb was predicted to stop. Now it climbs as with
    its true velocity reported."""
    hs = np.array([1.0, 3.0, 5.0])
    lifted = make_track("lift", seconds=20.0)
    zero = STATELESS[name]().predict(make_track("lift", seconds=20.0, zero_velocity=True), "climb", hs)
    true = STATELESS[name]().predict(lifted, "climb", hs)
    climbed = true.centres_enu_m[:, 2] - lifted.pos[-1, 2]
    assert np.all(climbed > 1.5 * hs)
    assert np.allclose(zero.centres_enu_m[:, 2], true.centres_enu_m[:, 2], atol=0.3)


@pytest.mark.parametrize("state", ["circle", "turn", "level"])
def test_a_climb_is_kept_through_a_turn(state):
    """The training flights never climb while they turn, and their vertical weights, fitted
    per turning phase, held the altitude in every turn: a fixed-wing changing altitude at a
    waypoint was predicted to level off. They are fitted per state over all phases now."""
    hs = np.array([3.0, 5.0, 10.0])
    spiral = make_track("spiral", seconds=30.0)
    climbed = StateAwarePredictor().predict(spiral, state, hs).centres_enu_m[:, 2] - spiral.pos[-1, 2]
    assert np.all(climbed > 0.75 * 2.5 * hs), climbed


@pytest.mark.parametrize("reported", [True, False], ids=["true", "zero"])
def test_kalman_filters_take_the_reported_velocity_on_a_1_hz_link_in_a_turn(reported):
    """The Kalman baselines' check keeps at least MIN_FIT_ROWS rows (its 2 s held too few at
    1 Hz, so the reported velocity was never used there) and checks against the tangent."""
    from plugins.kalman import _RowVelocityCheck

    check = _RowVelocityCheck()
    taken = [check.push(loiter_row(t, reported)) is not None for t in np.arange(0.0, 20.01, 1.0)]
    assert all(taken[6:]) if reported else not any(taken)


@pytest.mark.parametrize("hz, glitch", [(1.0, False), (10.0, True)])
def test_kalman_gate_takes_a_turn_on_a_slow_link_and_refuses_a_glitch(hz, glitch):
    """The gate tests a fix's position only: gated with the reported velocity too, every
    update of a 1 Hz turn was refused (a second's turn moves the velocity beyond the process
    noise) and the filter coasted straight. A 60 m position glitch is still refused."""
    kf, track = KalmanCVPredictor(), Track(1024)
    times = np.arange(0.0, 60.01, 1.0 / hz)
    for i, ti in enumerate(times):
        row = loiter_row(ti)
        if glitch and i == len(times) // 2:
            row[COL["e_m"]] += 60.0
        track.append(row)
        kf.predict(track, "turn", HORIZONS)
    assert kf.gate.refused_total == (1 if glitch else 0)


def test_fit_circle_recovers_centre_and_radius():
    a = np.linspace(0, 4, 50)
    pts = np.stack([3 + 20 * np.cos(a), -7 + 20 * np.sin(a)], axis=1)
    centre, radius, resid = fit_circle(pts)
    assert np.allclose(centre, [3, -7]) and radius == pytest.approx(20) and resid < 1e-9


def captured_orbit(t: np.ndarray, v: float = 9.0, r_turn: float = 25.0,
                   r_orbit: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """North for 5 s, a right turn of 25 m radius through 120°, then a right orbit of 40 m
    whose circle it joins on the tangent: how a multicopter flying to a loiter point enters
    it. Positions and velocities (N, 3)."""
    t1, turn = 5.0, math.radians(120.0)
    t2 = t1 + turn * r_turn / v
    c1 = np.array([r_turn, v * t1])
    a2 = math.pi - turn
    c2 = c1 + (r_orbit - r_turn) * np.array([-math.cos(a2), -math.sin(a2)])
    pos, vel = np.full((len(t), 3), 60.0), np.zeros((len(t), 3))
    for i, ti in enumerate(t):
        if ti < t1:
            pos[i, :2], vel[i, :2] = (0.0, v * ti), (0.0, v)
            continue
        centre, r, a = ((c1, r_turn, math.pi - (ti - t1) * v / r_turn) if ti < t2
                        else (c2, r_orbit, a2 - (ti - t2) * v / r_orbit))
        pos[i, :2] = centre + r * np.array([math.cos(a), math.sin(a)])
        vel[i, :2] = v * math.sin(a), -v * math.cos(a)  # clockwise
    return pos, vel


@pytest.mark.parametrize("seconds", [18.0, 20.0])
def test_an_orbit_is_not_fitted_across_the_turn_that_captured_it(seconds):
    track = make_track("capture", seconds=seconds)
    k = estimate_kinematics(track, 4.0)
    assert abs(k.turned) > math.radians(200)
    truth_3s = truth_after("capture", track, HORIZONS)[5, :2]
    # Fitted over the capture as well, the circle's centre and radius are wrong, and the
    # orbit starts metres off the vehicle.
    unchecked = orbit_path(track, k, HORIZONS, math.radians(200), max_offset_m=math.inf)
    assert unchecked is not None and np.linalg.norm(unchecked[0][5] - truth_3s) > 10.0
    assert orbit_path(track, k, HORIZONS, math.radians(200)) is None
    circle = make_track("circle")
    orbit = orbit_path(circle, estimate_kinematics(circle, 4.0), HORIZONS, math.radians(200))
    assert orbit is not None
    assert np.linalg.norm(orbit[0][5] - truth_after("circle", circle, HORIZONS)[5, :2]) < 0.5


# ------------------------------------------------------------------------ BP network
needs_model = pytest.mark.skipif(not DEFAULT_MODEL_PATH.is_file(), reason="no shipped predictors model")


@needs_model
@pytest.mark.parametrize("state_aware", [True, False], ids=["per_state", "all_states"])
def test_bp_network_goes_roughly_straight_on_a_line(state_aware):
    track = make_track("line")
    path = BPNetPredictor(state_aware=state_aware).predict(track, "level", HORIZONS)
    err = np.linalg.norm(path.centres_enu_m - truth_after("line", track, HORIZONS), axis=1)
    assert np.all(np.isfinite(err)) and err[HORIZONS == 5.0][0] < 5.0


def test_bp_rollout_of_a_zero_network_is_constant_velocity():
    net = {"x_mean": np.zeros(7), "x_scale": np.ones(7), "x_lo": np.full(7, -1e9), "x_hi": np.full(7, 1e9),
           "w1": np.zeros((7, 8)), "b1": np.zeros(8), "w2": np.zeros((8, 4)), "b2": np.zeros(4),
           "y_mean": np.zeros(4), "y_scale": np.ones(4)}
    k = estimate_kinematics(make_track("line"), 3.0)
    rel = rollout(net, k, 0.0, 0.5, 4)
    assert np.allclose(rel[-1], [3.0 * 2, 4.0 * 2, 0.0], atol=1e-6)


def _write_predictor_file(tmp_path, case: str):
    from plugins import bpnet

    src = np.load(DEFAULT_MODEL_PATH, allow_pickle=False)
    arrays = {k: src[k] for k in src.files}
    header = json.loads(DEFAULT_MODEL_PATH.with_suffix(".json").read_text())
    if case == "version":
        header["version"] = 0
    elif case == "shape":
        arrays["bp_level__w1"] = arrays["bp_level__w1"][:, :5]
    elif case == "missing_array":
        del arrays["bp_turn__b2"]
    elif case == "weights_shape":
        arrays["sa__w_h"] = arrays["sa__w_h"][..., :3]
    npz = tmp_path / "pred.npz"
    np.savez(npz, **arrays)
    (tmp_path / "pred.json").write_text(json.dumps(header))
    if case == "truncated":
        npz.write_bytes(npz.read_bytes()[:500])
    elif case == "missing":
        npz.unlink()
    bpnet._CACHE.clear()
    return str(npz)


@needs_model
@pytest.mark.parametrize("case", ["version", "shape", "missing_array", "truncated", "missing"])
def test_bad_predictor_model_files_are_refused(tmp_path, case):
    path = _write_predictor_file(tmp_path, case)
    with pytest.raises(ModelFileError) as err:
        BPNetPredictor(model=path)
    assert "pred." in str(err.value) and "\n" not in str(err.value)


@needs_model
def test_state_aware_refuses_weights_of_the_wrong_shape(tmp_path):
    path = _write_predictor_file(tmp_path, "weights_shape")
    with pytest.raises(ModelFileError):
        StateAwarePredictor(model=path)


# ---------------------------------------------------------------------- causality
def _replay(samples, names, cfg):
    from monitor.envelope import Envelope
    from monitor.pipeline import VehiclePipeline

    pipe = VehiclePipeline(samples[0].vehicle_id, cfg)
    preds = {n: registry.create("uavmon.predictors", n) for n in names}
    envs = {n: Envelope.load(n) for n in names}
    out = []
    for s in samples:
        res = pipe.process(s)
        if res is None:
            continue
        row = [res.path.centres_enu_m.copy(), res.radii_m.copy()]
        for n in names:
            path = preds[n].predict(pipe.track, res.state.state, HORIZONS)
            row += [path.centres_enu_m, envs[n].radii(path, res.state.state, pipe.track)]
        out.append((res.state.t_s, row))
    return out


def test_predictions_for_the_first_half_do_not_change_when_the_log_is_cut():
    from monitor import config as config_mod
    from monitor.convert import samples_from_mavlink
    from monitor.sim import SimSpec, simulate

    messages, _truth = simulate(SimSpec(vehicles=1, seed=5, duration_s=50.0, rate_hz=5.0,
                                        vehicle_types=("fixed_wing",)))
    samples = list(samples_from_mavlink(messages))
    cfg = config_mod.replace(config_mod.load(None), pipeline={"predictor": "default"})
    names = ["kf_cv", "kf_ca", "imm", "coordinated_turn", "adams"]
    if DEFAULT_MODEL_PATH.is_file():
        names.append("bpnet")
    full = _replay(samples, names, cfg)
    half = _replay(samples[: len(samples) // 2], names, cfg)
    assert len(half) > 50
    for (t_a, row_a), (t_b, row_b) in zip(half, full):
        assert t_a == t_b
        for a, b in zip(row_a, row_b):
            assert np.array_equal(a, b)


def _kin(omega_deg_s: float, now_deg_s: float, speed: float = 15.0, se_deg_s: float = 0.2,
         now_dot_deg_s2: float = 0.0):
    from plugins.kinematics import Kinematics

    return Kinematics(np.zeros(3), np.array([speed, 0.0, 0.0]), np.zeros(3), speed, 0.0,
                      math.radians(omega_deg_s), 0.0, 0.0, 0.0, 0.5, 0.1, math.radians(se_deg_s),
                      math.radians(now_deg_s), math.radians(now_deg_s), math.radians(now_dot_deg_s2))


@pytest.mark.parametrize("omega, now, now_dot, phase", [
    (0.5, 0.8, 0.0, "straight"), (12.0, 11.0, 0.0, "turning"), (12.0, 2.0, 0.0, "ending"),
    (12.0, -4.0, 0.0, "ending"), (1.0, 9.0, 0.0, "starting"),
    (12.0, 11.0, -10.0, "ending"),  # still turning, but rolling out
    (1.0, 2.0, 10.0, "starting"),  # not yet turning, but banking in
    (4.0, 4.0, 0.0, "straight"),  # a turn rate within twice its uncertainty is shrunk: wobble, not a turn
])
def test_turning_phases(omega, now, now_dot, phase):
    from plugins.state_aware import PHASES, turning_phase

    se = 3.0 if (omega, now) == (4.0, 4.0) else 0.2
    assert PHASES[turning_phase(_kin(omega, now, se_deg_s=se, now_dot_deg_s2=now_dot))] == phase


def test_state_aware_spread_widens_with_speed_times_turn_rate():
    from plugins.state_aware import sigma_features

    pred = StateAwarePredictor()
    coef = pred.sigma_coef[0, 1]  # climb, turning: any trained cell
    slow, fast = sigma_features(_kin(12.0, 12.0, speed=5.0)), sigma_features(_kin(12.0, 12.0, speed=25.0))
    assert np.all(coef @ fast >= coef @ slow)
    assert (coef @ fast)[-1] > (coef @ slow)[-1]


def test_lean_unwrap_is_numpys():
    from plugins.kinematics import unwrap

    rng = np.random.default_rng(0)
    for _ in range(300):
        p = np.concatenate([rng.uniform(-10.0, 10.0, rng.integers(0, 40)), [math.pi, -math.pi, 0.0]])
        assert np.array_equal(unwrap(p), np.unwrap(p))


def _braking_track(noise_m: float, dt: float = 0.1, repaired_at: int | None = None) -> tuple[Track, np.ndarray]:
    """Positions only, along a line, braking at 2 m/s² from 12 m/s for the last 3 s; the
    true velocity at the end."""
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 20.0 + 1e-9, dt)
    brake = np.clip(t - 17.0, 0.0, None)
    along = 12.0 * t - brake ** 2
    track = Track(600)
    for i in range(len(t)):
        row = np.full(len(COLUMNS), np.nan)
        row[0], row[-1] = T0 + t[i], 0.0
        row[1:4] = (along[i], 0.0, 40.0)
        row[1:3] += rng.normal(0.0, noise_m, 2)
        track.append(row)
    if repaired_at is not None:
        track.data[repaired_at, COL["repaired"]] = 1.0
    return track, np.array([12.0 - 2.0 * 3.0, 0.0])


def test_precise_positions_fit_the_newest_arc_only():
    """Motion-capture positions (mm) fit the position-only arc over the newest 0.6 s, so a
    braking vehicle's velocity lags less; GNSS-like noise, a slow grid or an interpolated
    row keep the whole window."""
    from plugins.kinematics import precise_positions

    precise, v_true = _braking_track(0.002)
    rows = precise.tail(2.0)
    assert precise_positions(rows, rows[:, 0] - rows[-1, 0])
    # A constant-speed arc lags a braking by half its span's deceleration: 0.6 against 2 m/s.
    assert np.linalg.norm(estimate_kinematics(precise, 2.0).v[:2] - v_true) < 0.7
    for track in (_braking_track(0.3)[0], _braking_track(0.002, dt=0.2)[0],
                  _braking_track(0.002, repaired_at=-3)[0]):
        rows = track.tail(2.0)
        assert not precise_positions(rows, rows[:, 0] - rows[-1, 0])
    lagging = estimate_kinematics(_braking_track(0.002, repaired_at=-3)[0], 2.0).v[:2]
    assert np.linalg.norm(lagging - v_true) > 1.5


def test_precise_positions_define_a_slow_vehicles_turn():
    """An indoor drone circling at 0.6 m/s (radius 1 m, 34°/s), positions only: with
    millimetre positions its turn rate is measured; with GNSS-like noise the course of so
    slow a vehicle is not trusted and the turn rate stays 0."""
    w, r = 0.6, 1.0
    for noise, expect in ((0.001, w), (0.3, 0.0)):
        rng = np.random.default_rng(8)
        track = Track(600)
        for t in np.arange(0.0, 20.0 + 1e-9, 0.1):
            row = np.full(len(COLUMNS), np.nan)
            row[0], row[-1] = T0 + t, 0.0
            row[1:4] = (r * math.cos(w * t) + rng.normal(0, noise), r * math.sin(w * t) + rng.normal(0, noise), 2.0)
            track.append(row)
        assert estimate_kinematics(track, 2.0).omega == pytest.approx(expect, abs=0.1), noise
