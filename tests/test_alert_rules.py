"""Alert levels on hand-made paths, the lifecycle (M-of-N, rate limit, escalation,
hysteresis, no flapping, breach at once), FENCE_STATUS fields and the sinks."""

from __future__ import annotations

import json
import logging
import time

import numpy as np
import pytest

from alerts.fences import circle_fence, polygon_fence, project
from alerts.rules import ADVISORY, BREACH, NONE, WARNING, GeofenceMonitor, assess
from alerts.sinks import DatabaseSink, LogSink, ZenohSink
from monitor.config import AlertConfig, GeofenceConfig
from monitor.geo import LocalFrame
from monitor.messages import Alert, decode, encode, to_wire
from monitor.protocols import AlertSink, PredictedPath, SinkContext

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
H = np.round(np.arange(1, 21) * 0.5, 1)  # 0.5 … 10 s
T0 = 1.7e9


def zone(e: float = 0.0, n: float = 300.0, r: float = 100.0, name: str = "zone", kind: str = "exclusion", **kw):
    lat, lon, _ = FRAME.to_geodetic(e, n, 0.0)
    return circle_fence(name, kind, float(lat), float(lon), r, **kw)


def straight(p, v) -> PredictedPath:
    p, v = np.asarray(p, float), np.asarray(v, float)
    return PredictedPath(H, p + H[:, None] * v, np.ones_like(H))


def radii(base: float = 1.0, growth: float = 1.0) -> np.ndarray:
    return base + growth * H


def step(gm, t, p, v, r=None):
    r = radii() if r is None else r
    return gm.update(T0 + t, FRAME, np.asarray(p, float), straight(p, v), r, None)


def levels(alerts):
    return [a.level for a in alerts]


# --------------------------------------------------------------------------- levels


def test_levels_on_hand_made_paths():
    scene = project([zone()], FRAME)  # exclusion disc of 100 m at 300 m north: edge at n = 200
    def level(p, v, r):
        c = np.asarray(p, float) + H[:, None] * np.asarray(v, float)
        return int(assess(scene, np.asarray(p, float), H, c, r, margin_m=2.0).observed[0])
    assert level([0, 0, 50], [0, 0, 0], radii()) == NONE
    assert level([0, 150, 50], [0, 10, 0], radii()) == WARNING  # centre crosses at 5 s
    assert level([0, 150, 50], [0, 2, 0], radii(1, 3)) == ADVISORY  # centre reaches 170 m, envelope 31 m
    assert level([0, 150, 50], [0, 2, 0], radii(1, 0.5)) == NONE
    assert level([0, 250, 50], [0, -10, 0], radii()) == BREACH
    assert level([150, 150, 50], [0, 10, 0], radii()) == NONE  # passes 50 m beside the disc


def test_time_to_breach_is_interpolated_between_horizons():
    scene = project([zone()], FRAME)
    p = np.array([0.0, 150.0, 50.0])
    a = assess(scene, p, H, p + H[:, None] * np.array([0.0, 7.0, 0.0]), radii(), 2.0)
    assert a.observed[0] == WARNING
    assert a.time_to_breach_s[0] == pytest.approx(50.0 / 7.0, abs=1e-9)  # 7.14 s, between 7.0 and 7.5
    assert a.clearance_m[0] == pytest.approx(50.0)
    # The first horizon already violates: interpolate from the current position (h = 0).
    p = np.array([0.0, 195.0, 50.0])
    a = assess(scene, p, H, p + H[:, None] * np.array([0.0, 20.0, 0.0]), radii(), 2.0)
    assert a.time_to_breach_s[0] == pytest.approx(0.25)


def test_advisory_time_is_when_the_envelope_first_reaches():
    scene = project([zone()], FRAME)
    p = np.array([0.0, 150.0, 50.0])
    r = radii(0.0, 5.0)  # r = 5 h; clearance 50 - 2 h; reached when 7 h = 50
    a = assess(scene, p, H, p + H[:, None] * np.array([0.0, 2.0, 0.0]), r, 2.0)
    assert a.observed[0] == ADVISORY
    assert a.time_to_breach_s[0] == pytest.approx(50.0 / 7.0)


def test_keep_in_polygon_warns_before_the_vehicle_leaves_it():
    lat, lon, _ = FRAME.to_geodetic(np.array([-100.0, 100.0, 100.0, -100.0]),
                                    np.array([-100.0, -100.0, 100.0, 100.0]), 0.0)
    area = polygon_fence("square", "inclusion", list(zip(lat.tolist(), lon.tolist())))
    gm = GeofenceMonitor(6, [area])
    out = []
    for i in range(40):  # east at 10 m/s from e = 40: the edge (e = 100) is 6 s ahead
        out += step(gm, 0.1 * i, [40 + i, 0, 50], [10, 0, 0], radii(0.5, 0.2))
    assert out[0].level == "warning" and out[0].fence == "square"
    assert out[0].time_to_breach_s == pytest.approx(6.0 - 0.1, abs=1e-6)
    assert out[0].distance_m == pytest.approx(59.0)
    assert "predicted to breach inclusion 'square' in 5.9 s (59 m)" in out[0].message


def test_no_advisory_behind_a_vehicle_flying_away():
    scene = project([zone()], FRAME)  # edge at n = 200
    p = np.array([0.0, 180.0, 50.0])
    away = p + H[:, None] * np.array([0.0, -5.0, 0.0])
    wide = radii(5.0, 10.0)  # reaches 105 m at 10 s: far past the fence behind
    assert assess(scene, p, H, away, wide, 2.0).observed[0] == NONE
    towards = p + H[:, None] * np.array([0.0, 1.0, 0.0])
    assert assess(scene, p, H, towards, wide, 2.0).observed[0] == ADVISORY


def test_no_path_still_checks_breach():
    gm = GeofenceMonitor(1, [zone()], AlertConfig(), GeofenceConfig())
    out = gm.update(T0, FRAME, np.array([0.0, 300.0, 50.0]), None, None, None)
    assert levels(out) == ["breach"]


def test_nan_prediction_raises_nothing():
    gm = GeofenceMonitor(1, [zone()])
    p = np.array([0.0, 150.0, 50.0])
    path = PredictedPath(H, np.full((len(H), 3), np.nan), np.ones_like(H))
    for i in range(10):
        assert gm.update(T0 + 0.1 * i, FRAME, p, path, np.full(len(H), np.nan), None) == []


# --------------------------------------------------------------------------- lifecycle


def test_warning_needs_m_of_n_and_breach_is_immediate():
    gm = GeofenceMonitor(7, [zone()], AlertConfig(raise_m=2, raise_n=3))
    assert step(gm, 0.0, [0, 150, 50], [0, 10, 0]) == []  # one warning observation: not yet
    out = step(gm, 0.1, [0, 151, 50], [0, 10, 0])
    assert levels(out) == ["warning"]
    gm2 = GeofenceMonitor(7, [zone()], AlertConfig(raise_m=3, raise_n=3))
    # 10 m outside, drifting closer at 0.5 m/s: only the envelope (r = 1 + h) reaches it.
    got = [levels(step(gm2, 0.1 * i, [0, 190, 50], [0, 0.5, 0])) for i in range(4)]
    assert got == [[], [], ["advisory"], []]
    # An isolated warning observation among quiet ones never raises.
    gm3 = GeofenceMonitor(7, [zone()], AlertConfig(raise_m=2, raise_n=3))
    seq = [([0, 150, 50], [0, 10, 0]), ([0, 0, 50], [0, 0, 0]), ([0, 0, 50], [0, 0, 0]),
           ([0, 150, 50], [0, 10, 0]), ([0, 0, 50], [0, 0, 0]), ([0, 0, 50], [0, 0, 0])]
    for i, (p, v) in enumerate(seq):
        assert step(gm3, 0.1 * i, p, v, radii(0.1, 0.0)) == []


def test_breach_reported_on_the_first_update_inside():
    gm = GeofenceMonitor(2, [zone()])
    out = step(gm, 0.0, [0, 201, 50], [0, 0, 0], radii(0.1, 0.0))
    assert levels(out) == ["breach"]
    a = out[0]
    assert a.breach_count == 1 and a.breach_type == 3 and a.time_to_breach_s == 0.0
    assert a.distance_m == pytest.approx(-1.0) and a.fence == "zone"


def test_full_episode_escalates_updates_at_most_once_a_second_and_clears():
    cfg = AlertConfig(raise_m=2, raise_n=3, clear_after_s=2.0, clear_margin_m=2.0, min_interval_s=1.0)
    gm = GeofenceMonitor(3, [zone()], cfg)
    out = []
    for i in range(500):  # 10 Hz: 0 → 250 m north at 10 m/s, then back south
        t = 0.1 * i
        n = 10 * t if t <= 25 else 250 - 10 * (t - 25)
        v = [0, 10, 0] if t < 25 else [0, -10, 0]
        out += [(t, a) for a in step(gm, t, [0, n, 50], v)]
    seen = [a.level for _, a in out]
    firsts = [lv for k, lv in enumerate(seen) if k == 0 or seen[k - 1] != lv]
    assert firsts == ["advisory", "warning", "breach", "clear"]
    assert len({a.id for _, a in out}) == 1  # one episode, one stable id
    assert out[0][1].id.startswith("3-zone-1-")
    times = [t for t, a in out]
    same_level = [(t1 - t0) for (t0, a0), (t1, a1) in zip(out, out[1:]) if a0.level == a1.level]
    assert min(same_level) >= 1.0 - 1e-6  # at most one message per second per pair
    t_breach = next(t for t, a in out if a.level == "breach")
    assert t_breach == pytest.approx(20.0, abs=0.051)  # the update the vehicle reached the edge
    warn = [a for _, a in out if a.level == "warning"]
    assert warn[0].time_to_breach_s == pytest.approx(20.0 - times[seen.index("warning")], abs=0.01)
    assert "vehicle 3 predicted to breach exclusion 'zone' in" in warn[0].message
    clear = out[-1][1]
    assert clear.level == "clear" and clear.cleared_t_s == pytest.approx(clear.t_s)
    # Cleared only once 2 s clear and at least the margin outside (edge crossed back at 30 s).
    assert clear.t_s - T0 >= 32.0 - 1e-6 and clear.distance_m >= 2.0
    assert clear.breach_count == 1 and clear.breach_type == 0
    assert "clear of exclusion 'zone'" in clear.message
    assert gm.open_alerts() == {}


def test_boundary_noise_does_not_flap():
    rng = np.random.default_rng(4)
    gm = GeofenceMonitor(5, [zone()], AlertConfig())
    out = []
    for i in range(600):  # hovering at the edge with 1.5 m of noise: in and out of the fence
        n = 200.0 + rng.normal(0, 1.0)
        v = rng.normal(0, 0.5, 3)
        out += step(gm, 0.1 * i, [0, n, 50], v, radii(0.5, 0.3))
    assert "breach" in levels(out)
    assert "clear" not in levels(out)
    assert len({a.id for a in out}) == 1
    assert len(out) <= 62  # ≤ 1 message per second over 60 s
    assert out[-1].breach_count == 1  # one breach episode, not one per crossing


def test_re_entry_after_clear_is_a_new_episode_and_counts_a_new_breach():
    gm = GeofenceMonitor(5, [zone()], AlertConfig(clear_after_s=1.0))
    out = []
    for i in range(100):
        t = 0.1 * i
        n = 250 if (t < 2 or t >= 6) else 0.0  # inside, far away, inside again
        out += step(gm, t, [0, n, 50], [0, 0, 0], radii(0.1, 0.0))
    assert levels(out).count("clear") == 1
    breaches = [a for a in out if a.level == "breach"]
    assert len({a.id for a in breaches}) == 2
    assert breaches[-1].breach_count == 2
    assert breaches[-1].id.split("-")[2] == "2"


def test_de_escalates_from_breach_to_warning_while_the_path_still_violates():
    gm = GeofenceMonitor(5, [zone()], AlertConfig(clear_after_s=1.0))
    out = []
    for i in range(60):  # inside, then outside 30 m from the edge but heading back in
        t = 0.1 * i
        if t < 1.0:
            out += step(gm, t, [0, 250, 50], [0, 0, 0], radii(0.1, 0.0))
        else:
            out += step(gm, t, [0, 170, 50], [0, 5, 0], radii(0.1, 0.0))
    assert levels(out)[0] == "breach"
    assert "warning" in levels(out) and "clear" not in levels(out)
    assert len({a.id for a in out}) == 1


def test_inclusion_fence_breach_types_and_messages():
    f = zone(0, 0, 200, name="field", kind="inclusion", floor_m=5, ceiling_m=120, frame="home")
    gm = GeofenceMonitor(9, [f])
    out = step(gm, 0.0, [0, 0, 130], [0, 0, 0], radii(0.1, 0))
    assert out[0].breach_type == 2 and "above the ceiling of inclusion 'field'" in out[0].message
    gm = GeofenceMonitor(9, [f])
    out = step(gm, 0.0, [0, 0, 2], [0, 0, 0], radii(0.1, 0))
    assert out[0].breach_type == 1 and "below the floor" in out[0].message
    gm = GeofenceMonitor(9, [f])
    out = step(gm, 0.0, [0, 230, 50], [0, 0, 0], radii(0.1, 0))
    assert out[0].breach_type == 3 and "outside inclusion 'field' (30 m)" in out[0].message


def test_global_altitude_limits_are_checks_of_their_own():
    gcfg = GeofenceConfig(min_alt_m=float("nan"), max_alt_m=488.0 + 100.0)
    gm = GeofenceMonitor(4, [zone(5000, 0, 10)], AlertConfig(), gcfg)
    assert gm.check_names == ["zone", "max altitude"]
    out = []
    for i in range(30):  # climbing at 5 m/s from 80 m: predicted to cross 100 m in 4 s
        out += step(gm, 0.1 * i, [0, 0, 80 + 0.5 * i], [0, 0, 5], radii(0.1, 0.1))
    assert levels(out)[0] == "warning" and out[0].fence == "max altitude"
    assert out[0].time_to_breach_s == pytest.approx(3.9, abs=0.05)
    out = step(gm, 10.0, [0, 0, 101], [0, 0, 0])
    assert out[-1].level == "breach" and out[-1].breach_type == 2


def test_several_inclusion_fences_intersection_or_union():
    a = zone(0, 0, 100, name="a", kind="inclusion")
    b = zone(150, 0, 100, name="b", kind="inclusion")
    p = [-50, 0, 50]  # inside a, outside b
    gm = GeofenceMonitor(1, [a, b], AlertConfig(), GeofenceConfig(inclusion_union=False))
    assert [(x.fence, x.level) for x in step(gm, 0, p, [0, 0, 0], radii(0.1, 0))] == [("b", "breach")]
    gm = GeofenceMonitor(1, [a, b], AlertConfig(), GeofenceConfig(inclusion_union=True))
    assert gm.check_names == ["inclusion union (a, b)"]
    assert step(gm, 0, p, [0, 0, 0], radii(0.1, 0)) == []
    out = step(gm, 0.1, [-150, 0, 50], [0, 0, 0], radii(0.1, 0))
    assert [(x.fence, x.level) for x in out] == [("inclusion union (a, b)", "breach")]


def test_duplicate_names_across_files_stay_distinct():
    gm = GeofenceMonitor(1, [zone(0, 300, 50), zone(0, -300, 50)])
    assert gm.check_names == ["zone", "zone#2"]


def test_frame_change_reprojects():
    gm = GeofenceMonitor(1, [zone()])
    assert levels(step(gm, 0, [0, 300, 50], [0, 0, 0])) == ["breach"]
    other = LocalFrame(FRAME.lat0_deg, FRAME.lon0_deg + 0.1, FRAME.alt0_m)
    out = gm.update(T0 + 5, other, np.array([0.0, 300.0, 50.0]), None, None, None)
    assert levels(out) == ["clear"]  # 7.5 km away on the new frame


def test_breach_count_is_per_vehicle_over_fences():
    gm = GeofenceMonitor(1, [zone(0, 300, 50, name="a"), zone(0, 300, 80, name="b")])
    out = step(gm, 0, [0, 300, 50], [0, 0, 0])
    assert [(a.fence, a.breach_count) for a in out] == [("a", 1), ("b", 2)]
    assert gm.breach_count == 2


def test_update_messages_round_trip_the_wire():
    gm = GeofenceMonitor(1, [zone()])
    out = step(gm, 0, [0, 300, 50], [0, 0, 0])
    assert to_wire(decode("alert", encode(out[0]))) == to_wire(out[0])


# --------------------------------------------------------------------------- sinks


class FakeStore:
    def __init__(self):
        self.alerts = []

    def add_alert(self, alert):
        self.alerts.append(alert)


def _alert(level="warning") -> Alert:
    return Alert(id="1-zone-1-0", vehicle_id=1, t_s=T0, level=level, fence="zone", time_to_breach_s=4.2,
                 distance_m=40.0, lat_deg=47.0, lon_deg=8.0, alt_m=500.0,
                 message="vehicle 1 predicted to breach exclusion 'zone' in 4.2 s (40 m)")


def test_zenoh_sink_publishes_the_encoded_alert_on_the_vehicle_key():
    sent = []
    ctx = SinkContext(publish=lambda key, payload, vid: sent.append((key, payload, vid)), store=None,
                      logger=logging.getLogger("test"))
    sink = ZenohSink(ctx)
    assert isinstance(sink, AlertSink)
    sink.emit(_alert())
    (key, payload, vid), = sent
    assert key == "alert" and vid == 1 and decode("alert", payload) == _alert()
    ZenohSink(SinkContext(None, None, logging.getLogger("test"))).emit(_alert())  # no bus: nothing


def test_database_sink_hands_alerts_to_the_store_and_tolerates_none():
    store = FakeStore()
    DatabaseSink(SinkContext(None, store, logging.getLogger("test"))).emit(_alert())
    assert store.alerts == [_alert()]
    DatabaseSink(SinkContext(None, None, logging.getLogger("test"))).emit(_alert())


def test_log_sink_one_line_with_warning_level_for_warning_and_breach(caplog):
    sink = LogSink(SinkContext(None, None, logging.getLogger("uavmon.test")))
    with caplog.at_level(logging.INFO, logger="uavmon.test"):
        for level in ("advisory", "warning", "breach", "clear"):
            sink.emit(_alert(level))
    assert [r.levelno for r in caplog.records] == [logging.INFO, logging.WARNING, logging.WARNING, logging.INFO]
    assert all("\n" not in r.getMessage() and "id=1-zone-1-0" in r.getMessage() for r in caplog.records)


def test_a_failing_sink_never_raises(caplog):
    def broken(*_):
        raise RuntimeError("bus down")

    class BrokenStore:
        def add_alert(self, alert):
            raise RuntimeError("disk full")

    ctx = SinkContext(broken, BrokenStore(), logging.getLogger("uavmon.test"))
    z, d = ZenohSink(ctx), DatabaseSink(ctx)
    with caplog.at_level(logging.ERROR, logger="uavmon.test"):
        for _ in range(3):
            z.emit(_alert())
            d.emit(_alert())
    assert z.failures == 3 and d.failures == 3
    assert len(caplog.records) == 2  # logged once per sink


def test_sinks_are_registered_entry_points():
    from monitor import registry
    for name, cls in (("zenoh", ZenohSink), ("database", DatabaseSink), ("log", LogSink)):
        assert registry.load("uavmon.sinks", name) is cls


# --------------------------------------------------------------------------- through the pipeline


def _fly_pipeline(fence, positions):
    from monitor import config
    from monitor.messages import TelemetrySample
    from monitor.pipeline import VehiclePipeline

    pipe = VehiclePipeline(1, config.load(), fences=[fence])
    out = []
    for i, (e, n) in enumerate(positions):
        lat, lon, alt = FRAME.to_geodetic(e, n, 50.0)
        vn = 10.0 * (positions[min(i + 1, len(positions) - 1)][1] - positions[max(i - 1, 0)][1]) / 2.0
        sample = TelemetrySample(1, T0 + 0.1 * i, float(lat), float(lon), float(alt),
                                 vn_m_s=vn, ve_m_s=0.0, vd_m_s=0.0)
        step = pipe.process(sample)
        if step is not None:
            out += [(0.1 * i, a) for a in step.alerts]
    return out, pipe


def test_pipeline_raises_advisory_warning_breach_then_clear():
    n = [10.0 * 0.1 * i for i in range(300)]  # north at 10 m/s for 30 s, then back
    n += [n[-1] - 10.0 * 0.1 * i for i in range(300)]
    out, _ = _fly_pipeline(zone(0, 380, 100), [(0.0, x) for x in n])
    seen = [a.level for _, a in out]
    firsts = [lv for k, lv in enumerate(seen) if k == 0 or seen[k - 1] != lv]
    assert firsts[0] in ("advisory", "warning") and "breach" in firsts and firsts[-1] == "clear"
    assert firsts.index("warning") < firsts.index("breach")
    t_breach = next(t for t, a in out if a.level == "breach")
    assert t_breach <= 28.0 + 1.0  # the edge (n = 280 m) is reached at 28 s


def test_a_gps_glitch_the_preprocessing_rejects_raises_no_alert():
    # Flying north 20 m beside a zone; a 0.4 s GPS jump of 45 m east lands inside it.
    positions = [(45.0 if 195 <= i < 199 else 0.0, 1.0 * i) for i in range(300)]  # 10 m/s
    out, pipe = _fly_pipeline(zone(60, 200, 40), positions)
    assert pipe.summary.get("accepted", 0) > 0
    assert [a.level for _, a in out if a.level == "breach"] == []


# --------------------------------------------------------------------------- through the service


@pytest.mark.integration
def test_service_alerts_a_simulated_breach_over_zenoh(tmp_path, udp_port):
    """Simulator → UDP → MAVSDK → pipeline → Zenoh: advisory, warning and breach in that
    order on a separate session, then the clear once the vehicle has left the zone."""
    import sqlite3

    from monitor.sim import SimSpec, send_udp

    from .test_service_e2e import Collector, start_service, stop_service

    zone_enu = (300.0, 250.0, 60.0)
    spec = SimSpec(vehicles=1, seed=21, duration_s=90.0, vehicle_types=("multicopter",),
                   scenario="breach", zone=zone_enu)
    home = LocalFrame(*spec.home)
    lat, lon, _ = home.to_geodetic(zone_enu[0], zone_enu[1], 0.0)
    fence_file = tmp_path / "zone.geojson"
    fence_file.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"name": "zone", "type": "exclusion", "radius_m": zone_enu[2]},
        "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]}}]}))
    db = str(tmp_path / "alerts.db")
    proc, session = start_service(udp_port, db, "--geofence", str(fence_file))
    got = Collector()
    sub = session.declare_subscriber("uavmon/vehicle/*/alert", got)
    time.sleep(0.5)
    try:
        send_udp(spec, "127.0.0.1", udp_port, speed=3.0)
        time.sleep(1.0)
    finally:
        code, _, out = stop_service(proc)
        sub.undeclare(), session.close()
    assert code == 0, out
    alerts = got.of("alert")
    levels = [a["level"] for a in alerts]
    assert {"advisory", "warning", "breach", "clear"} <= set(levels), levels
    first = {lv: levels.index(lv) for lv in set(levels)}
    assert first["advisory"] < first["warning"] < first["breach"], levels
    assert "clear" in levels[first["breach"]:], levels
    assert alerts[0]["fence"] == "zone" and alerts[0]["vehicle_id"] == 1
    breach = next(a for a in alerts if a["level"] == "breach")
    assert breach["breach_type"] == 3 and breach["breach_count"] == 1
    con = sqlite3.connect(db)
    rows = con.execute("SELECT id, level, cleared_t FROM alerts").fetchall()
    assert rows and any(cleared is not None for _, _, cleared in rows)


# --------------------------------------------------------------------------- evaluation scoring


def test_evaluation_scores_lead_delay_and_episodes():
    from monitor.evaluate_alerts import _episodes, score_breach, score_miss

    def alert(level, t, n=1):
        return Alert(id=f"1-zone-{n}-0", vehicle_id=1, t_s=t, level=level, fence="zone",
                     time_to_breach_s=float("nan"), distance_m=0.0, lat_deg=0.0, lon_deg=0.0, alt_m=0.0, message="")

    eps = _episodes([alert("advisory", 88.0), alert("warning", 90.0), alert("warning", 91.0),
                     alert("breach", 100.2), alert("clear", 110.0)])
    flight = {"entry_t": 100.0, "first_inside_received_t": 100.1, "episodes": eps, "min_gap_m": -20.0}
    s = score_breach(flight)
    assert s["preceded"] and s["lead_s"] == pytest.approx(12.0) and s["warning_lead_s"] == pytest.approx(10.0)
    assert s["delay_s"] == pytest.approx(0.1) and s["delay_from_entry_s"] == pytest.approx(0.2)
    miss = {"entry_t": None, "first_inside_received_t": None, "min_gap_m": 25.0,
            "episodes": _episodes([alert("advisory", 1.0, 1), alert("warning", 2.0, 1), alert("clear", 5.0, 1),
                                   alert("advisory", 30.0, 2), alert("clear", 33.0, 2)])}
    assert score_miss(miss) == {"warning_episodes": 1, "breach_episodes": 0, "advisory_only_episodes": 1,
                                "entered": False, "min_gap_m": 25.0}

