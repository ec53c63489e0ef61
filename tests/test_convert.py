import math

import pytest
from hypothesis import given, strategies as st

from monitor.convert import LOCAL_ORIGIN, TelemetryFuser
from monitor.errors import TelemetryRejected

GPI = dict(time_boot_ms=1500, lat=473977420, lon=85455940, alt=500000, relative_alt=12000,
           vx=250, vy=-100, vz=-50, hdg=9000)


def test_global_position_fused_with_latest_attitude_and_pressure():
    f = TelemetryFuser(7)
    assert f.update("ATTITUDE", dict(time_boot_ms=1400, roll=0.1, pitch=-0.05, yaw=1.2,
                                     rollspeed=0, pitchspeed=0, yawspeed=0), 10.0) is None
    assert f.update("SCALED_PRESSURE", dict(time_boot_ms=1400, press_abs=955.5, press_diff=0,
                                            temperature=2000), 10.0) is None
    s = f.update("GLOBAL_POSITION_INT", GPI, 10.1)
    assert s.vehicle_id == 7 and s.t_s == 10.1
    assert s.lat_deg == pytest.approx(47.397742) and s.lon_deg == pytest.approx(8.545594)
    assert s.alt_m == pytest.approx(500.0)
    assert (s.vn_m_s, s.ve_m_s, s.vd_m_s) == pytest.approx((2.5, -1.0, -0.5))
    assert s.roll_rad == pytest.approx(0.1) and s.press_hpa == pytest.approx(955.5)
    assert s.time_boot_s == pytest.approx(1.5)
    assert math.isnan(s.gyro_x_rad_s)


@pytest.mark.parametrize("name,fields,reason", [
    ("GLOBAL_POSITION_INT", {**GPI, "lat": 0, "lon": 0}, "no_fix"),
    ("GLOBAL_POSITION_INT", {**GPI, "lat": 950000000}, "out_of_range"),
    ("GLOBAL_POSITION_INT", {**GPI, "alt": 90_000_000}, "out_of_range"),
    ("GLOBAL_POSITION_INT", {k: v for k, v in GPI.items() if k != "lat"}, "missing_field"),
    ("ATTITUDE", dict(roll=float("nan"), pitch=0.0, yaw=0.0), "non_finite"),
    ("ATTITUDE", dict(roll=0.0, pitch=float("inf"), yaw=0.0), "non_finite"),
    ("SCALED_PRESSURE", dict(press_abs=5000.0), "out_of_range"),
    ("SCALED_PRESSURE", dict(press_abs="x"), "bad_field"),
], ids=["no-fix", "lat-95", "alt-90km", "no-lat", "nan-roll", "inf-pitch",
        "pressure-5000", "pressure-text"])
def test_rejections_name_their_reason(name, fields, reason):
    with pytest.raises(TelemetryRejected) as e:
        TelemetryFuser(1).update(name, fields, 0.0)
    assert e.value.reason == reason


def test_raw_gps_stands_in_only_without_global_position():
    f = TelemetryFuser(1)
    raw = dict(time_usec=2_000_000, fix_type=3, lat=473977420, lon=85455940, alt=500000,
               eph=100, epv=100, vel=500, cog=9000, satellites_visible=10)
    assert f.update("GPS_RAW_INT", raw, 5.0).ve_m_s == pytest.approx(5.0)
    f.update("GLOBAL_POSITION_INT", GPI, 6.0)
    assert f.update("GPS_RAW_INT", raw, 6.5) is None
    with pytest.raises(TelemetryRejected):
        TelemetryFuser(1).update("GPS_RAW_INT", {**raw, "fix_type": 1}, 0.0)


LPN = dict(time_boot_ms=2000, x=10.0, y=-5.0, z=-3.0, vx=1.0, vy=0.5, vz=-0.2)
ORIGIN = dict(latitude=-353632610, longitude=1491652300, altitude=584000)


def test_local_position_about_its_origin_when_no_global_position():
    f = TelemetryFuser(3)
    s = f.update("LOCAL_POSITION_NED", LPN, 1.0)  # no origin yet: the default one
    assert s.lat_deg == pytest.approx(LOCAL_ORIGIN[0] + 10.0 / 111_200, abs=1e-5)
    assert s.alt_m == pytest.approx(LOCAL_ORIGIN[2] + 3.0)
    assert f.update("GPS_GLOBAL_ORIGIN", ORIGIN, 1.05) is None
    s = f.update("LOCAL_POSITION_NED", LPN, 1.1)
    assert s.lat_deg == pytest.approx(-35.363261 + 10.0 / 110_900, abs=1e-5)
    assert s.lon_deg == pytest.approx(149.16523 - 5.0 / 90_800, abs=1e-5)
    assert s.alt_m == pytest.approx(587.0)
    assert (s.vn_m_s, s.ve_m_s, s.vd_m_s) == (1.0, 0.5, -0.2) and s.time_boot_s == 2.0
    assert f.counts == {"local_position": 2}
    f.update("GLOBAL_POSITION_INT", GPI, 2.0)  # a global position wins while it comes
    assert f.update("LOCAL_POSITION_NED", LPN, 2.1) is None
    assert f.update("LOCAL_POSITION_NED", LPN, 5.5) is not None  # and it stopped 3.5 s ago


def test_lost_fix_falls_back_to_local_only_about_a_known_origin():
    f = TelemetryFuser(3)
    f.update("GLOBAL_POSITION_INT", GPI, 1.0)
    with pytest.raises(TelemetryRejected) as e:
        f.update("LOCAL_POSITION_NED", LPN, 5.0)
    assert e.value.reason == "local_without_origin"
    for bad, reason in [({**LPN, "x": 2e6}, "out_of_range"), ({**LPN, "z": float("nan")}, "non_finite")]:
        with pytest.raises(TelemetryRejected) as e:
            TelemetryFuser(4).update("LOCAL_POSITION_NED", bad, 1.0)
        assert e.value.reason == reason
    with pytest.raises(TelemetryRejected):
        TelemetryFuser(4).update("GPS_GLOBAL_ORIGIN", {**ORIGIN, "latitude": 10**10}, 1.0)
    # A receiver waiting for its first fix (outdoors, on the ground): no place without the origin.
    waiting = TelemetryFuser(5)
    with pytest.raises(TelemetryRejected):
        waiting.update("GPS_RAW_INT", dict(fix_type=1, lat=0, lon=0, alt=0), 1.0)
    assert not waiting.local_position_usable()
    with pytest.raises(TelemetryRejected) as e:
        waiting.update("LOCAL_POSITION_NED", LPN, 4.5)
    assert e.value.reason == "local_without_origin"
    waiting.update("GPS_GLOBAL_ORIGIN", ORIGIN, 5.0)
    assert waiting.update("LOCAL_POSITION_NED", LPN, 5.1).lat_deg == pytest.approx(-35.3632, abs=1e-3)


@given(st.dictionaries(st.sampled_from(list(GPI) + ["roll", "pitch", "yaw", "press_abs", "x", "y", "z",
                                                   "latitude", "longitude", "altitude"]),
                       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(),
                                 st.text(max_size=3), st.none()), max_size=12),
       st.sampled_from(["GLOBAL_POSITION_INT", "ATTITUDE", "SCALED_PRESSURE", "GPS_RAW_INT",
                        "SCALED_IMU", "HIGHRES_IMU", "VFR_HUD", "LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN"]))
def test_fuzz_only_rejects_never_crashes(fields, name):
    f = TelemetryFuser(1)
    try:
        s = f.update(name, fields, 1.0)
    except TelemetryRejected:
        return
    if s is not None:
        assert all(math.isfinite(v) for v in (s.lat_deg, s.lon_deg, s.alt_m))
        assert -90 <= s.lat_deg <= 90 and -180 <= s.lon_deg <= 180


@pytest.mark.parametrize("vx", [30000, "junk", None, float("nan")], ids=["300m_s", "text", "absent", "nan"])
def test_bad_velocity_keeps_the_position(vx):
    fields = {**GPI, "vx": vx} if vx is not None else {k: v for k, v in GPI.items() if k != "vx"}
    f = TelemetryFuser(1)
    s = f.update("GLOBAL_POSITION_INT", fields, 1.0)
    assert s.lat_deg == pytest.approx(47.397742) and math.isnan(s.vn_m_s) and s.ve_m_s == -1.0
    assert f.counts == {"velocity_absent" if vx is None else "velocity_garbage": 1}
