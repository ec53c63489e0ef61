"""State-recognition evaluation: formula (12) against the paper's own Table III, the two
causal scoring rules, scoring a history database against a simulator truth, the command."""

from __future__ import annotations

import argparse
import sqlite3

import numpy as np
import pytest

from monitor.errors import ConfigError, InputError
from monitor.evaluate_states import (
    PAPER_TABLE_III, add_arguments, alpha_f1, causal_truth, confusion, evaluate_database, run,
    scores,
)
from monitor.messages import FLIGHT_STATES

CLIMB, LEVEL, CIRCLE, TURN, DESCENT = range(5)


def f1_from_pr(p, r, alpha=0.7):
    # TP/(TP + α·FP + (1−α)·FN) with FP = TP(1/P − 1), FN = TP(1/R − 1)
    return 1.0 / (1.0 + alpha * (1.0 / p - 1.0) + (1.0 - alpha) * (1.0 / r - 1.0))


@pytest.mark.parametrize("part", ["train", "test"])
def test_formula_12_reproduces_the_papers_table(part):
    t = PAPER_TABLE_III[part]
    got = [100 * f1_from_pr(p / 100, r / 100) for p, r in zip(t["precision"], t["recall"])]
    matches = [abs(g - f) < 0.02 for g, f in zip(got, t["f1"])]
    # Eight of the ten printed figures follow; level and descent on the test set do not
    # follow from their own P and R with either weighting (typos in the paper).
    assert sum(matches) == (5 if part == "train" else 3)


def test_alpha_f1_by_hand():
    # TP 8, FP 2, FN 4: 8 / (8 + 0.7·2 + 0.3·4) = 8 / 10.6
    assert float(alpha_f1(8, 2, 4)) == pytest.approx(8 / 10.6)
    assert float(alpha_f1(5, 0, 0)) == 1.0


def test_scores_of_a_confusion_matrix():
    truth = [CLIMB] * 10 + [LEVEL] * 10
    pred = [CLIMB] * 8 + [LEVEL] * 2 + [LEVEL] * 9 + [CLIMB]
    c = confusion(truth, pred)
    assert c[CLIMB, CLIMB] == 8 and c[CLIMB, LEVEL] == 2 and c[LEVEL, CLIMB] == 1
    s = scores(c)
    assert s["precision"][CLIMB] == pytest.approx(8 / 9)
    assert s["recall"][CLIMB] == pytest.approx(0.8)
    assert s["f1"][CLIMB] == pytest.approx(8 / (8 + 0.7 * 1 + 0.3 * 2))
    assert np.isnan(s["precision"][CIRCLE])


def test_causal_rules():
    state = np.array([TURN, TURN, CIRCLE, CIRCLE, CIRCLE, LEVEL, CLIMB])
    pred = np.array([CIRCLE, TURN, TURN, TURN, LEVEL, LEVEL, LEVEL])
    seg_t = np.array([10.0, 10.0, 10.0, 40.0, 10.0, 3.0, 20.0])
    turned = np.array([90.0, 90.0, 120.0, 250.0, 100.0, 0.0, 0.0])
    keep, truth = causal_truth(state, pred, seg_t, turned, skip_s=6.0)
    assert keep.tolist() == [True, True, True, True, True, False, True]
    # In the first half revolution turn and circle are both right; past it only circle;
    # "level" is never right in a turn or circle.
    assert truth.tolist() == [CIRCLE, TURN, TURN, CIRCLE, CIRCLE, LEVEL, CLIMB]


@pytest.fixture(scope="module")
def sim_flight(tmp_path_factory):
    from monitor.sim import SimSpec, write_tlog

    folder = tmp_path_factory.mktemp("flight")
    path = folder / "f.tlog"
    truths = write_tlog(str(path), SimSpec(vehicles=2, seed=5, duration_s=120.0, rate_hz=5.0))
    return path, truths


def make_db(path, truths, corrupt_every=0, id_shift=0):
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE states (flight_id INTEGER, vehicle_id INTEGER, t REAL, state TEXT, confidence REAL)")
    for tr in truths:
        states = [str(s) for s in tr.state]
        for k, (t, s) in enumerate(zip(tr.t_unix_s, states)):
            if corrupt_every and k % corrupt_every == 0:
                s = "descent" if s != "descent" else "climb"
            con.execute("INSERT INTO states VALUES (1, ?, ?, ?, 0.9)", (tr.system_id + id_shift, float(t) + 0.05, s))
    con.commit()
    con.close()


def test_database_scored_against_truth(sim_flight, tmp_path):
    tlog, truths = sim_flight
    db = tmp_path / "perfect.db"
    make_db(db, truths)
    c = evaluate_database(str(db), str(tlog), skip_s=6.0)
    s = scores(c)
    present = c.sum(axis=1) > 0
    assert c.sum() > 0 and np.allclose(s["f1"][present], 1.0)
    db2 = tmp_path / "noisy.db"
    make_db(db2, truths, corrupt_every=10)
    c2 = evaluate_database(str(db2), str(tlog) + ".truth.csv", skip_s=6.0)
    assert 0.8 < np.trace(c2) / c2.sum() < 0.95


def test_database_errors(sim_flight, tmp_path):
    tlog, truths = sim_flight
    with pytest.raises(InputError):
        evaluate_database(str(tmp_path / "missing.db"), str(tlog), 6.0)
    db = tmp_path / "other.db"
    make_db(db, truths, id_shift=100)
    with pytest.raises(InputError, match="no state row matches"):
        evaluate_database(str(db), str(tlog), 6.0)


def parse(argv):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(argv)


def test_command_on_a_database(sim_flight, tmp_path, capsys):
    tlog, truths = sim_flight
    db = tmp_path / "h.db"
    make_db(db, truths)
    assert run(parse(["--db", str(db), "--truth", str(tlog), "--out", str(tmp_path / "out")])) == 0
    out = capsys.readouterr().out
    assert "precision" in out and "paper test" in out and "scoring rules" in out
    assert (tmp_path / "out" / "confusion_db.png").stat().st_size > 1000
    with pytest.raises(ConfigError):
        run(parse(["--db", str(db)]))


def test_command_on_test_flights(tmp_path, capsys):
    args = parse(["--no-train", "--test-flights", "1", "--duration", "120", "--jobs", "1",
                  "--out", str(tmp_path)])
    assert run(args) == 0
    out = capsys.readouterr().out
    assert "Test flights" in out and "F1 (alpha=0.7)" in out
    assert (tmp_path / "confusion_test.png").exists()
    for name in FLIGHT_STATES[:1]:
        assert name in out or "climbing" in out
