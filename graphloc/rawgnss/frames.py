"""ECEF <-> the run's local ENU: one rotation and one origin, applied to arrays of satellites at once.

``graphloc.geo.Datum`` converts geodetic coordinates; satellites arrive in ECEF (20 000 km up), and
the topocentric frame is exactly ``R (x - x0)``, so this is a 3x3 matrix product (checked against
the Datum's PROJ pipeline in the tests), cheap for every satellite of every epoch.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from pyproj import Transformer

from ..geo import Datum

__all__ = ["EnuFrame", "geodetic_to_ecef", "ecef_to_geodetic", "az_el"]


@lru_cache(maxsize=1)
def _cart() -> Transformer:
    """Built once: screening converts every epoch's solution."""
    return Transformer.from_pipeline("+proj=cart +ellps=WGS84")


def geodetic_to_ecef(lat_deg, lon_deg, h_m) -> np.ndarray:
    x, y, z = _cart().transform(np.asarray(lon_deg, float), np.asarray(lat_deg, float), np.asarray(h_m, float))
    return np.stack([np.asarray(x), np.asarray(y), np.asarray(z)], axis=-1)


def ecef_to_geodetic(xyz) -> np.ndarray:
    """(..., 3) ECEF -> (..., 3) lat, lon (degrees), height (m)."""
    a = np.asarray(xyz, dtype=np.float64)
    lon, lat, h = _cart().transform(a[..., 0].copy(), a[..., 1].copy(), a[..., 2].copy(), direction="INVERSE")
    return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(h)], axis=-1)


@dataclass(frozen=True)
class EnuFrame:
    """The datum's ENU frame seen from ECEF: ``enu = R @ (ecef - origin)``."""

    datum: Datum

    @cached_property
    def origin(self) -> np.ndarray:
        return geodetic_to_ecef(self.datum.lat0, self.datum.lon0, self.datum.h0)

    @cached_property
    def R(self) -> np.ndarray:
        return self.datum.ecef_R_enu().T

    def to_enu(self, ecef: np.ndarray) -> np.ndarray:
        return (np.asarray(ecef, dtype=np.float64) - self.origin) @ self.R.T

    def to_ecef(self, enu: np.ndarray) -> np.ndarray:
        return np.asarray(enu, dtype=np.float64) @ self.R + self.origin

    def vec_to_enu(self, v_ecef: np.ndarray) -> np.ndarray:
        return np.asarray(v_ecef, dtype=np.float64) @ self.R.T

    @classmethod
    def at_ecef(cls, xyz: np.ndarray) -> "EnuFrame":
        lat, lon, h = ecef_to_geodetic(np.asarray(xyz, float).reshape(3))
        return cls(Datum(float(lat), float(lon), float(h)))


def az_el(rx_enu: np.ndarray, sat_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth (rad, clockwise from north) and elevation (rad) of each satellite seen from ``rx_enu``.

    The local vertical at the receiver is the datum's within a few kilometres (1e-4 rad per 600 m),
    far inside any elevation mask's meaning.
    """
    d = np.asarray(sat_enu, float) - np.asarray(rx_enu, float).reshape(1, 3)
    az = np.arctan2(d[:, 0], d[:, 1]) % (2 * np.pi)
    el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    return az, el
