"""Local tangent plane (east-north-up metres) around an origin, vectorised with numpy.

In: latitude/longitude in degrees and altitude AMSL in metres. Out: ENU metres. The
projection uses the WGS-84 radii of curvature at the origin (meridional M and prime
vertical N), which is exact to first order and within centimetres over the few
kilometres a monitored vehicle covers; longitude differences are wrapped so that a
frame that straddles the antimeridian stays continuous.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


def wrap_deg(delta_deg: np.ndarray | float) -> np.ndarray | float:
    """Wrap a longitude difference into [-180, 180)."""
    return (np.asarray(delta_deg) + 180.0) % 360.0 - 180.0


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """An east-north-up frame tangent at (lat0_deg, lon0_deg, alt0_m)."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0
    #: Meridional radius M and N·cos(lat0) at the origin (computed once).
    _radii: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        phi = math.radians(self.lat0_deg)
        s2 = math.sin(phi) ** 2
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s2)
        m = WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5
        object.__setattr__(self, "_radii", (m, n * math.cos(phi)))

    @property
    def radii_m(self) -> tuple[float, float]:
        """Meridional radius M and N·cos(lat0) at the origin (m per radian of latitude, longitude)."""
        return self._radii

    def to_enu(self, lat_deg, lon_deg, alt_m):
        """ENU metres of geodetic points (scalars or arrays broadcast together)."""
        m, ncos = self._radii
        e = np.radians(wrap_deg(np.asarray(lon_deg, dtype=float) - self.lon0_deg)) * ncos
        n = np.radians(np.asarray(lat_deg, dtype=float) - self.lat0_deg) * m
        u = np.asarray(alt_m, dtype=float) - self.alt0_m
        return e, n, u

    def to_geodetic(self, e_m, n_m, u_m):
        """Latitude, longitude (degrees, longitude wrapped) and AMSL altitude of ENU points."""
        m, ncos = self._radii
        lat = self.lat0_deg + np.degrees(np.asarray(n_m, dtype=float) / m)
        lon = wrap_deg(self.lon0_deg + np.degrees(np.asarray(e_m, dtype=float) / ncos))
        return lat, lon, np.asarray(u_m, dtype=float) + self.alt0_m

    def point_to_geodetic(self, e_m: float, n_m: float, u_m: float) -> tuple[float, float, float]:
        """``to_geodetic`` of one point, in plain floats (the same operations)."""
        m, ncos = self._radii
        return (self.lat0_deg + math.degrees(n_m / m),
                (self.lon0_deg + math.degrees(e_m / ncos) + 180.0) % 360.0 - 180.0, u_m + self.alt0_m)
