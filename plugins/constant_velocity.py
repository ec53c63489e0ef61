"""Constant-velocity extrapolation: the baseline every predictor is measured against.

In: the track (reported ENU velocity of the newest row; where the vehicle reports none,
or reports one that disagrees with its positions, the velocity of a line fitted to the
last ``fit_window_s`` of positions). Out: ``p(t + h) = p(t) + v·h`` and a spread that
grows linearly with the horizon from the recent fit residual.
"""

from __future__ import annotations

import numpy as np

from monitor.protocols import PredictedPath
from monitor.track import Track
from plugins.kinematics import velocity_consistent


def position_velocity(track: Track, fit_window_s: float = 2.0) -> tuple[np.ndarray, np.ndarray, float]:
    """Newest position, a velocity estimate and the fit's residual RMS (m)."""
    rows = track.tail(fit_window_s)
    t, pos = rows[:, 0], rows[:, 1:4]
    p_now = pos[-1].copy()
    if len(rows) >= 3:
        tc = t - t[-1]
        a = np.stack([np.ones_like(tc), tc], axis=1)
        coef, *_ = np.linalg.lstsq(a, pos, rcond=None)
        v_fit = coef[1]
        resid = float(np.sqrt(np.mean(np.sum((a @ coef - pos) ** 2, axis=1))))
    else:
        v_fit, resid = np.zeros(3), 1.0
    return p_now, v_fit, resid


def reported_velocity(track: Track, v_fit: np.ndarray, tolerance_m_s: float = 2.0) -> np.ndarray:
    """The vehicle's reported velocity when it agrees with its positions
    (``kinematics.velocity_consistent``), else ``v_fit``.

    Some autopilots and simulators leave GLOBAL_POSITION_INT's velocity at zero or stale.
    """
    v_rep = track.vel[-1]
    return v_rep.copy() if velocity_consistent(v_rep, v_fit, tolerance_m_s) else v_fit


class ConstantVelocityPredictor:
    """``p(t+h) = p(t) + v(t)·h`` with ``v`` the reported velocity (checked) or a fit."""

    name = "constant_velocity"

    def __init__(self, fit_window_s: float = 2.0, use_reported_velocity: bool = True):
        self.fit_window_s = fit_window_s
        self.use_reported_velocity = use_reported_velocity

    def predict(self, track: Track, state: str, horizons_s: np.ndarray) -> PredictedPath:
        p_now, v_fit, resid = position_velocity(track, self.fit_window_s)
        v = reported_velocity(track, v_fit) if self.use_reported_velocity else v_fit
        h = np.asarray(horizons_s, dtype=float)
        centres = p_now[None, :] + h[:, None] * v[None, :]
        sigma = np.hypot(resid, 0.5 * h * (1.0 + 0.1 * np.linalg.norm(v)))
        return PredictedPath(horizons_s=h, centres_enu_m=centres, sigma_m=sigma)
