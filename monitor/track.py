"""The cleaned recent history of one vehicle, on its local tangent plane.

In: rows appended by the preprocessing stage (uniform time grid once repaired). Out:
column views (numpy arrays, oldest first) read by the classifier and the predictors.
A fixed-capacity ring buffer, so memory per vehicle is bounded whatever the flight length.
"""

from __future__ import annotations

import numpy as np

#: Column order of a track row. Velocities are the vehicle's reported ones (ENU), NaN
#: when absent; attitude in radians; pressure in hPa; gyro rad/s and accel m/s² body axes.
COLUMNS: tuple[str, ...] = (
    "t_s", "e_m", "n_m", "u_m",
    "ve_m_s", "vn_m_s", "vu_m_s",
    "roll_rad", "pitch_rad", "yaw_rad",
    "press_hpa",
    "gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s",
    "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2",
    "repaired",  # 1.0 where the row was interpolated rather than measured
)
COL = {name: i for i, name in enumerate(COLUMNS)}


class Track:
    """Ring buffer of the last ``capacity`` rows of one vehicle."""

    def __init__(self, capacity: int = 600):
        self.capacity = capacity
        self._buf = np.full((2 * capacity, len(COLUMNS)), np.nan)
        self._start = 0
        self._len = 0

    def __len__(self) -> int:
        return self._len

    def reset(self) -> None:
        self._start = 0
        self._len = 0

    def append(self, row: np.ndarray) -> None:
        """Append one row (length ``len(COLUMNS)``)."""
        end = self._start + self._len
        if end == self._buf.shape[0]:
            # Compact: keep the newest capacity-1 rows at the front. Amortised O(1).
            keep = self.capacity - 1
            self._buf[:keep] = self._buf[end - keep:end]
            self._start, self._len, end = 0, keep, keep
        self._buf[end] = row
        if self._len == self.capacity:
            self._start += 1
        else:
            self._len += 1

    @property
    def data(self) -> np.ndarray:
        """All rows, oldest first, as a (N, len(COLUMNS)) view."""
        return self._buf[self._start:self._start + self._len]

    def column(self, name: str) -> np.ndarray:
        return self.data[:, COL[name]]

    @property
    def t(self) -> np.ndarray:
        return self.data[:, 0]

    @property
    def pos(self) -> np.ndarray:
        """(N, 3) east, north, up in metres."""
        return self.data[:, 1:4]

    @property
    def vel(self) -> np.ndarray:
        """(N, 3) reported ENU velocity in m/s (NaN where the vehicle sent none)."""
        return self.data[:, 4:7]

    def last(self, name: str) -> float:
        return float(self._buf[self._start + self._len - 1, COL[name]])

    def tail(self, seconds: float) -> np.ndarray:
        """Rows of the last ``seconds`` (inclusive of the newest)."""
        d = self.data
        if not len(d):
            return d
        i = np.searchsorted(d[:, 0], d[-1, 0] - seconds, side="left")
        return d[i:]
