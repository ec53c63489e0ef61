"""The envelope: Givens geometry (formulas 18-24), formula (16), calibration, model files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from monitor import envelope as env_mod
from monitor.envelope import (CalibrationTable, Envelope, FleetFactor, circle_points, combine_axes,
                              conformal_quantile, fit_calibration_table, givens_matrix,
                              leverage_interval_radius, load_calibration,
                              regression_interval_radius, save_calibration, travel_normals)
from monitor.errors import ModelFileError
from monitor.messages import FLIGHT_STATES
from monitor.protocols import PredictedPath
from monitor.track import COLUMNS, Track

HORIZONS = np.arange(0.5, 10.01, 0.5)

finite = st.floats(-1e3, 1e3, allow_nan=False)
vectors = st.tuples(finite, finite, finite).filter(lambda v: math.hypot(*v) > 1e-3)


@given(vectors)
def test_givens_matrix_turns_the_normal_onto_z_and_is_a_rotation(normal):
    g = givens_matrix(np.array(normal))
    n = np.array(normal) / np.linalg.norm(normal)
    assert np.allclose(g @ n, [0.0, 0.0, 1.0], atol=1e-9)
    assert np.allclose(g @ g.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(g), 1.0)


@given(vectors, st.tuples(finite, finite, finite), st.floats(0.01, 500.0))
def test_circle_points_lie_orthogonal_to_the_normal_at_the_radius(normal, centre, radius):
    c = np.array(centre)
    n = np.array(normal) / np.linalg.norm(normal)
    pts = circle_points(c, np.array(normal), radius, n=16)
    assert pts.shape == (16, 3)
    assert np.allclose((pts - c) @ n, 0.0, atol=1e-6 * max(1.0, radius))
    assert np.allclose(np.linalg.norm(pts - c, axis=1), radius, rtol=1e-9)
    assert np.allclose(pts.mean(axis=0), c, atol=1e-6 * max(1.0, radius))


@pytest.mark.parametrize("normal", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, -1, 0), (-1, -1, 0)],
                         ids=["up", "down", "east", "south", "southwest"])
def test_givens_matrix_axis_directions(normal):
    assert np.allclose(givens_matrix(np.array(normal, float)) @ (np.array(normal) / np.linalg.norm(normal)),
                       [0, 0, 1])


def test_givens_matrix_of_a_zero_normal_is_the_identity():
    assert np.array_equal(givens_matrix(np.zeros(3)), np.eye(3))


def test_travel_normals_follow_the_path_and_survive_a_hover():
    p0 = np.zeros(3)
    centres = np.array([[1.0, 0, 0], [2.0, 0, 0], [2.0, 0, 0], [2.0, 1.0, 0]])
    n = travel_normals(p0, centres)
    assert np.allclose(n, [[1, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0]])
    hover = travel_normals(p0, np.zeros((3, 3)))
    assert np.allclose(hover, [[0, 0, 1]] * 3)  # horizontal circles


def test_regression_interval_radius_is_formula_16():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    s, n, xbar, sxx = 0.5, len(x), x.mean(), float(np.sum((x - x.mean()) ** 2))
    r = regression_interval_radius(s, n, 6.0, xbar, sxx)
    assert math.isclose(float(r), s * math.sqrt(1 + 1 / n + (6.0 - xbar) ** 2 / sxx))
    # The leverage form of a line fit gives the same interval.
    design = np.stack([np.ones_like(x), x], axis=1)
    assert np.isclose(leverage_interval_radius(s, design, np.array([1.0, 6.0]))[0], r)
    # Formula (17) combines the axes.
    assert math.isclose(float(combine_axes(np.array([3.0, 4.0, 12.0]))), 13.0)


def test_conformal_quantile_is_the_finite_sample_order_statistic():
    scores = np.arange(1, 20, dtype=float)  # 19 scores: ceil(20 * 0.95) = 19th
    assert conformal_quantile(scores, 0.95) == 19.0
    assert conformal_quantile(scores[:10], 0.95) == math.inf
    assert conformal_quantile(scores, 0.5) == 10.0


def _row(t: float, pos=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A track row at ``t`` and ENU position ``pos`` (the other columns unknown)."""
    row = np.full(len(COLUMNS), np.nan)
    row[0], row[1:4], row[-1] = t, pos, 0.0
    return row


def _track_at(t: float, pos, dt: float = 0.1, n: int = 30) -> Track:
    tr = Track(100)
    for i in range(n):
        tr.append(_row(t - (n - 1 - i) * dt, pos))
    return tr


def _table(value_by_state: dict[str, float], n_h: int = 3) -> CalibrationTable:
    rng = np.random.default_rng(0)
    scores, states, hidx, bidx = [], [], [], []
    for s, v in value_by_state.items():
        for h in range(n_h):
            x = rng.uniform(0, 2 * v, 2000)
            scores.append(x)
            states.append(np.full(len(x), FLIGHT_STATES.index(s)))
            hidx.append(np.full(len(x), h))
            bidx.append(np.zeros(len(x), int))
    q, c = fit_calibration_table(np.concatenate(scores), np.concatenate(states),
                                 np.concatenate(hidx), np.concatenate(bidx), n_h)
    return CalibrationTable(np.array([1.0, 3.0, 5.0])[:n_h], q, c)


def test_calibration_table_is_per_state_and_pools_where_data_is_missing():
    tab = _table({"level": 1.0, "circle": 5.0})
    hs = np.array([1.0, 3.0, 5.0])
    level = tab.lookup(0.95, 0, "level", hs)
    circle = tab.lookup(0.95, 0, "circle", hs)
    assert np.allclose(level, 1.9, atol=0.1) and np.allclose(circle, 9.5, atol=0.4)
    # climb has no data: the pooled row of the bucket, between the two.
    climb = tab.lookup(0.95, 0, "climb", hs)
    assert np.all(climb > level) and np.all(climb <= circle + 1e-9)
    # An empty rate bucket takes the pooled value of all buckets.
    assert np.allclose(tab.lookup(0.95, 3, "level", hs), tab.lookup(0.95, 0, "level", hs), rtol=0.2)
    assert np.all(tab.lookup(0.99, 0, "level", hs) >= level)


def test_saved_calibration_round_trips_and_scales_sigma(tmp_path):
    tab = _table({"level": 1.0, "turn": 3.0})
    path = tmp_path / "pred_envelope.npz"
    save_calibration(path, {"kf_cv": tab})
    loaded = load_calibration(path)["kf_cv"]
    assert np.array_equal(loaded.quantiles, tab.quantiles)
    env = Envelope.load("kf_cv", 0.95, str(path), online=False, gnss_sigma_m=0.0)
    assert env.calibrated
    track = _track_at(100.0, [0, 0, 0])
    path_ = PredictedPath(np.array([1.0, 3.0, 5.0]), np.zeros((3, 3)), np.array([1.0, 2.0, 4.0]))
    r = env.radii(path_, "turn", track)
    assert np.allclose(r, tab.lookup(0.95, 0, "turn", path_.horizons_s) * path_.sigma_m)
    # A predictor the file does not know: uncalibrated fallback sqrt(-ln(1 - p)).
    other = Envelope.load("bpnet", 0.95, str(path), online=False, gnss_sigma_m=0.0)
    assert not other.calibrated
    assert np.allclose(other.radii(path_, "turn", track), math.sqrt(-math.log(0.05)) * path_.sigma_m)


def test_no_radius_is_below_the_gnss_floor():
    env = Envelope("none", 0.95, online=False)
    track = _track_at(100.0, [0, 0, 0])
    path = PredictedPath(np.array([0.5, 5.0]), np.zeros((2, 3)), np.array([0.01, 10.0]))
    r = env.radii(path, "level", track)
    assert r[0] == pytest.approx(env_mod.GNSS_SIGMA_M * math.sqrt(-math.log(0.05)))
    assert r[0] == pytest.approx(3.98, abs=0.01)
    assert r[1] == pytest.approx(10.0 * math.sqrt(-math.log(0.05)))


def test_missing_shipped_table_falls_back_uncalibrated(monkeypatch, tmp_path):
    monkeypatch.setattr(env_mod, "DEFAULT_ENVELOPE_PATH", tmp_path / "absent.npz")
    env = Envelope.load("constant_velocity")
    assert not env.calibrated and env.source == ""


def _write_pair(tmp_path, header: dict, arrays: dict):
    npz = tmp_path / "cal.npz"
    np.savez(npz, **arrays)
    (tmp_path / "cal.json").write_text(json.dumps(header))
    return npz


def _good_header_and_arrays():
    tab = _table({"level": 1.0})
    header = {"format": env_mod.ENVELOPE_FORMAT, "version": env_mod.ENVELOPE_VERSION,
              "states": list(env_mod.TABLE_STATES), "probabilities": list(env_mod.TABLE_PROBABILITIES),
              "dt_bucket_edges_s": list(env_mod.DT_BUCKET_EDGES_S),
              "predictors": {"x": {"horizons": 3}}}
    arrays = {"x__horizons_s": tab.horizons_s, "x__quantiles": tab.quantiles, "x__counts": tab.counts}
    return header, arrays


def _refusal(case: str, tmp_path):
    header, arrays = _good_header_and_arrays()
    if case == "version":
        header["version"] = 99
    elif case == "format":
        header["format"] = "something else"
    elif case == "shape":
        arrays["x__quantiles"] = arrays["x__quantiles"][:, :, :2]
    elif case == "missing_array":
        del arrays["x__counts"]
    npz = _write_pair(tmp_path, header, arrays)
    if case == "truncated":
        data = npz.read_bytes()
        npz.write_bytes(data[: len(data) // 2])
    elif case == "missing_json":
        (tmp_path / "cal.json").unlink()
    elif case == "missing_npz":
        npz.unlink()
    elif case == "bad_json":
        (tmp_path / "cal.json").write_text("{not json")
    return npz


@pytest.mark.parametrize("case", ["version", "format", "shape", "missing_array", "truncated",
                                  "missing_json", "missing_npz", "bad_json"])
def test_bad_calibration_files_are_refused_in_one_line_naming_the_file(case, tmp_path):
    npz = _refusal(case, tmp_path)
    with pytest.raises(ModelFileError) as err:
        Envelope.load("x", 0.95, str(npz))
    msg = str(err.value)
    assert "\n" not in msg and "cal." in msg


def test_the_good_pair_loads(tmp_path):
    header, arrays = _good_header_and_arrays()
    npz = _write_pair(tmp_path, header, arrays)
    assert Envelope.load("x", 0.95, str(npz)).calibrated


def test_online_factor_reaches_the_probability_on_a_vehicle_the_table_does_not_fit():
    """The vehicle's own realised errors (ACI) bring coverage near p even when sigma is 3x too small."""
    rng = np.random.default_rng(3)
    env = Envelope("none", 0.95)
    track = Track(400)
    hs = np.array([1.0, 3.0, 5.0])
    hits = []
    for i in range(6000):
        track.append(_row(i * 0.1))
        errs = rng.normal(0.0, 3.0, size=(3, 2)) * hs[:, None] ** 0.5  # true error, sigma 3x larger
        centres = np.zeros((3, 3))
        centres[:, :2] = errs  # truth is the origin
        r = env.radii(PredictedPath(hs, centres, 1.0 * hs ** 0.5), "level", track)
        if i > 1500:
            hits.append(np.linalg.norm(centres, axis=1) <= r)
    cover = np.mean(hits, axis=0)
    assert np.all(cover > 0.92) and np.all(cover < 0.98), cover
    assert np.all(env.factors(track) > 1.5)


def test_each_pending_prediction_is_checked_once_per_horizon_when_its_time_comes():
    """After n updates at 0.1 s, more than the ring of pending predictions holds, the
    horizon of h s has been checked exactly once for every prediction h s old or older."""
    env = Envelope("none", 0.95)
    track = Track(400)
    hs = np.array([0.5, 1.0, 3.0, 7.5])
    n = 300
    for i in range(n):
        track.append(_row(i * 0.1))
        env.radii(PredictedPath(hs, np.zeros((4, 3)), np.ones(4)), "level", track)
    st = env._states[track]
    due = sum(max(0, n - round(h / 0.1)) for h in hs)  # the newest update checks before it issues
    assert st.checked == due and st.misses == 0


def test_a_track_reset_forgets_pending_predictions_but_keeps_the_factor():
    env = Envelope("none", 0.9)
    track = _track_at(100.0, [0, 0, 0])
    hs = np.array([1.0])
    for i in range(50):
        track.append(_row(100.0 + 0.1 * (i + 1)))
        env.radii(PredictedPath(hs, np.array([[10.0, 0, 0]]), np.array([1.0])), "level", track)
    f = env.factors(track)[0]
    assert f > 1.0  # every prediction missed
    track.reset()
    track.append(_row(50.0))  # a restart earlier in time (a new replay)
    env.radii(PredictedPath(hs, np.array([[0.0, 0, 0]]), np.array([1.0])), "level", track)
    assert env.factors(track)[0] == pytest.approx(f)


def test_the_fleet_factor_hands_what_earlier_vehicles_learnt_to_a_new_one_in_the_same_band():
    """Predictions made with low confidence are 3x too narrow, confident ones fit: the fleet
    widens the low band (within its bounds) and leaves the confident one at the table, so a
    vehicle just discovered starts with the widening its predecessors learnt."""
    rng = np.random.default_rng(5)
    fleet = FleetFactor()
    env = Envelope("none", 0.95, fleet=fleet)
    hs = np.array([1.0, 3.0])
    for _vehicle in range(4):
        track = Track(400)
        for i in range(3000):
            track.append(_row(i * 0.1))
            confident = i % 2 == 0
            centres = np.zeros((2, 3))
            centres[:, :2] = rng.normal(0.0, 1.0 if confident else 3.0, size=(2, 2))  # truth: the origin
            env.radii(PredictedPath(hs, centres, np.full(2, 3.0)), "level", track, 0.995 if confident else 0.3)
    f = fleet.factors()
    assert np.all(f[fleet.band(0.3)] > 1.1) and np.all((f >= 1.0) & (f <= 2.0)), f
    assert np.all(f[fleet.band(0.995)] == 1.0), f
    new = Track(400)
    new.append(_row(0.0))
    path = PredictedPath(hs, np.zeros((2, 3)), np.full(2, 3.0))
    low, high = env.radii(path, "level", new, 0.3), env.radii(path, "level", new, 0.995)
    assert np.allclose(low / high, f[fleet.band(0.3)]), (low, high)
    alone = Envelope("none", 0.95)
    assert np.allclose(alone.radii(path, "level", new, 0.3), high)  # no fleet: no widening


def test_one_vehicle_far_off_widens_its_own_envelope_not_the_fleets():
    """A vehicle whose errors are 4x its spread learns that in its own factor within seconds, so
    the few misses the fleet sees from it barely move the factor the others are given."""
    rng = np.random.default_rng(6)
    fleet = FleetFactor()
    env = Envelope("none", 0.95, fleet=fleet)
    hs = np.array([1.0, 3.0])
    tracks = [Track(400) for _ in range(4)]
    for i in range(3000):
        for k, track in enumerate(tracks):
            track.append(_row(i * 0.1))
            centres = np.zeros((2, 3))
            centres[:, :2] = rng.normal(0.0, 4.0 if k == 0 else 1.0, size=(2, 2))  # truth: the origin
            env.radii(PredictedPath(hs, centres, np.full(2, 1.0)), "level", track, 0.3)
    assert np.all(env.factors(tracks[0]) > 2.0), env.factors(tracks[0])  # 2.45 covers it
    assert np.all(fleet.factors()[fleet.band(0.3)] < 1.05), fleet.factors()


@pytest.mark.parametrize("unbiased", [False, True], ids=["gnss", "motion_capture"])
def test_only_unbiased_positions_let_the_online_factor_narrow_the_radius(unbiased):
    """Sigma 3x too large: with GNSS positions (a bias they cannot show) the factor stays at 1
    and the envelope over-covers; motion-capture positions let it narrow towards p."""
    from monitor.envelope import UNBIASED_F_BOUNDS

    rng = np.random.default_rng(4)
    env = Envelope("none", 0.95, **({"gnss_sigma_m": 0.0, "f_bounds": UNBIASED_F_BOUNDS} if unbiased else {}))
    track = Track(400)
    hs = np.array([1.0, 3.0])
    hits = []
    for i in range(6000):
        track.append(_row(i * 0.1))
        centres = np.zeros((2, 3))
        centres[:, :2] = rng.normal(0.0, 1.0, size=(2, 2))  # truth is the origin
        r = env.radii(PredictedPath(hs, centres, np.full(2, 3.0)), "level", track)
        if i > 3000:
            hits.append(np.linalg.norm(centres, axis=1) <= r)
    cover = np.mean(hits, axis=0)
    if unbiased:
        assert np.all(env.factors(track) < 0.7) and np.all(cover < 0.975), cover
    else:
        assert np.all(env.factors(track) == 1.0) and np.all(cover > 0.995), cover


def _stop_and_go(speed: float, accel: float, hover_s: float, dt: float = 0.1):
    """East positions of a vehicle cruising at ``speed``, braking at ``accel`` to a hover of
    ``hover_s`` and leaving the same way: (times, east, index of the hover's last row)."""
    v, e, ts, es = speed, 0.0, [], []
    t, phase, hovered = 0.0, "cruise", 0.0
    while t < 60.0:
        ts.append(t)
        es.append(e)
        if phase == "cruise" and t >= 20.0:
            phase = "brake"
        if phase == "brake":
            v = max(v - accel * dt, 0.0)
            phase = "hover" if v == 0.0 else phase
        elif phase == "hover":
            hovered += dt
            phase = "leave" if hovered >= hover_s else phase
            last_hover = len(ts) - 1
        elif phase == "leave":
            v = min(v + accel * dt, speed)
        e += v * dt
        t += dt
    return np.array(ts), np.array(es), last_hover


def test_a_hovering_vehicle_is_allowed_to_leave_at_the_speed_and_acceleration_it_flew_with():
    """A multicopter stopped at a waypoint sets off when its mission says: its radii reach
    where it is by each horizon after leaving at once, and a vehicle that never moved, or
    is on its way, gets no such allowance."""
    t, e, i = _stop_and_go(speed=8.0, accel=2.5, hover_s=4.0)
    hs = np.array([1.0, 3.0, 5.0, 10.0])
    zeros = np.zeros_like(t)
    reach = env_mod.departure_reach_m(t[:i + 1], e[:i + 1], zeros[:i + 1], hs)
    gone = np.interp(t[i] + hs, t, e) - e[i]  # where it is after leaving at once
    assert reach is not None and np.all(reach >= gone - 0.5) and np.all(reach < gone + 6.0), (reach, gone)
    assert reach[-1] < 8.0 * 10.0  # it speeds up first
    on_its_way = np.searchsorted(t, 19.0)
    assert env_mod.departure_reach_m(t[:on_its_way], e[:on_its_way], zeros[:on_its_way], hs) is None
    assert env_mod.departure_reach_m(t, zeros, zeros, hs) is None  # never moved: parked
    long = _stop_and_go(speed=8.0, accel=2.5, hover_s=40.0)
    j = np.searchsorted(long[0], 60.0 - 0.05)  # 30 s and more into the hover
    assert env_mod.departure_reach_m(long[0][:j], long[1][:j], zeros[:j], hs) is None

    env = Envelope("none", 0.95)
    track = Track(600)
    for k in range(i + 1):
        track.append(_row(t[k], (e[k], 0.0, 0.0)))
    path = PredictedPath(hs, np.tile([e[i], 0.0, 0.0], (len(hs), 1)), np.full(len(hs), 0.5))
    r = env.radii(path, "level", track)
    assert np.all(r >= reach - 1e-9) and np.all(r >= gone - 0.5)
    assert not np.all(Envelope("none", 0.95, departures=False).radii(path, "level", track) >= gone - 0.5)
