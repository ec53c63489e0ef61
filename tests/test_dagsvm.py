"""The DAG-SVM classifier: numpy decisions equal scikit-learn's, the DAG walks four nodes,
model files are refused with one clear line, models are shared, hysteresis holds."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from monitor import registry
from monitor.errors import ConfigError, ModelFileError
from monitor.features import FEATURE_NAMES
from monitor.messages import FLIGHT_STATES
from monitor.train_states import fit_model
from plugins.dagsvm import (
    PAIR_INDEX, PAIRS, DagSvmClassifier, default_model_path, header_path, load_model, save_model,
)

N_FEAT = len(FEATURE_NAMES)


def synthetic_set(n_per_state=60, seed=0, centres=None):
    rng = np.random.default_rng(seed)
    if centres is None:
        centres = rng.normal(0, 3.0, (len(FLIGHT_STATES), N_FEAT))
    X = np.concatenate([c + rng.normal(0, 1.5, (n_per_state, N_FEAT)) for c in centres])
    y = np.repeat(np.arange(len(FLIGHT_STATES)), n_per_state)
    return X, y, centres


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    X, y, centres = synthetic_set()
    Xc, yc, _ = synthetic_set(20, seed=1, centres=centres)
    estimators = []
    arrays, info = fit_model(X, y, Xc, yc, seed=0, estimators=estimators)
    path = tmp_path_factory.mktemp("model") / "states.npz"
    save_model(path, {"window_s": 4.0, "seed": 0, "command": "test", **info}, **arrays)
    return dict(path=str(path), X=X, y=y, centres=centres, estimators=estimators, info=info)


def test_numpy_decisions_equal_scikit_learn(small_model):
    model = load_model(small_model["path"])
    Y = model.project(small_model["X"])
    for p, svc in enumerate(small_model["estimators"]):
        expected = svc.decision_function(Y)
        got = np.array([model.pairs[p].decision(y) for y in Y])
        assert got == pytest.approx(expected, abs=1e-9)
        assert model.pairs[p].decision_batch(Y) == pytest.approx(expected, abs=1e-9)
        # f > 0 means the pair's second state, as scikit-learn's classes_[1].
        assert list(svc.classes_) == [0, 1]


def test_dag_walks_four_nodes_and_matches_a_manual_walk(small_model):
    model = load_model(small_model["path"])
    Y = model.project(small_model["X"])
    est = small_model["estimators"]
    for y in Y[::7]:
        winner, conf, path = model.dag(y)
        assert len(path) == 4
        remaining = list(range(5))
        while len(remaining) > 1:
            i, j = remaining[0], remaining[-1]
            f = est[PAIR_INDEX[(i, j)]].decision_function(y[None, :])[0]
            remaining.remove(j if f <= 0 else i)
        assert winner == remaining[0]
        assert 0.0 <= conf <= 1.0
    assert np.array_equal(model.predict_batch(small_model["X"]),
                          [model.dag(y)[0] for y in Y])


def test_dag_recognises_the_synthetic_classes(small_model):
    model = load_model(small_model["path"])
    pred = model.predict_batch(small_model["X"])
    assert np.mean(pred == small_model["y"]) > 0.95


def test_model_file_layout(small_model):
    header = json.loads(header_path(small_model["path"]).read_text())
    assert header["format_version"] == 1 and header["features"] == list(FEATURE_NAMES)
    assert header["states"] == list(FLIGHT_STATES) and header["pairs"] == [list(p) for p in PAIRS]
    with np.load(small_model["path"], allow_pickle=False) as z:
        names = set(z.files)
        k = z["pca_components"].shape[0]
        assert z["sv_pool"].shape[1] == k + 1
    assert {"scaler_mean", "scaler_scale", "pca_mean", "pca_components", "extra_weights",
            "sv_pool", "intercepts", "gammas", "platt"} <= names
    assert {f"pair{p}_coef" for p in range(10)} <= names
    assert header["n_components"] == small_model["info"]["n_components"]


def test_models_are_shared_per_path(small_model):
    a = DagSvmClassifier(model=small_model["path"])
    b = DagSvmClassifier(model=small_model["path"])
    assert a.model is b.model
    assert a.features is not b.features  # per-vehicle state stays per vehicle


def _copy(small_model, tmp_path, name="m.npz"):
    src = small_model["path"]
    dst = tmp_path / name
    dst.write_bytes(open(src, "rb").read())
    header_path(dst).write_text(header_path(src).read_text())
    return dst


def _rewrite(dst, header_change=None, array_change=None):
    header = json.loads(header_path(dst).read_text())
    if array_change:
        with np.load(dst, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        array_change(arrays)
        np.savez(dst, **arrays)
        header.pop("npz_sha256", None)
    if header_change:
        header_change(header)
    header_path(dst).write_text(json.dumps(header))


def _one_line_error(path):
    with pytest.raises(ModelFileError) as err:
        load_model(path)
    text = str(err.value)
    assert "\n" not in text and str(path) in text
    return text


def test_missing_model(tmp_path):
    assert "not found" in _one_line_error(tmp_path / "nope.npz")


def test_missing_header(small_model, tmp_path):
    dst = _copy(small_model, tmp_path)
    header_path(dst).unlink()
    assert "header" in _one_line_error(dst)


def test_truncated_model(small_model, tmp_path):
    dst = _copy(small_model, tmp_path)
    data = dst.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    assert "truncated" in _one_line_error(dst)
    # Without the checksum in the header the archive itself is found damaged.
    _rewrite(dst, header_change=lambda h: h.pop("npz_sha256"))
    assert "truncated or not an npz" in _one_line_error(dst)


def test_other_format_version(small_model, tmp_path):
    dst = _copy(small_model, tmp_path)
    _rewrite(dst, header_change=lambda h: h.update(format_version=99))
    assert "format version 99" in _one_line_error(dst)


def test_other_feature_list(small_model, tmp_path):
    dst = _copy(small_model, tmp_path)
    _rewrite(dst, header_change=lambda h: h.update(features=h["features"][:-1]))
    assert "feature list" in _one_line_error(dst)


@pytest.mark.parametrize("name, bad", [
    ("scaler_mean", lambda a: a["scaler_mean"][:-1]),
    ("pca_components", lambda a: a["pca_components"][:, :-1]),
    ("sv_pool", lambda a: a["sv_pool"][:, :-1]),
    ("pair3_coef", lambda a: a["pair3_coef"][:-1]),
    ("gammas", lambda a: -a["gammas"]),
    ("intercepts", lambda a: np.full(10, np.nan)),
], ids=["scaler", "pca", "support-vectors", "dual-coef", "gamma", "intercept-nan"])
def test_wrong_shapes_and_values(small_model, tmp_path, name, bad):
    dst = _copy(small_model, tmp_path)
    _rewrite(dst, array_change=lambda a: a.__setitem__(name, bad(a)))
    assert name in _one_line_error(dst)


def test_pickled_arrays_are_refused(small_model, tmp_path):
    dst = _copy(small_model, tmp_path)
    _rewrite(dst, array_change=lambda a: a.__setitem__("platt", np.array([{"x": 1}], dtype=object)))
    text = _one_line_error(dst)
    assert "truncated or not an npz" in text or "platt" in text


def test_not_a_zip(small_model, tmp_path):
    dst = _copy(small_model, tmp_path)
    dst.write_text("print('hello')\n")
    _rewrite(dst, header_change=lambda h: h.pop("npz_sha256"))
    assert zipfile.is_zipfile(dst) is False
    _one_line_error(dst)


class ScriptedFeatures:
    """Feature stage replaced at our own seam: hands out prepared vectors in turn."""

    def __init__(self, vectors):
        self.vectors = list(vectors)

    def update(self, track):
        return self.vectors.pop(0)


def test_hysteresis_needs_k_consecutive_wins(small_model):
    centres = small_model["centres"]
    a, b = centres[1], centres[0]   # level, climb
    clf = DagSvmClassifier(model=small_model["path"], hysteresis_updates=3)
    clf.features = ScriptedFeatures([a, a, b, a, b, b, b, b])
    out = [clf.classify(None)[0] for _ in range(8)]
    assert out == ["level"] * 6 + ["climb"] * 2
    clf = DagSvmClassifier(model=small_model["path"], hysteresis_updates=1)
    clf.features = ScriptedFeatures([a, b, a])
    assert [clf.classify(None)[0] for _ in range(3)] == ["level", "climb", "level"]


def test_held_state_confidence_is_pairwise(small_model):
    centres = small_model["centres"]
    clf = DagSvmClassifier(model=small_model["path"], hysteresis_updates=3)
    clf.features = ScriptedFeatures([centres[1], centres[0]])
    state, conf = clf.classify(None)
    assert state == "level" and conf > 0.5
    state, conf = clf.classify(None)
    assert state == "level" and conf < 0.5  # held, while climb is winning


def test_no_window_yet_holds_with_zero_confidence(small_model):
    clf = DagSvmClassifier(model=small_model["path"])
    clf.features = ScriptedFeatures([None])
    assert clf.classify(None) == ("level", 0.0)


def test_bad_options(small_model):
    with pytest.raises(ConfigError):
        DagSvmClassifier(model=small_model["path"], hysteresis_updates=0)
    with pytest.raises(ConfigError):
        DagSvmClassifier(model=small_model["path"], initial_state="hover")


def test_shipped_model_loads_through_the_registry():
    assert default_model_path().exists()
    clf = registry.create("uavmon.classifiers", "dagsvm", {})
    assert clf.model.path == str(default_model_path())
    assert clf.model.header["command"].startswith("uavmon train states")
    assert default_model_path().stat().st_size < 2_000_000


def test_training_command_writes_a_loadable_model(tmp_path):
    import argparse

    from monitor import train_states

    parser = argparse.ArgumentParser()
    train_states.add_arguments(parser)
    out = tmp_path / "small.npz"
    args = parser.parse_args(["--flights", "1", "--per-state", "40", "--duration", "180",
                              "--jobs", "1", "--out", str(out)])
    assert train_states.run(args) == 0
    model = load_model(out)
    assert model.header["command"] == (f"uavmon train states --seed 3 --per-state 40 --flights 1 "
                                       f"--duration 180 --out {out}")
    assert 1 <= model.n_components <= 75
    with pytest.raises(ConfigError):
        train_states.run(parser.parse_args(["--out", str(tmp_path / "x.pkl")]))
