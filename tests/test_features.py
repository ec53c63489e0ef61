"""Trajectory features (paper §III-A, Table II): the formulas by hand, the invariances the
classifier relies on, and the incremental extractor against the batch definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monitor.features import (
    EXTRA_FEATURES, FEATURE_NAMES, PAPER_FEATURES, SIGNALS, FeatureExtractor, TurnEpisode,
    baseline_steps, curvature_three_points, features_of_track, integrate_gyro, position_signals,
    row_signal, window_stats,
)
from monitor.track import COL, COLUMNS, Track


def synthetic_rows(step_s=0.1, duration_s=40.0, speed=12.0, heading0_deg=0.0, turn_dps=0.0,
                   turn_start_s=10.0, turn_s=9.0, vz=0.0, origin=(0.0, 0.0, 50.0), mirror=False,
                   noise_m=0.0, seed=0):
    """Noise-free (or noisy) track rows of a level/turning/climbing flight."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / step_s)) + 1
    rows = np.zeros((n, len(COLUMNS)))
    e, nn, u = origin
    sign = -1.0 if mirror else 1.0
    for k in range(n):
        t = k * step_s
        psi = math.radians(heading0_deg + sign * turn_dps * min(max(t - turn_start_s, 0.0), turn_s))
        if k:
            e += speed * math.sin(psi) * step_s
            nn += speed * math.cos(psi) * step_s
            u += vz * step_s
        turning = turn_start_s <= t < turn_start_s + turn_s and turn_dps
        roll = sign * math.atan(speed * math.radians(turn_dps) / 9.80665) if turning else 0.0
        rows[k, COL["t_s"]] = 1.7e9 + t
        rows[k, 1:4] = (e + rng.normal(0, noise_m), nn + rng.normal(0, noise_m), u)
        rows[k, 4:7] = (speed * math.sin(psi), speed * math.cos(psi), vz)
        rows[k, COL["roll_rad"]] = roll
        rows[k, COL["pitch_rad"]] = 0.03
        rows[k, COL["yaw_rad"]] = (psi + math.pi) % (2 * math.pi) - math.pi
        rows[k, COL["press_hpa"]] = 1000.0
        rows[k, 11:17] = 0.0
    return rows


def test_feature_list():
    assert len(SIGNALS) == 15
    assert len(PAPER_FEATURES) == 75
    assert FEATURE_NAMES[:5] == ("x_along_m_mean", "x_along_m_var", "x_along_m_max",
                                 "x_along_m_min", "x_along_m_ptp")
    assert FEATURE_NAMES[75:] == EXTRA_FEATURES == ("turned_deg",)


def test_curvature_formula_6_by_hand():
    # Circle of radius 10: shoelace term 200, sides 10√2, 10√2, 20 → 2·200/4000 = 0.1.
    assert curvature_three_points((10, 0), (0, 10), (-10, 0)) == pytest.approx(0.1)
    assert curvature_three_points((-10, 0), (0, 10), (10, 0)) == pytest.approx(-0.1)
    assert curvature_three_points((0, 0), (1, 1), (2, 2)) == pytest.approx(0.0)
    assert curvature_three_points((0, 0), (0, 0), (0, 0)) == 0.0


def test_gyro_integration_formula_4():
    theta = integrate_gyro([0.0, 0.1, 0.0], np.tile([0.1, 0.0, -0.2], (10, 1)), 0.1)
    assert theta[-1] == pytest.approx([0.1, 0.1, -0.2])
    assert theta[0] == pytest.approx([0.01, 0.1, -0.02])


def test_window_stats_by_hand():
    sig = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    assert window_stats(sig) == pytest.approx([2, 2 / 3, 3, 1, 2, 20, 200 / 3, 30, 10, 20])


def test_compiled_window_statistics_are_the_batch_ones():
    """``FeatureExtractor``'s compiled statistics are ``window_stats`` of
    ``position_signals`` beside the row signals (to rounding), a NaN signal included."""
    from monitor.features import _window_features

    rng = np.random.default_rng(3)
    for w, scale in ((41, 30.0), (9, 0.2), (2, 5.0)):
        pos = np.cumsum(rng.normal(0, scale, (w, 3)), axis=0)
        rows = rng.normal(0, 3.0, (w, 12))
        rows[w // 2, 4] = np.nan
        block = np.concatenate([np.arange(w)[:, None] * 0.1, pos, rows], axis=1)
        out = np.empty(76)
        _window_features(block, out)
        full = np.concatenate([position_signals(pos, pos[-1] - pos[-2]), rows], axis=1)
        np.testing.assert_allclose(out[:75], window_stats(full), rtol=1e-12, atol=1e-12)


def test_row_signals_by_hand():
    # Three rows 1 s apart: east 0 → 10 → 20 m, up 0 → 1 → 3 m.
    rows = np.zeros((3, len(COLUMNS)))
    rows[:, 1] = [0.0, 10.0, 20.0]
    rows[:, 3] = [0.0, 1.0, 3.0]
    rows[:, COL["yaw_rad"]] = [0.0, 0.1, 0.2]
    sig = dict(zip(SIGNALS[3:], row_signal(rows[2], rows[1], rows[0], 1.0, 1)))
    assert sig["v_h_m_s"] == pytest.approx(10.0)          # (20 − 10)/1
    assert sig["v_z_m_s"] == pytest.approx(2.0)           # (3 − 1)/1
    assert sig["a_z_m_s2"] == pytest.approx(1.0)          # (3 − 2·1 + 0)/1²
    assert sig["a_along_m_s2"] == pytest.approx(0.0)
    assert sig["course_rate_deg_s"] == pytest.approx(0.0)
    assert sig["yaw_rate_deg_s"] == pytest.approx(math.degrees(0.1))
    assert sig["speed_m_s"] == pytest.approx(math.hypot(10.0, 2.0))
    assert sig["curvature_1_m"] == pytest.approx(0.0)


def test_position_signals_follow_the_chord():
    pos = np.array([[5.0, 5.0, 100.0], [5.0, 15.0, 101.0], [6.0, 25.0, 102.0], [5.0, 35.0, 103.0]])
    sig = position_signals(pos)
    assert sig[:, 0] == pytest.approx([0.0, 10.0, 20.0, 30.0], abs=0.05)
    assert sig[2, 1] == pytest.approx(1.0, abs=0.05)
    assert sig[:, 2] == pytest.approx([0.0, 1.0, 2.0, 3.0])


def test_baseline_is_one_second():
    assert [baseline_steps(s) for s in (0.1, 0.2, 0.5, 1.0)] == [10, 5, 2, 1]


def last_features(rows):
    return features_of_track(rows)[-1]


@pytest.mark.parametrize("heading0, origin", [(0.0, (0, 0, 50)), (137.0, (5000.0, -3000.0, 50.0)),
                                              (-75.0, (-20.0, 800.0, 50.0))],
                         ids=["north-at-home", "southeast-far", "west"])
def test_features_do_not_depend_on_place_or_heading(heading0, origin):
    ref = last_features(synthetic_rows(turn_dps=12.0, duration_s=16.0))
    other = last_features(synthetic_rows(turn_dps=12.0, duration_s=16.0, heading0_deg=heading0,
                                         origin=origin))
    assert other == pytest.approx(ref, rel=1e-6, abs=1e-6)


def test_features_do_not_depend_on_turn_direction():
    left = last_features(synthetic_rows(turn_dps=12.0, duration_s=16.0))
    right = last_features(synthetic_rows(turn_dps=12.0, duration_s=16.0, mirror=True))
    assert right == pytest.approx(left, rel=1e-6, abs=1e-6)


def test_features_similar_across_rates():
    f10 = dict(zip(FEATURE_NAMES, last_features(synthetic_rows(step_s=0.1, turn_dps=10.0, duration_s=16.0))))
    f2 = dict(zip(FEATURE_NAMES, last_features(synthetic_rows(step_s=0.5, turn_dps=10.0, duration_s=16.0))))
    for name in ("v_h_m_s_mean", "course_rate_deg_s_mean", "a_lat_m_s2_mean", "turned_deg",
                 "curvature_1_m_mean", "roll_abs_deg_mean"):
        assert f2[name] == pytest.approx(f10[name], rel=0.08), name


def test_level_turn_climb_signals():
    level = dict(zip(FEATURE_NAMES, last_features(synthetic_rows(duration_s=12.0))))
    turn = dict(zip(FEATURE_NAMES, last_features(synthetic_rows(turn_dps=15.0, duration_s=16.0))))
    climb = dict(zip(FEATURE_NAMES, last_features(synthetic_rows(vz=2.0, duration_s=12.0))))
    assert level["course_rate_deg_s_mean"] == pytest.approx(0.0, abs=1e-6)
    assert turn["course_rate_deg_s_mean"] == pytest.approx(15.0, rel=0.05)
    assert turn["curvature_1_m_mean"] == pytest.approx(math.radians(15.0) / 12.0, rel=0.05)
    assert turn["a_lat_m_s2_mean"] == pytest.approx(12.0 * math.radians(15.0), rel=0.05)
    assert climb["v_z_m_s_mean"] == pytest.approx(2.0)
    assert level["v_z_m_s_mean"] == pytest.approx(0.0, abs=1e-9)


def test_incremental_equals_batch_definition():
    rows = synthetic_rows(turn_dps=8.0, duration_s=20.0, vz=1.0, noise_m=0.3)
    track = Track(1000)
    fx = FeatureExtractor()
    for row in rows:
        track.append(row)
        got = fx.update(track)
    # The batch definition: signals of the rows of the last 4 s, then the statistics.
    lag = baseline_steps(0.1)
    idx = [k for k in range(2 * lag, len(rows)) if rows[k, 0] >= rows[-1, 0] - 4.0 + 1e-6]
    sig = np.array([row_signal(rows[k], rows[k - lag], rows[k - 2 * lag], 0.1, lag) for k in idx])
    pos = rows[idx, 1:4]
    full = np.concatenate([position_signals(pos, pos[-1] - pos[-2]), sig], axis=1)
    assert got[:75] == pytest.approx(window_stats(full), rel=1e-9, abs=1e-9)
    assert got[75] == pytest.approx(fx.turned_deg)


def test_window_restarts_with_the_track():
    rows = synthetic_rows(duration_s=12.0)
    track = Track(1000)
    fx = FeatureExtractor()
    for row in rows:
        track.append(row)
        fx.update(track)
    track.reset()
    later = synthetic_rows(duration_s=4.0)
    later[:, 0] += 60.0
    outs = []
    for row in later:
        track.append(row)
        outs.append(fx.update(track))
    first = next(i for i, v in enumerate(outs) if v is not None)
    assert first * 0.1 == pytest.approx(2.0 + 2 * 1.0, abs=0.15)  # 2 s baseline + 2 s of window


def test_missing_attitude_uses_gyro_integration():
    rows = synthetic_rows(duration_s=10.0)
    rows[:, COL["roll_rad"]:COL["yaw_rad"] + 1] = np.nan
    rows[:, COL["gyro_x_rad_s"]] = 0.05
    rows[:, COL["gyro_z_rad_s"]] = 0.1
    out = dict(zip(FEATURE_NAMES, features_of_track(rows)[-1]))
    assert all(np.isfinite(v) for v in out.values())
    # Formula (4) with the leak: θ(n) = (θ(n−1) + ω·T)·(1 − T/τ), τ = 10 s, over the 100
    # steps after the first of the 101 rows.
    roll = 0.0
    for _ in range(len(rows) - 1):
        roll = (roll + 0.05 * 0.1) * (1 - 0.1 / 10.0)
    assert out["roll_abs_deg_max"] == pytest.approx(math.degrees(roll), rel=1e-6)
    # The yaw is integrated without a leak: its rate is the gyro's 0.1 rad/s.
    assert out["yaw_rate_deg_s_mean"] == pytest.approx(math.degrees(0.1), rel=1e-6)


@pytest.mark.parametrize("rate_dps, seconds, expected", [(10.0, 27.0, 270.0), (20.0, 9.0, 180.0),
                                                         (3.0, 120.0, 360.0)],
                         ids=["270deg", "180deg", "slow-orbit"])
def test_turn_episode_counts_the_net_change(rate_dps, seconds, expected):
    ep = TurnEpisode()
    rng = np.random.default_rng(1)
    t = 0.0
    chi = 0.0
    for k in range(int(seconds / 0.1) + 45):  # 2 s straight, the turn, 2.5 s straight
        t = k * 0.1
        if t > 2.0 and t <= 2.0 + seconds:
            chi += math.radians(rate_dps) * 0.1
        noisy = chi + rng.normal(0, 0.01)
        ep.update(t, 8.0 * math.sin(noisy), 8.0 * math.cos(noisy))
    assert ep.turned_deg == pytest.approx(min(expected, 400.0), abs=8.0)
    # Straight again: the episode ends within a few seconds.
    for k in range(60):
        t += 0.1
        ep.update(t, 8.0 * math.sin(chi), 8.0 * math.cos(chi))
    assert ep.turned_deg == 0.0


def test_turn_episode_ignores_straight_noise():
    ep = TurnEpisode()
    rng = np.random.default_rng(2)
    values = []
    for k in range(600):
        chi = rng.normal(0, math.radians(1.0))
        values.append(ep.update(k * 0.1, 10 * math.sin(chi), 10 * math.cos(chi)))
    assert max(values) < 15.0
