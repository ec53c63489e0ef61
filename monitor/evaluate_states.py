"""``uavmon evaluate states``: the paper's Table III and Figure 4 for the state classifier.

In: a model file (default the shipped one); simulated training flights (regenerated from
the seed and sizes in the model's header), simulated test flights, or a history database
with a simulator truth sidecar. Out: per-state precision, recall and α-weighted F1 printed
beside the paper's figures; confusion-matrix heat maps (PNG) in ``--out``.

Sets:

* **train** / **held-out**: the model's own labelled windows (80 %/20 % of the windows
  drawn by ``uavmon train states``), classified window by window by the DAG (no
  hysteresis), against their training labels — the paper's training and test sets.
* **test flights**: ``--test-flights`` flights generated with other seeds and the
  simulator's ``"test"`` parameter ranges, run through the whole service path
  (MAVLink → convert → preprocess → ``DagSvmClassifier`` with its hysteresis) and scored
  at *every* update, as a causal monitor must be scored:

  1. updates less than ``--skip`` seconds (default 6 s: the 4 s window plus the
     vehicle's response lag) after a true change of state are left out;
  2. in the first half revolution of a turn or a circle segment
     (``seg_turned_deg < 180``), "turn" and "circle" are both right (until the heading
     has turned half a revolution they are the same manoeuvre so far).

* ``--degrade attitude,pressure,velocity,imu,yaw``: the test flights with that telemetry
  removed (or the yaw held), for robustness to vehicles that send less;
* ``--db FILE --truth LOG.tlog`` (or the ``.truth.csv``): the ``states`` table of a history
  database (``vehicle_id`` = MAVLink system id, ``t`` UNIX s) scored against the simulator
  truth with the same two rules, matched by vehicle and nearest truth time (within 0.6 s).

α-weighted F1, formula (12) with α = 0.7: ``F = TP / (TP + α·FP + (1 − α)·FN)``. As printed,
formula (12) puts α on FN, but the paper's own Table III figures follow from its stated
intent ("the weight for the accuracy [precision] rate should be greater"), i.e. α on FP:
e.g. circling, training P = 96.13 %, R = 93.25 % gives 95.25 % only that way. We follow
the figures.
"""

from __future__ import annotations

import argparse
import math
import os
import sqlite3
import time
from pathlib import Path

import numpy as np

from .errors import ConfigError, InputError
from .messages import FLIGHT_STATES

ALPHA = 0.7
DEFAULT_SKIP_S = 6.0
DEFAULT_TEST_FLIGHTS = 16
DEFAULT_TEST_SEED = 77

#: Paper Table III (per state in FLIGHT_STATES order): precision, recall, F1 (%).
PAPER_TABLE_III = {
    "train": {"precision": (97.54, 97.41, 96.13, 95.46, 98.02),
              "recall": (99.25, 98.63, 93.25, 94.63, 98.88),
              "f1": (98.05, 97.77, 95.25, 95.21, 98.27)},
    "test": {"precision": (92.65, 89.47, 84.04, 82.74, 92.57),
             "recall": (94.50, 93.50, 79.00, 81.50, 93.50),
             "f1": (93.20, 90.94, 82.46, 82.36, 92.58)},
}


# ---------------------------------------------------------------------------------------
# Scores
# ---------------------------------------------------------------------------------------

def confusion(truth: np.ndarray, predicted: np.ndarray, n: int = len(FLIGHT_STATES)) -> np.ndarray:
    """Counts ``C[true, predicted]``."""
    c = np.zeros((n, n), dtype=int)
    np.add.at(c, (np.asarray(truth, int), np.asarray(predicted, int)), 1)
    return c


def alpha_f1(tp, fp, fn, alpha: float = ALPHA):
    """Formula (12) as the paper's figures use it: ``TP / (TP + α·FP + (1 − α)·FN)``."""
    tp, fp, fn = (np.asarray(v, dtype=float) for v in (tp, fp, fn))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(tp + fp + fn > 0, tp / (tp + alpha * fp + (1 - alpha) * fn), np.nan)


def scores(c: np.ndarray, alpha: float = ALPHA) -> dict[str, np.ndarray]:
    """Per-state precision, recall and α-F1 (fractions) of a confusion matrix."""
    tp = np.diag(c).astype(float)
    fp = c.sum(axis=0) - tp
    fn = c.sum(axis=1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(tp + fp > 0, tp / (tp + fp), np.nan)
        recall = np.where(tp + fn > 0, tp / (tp + fn), np.nan)
    return {"precision": precision, "recall": recall, "f1": alpha_f1(tp, fp, fn, alpha),
            "support": c.sum(axis=1)}


def causal_truth(state: np.ndarray, predicted: np.ndarray, seg_t_s: np.ndarray,
                 turned_deg: np.ndarray, skip_s: float = DEFAULT_SKIP_S):
    """Apply the two scoring rules: (kept mask, effective truth).

    Rule 1 drops updates with ``seg_t_s < skip_s``; rule 2 makes "turn" and "circle" both
    right in the first half revolution of a turn or circle segment.
    """
    circle, turn = FLIGHT_STATES.index("circle"), FLIGHT_STATES.index("turn")
    truth = np.asarray(state, int).copy()
    pred = np.asarray(predicted, int)
    early = np.isin(truth, (circle, turn)) & (np.asarray(turned_deg) < 180.0) & np.isin(pred, (circle, turn))
    truth[early] = pred[early]
    keep = np.asarray(seg_t_s) >= skip_s
    return keep, truth


# ---------------------------------------------------------------------------------------
# Printing and figures
# ---------------------------------------------------------------------------------------

def format_table(title: str, c: np.ndarray, paper: str | None) -> str:
    s = scores(c)
    names = ("climbing", "level flight", "circling", "turning", "descending")
    w = 14
    lines = [title, "  " + "".ljust(28) + "".join(n.rjust(w) for n in names)]
    for key, label in (("precision", "precision"), ("recall", "recall"), ("f1", "F1 (alpha=0.7)")):
        lines.append("  " + label.ljust(28) + "".join(
            (f"{100 * v:.2f}%" if math.isfinite(v) else "-").rjust(w) for v in s[key]))
        if paper:
            lines.append("  " + f"  paper {paper}".ljust(28) + "".join(
                f"{v:.2f}%".rjust(w) for v in PAPER_TABLE_III[paper][key]))
    lines.append("  " + "windows (true)".ljust(28) + "".join(str(int(v)).rjust(w) for v in s["support"]))
    return "\n".join(lines)


def heat_map(c: np.ndarray, title: str, path: Path) -> None:
    """Confusion-matrix heat map (rows: true state, columns: recognised), like Figure 4."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frac = c / np.maximum(c.sum(axis=1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(5.6, 4.8), dpi=110)
    im = ax.imshow(frac, cmap="Blues", vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(FLIGHT_STATES)), FLIGHT_STATES, rotation=30)
    ax.set_yticks(range(len(FLIGHT_STATES)), FLIGHT_STATES)
    ax.set_xlabel("recognised state")
    ax.set_ylabel("true state")
    ax.set_title(title, fontsize=10)
    for i in range(len(FLIGHT_STATES)):
        for j in range(len(FLIGHT_STATES)):
            ax.text(j, i, f"{c[i, j]}", ha="center", va="center", fontsize=8,
                    color="white" if frac[i, j] > 0.5 else "black")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------
# The sets
# ---------------------------------------------------------------------------------------

def evaluate_training_windows(model, jobs: int, log=print):
    """(train confusion, held-out confusion) on the model's own windows, regenerated."""
    from .train_states import TrainingPlan, training_windows

    tr = model.header.get("training", {})
    plan = TrainingPlan(seed=int(model.header.get("seed", 3)), per_state=int(tr.get("per_state", 1500)),
                        flights=int(tr.get("flights", 40)), duration_s=float(tr.get("duration_s", 600.0)),
                        skip_s=float(tr.get("skip_s", 6.0)), C=float(model.header.get("C", 10.0)))
    log(f"regenerating the training windows ({plan.command()}) ...")
    updates, labels, chosen, itr, iheld, _ = training_windows(plan, jobs)
    X, y = updates.X[chosen], labels[chosen]
    pred = model.predict_batch(X)
    return confusion(y[itr], pred[itr]), confusion(y[iheld], pred[iheld])


def evaluate_test_flights(model_path: str, n_flights: int, seed: int, skip_s: float, jobs: int,
                          classifier_options: dict, duration_s: float = 600.0, log=print,
                          degrade: tuple[str, ...] = ()):
    """Confusion of the full classifier on unseen test flights, and the raw updates."""
    from .train_states import flight_specs, run_flights

    specs = flight_specs(n_flights, seed, "test", duration_s)
    log(f"simulating {n_flights} test flights (seed {seed}, param_ranges=test"
        + (f", without {', '.join(degrade)}" if degrade else "") + ") ...")
    u = run_flights(specs, jobs=jobs, model_path=model_path, classifier_options=classifier_options,
                    degrade=degrade)
    keep, truth = causal_truth(u.state, u.predicted, u.seg_t_s, u.turned_deg, skip_s)
    return confusion(truth[keep], u.predicted[keep]), u


def evaluate_database(db_path: str, truth_path: str, skip_s: float) -> np.ndarray:
    """Confusion of a history database's ``states`` table against a simulator truth."""
    from .sim import read_truth

    if not os.path.exists(db_path):
        raise InputError(f"{db_path}: no such database")
    try:
        truths = read_truth(truth_path)
    except FileNotFoundError:
        raise InputError(f"{truth_path}: no truth sidecar found") from None
    if not any(np.isin(tr.state, FLIGHT_STATES).any() for tr in truths):
        raise InputError(f"{truth_path}: its truth has no flight states (an ArduPilot SITL log's "
                         "SIMSTATE gives positions only)")
    try:
        con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
        rows = con.execute("SELECT vehicle_id, t, state FROM states ORDER BY vehicle_id, t").fetchall()
        con.close()
    except sqlite3.Error as e:
        raise InputError(f"{db_path}: cannot read its states table ({e})") from e
    if not rows:
        raise InputError(f"{db_path}: the states table is empty")
    by_id = {tr.system_id: tr for tr in truths}
    vid = np.array([r[0] for r in rows], dtype=int)
    t = np.array([r[1] for r in rows], dtype=float)
    names = [r[2] for r in rows]
    unknown = sorted({n for n in names if n not in FLIGHT_STATES})
    if unknown:
        raise InputError(f"{db_path}: unknown states in the states table: {', '.join(unknown)}")
    pred = np.array([FLIGHT_STATES.index(n) for n in names], dtype=int)
    state, seg_t, turned, ok = (np.zeros(len(t), int), np.zeros(len(t)), np.zeros(len(t)),
                                np.zeros(len(t), bool))
    for sid, tr in by_id.items():
        m = vid == sid
        if not m.any():
            continue
        tt = tr.t_unix_s
        i = np.clip(np.searchsorted(tt, t[m]), 1, len(tt) - 1)
        j = np.where(np.abs(tt[i - 1] - t[m]) <= np.abs(tt[i] - t[m]), i - 1, i)
        state[m] = [FLIGHT_STATES.index(str(s)) for s in tr.state[j]]
        seg_t[m] = tr.seg_t_s[j]
        turned[m] = tr.seg_turned_deg[j]
        ok[m] = np.abs(tt[j] - t[m]) <= 0.6
    if not ok.any():
        raise InputError(f"{db_path}: no state row matches the truth of {truth_path} "
                         "(vehicle ids or times differ)")
    keep, truth = causal_truth(state, pred, seg_t, turned, skip_s)
    keep &= ok
    return confusion(truth[keep], pred[keep])


# ---------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------

RULES = (f"scoring rules: updates within --skip seconds after a true change of state are left "
         f"out; in the first half revolution of a turn or circle segment, turn and circle are "
         f"both right. F1 = TP/(TP + {ALPHA}*FP + {1 - ALPHA:.1f}*FN) (formula (12), alpha on "
         f"precision as in the paper's figures).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="", help="model file (.npz; default: the shipped model)")
    parser.add_argument("--out", default="state-eval", help="folder for the heat maps (PNG)")
    parser.add_argument("--test-flights", type=int, default=DEFAULT_TEST_FLIGHTS)
    parser.add_argument("--test-seed", type=int, default=DEFAULT_TEST_SEED)
    parser.add_argument("--duration", type=float, default=600.0, help="seconds per test flight")
    parser.add_argument("--skip", type=float, default=DEFAULT_SKIP_S,
                        help="seconds after a true change of state left out of the scores")
    parser.add_argument("--no-train", action="store_true",
                        help="do not regenerate and score the training windows")
    parser.add_argument("--hysteresis-updates", type=int, default=3)
    parser.add_argument("--degrade", default="",
                        help="telemetry removed from the test flights, comma-separated: "
                             "attitude, pressure, velocity, imu, yaw (robustness)")
    parser.add_argument("--db", default="", help="history database whose states table is scored")
    parser.add_argument("--truth", default="", help="simulator .tlog or .truth.csv for --db")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))


def run(args: argparse.Namespace) -> int:
    from plugins.dagsvm import load_model

    out = Path(args.out)
    if bool(args.db) != bool(args.truth):
        raise ConfigError("evaluate states: --db and --truth go together")
    if args.skip < 0 or args.test_flights < 0:
        raise ConfigError("evaluate states: --skip and --test-flights must be >= 0")
    from .train_states import DEGRADE_FIELDS

    degrade = tuple(d.strip() for d in args.degrade.split(",") if d.strip())
    unknown = [d for d in degrade if d not in DEGRADE_FIELDS]
    if unknown:
        raise ConfigError(f"evaluate states: unknown --degrade {', '.join(unknown)} "
                          f"(choices: {', '.join(DEGRADE_FIELDS)})")
    print(RULES)
    if args.db:
        c = evaluate_database(args.db, args.truth, args.skip)
        print(format_table(f"\n{args.db} against {args.truth} ({int(c.sum())} updates scored)", c, "test"))
        heat_map(c, f"{Path(args.db).name}: states vs truth", out / "confusion_db.png")
        print(f"\nheat map: {out / 'confusion_db.png'}")
        return 0
    model = load_model(args.model)
    print(f"model {model.path}: {model.n_components} principal components, "
          f"trained by: {model.header.get('command', '?')}")
    t0 = time.perf_counter()
    written = []
    if not args.no_train:
        c_train, c_held = evaluate_training_windows(model, max(1, args.jobs))
        print(format_table("\nTraining set (80 % of the labelled windows; DAG per window)", c_train, "train"))
        print(format_table("\nHeld-out set (the other 20 %; DAG per window)", c_held, "test"))
        heat_map(c_train, "training set", out / "confusion_train.png")
        heat_map(c_held, "held-out 20 %", out / "confusion_heldout.png")
        written += [out / "confusion_train.png", out / "confusion_heldout.png"]
    if args.test_flights:
        c_test, u = evaluate_test_flights(
            model.path, args.test_flights, args.test_seed, args.skip, max(1, args.jobs),
            {"hysteresis_updates": args.hysteresis_updates}, args.duration, degrade=degrade)
        print(format_table(
            f"\nTest flights ({args.test_flights} flights, seed {args.test_seed}, parameter ranges "
            f"'test'{', without ' + '+'.join(degrade) if degrade else ''}; every update with "
            f"hysteresis; {int(c_test.sum())} of {len(u.t_s)} updates scored)",
            c_test, "test"))
        heat_map(c_test, "unseen test flights (causal scoring)", out / "confusion_test.png")
        written.append(out / "confusion_test.png")
        f1 = scores(c_test)["f1"]
        worst = int(np.nanargmin(f1))
        print(f"\nlowest test F1: {FLIGHT_STATES[worst]} {100 * f1[worst]:.2f}% "
              f"({'meets' if np.nanmin(f1) >= 0.95 else 'below'} the 0.95 target)")
    print(f"heat maps: {', '.join(str(p) for p in written)}  ({time.perf_counter() - t0:.0f} s)")
    return 0
