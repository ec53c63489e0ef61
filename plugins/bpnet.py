"""BP neural-network predictor (paper §IV-A, Table IV): 7 inputs, 8 hidden ReLU, 4 outputs.

In: the vehicle's ``Track`` and the recognised state. Out: a ``PredictedPath`` rolled out
step by step from the network's one-step kinematic prediction; ``sigma_m`` is the
network's own training error at each horizon (per state), so the envelope's tables
rescale a spread that already has the right shape.

The network (one per flight state, plus one trained on every state for "without state
recognition") is a one-step transition model in the vehicle's own heading-aligned frame:

===  ===================================  ==========================================
 #   inputs (at the current step)         outputs (over the next ``step_s``)
===  ===================================  ==========================================
 1   horizontal speed s (m/s)             Δθ, course change (rad)
 2   vertical speed v_u (m/s)             Δs, horizontal speed change (m/s)
 3   turn rate ω (rad/s, + = left)        Δv_u, vertical speed change (m/s)
 4   along-track acceleration (m/s²)      Δω, turn-rate change (rad/s)
 5   vertical acceleration (m/s²)
 6   turn-rate change ω̇ (rad/s²)
 7   heading turned so far in the current turning episode (rad, signed)
===  ===================================  ==========================================

Inputs are read off the track by ``plugins.kinematics.estimate_kinematics``; the targets are
the true changes over ``step_s`` in simulator flights (``uavmon train predictors``). Every
left/right quantity is mirrored so a network sees left turns only (inputs 3, 6, 7 and
outputs 1, 4 change sign for a right turn), which halves what it must learn.

Roll-out to the horizon: starting from the estimated state, each step applies the net,
moves the position by ``step_s`` at the mid-step speed and course
(``p += step·(s + Δs/2)(cos, sin)(θ + Δθ/2)``, ``u += step·(v_u + Δv_u/2)``), then updates
the inputs from the outputs (s += Δs, ω += Δω, accelerations = Δ/step, turned += Δθ) and
repeats; horizons between steps are interpolated.

Weights are stored in ``monitor/models/predictors.npz`` (+ ``.json``), no pickles, and
evaluated with numpy.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from monitor.envelope import MODELS_DIR, load_model_arrays
from monitor.errors import ModelFileError
from monitor.messages import FLIGHT_STATES
from monitor.protocols import PredictedPath
from monitor.track import Track
from plugins.kinematics import Kinematics, estimate_kinematics

PREDICTORS_FORMAT = "uavmon.predictors"
PREDICTORS_VERSION = 1
DEFAULT_MODEL_PATH = MODELS_DIR / "predictors.npz"

N_INPUTS, N_HIDDEN, N_OUTPUTS = 7, 8, 4
NET_KEYS = FLIGHT_STATES + ("any",)
INPUT_NAMES = ("speed_h_m_s", "vu_m_s", "omega_rad_s", "a_long_m_s2", "a_u_m_s2",
               "omega_dot_rad_s2", "turned_rad")
OUTPUT_NAMES = ("d_theta_rad", "d_speed_m_s", "d_vu_m_s", "d_omega_rad_s")


# ------------------------------------------------------------------------- pure core
def kinematic_inputs(k: Kinematics, a_u: float) -> tuple[np.ndarray, float]:
    """The 7 inputs of one state (mirrored to a left turn) and the mirror sign (+1/-1)."""
    sign = -1.0 if k.omega < 0 else 1.0
    x = np.array([k.speed_h, k.v[2], sign * k.omega, k.a_long, a_u,
                  sign * k.omega_dot, sign * k.turned])
    return x, sign


def forward(net: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """One network evaluation on raw inputs (N, 7) or (7,): standardise, ReLU layer, linear."""
    z = (x - net["x_mean"]) / net["x_scale"]
    h = np.maximum(z @ net["w1"] + net["b1"], 0.0)
    return (h @ net["w2"] + net["b2"]) * net["y_scale"] + net["y_mean"]


def rollout(net: dict[str, np.ndarray], k: Kinematics, a_u: float, step_s: float,
            n_steps: int) -> np.ndarray:
    """(n_steps + 1, 3) positions of the recursive roll-out (see the module docstring)."""
    x, sign = kinematic_inputs(k, a_u)
    s, vu, om, a_l, a_uu, om_dot, turned = (float(v) for v in x)
    theta = sign * k.theta  # mirrored course: left turns only
    e, n, u = 0.0, 0.0, 0.0
    out = np.empty((n_steps + 1, 3))
    out[0] = 0.0
    xm, xs = net["x_mean"], net["x_scale"]
    w1, b1, w2, b2 = net["w1"], net["b1"], net["w2"], net["b2"]
    ym, ys = net["y_mean"], net["y_scale"]
    lo, hi = net["x_lo"], net["x_hi"]
    for i in range(n_steps):
        inp = np.minimum(np.maximum(np.array([s, vu, om, a_l, a_uu, om_dot, turned]), lo), hi)
        hdn = np.maximum(((inp - xm) / xs) @ w1 + b1, 0.0)
        d_theta, d_s, d_vu, d_om = ((hdn @ w2 + b2) * ys + ym).tolist()
        th_mid = theta + 0.5 * d_theta
        s_mid = max(s + 0.5 * d_s, 0.0)
        e += step_s * s_mid * math.cos(th_mid)
        n += step_s * s_mid * math.sin(th_mid)
        u += step_s * (vu + 0.5 * d_vu)
        theta += d_theta
        s = max(s + d_s, 0.0)
        vu += d_vu
        om_dot = d_om / step_s
        om += d_om
        a_l, a_uu = d_s / step_s, d_vu / step_s
        turned += d_theta
        out[i + 1] = (e, n, u)
    if sign < 0:  # mirror back: the course was negated, i.e. reflect north about the start
        out[:, 1] = -out[:, 1]
    return out


# ------------------------------------------------------------------------ model file
_CACHE: dict[str, dict[str, Any]] = {}


def load_predictor_models(path: str | Path = "") -> dict[str, Any]:
    """Header and networks of a predictors file (cached per path at module level).

    Returns ``{"header": dict, "nets": {state: arrays}, "arrays": all arrays}``. Missing,
    truncated, other version or wrong shapes: ``ModelFileError`` naming the file.
    """
    p = Path(path) if path else DEFAULT_MODEL_PATH
    key = str(p.resolve())
    if key in _CACHE:
        return _CACHE[key]
    header, arrays = load_model_arrays(p, PREDICTORS_FORMAT, PREDICTORS_VERSION)
    shapes = {"x_mean": (N_INPUTS,), "x_scale": (N_INPUTS,), "x_lo": (N_INPUTS,),
              "x_hi": (N_INPUTS,), "w1": (N_INPUTS, N_HIDDEN), "b1": (N_HIDDEN,),
              "w2": (N_HIDDEN, N_OUTPUTS), "b2": (N_OUTPUTS,), "y_mean": (N_OUTPUTS,),
              "y_scale": (N_OUTPUTS,)}
    nets: dict[str, dict[str, np.ndarray]] = {}
    n_h = len(header.get("bp_horizons_s", []))
    for state in NET_KEYS:
        net = {}
        for name, shape in shapes.items():
            arr = arrays.get(f"bp_{state}__{name}")
            if arr is None:
                raise ModelFileError(f"{p}: array bp_{state}__{name} missing")
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise ModelFileError(f"{p}: array bp_{state}__{name} has shape {arr.shape}, expected {shape}")
            net[name] = arr.astype(float)
        rms = arrays.get(f"bp_{state}__rms_m")
        if rms is None or rms.shape != (n_h,) or n_h == 0:
            raise ModelFileError(f"{p}: array bp_{state}__rms_m missing or of the wrong shape")
        net["rms_m"] = rms.astype(float)
        nets[state] = net
    out = {"header": header, "nets": nets, "arrays": arrays, "path": str(p)}
    _CACHE[key] = out
    return out


# --------------------------------------------------------------------------- plugin
class BPNetPredictor:
    """Per-state BP network roll-out (``state_aware=True``) or the all-state network."""

    name = "bpnet"

    def __init__(self, model: str = "", state_aware: bool = True, window_s: float = 3.0,
                 use_reported_velocity: bool = True):
        models = load_predictor_models(model)
        self.header = models["header"]
        self.nets = models["nets"]
        self.step_s = float(self.header.get("bp_step_s", 0.5))
        self.rms_horizons = np.asarray(self.header["bp_horizons_s"], dtype=float)
        self.state_aware = state_aware
        self.window_s = window_s
        self.use_reported_velocity = use_reported_velocity

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        hs = np.asarray(horizons_s, dtype=float)
        k = estimate_kinematics(track, self.window_s, self.use_reported_velocity)
        a_u = float(k.acc[2])
        net = self.nets[state if self.state_aware and state in self.nets else "any"]
        n_steps = max(1, int(math.ceil(hs[-1] / self.step_s - 1e-9)))
        rel = rollout(net, k, a_u, self.step_s, n_steps)
        grid = np.arange(n_steps + 1) * self.step_s
        centres = k.p0 + np.stack([np.interp(hs, grid, rel[:, j]) for j in range(3)], axis=1)
        sigma = np.hypot(np.interp(hs, self.rms_horizons, net["rms_m"]), k.resid)
        return PredictedPath(hs, centres, sigma)
