import math

import pytest
from hypothesis import given, strategies as st

from monitor.convert import TelemetryFuser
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


@given(st.dictionaries(st.sampled_from(list(GPI) + ["roll", "pitch", "yaw", "press_abs"]),
                       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(),
                                 st.text(max_size=3), st.none()), max_size=12),
       st.sampled_from(["GLOBAL_POSITION_INT", "ATTITUDE", "SCALED_PRESSURE", "GPS_RAW_INT",
                        "SCALED_IMU", "HIGHRES_IMU", "VFR_HUD"]))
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
