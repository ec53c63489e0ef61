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
