"""A threshold classifier with the simulator's own state definitions.

It is the reference the DAG-SVM must beat and the fallback when no model file is
installed. In: the last ``window_s`` of the track. Out: climb / descent by vertical
speed (±1 m/s), otherwise turn or circle by heading rate (≥ 3 °/s; circle once the
heading has turned more than half a revolution in the same direction), else level.
"""

from __future__ import annotations

import numpy as np

from monitor.track import Track


class RuleClassifier:
    def __init__(self, window_s: float = 4.0, orbit_window_s: float = 30.0):
        self.window_s = window_s
        self.orbit_window_s = orbit_window_s

    def classify(self, track: Track) -> tuple[str, float]:
        rows = track.tail(self.window_s)
        if len(rows) < 3:
            return "level", 0.0
        t, pos = rows[:, 0], rows[:, 1:4]
        dt = max(t[-1] - t[0], 1e-6)
        vz = (pos[-1, 2] - pos[0, 2]) / dt
        if vz >= 1.0:
            return "climb", float(min(1.0, vz / 2.0))
        if vz <= -1.0:
            return "descent", float(min(1.0, -vz / 2.0))
        long = track.tail(self.orbit_window_s)
        d = np.diff(long[:, 1:3], axis=0)
        moving = np.hypot(d[:, 0], d[:, 1]) > 1e-3
        heading = np.unwrap(np.arctan2(d[moving, 0], d[moving, 1])) if moving.sum() >= 3 else np.zeros(3)
        recent = heading[-max(2, int(len(heading) * self.window_s / self.orbit_window_s)):]
        rate = np.degrees(recent[-1] - recent[0]) / dt
        if abs(rate) < 3.0:
            return "level", float(min(1.0, 1.0 - abs(rate) / 3.0 + 0.3))
        # Turned more than half a revolution in one direction: an orbit.
        turned = np.degrees(np.ptp(heading))
        return ("circle" if turned > 180.0 else "turn"), float(min(1.0, abs(rate) / 10.0))
