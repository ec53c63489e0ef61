"""Multivariate Adams predictor-corrector (paper §IV-B, Algorithm 1, formulas (13)–(17)).

In: the vehicle's ``Track`` (the last ``window_s`` of positions and velocities) and the
recognised state. Out: a ``PredictedPath`` whose centres integrate the fitted velocity
field and whose ``sigma_m`` is the prediction interval of formula (16) carried through the
integration and combined over the axes by formula (17).

1. Per axis k ∈ {e, n, u} the velocity is regressed on the position and the time
   (formula (14)): ``v_k = a x_k² + b τ² + c x_k τ + d x_k + e τ + f``, fitted by least
   squares (formula (13)) over the window. τ is the time relative to the newest row and
   x_k the position relative to the window's mean, both scaled to about [-1, 1] by the
   window's extent, so the normal equations stay well conditioned. The velocity samples
   are the reported velocity where it agrees with the positions, otherwise a
   local least-squares slope of the positions.
2. The ODE ``dx_k/dτ = v_k(τ, x_k)`` is integrated from the newest position with the
   four-step Adams–Bashforth predictor and the Adams–Moulton corrector of formula (15),
   started by three classical Runge–Kutta (RK4) steps.
3. Guards against the quadratic terms blowing up far from the data: the regression is a
   ridge fit whose penalty shrinks the quadratic and cross terms towards the linear model
   (``ridge``), the regressors are clamped to the fitted range widened by ``clamp_margin``
   (so beyond it the field is held, not extrapolated quadratically), and the resulting
   velocity is limited to ``max_speed_factor`` × the largest speed in the window.

With state recognition (``state_aware=True``, the paper's claim) each flight state has its
own regression settings (window, penalty, clamp: the paper's five models), chosen per
state by ``uavmon train predictors`` on the training flights (a small grid, least mean
error over the horizons) and kept in ``monitor/models/predictors.json``, else
``STATE_SETTINGS``; without recognition one setting, tuned on every state, serves all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from monitor.protocols import PredictedPath
from monitor.track import Track
from plugins.kinematics import fitted_velocity, track_velocities


@dataclass(frozen=True)
class AdamsSettings:
    """Regression settings of one flight state."""

    window_s: float = 3.0
    ridge: float = 1.0  # penalty on the quadratic/cross terms (scaled regressors)
    ridge_linear: float = 0.01  # penalty on the linear terms
    clamp_margin: float = 0.25  # fraction of the fitted range beyond which regressors are held
    max_speed_factor: float = 1.5


#: Per-state settings used when no trained ones are shipped. Straight states need no
#: curvature (heavy shrinkage); turns and orbits need the quadratic terms.
STATE_SETTINGS: dict[str, AdamsSettings] = {
    "climb": AdamsSettings(window_s=3.0, ridge=30.0, clamp_margin=0.1),
    "descent": AdamsSettings(window_s=3.0, ridge=30.0, clamp_margin=0.1),
    "level": AdamsSettings(window_s=3.0, ridge=30.0, clamp_margin=0.1),
    "turn": AdamsSettings(window_s=2.5, ridge=1.0, clamp_margin=0.5),
    "circle": AdamsSettings(window_s=3.0, ridge=0.3, clamp_margin=1.0),
}
GENERIC_SETTINGS = AdamsSettings(window_s=3.0, ridge=3.0, clamp_margin=0.3)

#: Adams–Bashforth (predictor) and Adams–Moulton (corrector) weights of formula (15).
AB4 = np.array([55.0, -59.0, 37.0, -9.0]) / 24.0
AM4 = np.array([9.0, 19.0, -5.0, 1.0]) / 24.0


# ------------------------------------------------------------------------- pure core
def design_matrix(x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Regressors of formula (14) per axis: (..., 6) = [x², τ², xτ, x, τ, 1]."""
    return np.stack([x * x, tau * tau, x * tau, x, tau, np.ones_like(x)], axis=-1)


@dataclass
class VelocityField:
    """The fitted formula-(14) field of three axes, with what formula (16) needs."""

    coef: np.ndarray  # (3, 6) per axis
    x_mean: np.ndarray  # (3,) position offsets
    x_scale: np.ndarray  # (3,)
    tau_scale: float
    x_lo: np.ndarray  # (3,) clamp range (scaled)
    x_hi: np.ndarray
    tau_lo: float
    tau_hi: float
    resid_std: np.ndarray  # (3,) S of formula (16)
    gram_inv: np.ndarray  # (3, 6, 6) for the leverage
    n: int
    v_max: float
    _plain: tuple | None = None

    def __call__(self, tau: float, x) -> np.ndarray:
        """Velocity (3,) at time τ (s after the newest row) and position x (3,)."""
        return np.array(self.velocity(tau, (float(x[0]), float(x[1]), float(x[2]))))

    def velocity(self, tau: float, x: tuple[float, float, float]) -> tuple[float, float, float]:
        """``__call__`` on plain floats (the integrator's inner loop: ~10× cheaper)."""
        if self._plain is None:
            self._plain = (self.coef.tolist(), self.x_mean.tolist(), self.x_scale.tolist(),
                           self.x_lo.tolist(), self.x_hi.tolist())
        coef, mean, scale, lo, hi = self._plain
        ts = min(max(tau / self.tau_scale, self.tau_lo), self.tau_hi)
        out = []
        for k in range(3):
            xs = min(max((x[k] - mean[k]) / scale[k], lo[k]), hi[k])
            c = coef[k]
            out.append((c[0] * xs + c[2] * ts + c[3]) * xs + (c[1] * ts + c[4]) * ts + c[5])
        speed = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2)
        if speed > self.v_max:
            g = self.v_max / speed
            return out[0] * g, out[1] * g, out[2] * g
        return out[0], out[1], out[2]

    def interval(self, taus: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Formula (16) per axis at (τ, x) pairs (S,), (S, 3): ``S·sqrt(1 + z (XᵀX)⁻¹ zᵀ)``,
        the leverage form of the regression's prediction interval, (S, 3)."""
        xs = np.clip((x - self.x_mean) / self.x_scale, self.x_lo, self.x_hi)
        ts = np.clip(np.asarray(taus) / self.tau_scale, self.tau_lo, self.tau_hi)[:, None] * np.ones(3)
        reg = design_matrix(xs, ts)  # (S, 3, 6)
        lever = np.einsum("skj,kjl,skl->sk", reg, self.gram_inv, reg)
        return self.resid_std * np.sqrt(1.0 + np.maximum(lever, 0.0))


def fit_velocity_field(t: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                       settings: AdamsSettings) -> VelocityField:
    """Ridge least squares (formula (13)) of formula (14) over the window, per axis."""
    tau = t - t[-1]
    tau_scale = max(-float(tau[0]), 1e-3)
    x_mean = pos.mean(axis=0)
    x_scale = np.maximum(np.ptp(pos, axis=0) / 2.0, 1.0)
    xs = (pos - x_mean) / x_scale  # (N, 3)
    ts = tau / tau_scale
    penalty = np.array([settings.ridge, settings.ridge, settings.ridge,
                        settings.ridge_linear, settings.ridge_linear, 0.0])
    coef = np.zeros((3, 6))
    gram_inv = np.zeros((3, 6, 6))
    resid_std = np.zeros(3)
    n = len(t)
    for k in range(3):
        a = design_matrix(xs[:, k], ts)
        gram = a.T @ a + np.diag(penalty * n)
        gi = np.linalg.pinv(gram)
        coef[k] = gi @ (a.T @ vel[:, k])
        gram_inv[k] = gi
        r = a @ coef[k] - vel[:, k]
        resid_std[k] = math.sqrt(float(r @ r) / max(n - 6, 1))
    m = settings.clamp_margin
    lo, hi = xs.min(axis=0), xs.max(axis=0)
    span = np.maximum(hi - lo, 1e-3)
    v_max = settings.max_speed_factor * float(np.max(np.linalg.norm(vel, axis=1))) + 0.5
    return VelocityField(coef, x_mean, x_scale, tau_scale, lo - m * span, hi + m * span,
                         -1.0 - m, m, resid_std, gram_inv, n, v_max)


def _axpy(x, h, *terms):
    """``x + h·Σ wᵢ fᵢ`` on 3-tuples (terms are (w, f) pairs)."""
    return tuple(x[k] + h * sum(w * f[k] for w, f in terms) for k in range(3))


def rk4_step(f, tau: float, x, h: float):
    """One classical Runge–Kutta step (the one-step starter of formula (15)); ``f(τ, x)``
    takes and returns 3-tuples."""
    k1 = f(tau, x)
    k2 = f(tau + h / 2, _axpy(x, h / 2, (1.0, k1)))
    k3 = f(tau + h / 2, _axpy(x, h / 2, (1.0, k2)))
    k4 = f(tau + h, _axpy(x, h, (1.0, k3)))
    return _axpy(x, h / 6.0, (1.0, k1), (2.0, k2), (2.0, k3), (1.0, k4))


def adams_integrate(f, x0, step_s: float, n_steps: int) -> np.ndarray:
    """(n_steps + 1, 3) positions of ``dx/dτ = f(τ, x)`` from x0 at τ = 0 (formula (15)).

    Three RK4 steps start the history; then each step is an Adams–Bashforth 4-step
    prediction ``y⁽⁰⁾ₙ₊₁ = yₙ + h/24 (55fₙ − 59fₙ₋₁ + 37fₙ₋₂ − 9fₙ₋₃)`` corrected once by
    Adams–Moulton ``yₙ₊₁ = yₙ + h/24 (9f(τₙ₊₁, y⁽⁰⁾ₙ₊₁) + 19fₙ − 5fₙ₋₁ + fₙ₋₂)``.
    ``f(τ, x)`` takes and returns 3-tuples of floats.
    """
    h = step_s
    x = tuple(float(v) for v in x0)
    xs = [x]
    fs = [f(0.0, x)]
    b0, b1, b2, b3 = AB4.tolist()
    m0, m1, m2, m3 = AM4.tolist()
    for i in range(n_steps):
        if i < 3:
            x = rk4_step(f, i * h, x, h)
        else:
            fn, fn1, fn2, fn3 = fs[-1], fs[-2], fs[-3], fs[-4]
            pred = _axpy(x, h, (b0, fn), (b1, fn1), (b2, fn2), (b3, fn3))
            f_pred = f((i + 1) * h, pred)
            x = _axpy(x, h, (m0, f_pred), (m1, fn), (m2, fn1), (m3, fn2))
        xs.append(x)
        fs.append(f((i + 1) * h, x))
    return np.array(xs)


# --------------------------------------------------------------------------- plugin
def _trained_settings(model: str = "") -> dict:
    """Per-state settings tuned by ``uavmon train predictors`` (header key ``adams``), if
    the predictors model file is there (an explicitly named one must load)."""
    from plugins.bpnet import DEFAULT_MODEL_PATH, load_predictor_models

    if not model and not DEFAULT_MODEL_PATH.is_file():
        return {}
    header = load_predictor_models(model)["header"]
    fields = set(AdamsSettings.__dataclass_fields__)
    return {state: {k: float(v) for k, v in over.items() if k in fields}
            for state, over in dict(header.get("adams", {})).items()}



class AdamsPredictor:
    """Formula-(14) velocity field integrated by Adams predictor-corrector (formula (15)).

    ``state_aware``: per-state settings (the paper's five models) or one generic one.
    ``step_s``: the integration step. ``settings``: optional ``{state: {field: value}}``
    overriding the defaults (the training command writes tuned ones)."""

    name = "adams"

    def __init__(self, state_aware: bool = True, step_s: float = 0.25,
                 use_reported_velocity: bool = True, settings: dict | None = None,
                 pos_noise_m: float = 0.7, model: str = ""):
        self.state_aware = state_aware
        self.step_s = step_s
        self.use_reported_velocity = use_reported_velocity
        self.pos_noise_m = pos_noise_m
        self.settings = dict(STATE_SETTINGS)
        self.generic = GENERIC_SETTINGS
        trained = _trained_settings(model)
        for state, over in list(trained.items()) + list((settings or {}).items()):
            if state == "any":
                self.generic = AdamsSettings(**{**self.generic.__dict__, **over})
            else:
                base = self.settings.get(state, GENERIC_SETTINGS)
                self.settings[state] = AdamsSettings(**{**base.__dict__, **over})

    def settings_for(self, state: str) -> AdamsSettings:
        return self.settings.get(state, self.generic) if self.state_aware else self.generic

    def _velocities(self, rows: np.ndarray) -> np.ndarray:
        return track_velocities(rows, self.use_reported_velocity)[0]

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        hs = np.asarray(horizons_s, dtype=float)
        cfg = self.settings_for(state)
        rows = track.tail(cfg.window_s)
        if len(rows) < 8:  # too little to fit six coefficients per axis: constant velocity
            p_now = rows[-1, 1:4] if len(rows) else np.zeros(3)
            v, resid = fitted_velocity(rows[:, 0], rows[:, 1:4]) if len(rows) >= 3 else (np.zeros(3), 2.0)
            return PredictedPath(hs, p_now + hs[:, None] * v,
                                 np.hypot(max(resid, 1.0), 0.5 * hs * (1 + 0.1 * np.linalg.norm(v))))
        vel = self._velocities(rows)
        field = fit_velocity_field(rows[:, 0], rows[:, 1:4], vel, cfg)
        n_steps = int(math.ceil(hs[-1] / self.step_s - 1e-9))
        xs = adams_integrate(field.velocity, rows[-1, 1:4], self.step_s, n_steps)
        grid = np.arange(n_steps + 1) * self.step_s
        centres = np.stack([np.interp(hs, grid, xs[:, k]) for k in range(3)], axis=1)
        # Formula (16) per axis along the path, integrated (velocity interval × time),
        # then combined by formula (17) with the position noise.
        r_axes = field.interval(grid, xs)  # (S+1, 3)
        pos_spread = np.cumsum(r_axes * self.step_s, axis=0)
        spread = np.stack([np.interp(hs, grid, pos_spread[:, k]) for k in range(3)], axis=1)
        sigma = np.sqrt(np.sum(spread ** 2, axis=1) + self.pos_noise_m ** 2)
        return PredictedPath(hs, centres, sigma)
