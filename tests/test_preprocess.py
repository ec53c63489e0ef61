"""Preprocessing (paper §II-B): the pure steps against hand-worked values, then the
streaming class on synthetic flights with known truth (glitches, gaps, manoeuvres, rates)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from monitor.errors import ConfigError, TelemetryRejected
from monitor.geo import LocalFrame
from monitor.messages import TelemetrySample
from monitor.preprocess import (
    StreamingPreprocessor, adaptive_coefficient, adaptive_smooth, choose_nodes,
    complementary_altitude, newton_divided_differences, newton_eval, predictive_smooth_step,
    pressure_altitude_m, reject_3sigma, sigma_bounds,
)
from monitor.track import COL, Track

FRAME = LocalFrame(47.0, 8.0, 500.0)
T0 = 1.7e9


# --- pure functions, values worked out by hand ------------------------------------------

def test_divided_differences_of_a_cubic():
    # y = t³ on 0..3: f[0]=0, f[0,1]=1, f[0,1,2]=(7−1)/2=3, f[0..3]=1.
    coef = newton_divided_differences([0, 1, 2, 3], [0, 1, 8, 27])
    assert coef == pytest.approx([0, 1, 3, 1])
    assert newton_eval([0, 1, 2, 3], coef, 1.5) == pytest.approx(3.375)


def test_newton_hand_table():
    # y = 1, 2, 0, 5: first 1, −2, 5; second −1.5, 3.5; third 5/3.
    t, y = [0, 1, 2, 3], [1, 2, 0, 5]
    coef = newton_divided_differences(t, y)
    assert coef == pytest.approx([1, 1, -1.5, 5 / 3])
    # p(0.5) = 1 + 0.5 + 0.375 + 0.625
    assert newton_eval(t, coef, 0.5) == pytest.approx(2.5)
    assert newton_eval(t, coef, np.array(t, float)) == pytest.approx(y)


def test_newton_vector_channels():
    t = [0.0, 0.1, 0.3, 0.6]
    y = np.stack([np.array(t) * 2 + 1, np.array(t) ** 2], axis=1)
    out = newton_eval(t, newton_divided_differences(t, y), np.array([0.2, 0.5]))
    assert out.shape == (2, 2)
    assert out[:, 0] == pytest.approx([1.4, 2.0])
    assert out[:, 1] == pytest.approx([0.04, 0.25])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.01, 2.0), min_size=1, max_size=3),
       st.lists(st.floats(-1e4, 1e4), min_size=16, max_size=16),
       st.floats(-0.5, 0.2))
def test_streaming_newton_is_the_numpy_table_exactly(gaps, base, offset):
    """The compiled per-update Newton of the streaming class gives the very same numbers as
    ``newton_eval(newton_divided_differences(...))``."""
    from monitor.preprocess import _newton_rows

    t = (100.0 + np.concatenate([[0.0], np.cumsum(gaps)]))[::-1].tolist()  # newest first
    y = np.array(base) * np.linspace(1.0, 1.3, len(t))[:, None] + np.arange(len(t))[:, None]
    y[-1, 9] = np.nan  # a blank value propagates the same way
    x = [t[0] + offset, t[0]]
    expected = newton_eval(t, newton_divided_differences(t, y), np.array(x))
    assert np.array_equal(_newton_rows(np.array(t), y, np.array(x)), expected, equal_nan=True)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=4, max_size=4),
       st.lists(st.floats(0.05, 2.0), min_size=3, max_size=3),
       st.floats(0, 1))
def test_newton_cubic_reproduces_any_cubic(c, gaps, where):
    t = np.concatenate([[0.0], np.cumsum(gaps)])
    f = np.polynomial.Polynomial(c)
    x = where * t[-1]
    value = newton_eval(t, newton_divided_differences(t, f(t)), x)
    assert value == pytest.approx(f(x), abs=1e-6 * (1 + abs(f(x))))


def test_sigma_bounds_and_rule():
    low, high = sigma_bounds([1, 2, 3, 4, 5])  # mean 3, σ = √2
    assert (low, high) == pytest.approx((3 - 3 * math.sqrt(2), 3 + 3 * math.sqrt(2)))
    assert sigma_bounds([0.0, 0.0, 0.0], floor=0.5) == pytest.approx((-0.5, 0.5))
    # 19 zeros and a 10: mean 0.5, σ = √4.75 = 2.179, upper bound 7.04 → 10 is out.
    values = [0.0] * 19 + [10.0]
    assert reject_3sigma(values).tolist() == [False] * 19 + [True]
    # Nine zeros and a 10: mean 1, σ = 3, upper bound exactly 10 → kept (open interval).
    assert not reject_3sigma([0.0] * 9 + [10.0]).any()
    rows = np.zeros((20, 2))
    rows[7, 1] = 10.0
    assert np.flatnonzero(reject_3sigma(rows)).tolist() == [7]


@pytest.mark.parametrize("deviation, expected", [(0.5, 0.1), (1.0, 0.1), (2.0, 0.55), (4.0, 0.775)],
                         ids=["steady", "at-threshold", "twice", "four-times"])
def test_adaptive_coefficient(deviation, expected):
    assert adaptive_coefficient(deviation, 1.0, 0.1, 1.0) == pytest.approx(expected)


def test_adaptive_smooth_formula_1():
    # Y0 = 0; Y1 = 0.5·0.4 + 0.5·0 = 0.2 (steady, m = 0.5);
    # Y2: |10 − 0.2| = 9.8 → m = 0.5 + 0.5·(1 − 1/9.8) = 0.94898 → Y2 = 9.5010
    y = adaptive_smooth([0.0, 0.4, 10.0], threshold=1.0, m_min=0.5)
    assert y[:2] == pytest.approx([0.0, 0.2])
    m = 0.5 + 0.5 * (1 - 1 / 9.8)
    assert y[2] == pytest.approx(m * 10 + (1 - m) * 0.2)


def test_predictive_step_has_no_lag_on_constant_velocity():
    y, m = predictive_smooth_step([0.0, 0.0], [10.0, 0.0], 0.1, [1.2, 0.0], 1.0, 0.2)
    assert m == pytest.approx(0.2)
    assert y == pytest.approx([1.04, 0.0])  # prediction 1.0 + 0.2·0.2
    # A constant-velocity ramp sampled exactly comes through unchanged.
    y = np.zeros(2)
    for k in range(1, 50):
        y, _ = predictive_smooth_step(y, [10.0, -3.0], 0.1, [k * 1.0, -k * 0.3], 1.0, 0.1)
    assert y == pytest.approx([49.0, -14.7])


def test_complementary_altitude_and_formula_2():
    assert complementary_altitude(100.0, 2.0, 105.0, 0.1) == pytest.approx(102.3)
    assert pressure_altitude_m(1013.25) == pytest.approx(0.0)
    # Standard atmosphere at 1000 m: 898.75 hPa → 44300·(1 − 0.887^(1/5.256)) ≈ 999.2 m.
    assert pressure_altitude_m(898.75) == pytest.approx(999.2, abs=0.5)


def test_choose_nodes_consecutive_and_across_a_gap():
    steady = [0.1 * k for k in range(10)]
    assert choose_nodes(steady, 9) == [9, 8, 7, 6]
    times = [0.1 * k for k in range(50)] + [7.0]
    # gap 4.9 → 7.0 (2.1 s): earlier nodes at least 2.1 s apart: 2.8, 0.7.
    assert choose_nodes(times, 50) == [50, 49, 28, 7]
    assert choose_nodes([0.0, 0.1], 1) == [1, 0]
    assert choose_nodes([0.0], 0) == [0]


# --- streaming class on synthetic flights ---------------------------------------------------

def flight(rate_hz=10.0, duration_s=60.0, noise_m=1.0, seed=0, turn_rate_dps=10.0,
           glitch=None, drop=None, velocity=True, zero_velocity=False, pressure=True,
           speed=15.0, jitter_s=0.0):
    """Samples of a straight-turn-climb flight and its truth (t, e, n, u)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    e = n = 0.0
    u = 100.0
    samples, truth = [], []
    for k in range(int(duration_s * rate_hz)):
        t = k * dt
        psi = math.radians(90.0 + turn_rate_dps * min(max(t - 20.0, 0.0), 9.0))
        vu = 2.0 if 35.0 < t < 45.0 else 0.0
        if k:
            e += speed * math.sin(psi) * dt
            n += speed * math.cos(psi) * dt
            u += vu * dt
        truth.append((T0 + t, e, n, u))
        if drop and drop[0] <= t < drop[0] + drop[1]:
            continue
        ge, gn, gu = (e + rng.normal(0, noise_m), n + rng.normal(0, noise_m),
                      u + rng.normal(0, 1.5 * noise_m))
        if glitch and glitch[0] <= t < glitch[0] + glitch[1]:
            ge += glitch[2]
        lat, lon, alt = FRAME.to_geodetic(ge, gn, gu)
        p = 1013.25 * (1 - 2.25577e-5 * (u + 500.0)) ** 5.25588 + rng.normal(0, 0.005 * (noise_m > 0))
        v = (0.0, 0.0, 0.0) if zero_velocity else (
            speed * math.cos(psi) + rng.normal(0, 0.1 * (noise_m > 0)),
            speed * math.sin(psi) + rng.normal(0, 0.1 * (noise_m > 0)), -vu)
        if not velocity:
            v = (math.nan, math.nan, math.nan)
        samples.append(TelemetrySample(
            1, T0 + t + (rng.uniform(0, jitter_s) if jitter_s else 0.0),
            float(lat), float(lon), float(alt), vn_m_s=v[0], ve_m_s=v[1], vd_m_s=v[2],
            roll_rad=0.1, pitch_rad=0.05, yaw_rad=float((psi + math.pi) % (2 * math.pi) - math.pi),
            press_hpa=p if pressure else math.nan, time_boot_s=t + 10.0))
    return samples, np.array(truth)


def run(samples, **options):
    pre = StreamingPreprocessor(**options)
    track = Track(5000)
    rejected = []
    for s in samples:
        try:
            pre.update(s, FRAME, track)
        except TelemetryRejected as e:
            rejected.append((s.t_s, e.reason))
    return pre, track, rejected


def errors(track, truth):
    d = track.data
    te = np.interp(d[:, 0], truth[:, 0], truth[:, 1])
    tn = np.interp(d[:, 0], truth[:, 0], truth[:, 2])
    tu = np.interp(d[:, 0], truth[:, 0], truth[:, 3])
    return np.hypot(d[:, 1] - te, d[:, 2] - tn), np.abs(d[:, 3] - tu)


@pytest.mark.parametrize("rate_hz, step", [(10.0, 0.1), (5.0, 0.2), (2.0, 0.5), (1.0, 1.0)],
                         ids=["10Hz", "5Hz", "2Hz", "1Hz"])
def test_grid_follows_the_link_rate(rate_hz, step):
    samples, truth = flight(rate_hz=rate_hz)
    pre, track, rejected = run(samples)
    assert pre.grid_step_s == pytest.approx(step)
    assert np.allclose(np.diff(track.t), step, atol=1e-5)
    assert not rejected
    horiz, vert = errors(track, truth)
    assert np.sqrt(np.mean(horiz ** 2)) < 1.0  # GPS σ = 1 m per axis
    assert np.sqrt(np.mean(vert ** 2)) < 1.0  # GPS σ = 1.5 m, fused with the baro


@pytest.mark.parametrize("rate_hz, duration_s", [(10.0, 0.2), (10.0, 1.0), (10.0, 2.0), (2.0, 1.5)],
                         ids=["0.2s", "1s", "2s", "2Hz-1.5s"])
def test_gps_glitch_rejected_for_its_whole_duration(rate_hz, duration_s):
    samples, truth = flight(rate_hz=rate_hz, glitch=(12.0, duration_s, 30.0))
    pre, track, rejected = run(samples)
    in_glitch = [s for s in samples if 12.0 <= s.t_s - T0 < 12.0 + duration_s - 1e-9]
    assert len(rejected) == len(in_glitch)
    assert {r for _, r in rejected} == {"gps_jump"}
    assert pre.counts["gps_jump"] == len(in_glitch)
    horiz, _ = errors(track, truth)
    assert horiz.max() < 4.0
    assert pre.counts["repaired"] >= len(in_glitch) - 1
    repaired_t = track.t[track.column("repaired") == 1.0] - T0
    assert repaired_t.min() >= 12.0 - 1e-3 and repaired_t.max() < 12.0 + duration_s + 1e-3


@pytest.mark.parametrize("velocity", [True, False], ids=["reported-velocity", "no-velocity"])
def test_hard_manoeuvre_is_kept(velocity):
    # 20 m/s at 30°/s: 10.5 m/s² lateral acceleration, no sample may be rejected.
    samples, truth = flight(turn_rate_dps=30.0, speed=20.0, velocity=velocity)
    pre, track, rejected = run(samples)
    assert not rejected
    horiz, _ = errors(track, truth)
    assert horiz.max() < 4.0


def test_glitch_rejected_without_velocity():
    samples, truth = flight(glitch=(12.0, 1.0, 30.0), velocity=False)
    pre, track, rejected = run(samples)
    assert len(rejected) == 10


def test_zero_velocity_fault_is_not_trusted():
    samples, truth = flight(zero_velocity=True, glitch=(30.0, 1.0, 30.0))
    pre, track, rejected = run(samples)
    assert len(rejected) == 10
    horiz, _ = errors(track, truth)
    assert np.sqrt(np.mean(horiz[50:] ** 2)) < 1.5
    assert np.all(track.column("ve_m_s") == 0.0)  # the column holds what was reported


def test_no_lag_at_speed():
    samples, truth = flight(noise_m=0.0, speed=25.0)
    pre, track, rejected = run(samples)
    horiz, vert = errors(track, truth)
    assert horiz.max() < 0.3 and vert.max() < 0.3


def test_long_gap_restarts_without_inventing_samples():
    samples, truth = flight(drop=(20.0, 4.0))
    pre, track, rejected = run(samples)
    assert pre.counts["gaps"] == 1 and pre.counts["restarts"] == 1
    assert track.t[0] - T0 == pytest.approx(24.0, abs=1e-6)  # the window restarted
    assert np.allclose(np.diff(track.t), 0.1, atol=1e-5)


def test_short_gap_is_repaired_by_newton():
    samples, truth = flight(drop=(20.0, 1.5))
    pre, track, rejected = run(samples)
    assert pre.counts.get("gaps", 0) == 0
    rep = track.column("repaired") == 1.0
    assert rep.sum() == 15
    horiz, _ = errors(track, truth)
    assert horiz[rep].max() < 4.0


def test_rows_are_newton_interpolation_without_smoothing():
    """With smoothing off (τ = 0) and no pressure, a repaired row equals the pure cubic."""
    samples, truth = flight(noise_m=0.0, pressure=False, drop=(10.0, 0.3))
    pre, track, _ = run(samples, smooth_tau_s=0.0)
    kept = [s for s in samples if s.t_s - T0 < 10.3 + 1e-9]
    times = [s.t_s for s in kept]
    enu = np.array([FRAME.to_enu(s.lat_deg, s.lon_deg, s.alt_m) for s in kept], dtype=float)
    nodes = choose_nodes(times, len(times) - 1)
    tn = np.array([times[i] for i in nodes])
    coef = newton_divided_differences(tn, enu[nodes])
    row = track.data[np.argmin(np.abs(track.t - (T0 + 10.1)))]
    assert row[COL["repaired"]] == 1.0
    assert row[1:4] == pytest.approx(newton_eval(tn, coef, row[0]), abs=1e-6)


def test_position_that_really_moved_is_reacquired():
    samples, truth = flight(glitch=(12.0, 100.0, 40.0))  # a lasting 40 m offset
    pre, track, rejected = run(samples)
    assert pre.counts["reacquired"] == 1
    assert 20 <= len(rejected) <= 26  # about reacquire_s = 2.5 s of samples
    assert track.data[-1, 1] == pytest.approx(truth[-1, 1] + 40.0, abs=3.0)


def test_out_of_order_sample_refused():
    samples, _ = flight(duration_s=2.0)
    pre = StreamingPreprocessor()
    track = Track()
    for s in samples[:10]:
        pre.update(s, FRAME, track)
    with pytest.raises(TelemetryRejected) as err:
        pre.update(samples[5], FRAME, track)
    assert err.value.reason == "out_of_order"


def test_vehicle_clock_removes_arrival_jitter():
    samples, truth = flight(jitter_s=0.08, speed=25.0)
    pre, track, rejected = run(samples)
    assert not rejected
    assert np.allclose(np.diff(track.t), 0.1, atol=1e-5)
    # Rows sit on the vehicle clock placed at the smallest latency seen (≈ 0 here).
    horiz, _ = errors(track, truth)
    _, track_rx, _ = run(samples, vehicle_clock=False)
    horiz_rx, _ = errors(track_rx, truth)
    assert np.sqrt(np.mean(horiz[100:] ** 2)) < 0.7 * np.sqrt(np.mean(horiz_rx[100:] ** 2))


def test_pressure_outlier_blanked_and_repaired():
    samples, truth = flight()
    bad = samples[150]
    samples[150] = replace(bad, press_hpa=bad.press_hpa - 5.0)
    pre, track, rejected = run(samples)
    assert not rejected and pre.counts["pressure_outlier"] == 1
    _, vert = errors(track, truth)
    assert vert.max() < 2.5


def test_a_pressure_held_over_an_outage_does_not_lift_the_altitude():
    """The first sample after an outage carries the last pressure from before it (its
    SCALED_PRESSURE comes after the position). The next is refused as a pressure outlier,
    the one after agrees with it, so the held one was the odd one: the fused altitude must
    not add the climb the held pressure missed (12 m here) on top of the GPS altitude."""
    samples, truth = flight(drop=(38.0, 6.0))  # climbing at 2 m/s through the outage
    after = next(i for i, s in enumerate(samples) if s.t_s - T0 >= 44.0)
    samples[after] = replace(samples[after], press_hpa=samples[after - 1].press_hpa)
    pre, track, _ = run(samples)
    assert pre.counts["gaps"] == 1 and pre.counts["pressure_outlier"] == 1
    _, vert = errors(track, truth)
    assert vert.max() < 2.5, vert.max()


def test_bad_options():
    with pytest.raises(ConfigError):
        StreamingPreprocessor(grid_step_s=0.0)
    with pytest.raises(ConfigError):
        StreamingPreprocessor(max_gap_s=0.05)


@pytest.mark.parametrize("zero_velocity", [False, True], ids=["velocity", "zeros"])
def test_overlapping_glitches_that_outlast_reacquire_are_undone(zero_velocity):
    # Two glitches back to back (20 m then 50 m, 3.3 s together): the filter re-acquires
    # onto the second after reacquire_s, then returns to the true track at once. A vehicle
    # that reports zeros too: the abandoned track is carried on by the tracker's velocity.
    samples, truth = flight(glitch=(12.0, 1.5, 20.0), zero_velocity=zero_velocity)
    out = []
    for s in samples:
        dt = s.t_s - T0
        if 13.3 <= dt < 15.3:
            e, n, u = FRAME.to_enu(s.lat_deg, s.lon_deg, s.alt_m)
            lat, lon, alt = FRAME.to_geodetic(e + 50.0 - (20.0 if dt < 13.5 else 0.0), n, u)
            s = replace(s, lat_deg=float(lat), lon_deg=float(lon))
        out.append(s)
    pre, track, rejected = run(out)
    assert pre.counts["reacquired"] == 2
    assert all(t - T0 < 15.3 + 1e-6 for t, _ in rejected)  # nothing good refused after it
    horiz, _ = errors(track, truth)
    assert np.all(horiz[track.t - T0 > 16.0] < 4.0)


def test_grid_starts_behind_a_slow_first_second():
    """A link whose first intervals are 0.1, 0.1 and 2.9 s starts its grid at the first sample
    only at the fourth: that sample fills the 3.1 s behind it with one row per grid step."""
    samples, _ = flight(rate_hz=10.0, duration_s=10.0, noise_m=0.0)
    picked = samples[:3] + samples[31:]
    pre, track, rejected = run(picked)
    t = track.data[:, 0]
    assert not rejected and pre.grid_step_s == pytest.approx(0.1)
    assert t[0] == pytest.approx(picked[0].t_s) and len(t) == len(samples)
    assert np.allclose(np.diff(t), 0.1)
