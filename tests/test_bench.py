"""``uavmon bench ingest`` runs the real ingest (MAVSDK on loopback) and writes its table."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration


def test_bench_ingest_writes_a_row_per_fleet_size(tmp_path):
    out = tmp_path / "ingest.json"
    r = subprocess.run([sys.executable, "-m", "monitor.cli", "--log-level", "warning", "bench", "ingest",
                        "--vehicles", "1", "3", "--duration", "2", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    table = json.loads(out.read_text())
    assert [row["vehicles"] for row in table["rows"]] == [1, 3] and table["machine"]["cpus"] >= 1
    for row in table["rows"]:
        assert row["served"] == row["vehicles"]
        assert row["position_updates_delivered_per_s"] > 0.5 * row["position_updates_sent_per_s"]
        assert row["mavsdk_callback_drops"] == 0 and row["inbox_drops"] == 0 and row["cpu_cores"] > 0
