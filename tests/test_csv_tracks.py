"""CSV position tracks (motion capture, ground-station exports) as a log source."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from monitor.convert import LOCAL_ORIGIN as ORIGIN
from monitor.envelope import GNSS_SIGMA_M
from monitor.errors import LogFormatError
from monitor.geo import LocalFrame
from monitor.sources import open_log
from monitor.sources.fuse import FALLBACK_EPOCH_S
from monitor.store import HistoryStore


def _read(path) -> tuple[str, list, dict, object]:
    name, source = open_log(str(path))
    report: dict[str, int] = {}
    return name, list(source.read(str(path), report)), report, source


def test_a_motion_capture_track_in_ns_with_a_euroc_header(tmp_path):
    t_ns = 1_403_636_579_758_555_392 + np.arange(200) * 5_000_000  # 200 Hz, UNIX ns
    x, y, z = np.linspace(0, 4, 200), np.linspace(0, -2, 200), np.full(200, 1.5)
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    lines += [f"{t},{a:.4f},{b:.4f},{c:.4f},1,0,0,0" for t, a, b, c in zip(t_ns, x, y, z)]
    path = tmp_path / "groundtruth.txt"  # the name says nothing: the header does
    path.write_text("\n".join(lines) + "\n")
    name, samples, report, source = _read(path)
    assert name == "csv" and len(samples) == 200 and "no_utc_time" not in report
    assert samples[0].t_s == pytest.approx(1_403_636_579.758555, abs=1e-5)
    assert samples[1].t_s - samples[0].t_s == pytest.approx(0.005, abs=1e-6)
    e, n, u = LocalFrame(*ORIGIN).to_enu(samples[-1].lat_deg, samples[-1].lon_deg, samples[-1].alt_m)
    assert (float(e), float(n), float(u)) == pytest.approx((4.0, -2.0, 1.5), abs=1e-3)
    assert all(math.isnan(s.vn_m_s) for s in samples) and all(math.isnan(s.yaw_rad) for s in samples)
    assert source.position_sigma_m == {1: 0.0}  # not a GNSS receiver: no hidden bias floor


def test_geodetic_rows_of_two_vehicles_with_iso_times_and_ned_velocity(tmp_path):
    lines = ["Timestamp;vehicle;lat;lon;altitudeAMSL;vn;ve;vd"]
    for k in range(30):
        for vid, dlat in (("alpha", 0.0), ("bravo", 0.001)):
            lines.append(f"2026-05-01 12:00:{k:02d}.500;{vid};{47.39 + dlat + k * 1e-5:.7f};8.54;"
                         f"{500 + k:.1f};1.1;0.0;-1.0")
    lines.insert(5, "2026-05-01 12:00:02.500;alpha;not-a-number;8.54;500;1;0;0")
    lines.insert(9, "2026-05-01 12:00:03.500;bravo;0;0;500;1;0;0")  # lat = lon = 0: no fix
    path = tmp_path / "qgc-export.csv"
    path.write_text("\n".join(lines) + "\n")
    name, samples, report, source = _read(path)
    assert name == "csv" and source.position_sigma_m == {}
    assert {s.vehicle_id for s in samples} == {1, 2}
    assert report["bad_record"] == 1 and report["no_fix"] == 1
    first = next(s for s in samples if s.vehicle_id == 1)
    assert first.t_s == pytest.approx(1_777_636_800.5)  # UTC
    assert (first.lat_deg, first.alt_m, first.vn_m_s, first.vd_m_s) == pytest.approx((47.39, 500.0, 1.1, -1.0))
    assert [s.t_s for s in samples] == sorted(s.t_s for s in samples)


def test_relative_seconds_are_placed_at_the_documented_epoch_and_a_cut_row_ends_the_file(tmp_path):
    path = tmp_path / "mocap.csv"
    path.write_text("time,x,y,z\n" + "".join(f"{0.01 * k:.2f},{0.02 * k:.3f},0,1\n" for k in range(50))
                    + "0.50,1.0")  # the last row cut short, no newline
    _, source = open_log(str(path))
    report: dict[str, int] = {}
    got = []
    with pytest.raises(LogFormatError, match=r"mocap.csv: truncated CSV track: the last row \(line 52\)"):
        for s in source.read(str(path), report):
            got.append(s)
    assert len(got) == 50 and report["no_utc_time"] == 1
    assert got[0].t_s == pytest.approx(FALLBACK_EPOCH_S)


@pytest.mark.parametrize("content", [b"name,age,city\nx,3,y\n", b"t,a,b,c\n1,2,3,4\n", b"time,x,y,z\n"])
def test_a_table_that_is_not_a_track_is_one_line(tmp_path, content):
    path = tmp_path / "table.csv"
    path.write_bytes(content)
    with pytest.raises(LogFormatError) as e:
        name, source = open_log(str(path))
        list(source.read(str(path), {}))
    assert "\n" not in str(e.value) and "table.csv" in str(e.value)


def _uavmon(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "monitor.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_replay_and_self_scoring_of_a_track_without_velocity(tmp_path):
    """A simulator flight written as a motion-capture track (``uavmon sim --track-csv``): replayed,
    its envelope has no GNSS floor, and self-scoring compares against constant velocity
    from the positions."""
    path, db, out = tmp_path / "track.csv", str(tmp_path / "t.db"), tmp_path / "eval"
    r = _uavmon("sim", "--vehicles", "1", "--seed", "41", "--duration", "90", "--track-csv", str(path))
    assert r.returncode == 0 and path.read_text().startswith("sysid,time_s,x,y,z\n"), r.stderr
    r = _uavmon("replay", str(path), "--db", db)
    assert r.returncode == 0, r.stderr
    with HistoryStore(db, create=False) as store:
        radii = store.arrays("predictions")["radius_m"]
    floor = math.sqrt(-math.log(0.05)) * GNSS_SIGMA_M
    assert radii.min() < 0.5 * floor
    r = _uavmon("evaluate", "prediction", "--db", db, "--out", str(out))
    assert r.returncode == 0, r.stderr
    five = json.loads((out / "prediction_eval_db.json").read_text())["models"]["state_aware"]["5"]
    assert five["n_cv_from_positions"] > 500 and five["n_cv"] == five["n_cv_from_positions"]
    assert 0 < five["median_vs_cv"] < 1 and 0.8 < five["coverage"] <= 1


def test_a_preamble_is_skipped_and_millimetres_are_scaled(tmp_path):
    path = tmp_path / "capture.csv"
    path.write_text("Take,flight-7,exported,2026-05-01\nFrame rate,120\n\n"
                    "frame;time [s];x [mm];y [mm];z [mm]\n"
                    + "".join(f"{k};{k / 120:.5f};{10.0 * k:.1f};-500;1500\n" for k in range(120)))
    name, samples, _, _ = _read(path)
    assert name == "csv" and len(samples) == 120
    e, n, u = LocalFrame(*ORIGIN).to_enu(samples[-1].lat_deg, samples[-1].lon_deg, samples[-1].alt_m)
    assert (float(e), float(n), float(u)) == pytest.approx((1.19, -0.5, 1.5), abs=1e-4)


def test_a_blank_separated_tum_trajectory(tmp_path):
    path = tmp_path / "stamped_groundtruth.txt"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n"
                    + "".join(f"{1540821844.0 + 0.01 * k:.6f}   {0.03 * k:.4f} 0.5 {1.0 + 0.001 * k:.4f} 0 0 0 1\n"
                              for k in range(300)))
    name, samples, report, source = _read(path)
    assert name == "csv" and len(samples) == 300 and "no_utc_time" not in report
    assert samples[0].t_s == pytest.approx(1540821844.0)
    e, n, u = LocalFrame(*ORIGIN).to_enu(samples[-1].lat_deg, samples[-1].lon_deg, samples[-1].alt_m)
    assert (float(e), float(n), float(u)) == pytest.approx((0.03 * 299, 0.5, 1.299), abs=1e-3)


def test_an_optitrack_motive_export_is_read_y_up_in_metres(tmp_path):
    """Motive's layout: metadata, type / name / id rows, Rotation-Position groups, then
    ``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z`` per rigid body; y-up, here in millimetres."""
    head = ["Format Version,1.23,Take Name,flight,Capture Frame Rate,100.000000,Rotation Type,Quaternion,"
            "Length Units,Millimeters,Coordinate Space,Global", "",
            ",,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Marker,Marker,Marker",
            ",,cf1,cf1,cf1,cf1,cf1,cf1,cf1,cf1:M1,cf1:M1,cf1:M1",
            ",,1,1,1,1,1,1,1,2,2,2",
            ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Position,Position,Position",
            "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,X,Y,Z"]
    rows = [f"{k},{k / 100:.6f},0,0,0,1,{20.0 * k:.1f},1500.0,{-10.0 * k:.1f},9,9,9" for k in range(200)]
    rows[50] = "50,0.500000,,,,,,,,,,"  # occluded: no position
    path = tmp_path / "Take 2026-05-01 Flight.csv"
    path.write_text("\n".join(head + rows) + "\n")
    name, samples, report, source = _read(path)
    assert name == "csv" and len(samples) == 199 and report["bad_record"] == 1
    assert source.position_sigma_m == {1: 0.0}
    e, n, u = LocalFrame(*ORIGIN).to_enu(samples[-1].lat_deg, samples[-1].lon_deg, samples[-1].alt_m)
    assert (float(e), float(n), float(u)) == pytest.approx((0.02 * 199, 0.01 * 199, 1.5), abs=1e-3)
    # cut mid-row: what came before, then one line
    path.write_text("\n".join(head + rows[:120]) + "\n120,1.200000,0,0")
    _, source = open_log(str(path))
    got = []
    with pytest.raises(LogFormatError, match="truncated Motive export"):
        got.extend(source.read(str(path), {}))
    assert len(got) == 119


def test_a_vicon_objects_export_is_read_from_frames_in_millimetres(tmp_path):
    lines = ["Objects", "100", ",,drone,,,,,", "Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ", ",,deg,deg,deg,mm,mm,mm"]
    lines += [f"{k + 1},0,0,0,0,{30.0 * k:.1f},-400,{1000 + 2.0 * k:.1f}" for k in range(150)]
    path = tmp_path / "vicon.csv"
    path.write_text("\n".join(lines) + "\n")
    name, samples, report, _ = _read(path)
    assert name == "csv" and len(samples) == 150 and report["no_utc_time"] == 1
    assert samples[1].t_s - samples[0].t_s == pytest.approx(0.01)
    e, n, u = LocalFrame(*ORIGIN).to_enu(samples[-1].lat_deg, samples[-1].lon_deg, samples[-1].alt_m)
    assert (float(e), float(n), float(u)) == pytest.approx((0.03 * 149, -0.4, 1.298), abs=1e-3)


def test_replay_position_sigma_overrides_the_source_and_is_checked(tmp_path):
    path, db = tmp_path / "track.csv", str(tmp_path / "t.db")
    assert _uavmon("sim", "--vehicles", "1", "--seed", "43", "--duration", "40", "--track-csv", str(path)).returncode == 0
    r = _uavmon("replay", str(path), "--db", db, "--position-sigma", "nan")
    assert r.returncode == 2 and r.stderr.strip().endswith("--position-sigma: must be 0..100 m, got nan")
    assert _uavmon("replay", str(path), "--db", db, "--position-sigma", str(GNSS_SIGMA_M)).returncode == 0
    with HistoryStore(db, create=False) as store:
        radii = store.arrays("predictions")["radius_m"]
    assert radii.min() >= math.sqrt(-math.log(0.05)) * GNSS_SIGMA_M - 0.01  # the receiver's floor, kept
