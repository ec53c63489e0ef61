import json
import math

from monitor.messages import Alert, Prediction, StateEstimate, TelemetrySample, VehicleStatus, decode, encode


def test_wire_carries_schema_vehicle_and_t_and_nulls_nan():
    s = TelemetrySample(vehicle_id=3, t_s=1700000000.25, lat_deg=47.1, lon_deg=8.5, alt_m=500.0)
    wire = json.loads(encode(s))
    assert wire["schema_version"] == 1 and wire["vehicle_id"] == 3 and wire["t"] == 1700000000.25
    assert "t_s" not in wire and wire["roll_rad"] is None
    back = decode("telemetry", encode(s))
    assert back.lat_deg == 47.1 and math.isnan(back.roll_rad)


def test_round_trips():
    p = Prediction(2, 10.0, "constant_velocity", "level", (1.0, 3.0), (47.0, 47.1), (8.0, 8.1),
                   (500.0, 501.0), (3.0, 6.0), ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
    assert decode("prediction", encode(p)) == p
    e = StateEstimate(2, 10.0, "circle", 0.8)
    assert decode("state", encode(e)) == e
    a = Alert("2-zone-1", 2, 10.0, "warning", "zone", 6.5, 42.0, 47.0, 8.0, 500.0, "msg", 1, 3)
    back = decode("alert", encode(a))
    assert back.id == a.id and math.isnan(back.cleared_t_s)
    st = VehicleStatus(2, 10.0, "lost", 4, {"inbox_dropped": 0})
    assert decode("status", encode(st)) == st


def test_encode_is_orjson_of_to_wire_whatever_the_numbers():
    """``encode`` hands the fields to orjson as they are; it must write what ``to_wire`` cleans."""
    import orjson
    from hypothesis import given
    from hypothesis import strategies as st

    from monitor.messages import to_wire

    floats = st.floats(allow_nan=True, allow_infinity=True)

    @given(floats, st.lists(floats, min_size=1, max_size=4), st.lists(st.tuples(floats, floats, floats),
                                                                      min_size=1, max_size=3))
    def check(x, row, rows):
        n = len(row)
        messages = [
            TelemetrySample(1, x, x, x, x, roll_rad=x),
            Prediction(1, x, "m", "level", tuple(row), tuple(row), tuple(row), tuple(row), tuple(row),
                       tuple(rows), probability=x),
            VehicleStatus(1, x, "online", 2, {"a": n}),
            Alert("1-z-1", 1, x, "warning", "zone", x, x, x, x, x, "msg", 1, 3),
        ]
        for m in messages:
            assert encode(m) == orjson.dumps(to_wire(m))

    check()
