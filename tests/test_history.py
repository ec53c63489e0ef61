"""``uavmon history``: listings, exports (CSV, GeoJSON, KML), stats, clear errors."""

from __future__ import annotations

import csv
import io
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from monitor import history
from monitor.cli import main
from monitor.geo import LocalFrame
from monitor.messages import Alert, Prediction, StateEstimate, TelemetrySample
from monitor.store import HistoryStore

T0 = 1_700_000_000.0
FRAME = LocalFrame(47.0, 8.0, 500.0)
KML = "{http://www.opengis.net/kml/2.2}"


def _state(k: int) -> str:
    return "climb" if k < 100 else ("level" if k < 200 else "turn")


def make_flight(store: HistoryStore, vehicle: int = 7, n: int = 300) -> int:
    """A vehicle flying north at 10 m/s and climbing 1 m/s for 10 s, then level; 10 Hz.
    Its predictions are exact for 1 s ahead and 2 m off at 3 s, radius 1.5 m."""
    flight = store.open_flight(vehicle, "test", T0, vehicle_type="quadrotor")
    for k in range(n):
        t = T0 + 0.1 * k
        up = min(0.1 * k, 10.0)
        lat, lon, alt = FRAME.to_geodetic(0.0, 1.0 * k, up)
        store.add_telemetry(flight, TelemetrySample(vehicle, t, float(lat), float(lon),
                                                    float(alt), vn_m_s=10.0, ve_m_s=0.0))
        store.add_state(flight, StateEstimate(vehicle, t, _state(k), 0.9))
        if k % 10 == 0:
            lat1, lon1, alt1 = FRAME.to_geodetic(0.0, 1.0 * k + 10.0, min(0.1 * (k + 10), 10.0))
            lat3, lon3, alt3 = FRAME.to_geodetic(2.0, 1.0 * k + 30.0, min(0.1 * (k + 30), 10.0))
            store.add_prediction(flight, Prediction(
                vehicle, t, "constant_velocity", _state(k), (1.0, 3.0),
                (float(lat1), float(lat3)), (float(lon1), float(lon3)),
                (float(alt1), float(alt3)), (1.5, 1.5)))
    lat, lon, alt = FRAME.to_geodetic(0.0, 150.0, 10.0)
    store.add_alert(Alert("7:north:1", vehicle, T0 + 15, "warning", "north", 4.0, 40.0,
                          float(lat), float(lon), float(alt), "warning: north fence in 4 s"),
                    flight)
    store.add_alert(Alert("7:north:1", vehicle, T0 + 20, "clear", "north", math.nan, math.nan,
                          float(lat), float(lon), float(alt), "clear"), flight)
    store.set_summary(flight, {"no_fix": 2, "repaired_gap": 5})
    store.end_flight(flight, T0 + 0.1 * (n - 1))
    return flight


@pytest.fixture
def db(tmp_path):
    path = str(tmp_path / "history.db")
    with HistoryStore(path) as store:
        make_flight(store)
    return path


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main(["history", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_flights_table_and_json(db, capsys):
    code, out, _ = run(capsys, "flights", "--db", db)
    assert code == 0
    assert "test" in out and "2023-11-14T22:13:20.000Z" in out
    code, out, _ = run(capsys, "--db", db, "flights", "--json")  # --db before the command too
    [row] = [json.loads(line) for line in out.splitlines()]
    assert (row["vehicle_id"], row["samples"], row["state_rows"], row["prediction_rows"],
            row["alerts"]) == (7, 300, 300, 60, 1)


def test_states_as_stretches_and_rows(db, capsys):
    code, out, _ = run(capsys, "states", "--db", db, "--flight", "1", "--json")
    runs = [json.loads(line) for line in out.splitlines()]
    assert [r["state"] for r in runs] == ["climb", "level", "turn"]
    assert [r["rows"] for r in runs] == [100, 100, 100]
    assert runs[0]["duration_s"] == pytest.approx(10.0)
    code, out, _ = run(capsys, "states", "--db", db, "--flight", "1", "--rows")
    assert len(out.splitlines()) == 302  # header, rule, 300 rows


def test_alerts_listing(db, capsys):
    code, out, _ = run(capsys, "alerts", "--db", db)
    assert code == 0 and "7:north:1" in out and "warning" in out
    code, out, _ = run(capsys, "alerts", "--db", db, "--flight", "1", "--json")
    [a] = [json.loads(line) for line in out.splitlines()]
    assert a["level"] == "warning" and a["cleared_t"] == T0 + 20


def test_export_csv(db, tmp_path, capsys):
    out_file = tmp_path / "flight.csv"
    code, out, _ = run(capsys, "export", "--db", db, "--flight", "1", "--format", "csv",
                       "--out", str(out_file))
    assert code == 0 and str(out_file) in out
    rows = list(csv.DictReader(io.StringIO(out_file.read_text())))
    assert len(rows) == 300
    assert rows[0]["state"] == "climb" and rows[150]["state"] == "level"
    assert float(rows[10]["vn_m_s"]) == 10.0 and rows[10]["press_hpa"] == ""
    assert rows[0]["time_utc"].endswith("Z")


def test_export_geojson(db, tmp_path, capsys):
    out_file = tmp_path / "flight.geojson"
    assert run(capsys, "export", "--db", db, "--flight", "1", "--format", "geojson",
               "--out", str(out_file))[0] == 0
    doc = json.loads(out_file.read_text())
    assert doc["type"] == "FeatureCollection"
    track = [f for f in doc["features"] if f["properties"]["kind"] == "track"][0]
    assert track["geometry"]["type"] == "LineString"
    coords = track["geometry"]["coordinates"]
    assert len(coords) == 300
    lon, lat, alt = coords[0]
    assert (lon, lat, alt) == pytest.approx((8.0, 47.0, 500.0))  # RFC 7946: lon, lat, alt
    points = [f for f in doc["features"] if f["properties"]["kind"] == "sample"]
    assert len(points) == 300 and points[250]["properties"]["state"] == "turn"
    alerts = [f for f in doc["features"] if f["properties"]["kind"] == "alert"]
    assert len(alerts) == 1 and alerts[0]["properties"]["level"] == "warning"


def test_export_kml_for_google_earth(db, tmp_path, capsys):
    out_file = tmp_path / "flight.kml"
    assert run(capsys, "export", "--db", db, "--flight", "1", "--format", "kml",
               "--out", str(out_file))[0] == 0
    root = ET.parse(out_file).getroot()
    assert root.tag == f"{KML}kml"
    lines = root.findall(f".//{KML}LineString")
    assert lines and all(ls.find(f"{KML}altitudeMode").text == "absolute" for ls in lines)
    whole = lines[0].find(f"{KML}coordinates").text.split()
    assert len(whole) == 300
    lon, lat, alt = map(float, whole[-1].split(","))
    assert alt == pytest.approx(510.0, abs=0.01) and lat > 47.0
    names = [p.find(f"{KML}name").text for p in root.findall(f".//{KML}Placemark")]
    assert any(n.startswith("climb") for n in names) and any(n.startswith("turn") for n in names)
    assert any(n.startswith("warning") for n in names)


def test_stats_prediction_error_and_state_shares(db, capsys):
    code, out, _ = run(capsys, "stats", "--db", db, "--json")
    [s] = [json.loads(line) for line in out.splitlines()]
    assert s["samples"] == 300 and s["duration_s"] == pytest.approx(29.9)
    assert s["states"]["climb"] == pytest.approx(1 / 3, abs=0.01)
    err = s["prediction_error"]
    assert err["1.0"]["median_m"] == pytest.approx(0.0, abs=0.01)
    assert err["1.0"]["coverage"] == 1.0
    assert err["3.0"]["median_m"] == pytest.approx(2.0, abs=0.01)
    assert err["3.0"]["coverage"] == 0.0
    assert err["3.0"]["n"] == 27  # the last 3 s have no later positions to compare with
    assert s["alerts"] == {"warning": 1} and s["preprocess"] == {"no_fix": 2, "repaired_gap": 5}
    code, out, _ = run(capsys, "stats", "--db", db)
    assert "median 2.00 m" in out and "envelope covers 100.0%" in out


def test_truth_is_not_made_up_across_a_gap():
    tel = {"t": np.array([0.0, 1.0, 10.0, 11.0]), "lat": np.full(4, 47.0),
           "lon": np.full(4, 8.0), "alt_m": np.full(4, 500.0)}
    out = history.truth_at(tel, FRAME, np.array([0.5, 5.0, 10.5, 12.0]))
    assert np.isfinite(out[0]).all() and np.isnan(out[1]).all()
    assert np.isfinite(out[2]).all() and np.isnan(out[3]).all()


@pytest.mark.parametrize("kind", ["missing", "text", "corrupt"])
def test_a_missing_or_corrupt_db_is_one_line_and_exit_2(tmp_path, capsys, kind, db):
    path = tmp_path / "bad.db"
    if kind == "text":
        path.write_text("not a database\n" * 100)
    elif kind == "corrupt":
        data = bytearray(open(db, "rb").read())
        data[100:4096] = b"\xff" * (4096 - 100)  # the header survives, the schema does not
        path.write_bytes(bytes(data))
    code, out, err = run(capsys, "flights", "--db", str(path))
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and str(path) in err


def test_an_unknown_flight_is_one_line(db, capsys):
    code, _, err = run(capsys, "export", "--db", db, "--flight", "99", "--format", "csv",
                       "--out", "-")
    assert code == 2 and "no flight 99" in err


def test_export_to_stdout(db, capsys):
    code, out, _ = run(capsys, "export", "--db", db, "--flight", "1", "--format", "geojson",
                       "--out", "-")
    assert code == 0 and json.loads(out)["type"] == "FeatureCollection"
