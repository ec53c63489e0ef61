"""``uavmon evaluate prediction``: scoring, the table, the figures, the database mode, and
the coverage of the shipped calibration on a small held-out set."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from monitor import evaluate_prediction as ev
from monitor.envelope import DEFAULT_ENVELOPE_PATH
from monitor.errors import ConfigError, InputError
from monitor.messages import FLIGHT_STATES

FAST = ("constant_velocity", "coordinated_turn", "state_aware", "state_aware_nostate")


@pytest.fixture(scope="module")
def small_run():
    flights = ev.sim_flights(1, 9100, "test", vehicles=2, duration_s=90.0, rates_hz=(5.0,))
    rec = ev.collect(flights, FAST, stride_s=1.0)
    return rec, rec.arrays()


def test_records_hold_every_variant_at_every_prediction_time(small_run):
    rec, arr = small_run
    n = len(arr["t"])
    assert n > 60
    assert arr["truth"].shape == (n, len(rec.horizons_s), 3)
    for v in FAST:
        assert arr[f"c:{v}"].shape == (n, len(rec.horizons_s), 3)
        assert np.all(arr[f"r:{v}"] > 0)
    assert set(arr["truth_state"]) <= set(FLIGHT_STATES)
    # The truth ends with the flight: late horizons are NaN there, never wrong numbers.
    assert np.isnan(arr["truth"][-1, -1]).all()
    # Each variant's fleet factor, learnt over the flights, is kept for the report.
    for v in FAST:
        fleet = rec.fleet[v]
        assert fleet["horizons_s"] == list(rec.horizons_s)
        assert all(1.0 <= f <= 2.0 for row in fleet["by_confidence"].values() for f in row)


def test_summary_table_and_ratios(small_run):
    rec, arr = small_run
    summary = ev.summarise(arr, rec.horizons_s, FAST)
    for v in FAST:
        row = summary["variants"][v]
        assert row["fde_1s"] <= row["fde_5s"] <= row["fde_10s"]
        assert row["ade_5s"] <= row["fde_5s"] + 1e-9 or row["ade_5s"] > 0
        assert 0.0 <= summary["coverage"][v]["all"]["5"] <= 1.0
    r = summary["ratios"]
    assert r["best_single_baseline"] == "coordinated_turn"
    assert math.isclose(r["vs_cv_5s"], summary["variants"]["state_aware"]["fde_5s"]
                        / summary["variants"]["constant_velocity"]["fde_5s"])
    summary["fleet_factor"] = rec.fleet["state_aware"]
    text = ev.format_table(summary)
    assert "Figure 8" in text and "state_aware" in text and "recognition" in text
    assert "fleet factor after the last flight" in text and ">=0.99" in text
    cov = summary["coverage"]["state_aware"]
    listed = {(c["by"], c["state"], c["horizon_s"]) for c in cov["out_of_band"]}
    for key in ("truth_state", "state"):
        for s in FLIGHT_STATES:
            for h in range(1, 11):
                share = cov[key][s][f"{h:g}"]
                out = share < ev.COVERAGE_BAND[0] or share > ev.COVERAGE_BAND[1]
                assert ((key, s, h) in listed) == out, (key, s, h, share)
    for c in cov["out_of_band"]:
        assert c["interval90"][0] <= c["coverage"] <= c["interval90"][1] and 1 <= c["vehicles"] <= 2


def test_a_cells_interval_comes_from_its_vehicles_not_its_predictions():
    vehicles = np.repeat(np.arange(10), 100)
    alike = np.tile(np.arange(100) < 95, 10)  # every vehicle covered 95 %
    assert ev.vehicle_interval(alike, vehicles) == pytest.approx((0.95, 0.95))
    one_biased = np.ones(1000, bool)
    one_biased[:100] = False  # one receiver's bias: that vehicle is missed all flight
    lo, hi = ev.vehicle_interval(one_biased, vehicles)
    assert lo < 0.85 and hi == 1.0  # 0.9 overall, but the draws without it reach 100 %


def test_formula_26_is_the_mean_distance_over_the_path():
    hs = np.array([1.0, 2.0])
    truth = np.zeros((2, 2, 3))
    centres = np.zeros((2, 2, 3))
    centres[0, :, 0] = [3.0, 4.0]
    centres[1, :, 0] = [1.0, 1.0]
    arr = {"t": np.arange(2.0), "truth": truth, "c:m": centres, "r:m": np.full((2, 2), 2.0),
           "truth_state": np.array(["level", "turn"]), "state": np.array(["level", "level"])}
    s = ev.summarise(arr, hs, ["m"])
    assert s["variants"]["m"]["mu_m"] == pytest.approx((3.5 + 1.0) / 2)
    assert s["by_state"]["m"]["truth_state"]["level"] == pytest.approx(3.5)
    assert s["variants"]["m"]["fde_1s"] == pytest.approx(2.0)


def test_figures_are_written(small_run, tmp_path):
    rec, arr = small_run
    summary = ev.summarise(arr, rec.horizons_s, FAST)
    written = ev.plot_figures(arr, rec.horizons_s, summary, tmp_path, FAST)
    assert (tmp_path / "fig8_error_by_state.png").stat().st_size > 1000
    assert any("fig6_paths_state_aware" in p for p in written)


@pytest.mark.skipif(not DEFAULT_ENVELOPE_PATH.is_file(), reason="no shipped calibration")
def test_shipped_calibration_covers_a_held_out_flight_within_a_loose_band():
    flights = ev.sim_flights(2, 9300, "test", vehicles=2, duration_s=150.0, rates_hz=(10.0, 4.0))
    rec = ev.collect(flights, ("state_aware",), stride_s=0.5)
    arr = rec.arrays()
    s = ev.summarise(arr, rec.horizons_s, ("state_aware",))
    for h in ("1", "3", "5", "10"):
        assert 0.85 <= s["coverage"]["state_aware"]["all"][h] <= 1.0, (h, s["coverage"]["state_aware"]["all"])


def test_cli_rejects_bad_options():
    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    with pytest.raises(ConfigError):
        ev.run(p.parse_args(["--variants", "nope"]))
    with pytest.raises(ConfigError):
        ev.run(p.parse_args(["--truth", "x.tlog"]))
    with pytest.raises(ConfigError, match="rate"):  # refused by the simulator's spec, at once
        ev.run(p.parse_args(["--rates", "0.1", "--flights", "1", "--no-plots", "--out", "/nonexistent"]))
    with pytest.raises(InputError):  # --db alone scores against the log itself: it must exist
        ev.run(p.parse_args(["--db", "no-such.db"]))


def test_scenario_option_picks_the_flights_and_keeps_the_default():
    from monitor.sim import SimSpec

    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    assert p.parse_args([]).scenario == "random"
    assert p.parse_args(["--scenario", "waypoints"]).scenario == "waypoints"
    with pytest.raises(SystemExit):
        p.parse_args(["--scenario", "breach"])
    spec, _ = next(ev.sim_flights(1, 9100, "test", duration_s=30.0))
    # The default flights are the ones made before the option existed.
    assert spec == SimSpec(vehicles=2, seed=9100, duration_s=30.0, rate_hz=10.0,
                           vehicle_types=("multicopter", "fixed_wing"), param_ranges="test",
                           zero_velocity=False, sysid_base=1)
    spec_w, (_, truths) = next(ev.sim_flights(1, 9100, "test", duration_s=30.0,
                                              scenario="waypoints"))
    assert spec_w.scenario == "waypoints" and len(truths) == 2
    summary = {"n_prediction_times": 0, "n_by_truth_state": {s: 0 for s in FLIGHT_STATES},
               "state_accuracy": math.nan, "variants": {}, "by_state": {}, "coverage": {},
               "flights": {"n": 1, "seed": 9100, "param_ranges": "test", "scenario": "waypoints"}}
    assert ev.format_table(summary).splitlines()[0].startswith(
        "simulated flights: scenario waypoints, 1 from seed 9100")


def test_db_mode_scores_a_replayed_tlog(tmp_path):
    from monitor import config as config_mod
    from monitor.replay import replay_file
    from monitor.sim import SimSpec, write_tlog
    from monitor.store import HistoryStore

    tlog = str(tmp_path / "flight.tlog")
    write_tlog(tlog, SimSpec(vehicles=1, seed=77, duration_s=60.0, rate_hz=5.0))
    db = str(tmp_path / "h.db")
    cfg = config_mod.replace(config_mod.load(None), pipeline={"predictor": "default"})
    with HistoryStore(db) as store:
        replay_file(tlog, store, cfg, [], {})
    result = ev.evaluate_db(db, tlog)
    rows = result["models"]["state_aware"]
    assert set(rows) >= {"1", "3", "5"}
    assert rows["1"]["fde_m"] < rows["5"]["fde_m"] < 100.0
    assert 0.0 <= rows["5"]["coverage"] <= 1.0
    p = argparse.ArgumentParser()
    ev.add_arguments(p)
    assert ev.run(p.parse_args(["--db", db, "--truth", tlog, "--out", str(tmp_path / "o")])) == 0
    assert json.loads((tmp_path / "o" / "prediction_eval_db.json").read_text())["models"]
    with pytest.raises(InputError):
        ev.evaluate_db(db, str(tmp_path / "absent.tlog"))
