"""The DAG-SVM flight-state classifier (paper §III-B, C): the default classifier plugin.

In: the vehicle's cleaned ``Track``. Out: ``(state, confidence)`` for the newest row.

Chain per update: incremental features (``monitor.features``, 75 + extension) →
standardise (scaler mean/scale) → PCA of the paper's 75 keeping 85 % of the variance
(formulas (7)–(11)), the standardised extension features appended to the components with
``extra_weights`` (the spread of the first component, so that they count as much) →
the directed acyclic graph of the ten pairwise RBF SVMs of the five states: the candidate
list starts as all five states in ``FLIGHT_STATES`` order (A–E), each node compares the
first and the last remaining state with their pair's SVM and drops the loser, so four
evaluations leave one state (not scikit-learn's one-vs-one vote). Each SVM is
``f(x) = Σ αᵢyᵢ·exp(−γ‖x − svᵢ‖²) + b``, evaluated with numpy from the arrays of the
model file; ``f > 0`` means the pair's second state.

Confidence: each pair carries a Platt sigmoid ``P(second | f) = 1 / (1 + exp(A·f + B))``
fitted on its training decisions; the confidence of the DAG's winner is the smallest
probability with which it won the nodes it took part in (nodes between two losing states
say nothing about the winner).

Hysteresis: the reported state changes only when a new state has won
``hysteresis_updates`` consecutive updates, or wins once with a confidence of at least
``switch_confidence`` (default 1.0: off); while the old state is held its confidence is
its pairwise probability against the current winner.

Model files are ``.npz`` (loaded with ``allow_pickle=False``) plus a JSON header beside them
(same name, ``.json``); nothing in a model file is ever executed. A missing, truncated,
other-version or wrong-shape file raises ``ModelFileError`` with one line naming the file.
Loaded models are cached per path at module level (200 vehicles share one copy).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from monitor.errors import ConfigError, ModelFileError
from monitor.features import EXTRA_FEATURES, FEATURE_NAMES, PAPER_FEATURES, FeatureExtractor
from monitor.jit import compiled
from monitor.messages import FLIGHT_STATES
from monitor.track import Track

FORMAT = "uavmon-states-dagsvm"
FORMAT_VERSION = 1
#: The ten pairs (i, j), i < j, indices into FLIGHT_STATES, in the file's order.
PAIRS: tuple[tuple[int, int], ...] = tuple(
    (i, j) for i in range(len(FLIGHT_STATES)) for j in range(i + 1, len(FLIGHT_STATES)))
PAIR_INDEX = {p: k for k, p in enumerate(PAIRS)}


def default_model_path() -> Path:
    """The shipped model, ``monitor/models/states.npz``, inside the installed package."""
    from importlib.resources import files

    return Path(str(files("monitor") / "models" / "states.npz"))


def header_path(npz_path: str | os.PathLike) -> Path:
    return Path(npz_path).with_suffix(".json")


@compiled
def _rbf_decision(sv, sv_sq, coef, intercept, gamma, x, x_sq):
    """``coef · exp(−γ·max(‖sv‖² − 2 sv·x + ‖x‖², 0)) + intercept`` (compiled: ``monitor.jit``)."""
    f = intercept
    for i in range(sv.shape[0]):
        dot = 0.0
        for k in range(sv.shape[1]):
            dot += sv[i, k] * x[k]
        f += coef[i] * math.exp(-gamma * max(sv_sq[i] - 2.0 * dot + x_sq, 0.0))
    return f


@dataclass(frozen=True)
class PairSvm:
    """One binary RBF SVM: ``f(x) = coef · exp(−γ‖x − sv‖²) + intercept``."""

    sv: np.ndarray          # (n, K)
    coef: np.ndarray        # (n,)  dual coefficients αᵢyᵢ
    intercept: float
    gamma: float
    sv_sq: np.ndarray       # (n,)  ‖svᵢ‖², precomputed
    platt_a: float
    platt_b: float

    def decision(self, x: np.ndarray, x_sq: float | None = None) -> float:
        """``f(x)``; ``x_sq`` is ``float(x @ x)`` when the caller already has it."""
        return _rbf_decision(self.sv, self.sv_sq, self.coef, self.intercept, self.gamma, x,
                             float(x @ x) if x_sq is None else x_sq)

    def decision_batch(self, x: np.ndarray) -> np.ndarray:
        d2 = self.sv_sq[None, :] - 2.0 * (x @ self.sv.T) + np.sum(x * x, axis=1)[:, None]
        return np.exp(-self.gamma * np.maximum(d2, 0.0)) @ self.coef + self.intercept

    def p_second(self, f: float) -> float:
        """Platt probability that the pair's second state is right, given ``f``."""
        z = self.platt_a * f + self.platt_b
        if z > 35.0:
            return 0.0
        return 1.0 / (1.0 + math.exp(z))


@dataclass(frozen=True)
class StateModel:
    """Everything a classifier needs, as numpy arrays, plus the JSON header."""

    path: str
    header: dict
    scaler_mean: np.ndarray
    scaler_scale: np.ndarray
    pca_mean: np.ndarray         # (75,)
    pca_components: np.ndarray   # (K, 75)
    extra_weights: np.ndarray    # (E,)
    pairs: tuple[PairSvm, ...]
    window_s: float

    @property
    def n_components(self) -> int:
        return int(self.pca_components.shape[0])

    def project(self, features: np.ndarray) -> np.ndarray:
        """Standardise, project the paper's 75 onto the principal components and append the
        weighted extension features: (F,) → (K + E,), (N, F) → (N, K + E)."""
        z = (features - self.scaler_mean) / self.scaler_scale
        n = len(PAPER_FEATURES)
        y = (z[..., :n] - self.pca_mean) @ self.pca_components.T
        return np.concatenate([y, z[..., n:] * self.extra_weights], axis=-1)

    def dag(self, y: np.ndarray) -> tuple[int, float, list[tuple[int, int, float]]]:
        """Walk the DAG for one projected vector: (winner, confidence, [(i, j, f)…])."""
        remaining = list(range(len(FLIGHT_STATES)))
        path = []
        y_sq = float(y @ y)
        while len(remaining) > 1:
            i, j = remaining[0], remaining[-1]
            svm = self.pairs[PAIR_INDEX[(i, j)]]
            f = svm.decision(y, y_sq)
            path.append((i, j, f))
            if f > 0:
                remaining.pop(0)
            else:
                remaining.pop()
        winner = remaining[0]
        conf = 1.0
        for i, j, f in path:
            if winner in (i, j):
                p = self.pairs[PAIR_INDEX[(i, j)]].p_second(f)
                conf = min(conf, p if winner == j else 1.0 - p)
        return winner, conf, path

    def pairwise_probability(self, state: int, other: int, y: np.ndarray) -> float:
        """Platt probability that ``state`` beats ``other`` at ``y``."""
        if state == other:
            return 1.0
        i, j = min(state, other), max(state, other)
        svm = self.pairs[PAIR_INDEX[(i, j)]]
        p = svm.p_second(svm.decision(y))
        return p if state == j else 1.0 - p

    def predict_batch(self, features: np.ndarray) -> np.ndarray:
        """DAG winners of many feature vectors (N, F) → (N,) state indices (vectorised)."""
        y = self.project(np.asarray(features, dtype=float))
        n = len(y)
        decisions = {p: svm.decision_batch(y) for p, svm in zip(PAIRS, self.pairs)}
        # Row r holds its remaining states in order in its first ``count`` entries.
        remaining = np.tile(np.arange(len(FLIGHT_STATES)), (n, 1))
        rows = np.arange(n)
        for count in range(len(FLIGHT_STATES), 1, -1):
            i, j = remaining[:, 0], remaining[rows, count - 1]
            f = np.empty(n)
            for (a, b), dec in decisions.items():
                mask = (i == a) & (j == b)
                f[mask] = dec[mask]
            remaining = np.where((f > 0)[:, None], np.roll(remaining, -1, axis=1), remaining)
        return remaining[:, 0]


# ---------------------------------------------------------------------------------------
# Model files
# ---------------------------------------------------------------------------------------

_CACHE: dict[tuple[str, int, int], StateModel] = {}


def _bad(path, what: str) -> ModelFileError:
    return ModelFileError(f"model file {path}: {what}")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_model(path: str | os.PathLike = "") -> StateModel:
    """The model at ``path`` (empty: the shipped one), cached per file; ``ModelFileError``
    with one line when it is missing, truncated, of another version or shape."""
    npz = Path(path) if path else default_model_path()
    try:
        st = npz.stat()
    except OSError:
        raise _bad(npz, "not found") from None
    key = (str(npz.resolve()), st.st_mtime_ns, st.st_size)
    model = _CACHE.get(key)
    if model is None:
        model = _read_model(npz)
        if len(_CACHE) > 16:  # a retrained file per path, not unbounded growth
            _CACHE.clear()
        _CACHE[key] = model
    return model


def _read_model(npz: Path) -> StateModel:
    hdr_path = header_path(npz)
    try:
        header = json.loads(hdr_path.read_text())
    except FileNotFoundError:
        raise _bad(npz, f"its JSON header {hdr_path.name} is missing") from None
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise _bad(npz, f"its JSON header {hdr_path.name} is not readable JSON ({e})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise _bad(npz, f"not a {FORMAT} model (header format {header.get('format') if isinstance(header, dict) else None!r})")
    if header.get("format_version") != FORMAT_VERSION:
        raise _bad(npz, f"format version {header.get('format_version')!r}, this uavmon reads {FORMAT_VERSION}")
    if list(header.get("features", [])) != list(FEATURE_NAMES):
        raise _bad(npz, "built for another feature list than this uavmon computes")
    if list(header.get("states", [])) != list(FLIGHT_STATES):
        raise _bad(npz, f"states {header.get('states')!r} differ from {list(FLIGHT_STATES)}")
    expected_sha = header.get("npz_sha256")
    if expected_sha and _sha256(npz) != expected_sha:
        raise _bad(npz, "arrays do not match their header (truncated or replaced; sha256 differs)")
    try:
        with np.load(npz, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise _bad(npz, f"truncated or not an npz archive ({type(e).__name__}: {e})") from None
    return _build(npz, header, arrays)


def _array(npz, arrays: dict, name: str, shape: tuple, dtype=float) -> np.ndarray:
    if name not in arrays:
        raise _bad(npz, f"array {name!r} is missing")
    a = arrays[name]
    if a.dtype.kind not in ("f", "i", "u"):
        raise _bad(npz, f"array {name!r} has dtype {a.dtype}, expected numbers")
    if len(a.shape) != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise _bad(npz, f"array {name!r} has shape {a.shape}, expected {want}")
    a = np.ascontiguousarray(a, dtype=dtype)
    if dtype is float and not np.all(np.isfinite(a)):
        raise _bad(npz, f"array {name!r} holds non-finite values")
    return a


def _build(npz: Path, header: dict, arrays: dict) -> StateModel:
    n_feat = len(FEATURE_NAMES)
    mean = _array(npz, arrays, "scaler_mean", (n_feat,))
    scale = _array(npz, arrays, "scaler_scale", (n_feat,))
    if np.any(scale <= 0):
        raise _bad(npz, "array 'scaler_scale' has values <= 0")
    n_paper = len(PAPER_FEATURES)
    comps = _array(npz, arrays, "pca_components", (None, n_paper))
    k = comps.shape[0]
    if not 1 <= k <= n_paper:
        raise _bad(npz, f"array 'pca_components' has {k} components")
    pca_mean = _array(npz, arrays, "pca_mean", (n_paper,))
    extra = _array(npz, arrays, "extra_weights", (len(EXTRA_FEATURES),))
    pool = _array(npz, arrays, "sv_pool", (None, k + len(EXTRA_FEATURES)))
    n_pairs = len(PAIRS)
    intercepts = _array(npz, arrays, "intercepts", (n_pairs,))
    gammas = _array(npz, arrays, "gammas", (n_pairs,))
    platt = _array(npz, arrays, "platt", (n_pairs, 2))
    if np.any(gammas <= 0):
        raise _bad(npz, "array 'gammas' has values <= 0")
    pairs = []
    for p in range(n_pairs):
        idx = _array(npz, arrays, f"pair{p}_index", (None,), dtype=np.int64)
        coef = _array(npz, arrays, f"pair{p}_coef", (len(idx),))
        if len(idx) == 0 or idx.min() < 0 or idx.max() >= len(pool):
            raise _bad(npz, f"array 'pair{p}_index' points outside 'sv_pool'")
        sv = np.ascontiguousarray(pool[idx])
        pairs.append(PairSvm(sv=sv, coef=coef, intercept=float(intercepts[p]),
                             gamma=float(gammas[p]), sv_sq=np.sum(sv * sv, axis=1),
                             platt_a=float(platt[p, 0]), platt_b=float(platt[p, 1])))
    window_s = float(header.get("window_s", 4.0))
    return StateModel(path=str(npz), header=header, scaler_mean=mean, scaler_scale=scale,
                      pca_mean=pca_mean, pca_components=comps, extra_weights=extra,
                      pairs=tuple(pairs),
                      window_s=window_s)


def save_model(path: str | os.PathLike, header: dict, *, scaler_mean, scaler_scale, pca_mean,
               pca_components, extra_weights, pair_svs: list[np.ndarray], pair_coefs: list[np.ndarray],
               intercepts, gammas, platt) -> dict:
    """Write ``path`` (.npz, compressed) and its JSON header; support vectors shared by
    several pairs are stored once (``sv_pool`` + per-pair indices). Returns the header."""
    npz = Path(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    pool_rows: dict[bytes, int] = {}
    pool: list[np.ndarray] = []
    arrays: dict[str, np.ndarray] = {}
    for p, (sv, coef) in enumerate(zip(pair_svs, pair_coefs)):
        idx = []
        for row in np.asarray(sv, dtype=float):
            key = row.tobytes()
            if key not in pool_rows:
                pool_rows[key] = len(pool)
                pool.append(row)
            idx.append(pool_rows[key])
        arrays[f"pair{p}_index"] = np.asarray(idx, dtype=np.int32)
        arrays[f"pair{p}_coef"] = np.asarray(coef, dtype=float)
    arrays.update(
        scaler_mean=np.asarray(scaler_mean, float), scaler_scale=np.asarray(scaler_scale, float),
        pca_mean=np.asarray(pca_mean, float), pca_components=np.asarray(pca_components, float),
        extra_weights=np.asarray(extra_weights, float),
        sv_pool=np.asarray(pool, float), intercepts=np.asarray(intercepts, float),
        gammas=np.asarray(gammas, float), platt=np.asarray(platt, float),
    )
    tmp = npz.with_name(npz.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, npz)
    header = dict(header)
    header.update(format=FORMAT, format_version=FORMAT_VERSION, features=list(FEATURE_NAMES),
                  states=list(FLIGHT_STATES), pairs=[list(p) for p in PAIRS],
                  n_components=int(np.asarray(pca_components).shape[0]),
                  n_support_vectors=len(pool), npz_sha256=_sha256(npz))
    header_path(npz).write_text(json.dumps(header, indent=2, sort_keys=False) + "\n")
    return header


# ---------------------------------------------------------------------------------------
# The plugin
# ---------------------------------------------------------------------------------------

class DagSvmClassifier:
    """PCA + DAG-SVM state of one vehicle, with hysteresis (one instance per vehicle)."""

    def __init__(self, model: str = "", hysteresis_updates: int = 3,
                 switch_confidence: float = 1.0, initial_state: str = "level"):
        if not isinstance(hysteresis_updates, int) or hysteresis_updates < 1:
            raise ConfigError(f"dagsvm: hysteresis_updates must be an integer >= 1, got {hysteresis_updates!r}")
        if initial_state not in FLIGHT_STATES:
            raise ConfigError(f"dagsvm: initial_state must be one of {', '.join(FLIGHT_STATES)}")
        self.model = load_model(model)
        self.hysteresis_updates = hysteresis_updates
        self.switch_confidence = float(switch_confidence)
        self.features = FeatureExtractor(self.model.window_s)
        self._state: int | None = None
        self._initial = FLIGHT_STATES.index(initial_state)
        self._candidate = -1
        self._votes = 0
        self.last_raw: tuple[int, float] | None = None   # the DAG's own answer, before hysteresis
        self.last_features: np.ndarray | None = None     # the vector of the last update

    def decide(self, features: np.ndarray) -> tuple[str, float]:
        """The DAG's answer for one feature vector, without hysteresis."""
        winner, conf, _ = self.model.dag(self.model.project(features))
        return FLIGHT_STATES[winner], conf

    def classify(self, track: Track) -> tuple[str, float]:
        x = self.features.update(track)
        self.last_features = x
        if x is None:
            state = self._initial if self._state is None else self._state
            return FLIGHT_STATES[state], 0.0
        y = self.model.project(x)
        winner, conf, _ = self.model.dag(y)
        self.last_raw = (winner, conf)
        if self._state is None or winner == self._state:
            self._state = winner
            self._candidate, self._votes = -1, 0
            return FLIGHT_STATES[winner], conf
        if winner == self._candidate:
            self._votes += 1
        else:
            self._candidate, self._votes = winner, 1
        if self._votes >= self.hysteresis_updates or conf >= self.switch_confidence:
            self._state = winner
            self._candidate, self._votes = -1, 0
            return FLIGHT_STATES[winner], conf
        held = self._state
        return FLIGHT_STATES[held], self.model.pairwise_probability(held, winner, y)
