"""The benchmark commands run and print or write their tables (``bench ingest`` with the real MAVSDK
on loopback)."""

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


def test_bench_jitter_counts_the_gaps_of_busy_processes(tmp_path):
    out = tmp_path / "jitter.json"
    r = subprocess.run([sys.executable, "-m", "monitor.cli", "bench", "jitter", "--processes", "1", "2",
                        "--duration", "0.5", "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert [row["processes"] for row in rows] == [1, 2]
    for row in rows:
        assert 0.0 <= row["stopped_share"] < 1.0 and row["longest_gap_ms"] >= 0.0
        assert row["gaps_over_5_ms_per_min"] >= row["gaps_over_20_ms_per_min"] >= row["gaps_over_50_ms_per_min"]


def test_bench_predictor_repeats_the_flight_and_reports_the_fastest_pass():
    r = subprocess.run([sys.executable, "-m", "monitor.cli", "bench", "predictor", "--duration", "20",
                        "--repeat", "2"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "2 pass(es)" in r.stdout and "fastest pass" in r.stdout
    name, updates, mean, median, p99, best_mean, best_p99 = r.stdout.strip().splitlines()[-1].split()
    assert name == "default" and int(updates) > 100
    assert 0 < float(best_mean) <= float(mean) and 0 < float(best_p99) <= float(p99)


def test_bench_predictor_times_the_whole_update_with_pipeline():
    r = subprocess.run([sys.executable, "-m", "monitor.cli", "bench", "predictor", "--pipeline", "--duration", "20",
                        "--repeat", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "the whole update" in r.stdout and r.stdout.strip().splitlines()[-1].split()[0] == "default"


def test_bench_service_load_sends_each_vehicle_at_its_own_phase():
    from monitor.bench.service import _datagrams

    own, sent = _datagrams(6, 2.0, 10.0, seed=3)
    same, sent_same = _datagrams(6, 2.0, 10.0, seed=3, synchronized=True)
    assert sent == sent_same > 0
    assert sorted((sid, data) for _, sid, data in own) == sorted((sid, data) for _, sid, data in same)
    assert {round(t * 10.0, 9) % 1.0 for t, _, _ in same} == {0.0}  # all at the tick
    phases = {sid: round(t % 0.1, 9) for t, sid, _ in own}
    assert len(set(phases.values())) == 6  # one phase per vehicle, kept from tick to tick
    assert all(round(t % 0.1, 9) == phases[sid] for t, sid, _ in own)
