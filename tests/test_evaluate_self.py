"""``uavmon evaluate prediction --db`` on a replayed log with no known truth."""

from __future__ import annotations

import json
import subprocess
import sys

from monitor.sim import SimSpec, write_tlog


def uavmon(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "monitor.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_scores_predictions_against_the_logs_own_positions_beside_cv(tmp_path):
    log, db, out = str(tmp_path / "f.tlog"), str(tmp_path / "f.db"), tmp_path / "eval"
    write_tlog(log, SimSpec(vehicles=1, seed=31, duration_s=90.0))
    assert uavmon("replay", log, "--db", db).returncode == 0
    r = uavmon("evaluate", "prediction", "--db", db, "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "constant velocity" in r.stdout
    result = json.loads((out / "prediction_eval_db.json").read_text())
    rows = result["models"]["state_aware"]
    assert {"1", "3", "5", "10"} <= set(rows)
    five = rows["5"]
    assert five["n"] > 500 and five["n_cv"] > 500
    assert 0 < five["median_m"] < 50 and 0 < five["median_vs_cv"] < 2 and 0.5 < five["coverage"] <= 1


def test_truth_without_db_is_one_line(tmp_path):
    r = uavmon("evaluate", "prediction", "--truth", str(tmp_path / "x.tlog"))
    assert r.returncode == 2 and "--truth needs --db" in r.stderr


def test_the_moving_rows_leave_out_the_time_on_the_ground(tmp_path):
    """A real log spends much of its time parked, where every model is right: the moving rows
    score only the predictions made while the positions covered 1 m/s or more."""
    from tests.test_sources import ALT0, BOOT_UNIX, LAT0, LON0, M_PER_DEG_LAT, Tlog, attitude, gpi, heartbeat

    log = Tlog(tmp_path / "parked-then-flying.tlog")
    for k in range(600):  # 60 s parked, then 60 s north at 8 m/s, 5 Hz
        boot = 10.0 + 0.2 * k
        flying = boot - 70.0
        north = 8.0 * max(flying, 0.0)
        if k % 5 == 0:
            log.add(BOOT_UNIX + boot, 1, 1, heartbeat())
        log.add(BOOT_UNIX + boot, 1, 1, gpi(boot, LAT0 + north / M_PER_DEG_LAT, LON0, ALT0,
                                            vn=8.0 if flying > 0 else 0.0))
        log.add(BOOT_UNIX + boot, 1, 1, attitude(boot))
    db, out = str(tmp_path / "f.db"), tmp_path / "eval"
    assert uavmon("replay", log.write(), "--db", db).returncode == 0
    r = uavmon("evaluate", "prediction", "--db", db, "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "moving (at least 1 m/s over the newest second)" in r.stdout
    five = json.loads((out / "prediction_eval_db.json").read_text())["models"]["state_aware"]["5"]
    moving = five["moving"]
    # From 0.2 s after take-off (1.6 m in the newest second) to 5 s before the log ends.
    assert abs(moving["n"] - ((125.0 - 70.2) / 0.2)) <= 3 and five["n"] > 500, (moving["n"], five["n"])
    assert moving["n_cv"] == moving["n"] and moving["coverage"] > 0.9
