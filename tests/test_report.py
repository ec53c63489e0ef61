"""``uavmon report``: a self-contained HTML page per flight whose figures all exist."""

from __future__ import annotations

import math
from html.parser import HTMLParser
from pathlib import Path

import pytest

from monitor.cli import main
from monitor.geo import LocalFrame
from monitor.messages import Alert, Prediction, StateEstimate, TelemetrySample
from monitor.report import error_table, tube_moments, FlightData
from monitor.store import HistoryStore

T0 = 1_700_000_000.0
FRAME = LocalFrame(47.0, 8.0, 500.0)
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images: list[str] = []
        self.links: list[str] = []
        self.scripts = 0

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs["src"])
        if tag == "a" and "href" in attrs:
            self.links.append(attrs["href"])
        if tag in ("script", "link", "iframe"):
            self.scripts += 1


def check_page(page: Path) -> Links:
    """Every figure the page references exists beside it and is a PNG; nothing online."""
    parser = Links()
    parser.feed(page.read_text(encoding="utf-8"))
    for src in parser.images:
        assert "://" not in src and not src.startswith("/"), src
        figure = page.parent / src
        assert figure.is_file(), f"{page} references missing {src}"
        assert figure.read_bytes()[:8] == PNG_MAGIC
    assert parser.scripts == 0
    return parser


def make_circle_flight(store: HistoryStore, with_predictions: bool = True) -> int:
    """Two orbits of radius 50 m at 10 m/s, 10 Hz, with constant-velocity-like
    predictions (1, 3, 5 s) and an alert raised then cleared."""
    flight = store.open_flight(3, "test", T0)
    omega = 10.0 / 50.0
    n = int(2 * 2 * math.pi / omega * 10)
    for k in range(n):
        t = 0.1 * k
        e, nn = 50 * math.sin(omega * t), 50 * (1 - math.cos(omega * t))
        lat, lon, alt = FRAME.to_geodetic(e, nn, 20.0)
        vn, ve = 10 * math.sin(omega * t), 10 * math.cos(omega * t)
        store.add_telemetry(flight, TelemetrySample(3, T0 + t, float(lat), float(lon), float(alt),
                                                    vn_m_s=vn, ve_m_s=ve, vd_m_s=0.0))
        store.add_state(flight, StateEstimate(3, T0 + t, "circle" if k > 30 else "level", 0.8))
        if with_predictions and k % 5 == 0:
            hs = (1.0, 3.0, 5.0)
            pts = [FRAME.to_geodetic(e + ve * h, nn + vn * h, 20.0) for h in hs]
            store.add_prediction(flight, Prediction(
                3, T0 + t, "constant_velocity", "circle", hs, tuple(float(p[0]) for p in pts),
                tuple(float(p[1]) for p in pts), tuple(float(p[2]) for p in pts),
                tuple(2.0 * h for h in hs)))
    lat, lon, alt = FRAME.to_geodetic(0, 100, 20.0)
    store.add_alert(Alert(f"{flight}:box:1", 3, T0 + 20, "breach", "box", 0.0, 0.0, float(lat),
                          float(lon), float(alt), "breach: box"), flight)
    store.add_alert(Alert(f"{flight}:box:1", 3, T0 + 30, "clear", "box", math.nan, math.nan,
                          float(lat), float(lon), float(alt), "clear"), flight)
    store.add_alert(Alert(f"{flight}:box:2", 3, T0 + 50, "warning", "box", 3.0, 20.0, float(lat),
                          float(lon), float(alt), "warning: box"), flight)
    store.set_summary(flight, {"no_fix": 4, "repaired_gap": 1})
    store.end_flight(flight, T0 + 0.1 * (n - 1))
    return flight


def test_report_of_a_flight_with_everything(tmp_path, capsys):
    db = str(tmp_path / "h.db")
    with HistoryStore(db) as store:
        full = make_circle_flight(store)
        bare = make_circle_flight(store, with_predictions=False)
    out = tmp_path / "report"
    assert main(["report", "--db", db, "--out", str(out)]) == 0
    assert "2 flight page(s)" in capsys.readouterr().out
    index = check_page(out / "index.html")
    assert index.links == [f"flight-{full}/index.html", f"flight-{bare}/index.html"]
    page = out / f"flight-{full}" / "index.html"
    figures = check_page(page).images
    assert figures == ["track.png", "altitude.png", "tubes.png", "error.png", "alerts.png"]
    text = page.read_text()
    assert "no_fix" in text and "breach: box" in text and "constant_velocity" in text
    bare_page = out / f"flight-{bare}" / "index.html"
    assert check_page(bare_page).images == ["track.png", "altitude.png", "alerts.png"]
    assert "No predictions stored" in bare_page.read_text()


def test_report_figures_of_the_error_table(tmp_path):
    db = str(tmp_path / "h.db")
    with HistoryStore(db) as store:
        fid = make_circle_flight(store)
        data = FlightData(store, store.flight(fid))
    rows = {r["horizon_s"]: r for r in error_table(data)}
    assert sorted(rows) == [1.0, 3.0, 5.0]
    # A straight-line guess on a 50 m orbit at 10 m/s: error grows with the horizon.
    assert rows[1.0]["median_m"] < rows[3.0]["median_m"] < rows[5.0]["median_m"]
    assert rows[1.0]["median_m"] == pytest.approx(50 * (10 / 50 * 1.0) ** 2 / 2, rel=0.1)
    assert 0.0 <= rows[5.0]["coverage"] <= 1.0


def test_tube_moments_are_spread_over_the_flight():
    import numpy as np

    moments = tube_moments(np.repeat(np.arange(100.0), 3), 6)
    assert moments.tolist() == [0.0, 20.0, 40.0, 59.0, 79.0, 99.0]
    assert tube_moments(np.array([5.0, 5.0]), 6).tolist() == [5.0]


def test_report_of_one_flight_and_bad_arguments(tmp_path, capsys):
    db = str(tmp_path / "h.db")
    with HistoryStore(db) as store:
        make_circle_flight(store)
    out = tmp_path / "one"
    assert main(["report", "--db", db, "--flight", "1", "--out", str(out)]) == 0
    check_page(out / "flight-1" / "index.html")
    assert main(["report", "--db", db, "--flight", "9", "--out", str(out)]) == 2
    assert main(["report", "--db", str(tmp_path / "none.db"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no flight 9" in err and "no such database" in err


@pytest.mark.parametrize("log", ["px4_vtol_hop_real.ulg", "px4_sitl_events.ulg",
                                 "ardupilot_sitl_plane.bin"])
def test_a_replayed_real_log_renders(log, tmp_path, capsys):
    path = DATA / log
    if not path.exists():
        pytest.skip(f"{path} absent: the shared real-log folder is not beside this clone")
    db = str(tmp_path / "r.db")
    code = main(["replay", str(path), "--db", db])
    # The DataFlash file ends inside a message: replay says so (one line) and keeps the rest.
    assert code in (0, 2)
    with HistoryStore(db, create=False) as store:
        [flight] = store.flights()
        assert flight["samples"] > 0 and flight["state_rows"] > 0
        assert flight["prediction_rows"] > 0
    out = tmp_path / "report"
    assert main(["report", "--db", db, "--out", str(out)]) == 0
    figures = check_page(out / f"flight-{flight['id']}" / "index.html").images
    assert {"track.png", "altitude.png", "tubes.png"} <= set(figures)
