"""``uavmon replay`` on simulator logs: the same tables as live, deterministic, any link rate."""

from __future__ import annotations

import sqlite3
import subprocess
import sys

import pytest

from monitor.sim import SimSpec, write_tlog

TABLES = ("flights", "telemetry", "states", "predictions")


def replay(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "monitor.cli", "replay", *args],
                          capture_output=True, text=True, timeout=300)


def counts(db: str) -> dict[str, int]:
    con = sqlite3.connect(db)
    return {t: con.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in TABLES}


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("logs") / "fleet.tlog")
    write_tlog(path, SimSpec(vehicles=2, seed=21, duration_s=60.0))
    return path


@pytest.mark.parametrize("rate_hz", [10.0, 2.0], ids=["10Hz", "2Hz"])
def test_replay_fills_every_table(tmp_path, rate_hz):
    log = str(tmp_path / f"fleet-{rate_hz:g}.tlog")
    write_tlog(log, SimSpec(vehicles=2, seed=3, duration_s=60.0, rate_hz=rate_hz))
    db = str(tmp_path / "h.db")
    r = replay(log, "--db", db)
    assert r.returncode == 0, r.stderr
    n = counts(db)
    assert n["flights"] == 2
    # One cleaned sample, one state and one prediction per update (~60 s at rate_hz, 2 vehicles).
    expected = 2 * 60 * rate_hz
    assert n["telemetry"] > 0.8 * expected, n
    assert n["states"] == n["telemetry"]
    con = sqlite3.connect(db)
    horizons = {h for (h,) in con.execute("SELECT DISTINCT horizon_s FROM predictions")}
    assert {1.0, 3.0, 5.0} <= horizons
    states = {s for (s,) in con.execute("SELECT DISTINCT state FROM states")}
    assert states <= {"climb", "level", "circle", "turn", "descent"}
    # Replay time is the vehicle clock placed on the log's UNIX times: inside the log's span.
    t0, t1 = con.execute("SELECT min(t), max(t) FROM telemetry").fetchone()
    assert 1.7e9 - 1 <= t0 < t1 <= 1.7e9 + 70


def test_replay_is_deterministic(tmp_path, sim_log):
    a, b = str(tmp_path / "a.db"), str(tmp_path / "b.db")
    assert replay(sim_log, "--db", a).returncode == 0
    assert replay(sim_log, "--db", b).returncode == 0
    q = "SELECT vehicle_id, t, horizon_s, lat, lon, alt_m, radius_m FROM predictions ORDER BY 1, 2, 3"
    assert sqlite3.connect(a).execute(q).fetchall() == sqlite3.connect(b).execute(q).fetchall()


def test_truncated_log_keeps_what_was_read(tmp_path, sim_log):
    data = open(sim_log, "rb").read()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 7])  # mid-message
    db = str(tmp_path / "cut.db")
    r = replay(str(cut), "--db", db)
    assert r.returncode == 2
    assert len([l for l in r.stderr.splitlines() if l.strip()]) == 1 and "cut.tlog" in r.stderr
    assert counts(db)["predictions"] > 0
