"""The fleet simulator: determinism, state definitions, rates, framing, switches,
scenarios (with the guidance-law ``waypoints`` flights and their labels), faults, UDP,
truth round trip, CLI."""

from __future__ import annotations

import argparse
import hashlib
import math
import socket
import struct
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil

from monitor.convert import samples_from_mavlink
from monitor.errors import ConfigError, InputError
from monitor.geo import LocalFrame
from monitor.messages import FLIGHT_STATES
from monitor.sim import (DEFAULT_ZONE, SETTLE_S, SensorSpec, SimSpec, read_truth, send_udp,
                         simulate, write_tlog)
from monitor.sim import cli as sim_cli
from monitor.sim.kinematics import G_M_S2, attitude_and_imu
from monitor.sim.mission import _fit_circle
from monitor.sim.spec import (RANGES, SENSOR_RANGES, TURN_RATE_DEG_S, WIND_M_S, draw,
                              draw_vehicle, split_of)
from monitor.sim.waypoints import (fly_waypoints, label_runs, label_states, merge_short_runs,
                                   path_course, runs)

QUIET = SensorSpec(noise=False, gps_bias=False, glitches=False, dropouts=False,
                   baro_drift=False)


def _digest(spec: SimSpec) -> str:
    stream, _ = simulate(spec)
    h = hashlib.sha256()
    for t, sid, data in stream:
        h.update(struct.pack(">dB", t, sid))
        h.update(data)
    return h.hexdigest()


def _messages(path):
    """(sysid, compid, type, msg) of every message of a tlog, via pymavlink."""
    conn = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        msg = conn.recv_match()
        if msg is None:
            return out
        out.append((msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type(), msg))


def _zone_gap(truth, zone=DEFAULT_ZONE):
    ce, cn, r = zone
    return np.hypot(truth.e_m - ce, truth.n_m - cn) - r


# ------------------------------------------------------------------------ determinism

def test_same_seed_gives_the_same_bytes():
    spec = SimSpec(vehicles=2, seed=7, duration_s=40.0, bad_field_rate=0.01, companion=True)
    assert _digest(spec) == _digest(spec)
    assert _digest(spec) != _digest(SimSpec(vehicles=2, seed=8, duration_s=40.0,
                                            bad_field_rate=0.01, companion=True))


def test_switching_noise_off_keeps_the_same_flight():
    _, noisy = simulate(SimSpec(vehicles=2, seed=4, duration_s=60.0))
    _, quiet = simulate(SimSpec(vehicles=2, seed=4, duration_s=60.0, sensors=QUIET))
    for a, b in zip(noisy, quiet):
        np.testing.assert_array_equal(a.e_m, b.e_m)
        np.testing.assert_array_equal(a.state, b.state)


# ------------------------------------------------------------------ state definitions

def _check_definitions(truths):
    """Every settled sample of every finished segment meets its state's definition."""
    for tr in truths:
        course = np.unwrap(np.arctan2(tr.ve_m_s, tr.vn_m_s))
        rate = np.zeros(len(tr))
        rate[1:] = np.degrees(np.diff(course) / np.diff(tr.t_unix_s))  # backward difference
        rate[np.hypot(tr.ve_m_s, tr.vn_m_s) < 1.0] = 0.0  # no course in a hover
        last = tr.seg_index.max()
        for s in np.unique(tr.seg_index):
            if s == last:
                continue  # cut short by the end of the flight
            m = tr.seg_index == s
            state = tr.state[m][0]
            settled = m & (tr.seg_t_s > SETTLE_S)
            ident = f"vehicle {tr.system_id} ({tr.vehicle_type}) segment {s} {state}"
            vu, r = tr.vu_m_s[settled], np.abs(rate[settled])
            if state == "climb":
                assert (vu >= 1.0).all(), ident
                assert (r < 3.0).all(), ident
            elif state == "descent":
                assert (vu <= -1.0).all(), ident
                assert (r < 3.0).all(), ident
            elif state == "level":
                assert (np.abs(vu) < 0.3).all(), ident
                assert (r < 3.0).all(), ident
            elif state == "turn":
                turned = tr.seg_turned_deg[m].max()
                duration = tr.seg_t_s[m][-1] + 1.0 / 10.0
                step = float(np.median(np.diff(tr.t_unix_s)))  # the last sample may precede the end
                assert 30.0 <= turned + 30.0 * step and turned <= 180.0, (ident, turned)
                assert 5.0 <= turned / duration <= 30.0, (ident, turned / duration)
                assert (np.abs(vu) < 0.3).all(), ident
            elif state == "circle":
                assert tr.seg_turned_deg[m].max() >= 360.0, ident
                ce, cn, radius = _fit_circle(tr.e_m[settled], tr.n_m[settled])
                assert 10.0 <= radius <= 100.0, (ident, radius)
                dist = np.hypot(tr.e_m[settled] - ce, tr.n_m[settled] - cn)
                assert np.abs(dist - radius).max() < 0.15 * radius + 3.0, ident
                assert (np.abs(vu) < 0.3).all(), ident
        assert tr.u_m.min() >= 20.0
        assert np.hypot(tr.e_m, tr.n_m).max() < 5000.0


@pytest.mark.parametrize("split", ["train", "test"])
def test_state_definitions_hold_on_the_truth(split):
    _, truths = simulate(SimSpec(vehicles=6, seed=11, duration_s=900.0, rate_hz=10.0,
                                 param_ranges=split))
    states = set(np.concatenate([t.state for t in truths]).tolist())
    assert states == {"climb", "level", "circle", "turn", "descent"}
    _check_definitions(truths)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), vehicle_type=st.sampled_from(["multicopter", "fixed_wing"]),
       split=st.sampled_from(["train", "test"]), wind=st.booleans())
def test_state_definitions_hold_for_any_seed(seed, vehicle_type, split, wind):
    sensors = SensorSpec(wind=wind)
    _, truths = simulate(SimSpec(vehicles=1, seed=seed, duration_s=400.0, sensors=sensors,
                                 vehicle_types=(vehicle_type,), param_ranges=split))
    _check_definitions(truths)


def test_train_and_test_parameter_ranges_do_not_overlap():
    rng = np.random.default_rng(0)
    for vehicle_type, table in RANGES.items():
        for split in ("train", "test"):
            for _ in range(50):
                p = draw_vehicle(rng, vehicle_type, split, SensorSpec())
                lo, hi = table["cruise"]
                assert split_of(p.cruise_speed_m_s, lo, hi) == split
                assert split_of(p.tau_speed_s, *table["tau_speed"]) == split
                assert split_of(p.tau_turn_s, *table["tau_turn"]) == split
                assert split_of(math.hypot(*p.wind_en_m_s), *WIND_M_S) == split
                assert split_of(p.gps_white_m, *SENSOR_RANGES["gps_white"]) == split
    for split in ("train", "test"):
        values = [draw(rng, *TURN_RATE_DEG_S, split) for _ in range(200)]
        assert {split_of(v, *TURN_RATE_DEG_S) for v in values} == {split}


# --------------------------------------------------------------- messages and framing

@pytest.mark.parametrize("rate_hz", [10.0, 4.0, 1.0], ids=["10Hz", "4Hz", "1Hz"])
def test_message_rates_per_type(tmp_path, rate_hz):
    duration = 60.0
    path = tmp_path / "flight.tlog"
    write_tlog(str(path), SimSpec(vehicles=2, seed=3, duration_s=duration, rate_hz=rate_hz,
                                  sensors=SensorSpec(dropouts=False)))
    counts: dict[tuple[int, str], int] = {}
    for sid, comp, name, _msg in _messages(path):
        assert comp == 1
        counts[(sid, name)] = counts.get((sid, name), 0) + 1
    expected = {"HEARTBEAT": 1.0, "GLOBAL_POSITION_INT": rate_hz, "ATTITUDE": rate_hz,
                "SCALED_PRESSURE": rate_hz, "SCALED_IMU": rate_hz,
                "GPS_RAW_INT": min(5.0, rate_hz), "VFR_HUD": min(4.0, rate_hz)}
    for sid in (1, 2):
        for name, rate in expected.items():
            assert abs(counts[(sid, name)] - rate * duration) <= 1, (sid, name)


def test_heartbeat_and_position_fields(tmp_path):
    path = tmp_path / "flight.tlog"
    truths = write_tlog(str(path), SimSpec(vehicles=2, seed=5, duration_s=20.0,
                                           start_unix_s=1.7e9))
    msgs = _messages(path)
    beats = {sid: m for sid, _c, name, m in msgs if name == "HEARTBEAT"}
    assert beats[1].type == mavutil.mavlink.MAV_TYPE_QUADROTOR
    assert beats[2].type == mavutil.mavlink.MAV_TYPE_FIXED_WING
    for m in beats.values():
        assert m.autopilot in (mavutil.mavlink.MAV_AUTOPILOT_PX4,
                               mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert m.system_status == mavutil.mavlink.MAV_STATE_ACTIVE
    gpi = [m for sid, _c, name, m in msgs if name == "GLOBAL_POSITION_INT" and sid == 1]
    first = gpi[0]
    # Boot clock starts before the flight; altitudes AMSL and relative to home.
    assert first.time_boot_ms > 5000
    assert abs(first.alt - first.relative_alt - 488000) < 100
    assert abs(first.lat * 1e-7 - truths[0].lat_deg[0]) < 1e-4
    assert all(m.get_header().mlen > 0 and m.get_msgbuf()[0] == 0xFD for m in gpi[:5])


def test_tlog_framing_big_endian_microseconds_monotone(tmp_path):
    path = tmp_path / "flight.tlog"
    spec = SimSpec(vehicles=3, seed=2, duration_s=30.0, start_unix_s=1.7e9)
    write_tlog(str(path), spec)
    data = path.read_bytes()
    pos, last, count = 0, 0, 0
    while pos < len(data):
        (stamp,) = struct.unpack(">Q", data[pos:pos + 8])
        assert stamp >= last
        assert 1.7e9 * 1e6 <= stamp <= (1.7e9 + 31.0) * 1e6
        last = stamp
        frame = data[pos + 8:]
        assert frame[0] == 0xFD                     # MAVLink 2
        length = 12 + frame[1] + (13 if frame[2] & 1 else 0)
        pos += 8 + length
        count += 1
    assert pos == len(data) and count > 1000


def test_no_noise_position_equals_truth_to_quantisation(tmp_path):
    path = tmp_path / "quiet.tlog"
    truths = write_tlog(str(path), SimSpec(vehicles=2, seed=9, duration_s=60.0, sensors=QUIET))
    by_sid = {t.system_id: t for t in truths}
    seen = {1: 0, 2: 0}
    for sid, _c, name, m in _messages(path):
        if name != "GLOBAL_POSITION_INT":
            continue
        tr = by_sid[sid]
        i = seen[sid]
        seen[sid] += 1
        assert abs(m.lat * 1e-7 - tr.lat_deg[i]) <= 0.51e-7
        assert abs(m.lon * 1e-7 - tr.lon_deg[i]) <= 0.51e-7
        assert abs(m.alt * 1e-3 - tr.alt_m[i]) <= 0.0006
        assert abs(m.vx * 0.01 - tr.vn_m_s[i]) <= 0.0051
        assert abs(m.vy * 0.01 - tr.ve_m_s[i]) <= 0.0051
        assert abs(-m.vz * 0.01 - tr.vu_m_s[i]) <= 0.0051
    assert seen[1] == len(by_sid[1]) and seen[2] == len(by_sid[2])


def test_glitches_jump_tens_of_metres_and_come_back():
    spec = SimSpec(vehicles=1, seed=1, duration_s=300.0,
                   sensors=SensorSpec(noise=False, gps_bias=False, dropouts=False,
                                      glitch_rate_per_min=4.0))
    stream, truths = simulate(spec)
    samples = list(samples_from_mavlink(stream))
    frame = LocalFrame(*spec.home)
    e, n, _ = frame.to_enu([s.lat_deg for s in samples], [s.lon_deg for s in samples], 0.0)
    tr = truths[0]
    t = np.array([s.t_s for s in samples])
    err = np.hypot(e - np.interp(t, tr.t_unix_s, tr.e_m), n - np.interp(t, tr.t_unix_s, tr.n_m))
    jumped = err > 10.0
    assert 0.001 < jumped.mean() < 0.2        # a few short jumps ...
    assert err[jumped].max() <= 61.0 and err[jumped].min() >= 10.0
    assert np.median(err) < 0.1               # ... and otherwise exact (3 ms send delay)


@pytest.mark.parametrize("scenario", ["random", "waypoints"])
def test_replay_through_the_converter_matches_truth(scenario):
    spec = SimSpec(vehicles=2, seed=6, duration_s=120.0, scenario=scenario,
                   sensors=SensorSpec(glitches=False))
    stream, truths = simulate(spec)
    counts: dict[str, int] = {}
    samples = list(samples_from_mavlink(stream, counts))
    assert counts == {}
    frame = LocalFrame(*spec.home)
    assert {tr.vehicle_type for tr in truths} == {"multicopter", "fixed_wing"}
    for tr in truths:
        assert set(tr.state.tolist()) <= set(FLIGHT_STATES) and "level" in set(tr.state)
        assert np.all(np.diff(tr.seg_index) >= 0)
        mine = [s for s in samples if s.vehicle_id == tr.system_id]
        assert len(mine) == int((tr.sent == 1).sum())
        t = np.array([s.t_s for s in mine])
        e, n, u = frame.to_enu([s.lat_deg for s in mine], [s.lon_deg for s in mine],
                               [s.alt_m for s in mine])
        err = np.hypot(e - np.interp(t, tr.t_unix_s, tr.e_m), n - np.interp(t, tr.t_unix_s, tr.n_m))
        assert np.median(err) < 3.0 and np.percentile(err, 99) < 8.0
        assert np.median(np.abs(u - np.interp(t, tr.t_unix_s, tr.u_m))) < 3.0
        vn = np.array([s.vn_m_s for s in mine])
        assert np.median(np.abs(vn - np.interp(t, tr.t_unix_s, tr.vn_m_s))) < 0.3
        assert all(math.isfinite(s.roll_rad) and math.isfinite(s.press_hpa) for s in mine[5:])


# ------------------------------------------------------------------------- scenarios

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_breach_enters_the_zone_after_a_long_approach(seed):
    _, truths = simulate(SimSpec(vehicles=2, seed=seed, duration_s=150.0, scenario="breach"))
    for tr in truths:
        gap = _zone_gap(tr)
        t = tr.t_unix_s - tr.t_unix_s[0]
        inside = gap < 0
        assert inside.any()
        speed = np.hypot(tr.ve_m_s[0], tr.vn_m_s[0])
        assert gap[0] >= 15.0 * speed * 0.9
        assert t[inside][0] >= 15.0
        entries = int(np.count_nonzero(np.diff(inside.astype(int)) == 1))
        assert entries == 1


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_nearmiss_passes_15_to_40_m_outside(seed):
    zone = (-200.0, 500.0, 80.0)
    _, truths = simulate(SimSpec(vehicles=2, seed=seed, duration_s=200.0,
                                 scenario="nearmiss", zone=zone))
    for tr in truths:
        gap = _zone_gap(tr, zone)
        assert 15.0 <= gap.min() <= 40.0


def test_nearmiss_includes_circling_beside_the_zone():
    circled = 0
    for seed in range(8):
        _, truths = simulate(SimSpec(vehicles=2, seed=seed, duration_s=200.0,
                                     scenario="nearmiss"))
        for tr in truths:
            gap = _zone_gap(tr)
            assert 15.0 <= gap.min() <= 40.0
            closest = int(np.argmin(gap))
            circled += tr.state[closest] == "circle"
    assert circled >= 1


@pytest.mark.parametrize("seed", [0, 1])
def test_return_turns_back_before_entering(seed):
    _, truths = simulate(SimSpec(vehicles=2, seed=seed, duration_s=150.0, scenario="return"))
    for tr in truths:
        gap = _zone_gap(tr)
        assert 0.0 < gap.min() < 15.0
        closest = int(np.argmin(gap))
        assert tr.state[closest] == "turn"
        assert gap[closest:].max() > 100.0    # and goes away


def test_level_scenario_flies_one_straight_leg():
    _, truths = simulate(SimSpec(vehicles=2, seed=1, duration_s=60.0, scenario="level"))
    for tr in truths:
        assert set(tr.state.tolist()) == {"level"}
        course = np.unwrap(np.arctan2(tr.ve_m_s, tr.vn_m_s))
        assert np.degrees(np.ptp(course)) < 10.0


def test_stopgo_multicopters_brake_hover_and_speed_up_within_their_limit():
    _, truths = simulate(SimSpec(vehicles=2, seed=3, duration_s=600.0, rate_hz=10.0, scenario="stopgo",
                                 vehicle_types=("multicopter", "fixed_wing"), sensors=QUIET))
    mc = truths[0]
    speed = np.hypot(mc.ve_m_s, mc.vn_m_s)
    accel = np.diff(speed) / np.diff(mc.t_unix_s)
    assert (speed < 0.3).sum() >= 20  # at least one hover of 2 s
    assert accel.min() < -1.0 and accel.max() > 1.0
    assert np.abs(accel).max() <= RANGES["multicopter"]["lat_accel"][1] * 0.9 + 0.05
    assert {"turn", "level"} <= set(mc.state.tolist())
    _check_definitions(truths)
    # Fixed-wings fly the plain random mission.
    _, plain = simulate(SimSpec(vehicles=2, seed=3, duration_s=600.0, rate_hz=10.0, scenario="random",
                                vehicle_types=("multicopter", "fixed_wing"), sensors=QUIET))
    np.testing.assert_array_equal(truths[1].e_m, plain[1].e_m)


# ------------------------------------------------------- waypoints (guidance-law) flights

def _waypoint_flight(vehicle_type: str, seed: int, duration_s: float = 600.0,
                     split: str = "test", wind: bool = True):
    rng = np.random.default_rng([seed, 77])
    params = draw_vehicle(rng, vehicle_type, split, SensorSpec(wind=wind))
    return params, fly_waypoints(params, rng, duration_s)


@pytest.mark.parametrize("vehicle_type", ["multicopter", "fixed_wing"])
def test_waypoints_flight_is_deterministic_for_a_seed(vehicle_type):
    _, a = _waypoint_flight(vehicle_type, 3, 200.0)
    _, b = _waypoint_flight(vehicle_type, 3, 200.0)
    _, c = _waypoint_flight(vehicle_type, 4, 200.0)
    for name in ("e_m", "n_m", "u_m", "ve_m_s", "vu_m_s", "course_rad", "bank_rad",
                 "state_code", "seg_index", "seg_turned_deg", "seg_start_s"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.segments == b.segments
    assert not np.array_equal(a.e_m, c.e_m)


def test_waypoints_scenario_gives_the_same_bytes_for_a_seed():
    spec = SimSpec(vehicles=2, seed=5, duration_s=40.0, scenario="waypoints")
    assert _digest(spec) == _digest(spec)
    assert _digest(spec) != _digest(SimSpec(vehicles=2, seed=5, duration_s=40.0))


@pytest.mark.parametrize("vehicle_type", ["multicopter", "fixed_wing"])
@pytest.mark.parametrize("seed,split,wind", [(0, "test", True), (1, "train", True),
                                             (2, "test", False)],
                         ids=["test-wind", "train-wind", "test-still"])
def test_waypoints_flight_is_physically_sane(vehicle_type, seed, split, wind):
    p, k = _waypoint_flight(vehicle_type, seed, 600.0, split, wind)
    n = len(k.t_s)
    assert n == int(math.ceil(600.0 / 0.02)) + 1
    np.testing.assert_allclose(np.diff(k.t_s), 0.02)
    for name in ("e_m", "n_m", "u_m", "ve_m_s", "vn_m_s", "vu_m_s", "course_rad",
                 "groundspeed_m_s", "bank_rad", "seg_t_s", "seg_turned_deg"):
        arr = getattr(k, name)
        assert len(arr) == n and np.isfinite(arr).all(), name
    # Positions integrate the velocities (the path is one trajectory, not pieces).
    np.testing.assert_allclose(np.diff(k.e_m), k.ve_m_s[:-1] * 0.02, atol=0.01)
    np.testing.assert_allclose(np.diff(k.u_m), k.vu_m_s[:-1] * 0.02, atol=0.01)
    np.testing.assert_allclose(k.groundspeed_m_s, np.hypot(k.ve_m_s, k.vn_m_s), atol=1e-9)
    assert p.min_alt_m <= k.u_m.min() and k.u_m.max() <= p.max_alt_m
    assert np.hypot(k.e_m, k.n_m).max() < p.max_home_m + 500.0
    assert k.vu_m_s.max() <= p.climb_rate_m_s + 1e-6
    assert k.vu_m_s.min() >= -p.descent_rate_m_s - 1e-6
    if vehicle_type == "fixed_wing":
        air = np.hypot(k.ve_m_s - k.wind_en_m_s[0], k.vn_m_s - k.wind_en_m_s[1])
        assert air.min() >= 0.9 * 13.0
        assert air.max() <= 1.2 * p.cruise_speed_m_s + 0.05
        assert np.abs(k.bank_rad).max() <= p.bank_max_rad + 1e-9
        assert np.degrees(np.abs(k.bank_rad).max()) > 15.0      # it does bank to turn
        if not wind:  # coordinated turns: in still air the course turns at g tan φ / V
            np.testing.assert_allclose(np.diff(k.course_rad),
                                       G_M_S2 * np.tan(k.bank_rad[1:]) / air[:-1] * 0.02,
                                       atol=1e-9)
    else:
        assert k.groundspeed_m_s.max() <= 1.1 * p.cruise_speed_m_s * 1.2
        assert np.all(k.bank_rad == 0.0)
        accel = np.hypot(np.diff(k.ve_m_s), np.diff(k.vn_m_s)) / 0.02
        assert accel.max() <= 4.0 + 1e-6             # the position controller's limit
        yaw_rate = np.degrees(np.abs(np.diff(k.course_rad))) / 0.02
        assert yaw_rate.max() <= 90.0 + 1e-6
    dyn = attitude_and_imu(k, p)
    assert all(np.isfinite(getattr(dyn, f)).all() for f in
               ("roll_rad", "pitch_rad", "yaw_rad", "p_rad_s", "q_rad_s", "r_rad_s",
                "fx_m_s2", "fy_m_s2", "fz_m_s2", "airspeed_m_s"))


def _check_waypoint_labels(k):
    """The label rules of ``sim.waypoints``, checked on the finished track."""
    code = {s: i for i, s in enumerate(FLIGHT_STATES)}
    starts = np.searchsorted(k.t_s, k.seg_start_s - 1e-9)
    assert starts[0] == 0 and len(starts) == len(k.segments)
    np.testing.assert_array_equal(k.seg_index, np.searchsorted(starts, np.arange(len(k.t_s)),
                                                               side="right") - 1)
    ends = np.append(starts[1:], len(k.t_s))
    assert (ends - starts).min() >= 50                     # no run shorter than 1 s
    for i, (a, b) in enumerate(zip(starts, ends)):
        seg = k.segments[i]
        assert (k.state_code[a:b] == code[seg.state]).all()
        assert math.isclose(seg.duration_s, (b - a) * 0.02)
        vz = k.vu_m_s[a:b]
        if seg.state == "climb":
            assert np.median(vz) >= 1.0 and np.mean(vz >= 1.0) > 0.8
        elif seg.state == "descent":
            assert np.median(vz) <= -1.0 and np.mean(vz <= -1.0) > 0.8
        elif seg.state in ("turn", "circle"):
            assert np.mean(np.abs(vz) < 1.0) > 0.8
            lo, hi = (30.0, 360.0) if seg.state == "turn" else (360.0, math.inf)
            assert lo <= seg.turn_deg < hi, (i, seg)
        if seg.state == "level":
            assert np.mean(np.abs(vz) < 1.0) > 0.8
    np.testing.assert_allclose(k.seg_t_s, k.t_s - k.seg_start_s[k.seg_index], atol=1e-9)


@pytest.mark.parametrize("vehicle_type", ["multicopter", "fixed_wing"])
def test_waypoints_flights_hold_every_state(vehicle_type):
    seen = set()
    for seed in range(4):
        _, k = _waypoint_flight(vehicle_type, seed, 600.0)
        states = {k.segments[i].state for i in np.unique(k.seg_index)}
        assert {"turn", "level"} <= states, (seed, states)
        _check_waypoint_labels(k)
        seen |= states
    assert seen == set(FLIGHT_STATES)


def test_waypoint_labels_follow_the_rules_on_a_known_path():
    dt = 0.02
    pieces = [  # (seconds, course rate deg/s, vz m/s)
        (20.0, 0.0, 0.0), (9.0, 10.0, 0.0), (20.0, 0.0, 0.0),     # a 90° turn
        (20.0, 20.0, 0.0), (20.0, 0.0, 0.0),                      # 400°: a circle
        (4.0, 5.0, 0.0), (20.0, 0.0, 0.0),                        # a 20° correction
        (0.5, 0.0, 2.0), (20.0, 0.0, 0.0),                        # a 0.5 s blip: merged
        (15.0, 0.0, 2.5), (10.0, 0.0, 0.0), (15.0, 0.0, -2.0),    # climb, level, descent
        (10.0, -12.0, 0.0), (10.0, 12.0, 0.0), (20.0, 0.0, 0.0),  # S-turn: two turns
    ]
    rate = np.concatenate([np.full(int(round(s / dt)), math.radians(r)) for s, r, _ in pieces])
    vz = np.concatenate([np.full(int(round(s / dt)), v) for s, _, v in pieces])
    course = np.concatenate([[0.0], np.cumsum(rate[:-1] * dt)])
    key = label_runs(course, vz, dt)
    names = [FLIGHT_STATES[int(k) % 10] for k in key[runs(key)[0]]]
    assert names == ["level", "turn", "level", "circle", "level", "climb", "level",
                     "descent", "turn", "turn", "level"]
    np.testing.assert_array_equal(label_states(course, vz, dt), key % 10)


def test_a_hover_holds_the_course_of_the_path():
    ve = np.concatenate([np.full(100, 5.0), np.zeros(100), np.full(100, -5.0)])
    vn = np.concatenate([np.zeros(100), np.full(100, 0.01), np.zeros(100)])
    course = path_course(ve, vn)
    assert np.allclose(course[:200], math.pi / 2)
    assert math.isclose(abs(course[-1] - course[0]), math.pi)


@given(st.lists(st.tuples(st.integers(0, 4), st.integers(1, 120)), min_size=1, max_size=40),
       st.integers(1, 60))
def test_merging_short_runs_leaves_none(pieces, min_len):
    labels = np.repeat(np.array([v for v, _ in pieces], np.int16),
                       [n for _, n in pieces])
    merged = merge_short_runs(labels, min_len)
    assert len(merged) == len(labels)
    assert set(merged.tolist()) <= set(labels.tolist())
    starts, ends = runs(merged)
    if len(starts) > 1:
        assert (ends - starts).min() >= min_len
    if (runs(labels)[1] - runs(labels)[0]).min() >= min_len:
        np.testing.assert_array_equal(merged, labels)       # nothing to merge, unchanged


def test_cli_writes_a_waypoints_tlog(tmp_path, capsys):
    path = tmp_path / "wp.tlog"
    code = sim_cli.run(_parse(["--vehicles", "2", "--duration", "30", "--tlog", str(path),
                               "--scenario", "waypoints", "--rate", "5"]))
    assert code == 0
    assert "messages" in capsys.readouterr().out
    truths = read_truth(str(path))
    assert len(truths) == 2 and all(len(t) == 150 for t in truths)


# ---------------------------------------------------------------------------- faults

def test_outage_silences_the_first_vehicle_only(tmp_path):
    path = tmp_path / "outage.tlog"
    write_tlog(str(path), SimSpec(vehicles=2, seed=1, duration_s=60.0, outage=(20.0, 10.0),
                                  start_unix_s=1.7e9, sensors=SensorSpec(dropouts=False),
                                  companion=True))
    times: dict[int, list[float]] = {1: [], 2: []}
    for sid, _c, _name, m in _messages(path):
        times[sid].append(m._timestamp - 1.7e9)
    t1, t2 = np.array(times[1]), np.array(times[2])
    assert not ((t1 >= 20.01) & (t1 < 30.0)).any()
    assert ((t1 > 15.0) & (t1 < 20.0)).any() and ((t1 > 30.1) & (t1 < 35.0)).any()
    assert ((t2 >= 20.0) & (t2 < 30.0)).sum() > 100


def test_zero_velocity_companion_no_fix_and_bad_fields(tmp_path):
    path = tmp_path / "faults.tlog"
    write_tlog(str(path), SimSpec(vehicles=1, seed=2, duration_s=60.0, zero_velocity=True,
                                  companion=True, gps_no_fix=(10.0, 5.0), bad_field_rate=0.05,
                                  start_unix_s=1.7e9, sensors=SensorSpec(dropouts=False)))
    msgs = _messages(path)
    companions = [m for _s, comp, name, m in msgs if comp == 68]
    assert len(companions) >= 55 and all(m.get_type() == "HEARTBEAT" for m in companions)
    assert companions[0].type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    gpi = [m for _s, comp, name, m in msgs if name == "GLOBAL_POSITION_INT"]
    assert all(m.vx in (0, 32000) and m.vy == m.vz == 0 for m in gpi)  # 32000: a bad field
    no_fix = [m for m in gpi if 10.0 <= m._timestamp - 1.7e9 - 0.004 and
              m._timestamp - 1.7e9 < 15.0 and m.lat == 0]
    assert len(no_fix) >= 45
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        raw = f.read()
    records = []
    pos = 0
    while pos < len(raw):
        (stamp,) = struct.unpack(">Q", raw[pos:pos + 8])
        length = 12 + raw[pos + 9] + (13 if raw[pos + 10] & 1 else 0)
        records.append((stamp * 1e-6, 1, raw[pos + 8:pos + 8 + length]))
        pos += 8 + length
    samples = list(samples_from_mavlink(records, counts))
    rejected = sum(counts.values())
    total = sum(1 for _s, comp, name, _m in msgs if comp == 1 and name != "HEARTBEAT")
    assert counts.get("no_fix", 0) >= 45
    assert counts.get("non_finite", 0) > 0 and counts.get("out_of_range", 0) > 0
    assert 0.02 * total < rejected - counts["no_fix"] < 0.08 * total
    assert samples


# ------------------------------------------------------------------------------- UDP

def _receiver(sock: socket.socket, got: list, stop: threading.Event, reply: bool):
    sock.settimeout(0.1)
    while not stop.is_set():
        try:
            data, addr = sock.recvfrom(65536)
        except socket.timeout:
            continue
        got.append(data)
        if reply and len(got) == 1:
            sock.sendto(b"\xfd\x00hello", addr)


@pytest.mark.parametrize("reply", [False, True], ids=["passive", "answering"])
def test_udp_send_delivers_every_message(reply):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    rx.bind(("127.0.0.1", 0))
    got: list[bytes] = []
    stop = threading.Event()
    thread = threading.Thread(target=_receiver, args=(rx, got, stop, reply))
    thread.start()
    try:
        stats = send_udp(SimSpec(vehicles=2, seed=1, duration_s=20.0), "127.0.0.1",
                         rx.getsockname()[1], speed=20.0)
    finally:
        stop.set()
        thread.join()
        rx.close()
    assert stats["messages_sent"] == len(got) > 1000
    assert stats["bytes_sent"] == sum(len(g) for g in got)
    assert 0.8 < stats["duration_s"] < 5.0
    if reply:
        assert stats["packets_received"] == 1 and stats["bytes_received"] == 7
    else:
        assert stats["packets_received"] == 0 and stats["bytes_received"] == 0
    sids = {g[5] for g in got}
    assert sids == {1, 2}


def test_udp_stop_event_ends_early():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    stop = threading.Event()
    timer = threading.Timer(0.5, stop.set)
    timer.start()
    try:
        stats = send_udp(SimSpec(vehicles=1, duration_s=60.0), "127.0.0.1",
                         rx.getsockname()[1], speed=1.0, stop=stop)
    finally:
        timer.cancel()
        rx.close()
    assert stats["duration_s"] < 3.0 and 0 < stats["messages_sent"] < 200


# --------------------------------------------------------------------- truth and CLI

def test_truth_csv_round_trip(tmp_path):
    path = tmp_path / "flight.tlog"
    written = write_tlog(str(path), SimSpec(vehicles=2, seed=3, duration_s=30.0))
    for read in (read_truth(str(path)), read_truth(str(path) + ".truth.csv")):
        assert [t.system_id for t in read] == [t.system_id for t in written]
        for a, b in zip(written, read):
            assert a.vehicle_type == b.vehicle_type
            np.testing.assert_allclose(a.t_unix_s, b.t_unix_s, atol=1e-6)
            np.testing.assert_allclose(a.lat_deg, b.lat_deg, atol=1e-9)
            np.testing.assert_allclose(a.e_m, b.e_m, atol=1e-4)
            np.testing.assert_array_equal(a.state, b.state)
            np.testing.assert_array_equal(a.seg_index, b.seg_index)
            np.testing.assert_array_equal(a.sent, b.sent)
    with pytest.raises(InputError):
        read_truth(str(tmp_path / "missing.tlog"))


def _parse(argv):
    parser = argparse.ArgumentParser()
    sim_cli.add_arguments(parser)
    return parser.parse_args(argv)


def test_cli_writes_a_tlog(tmp_path, capsys):
    path = tmp_path / "cli.tlog"
    code = sim_cli.run(_parse(["--vehicles", "2", "--duration", "20", "--tlog", str(path),
                               "--scenario", "level", "--no-noise", "--rate", "5",
                               "--companion", "--sysid-base", "10"]))
    assert code == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "messages" in out[0]
    assert {t.system_id for t in read_truth(str(path))} == {10, 11}


@pytest.mark.parametrize("argv", [
    ["--zone", "1,2"], ["--udp", "nohost"], ["--udp", "h:99999"], ["--types", "blimp"],
    ["--rate", "0"], ["--scenario", "loop"], ["--outage", "5"], ["--vehicles", "0"],
    ["--bad-field-rate", "2"], ["--scenario", "breach", "--duration", "30"],
    ["--sysid-base", "250", "--vehicles", "10"], ["--speed", "-1"], ["--damage-rate", "2"],
    ["--reboot", "-1"], ["--reboot", "500"], ["--link-delay", "-1"], ["--seed", "-3"],
], ids=lambda a: " ".join(a))
def test_cli_bad_values_raise_config_error(argv, tmp_path):
    extra = [] if "--udp" in argv or "--speed" in argv else ["--tlog", str(tmp_path / "x.tlog")]
    with pytest.raises(ConfigError) as info:
        sim_cli.run(_parse(argv + extra))
    assert "\n" not in str(info.value)


def test_framer_is_byte_identical_to_pymavlink():
    from pymavlink.dialects.v20 import common as mavlink2

    from monitor.sim.mavlink_out import Framer

    mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    cases = {
        "GLOBAL_POSITION_INT": [123456, 473977420, -85455940, 500000, 12000, 100, -200, 0, 0],
        "ATTITUDE": [5, 0.1, float("nan"), -3.0, 0.0, 0.0, 0.0],
        "GPS_RAW_INT": [10**9, 3, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 0, 0],
        "SCALED_IMU": [1, -2, 3, -1000, 5, 6, 7, 8, 9, 10, 2500],
        "SCALED_PRESSURE": [1, 950.5, 0.1, 2000, 0],
        "VFR_HUD": [12.5, 11.0, 359, 55, 530.2, -1.5],
        "HEARTBEAT": [2, 12, 157, 0x04040000, 4, 3],
        }
    for name, row in cases.items():
        mav.seq = 200
        expected = getattr(mav, name.lower() + "_encode")(*row).pack(mav)
        assert Framer(name).frame(list(row), 200, 7, 1) == expected, name


def test_reboot_restarts_the_boot_clock(tmp_path):
    path = tmp_path / "reboot.tlog"
    write_tlog(str(path), SimSpec(vehicles=2, seed=4, duration_s=60.0, reboot_s=30.0,
                                  start_unix_s=1.7e9, sensors=SensorSpec(dropouts=False)))
    boots = [(m._timestamp - 1.7e9, m.time_boot_ms) for sid, _c, name, m in _messages(path)
             if name == "GLOBAL_POSITION_INT" and sid == 1]
    before = [b for t, b in boots if t < 30.0]
    after = [(t, b) for t, b in boots if t >= 30.0]
    assert before[-1] > 30_000 and after[0][0] >= 35.9
    assert 5_500 <= after[0][1] <= 6_500 and all(b1 < b2 for (_, b1), (_, b2)
                                                  in zip(after, after[1:]))


def test_damaged_and_duplicated_frames():
    spec = SimSpec(vehicles=1, seed=3, duration_s=60.0, frame_damage_rate=0.05,
                   duplicate_rate=0.05, sensors=SensorSpec(dropouts=False))
    stream, truths = simulate(spec)
    records = list(stream)
    clean = list(simulate(SimSpec(vehicles=1, seed=3, duration_s=60.0,
                                  sensors=SensorSpec(dropouts=False)))[0])
    assert 1.03 * len(clean) < len(records) < 1.07 * len(clean)
    assert all(a[0] <= b[0] for a, b in zip(records, records[1:]))
    from pymavlink.dialects.v20 import common as mavlink2
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    good = 0
    for _t, _sid, data in records:
        good += sum(1 for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
    assert 0.9 * len(clean) < good < len(records)
    repeats = sum(1 for a, b in zip(records, records[1:]) if a[2] == b[2])
    assert 0.03 * len(clean) < repeats < 0.07 * len(clean)
    counts: dict[str, int] = {}
    samples = list(samples_from_mavlink(records, counts))
    assert len(samples) > 0.9 * len(truths[0])


def test_udp_per_vehicle_sockets_use_one_source_port_each():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    stats = send_udp(SimSpec(vehicles=3, seed=2, duration_s=3.0), "127.0.0.1",
                     rx.getsockname()[1], speed=0.0, per_vehicle_sockets=True)
    ports: dict[int, set[int]] = {}
    try:
        while True:
            data, addr = rx.recvfrom(65536)
            ports.setdefault(data[5], set()).add(addr[1])
    except socket.timeout:
        pass
    finally:
        rx.close()
    assert sorted(ports) == [1, 2, 3]
    assert all(len(p) == 1 for p in ports.values())
    assert len(set.union(*ports.values())) == 3 == len(stats["source_ports"])
