"""Datum: the one place that knows geodesy (WGS84 <-> local ENU, bearings).

Everything else in graphloc works in a local metric ENU frame (x east, y north, z up) anchored
at a datum; lat/lon in degrees exist only at the file edges. Every output holding local
coordinates records the datum through ``Datum.to_dict`` so it can be put back on the globe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from pyproj import Geod, Transformer

__all__ = ["Datum", "haversine_bearing", "haversine_distance", "WGS84_GEOD"]

WGS84_GEOD = Geod(ellps="WGS84")
_EARTH_RADIUS_M = 6371008.8


@dataclass(frozen=True)
class Datum:
    """Origin of a local ENU frame on the WGS84 ellipsoid (degrees, metres above ellipsoid).

    The transform is PROJ's exact cart + topocentric pipeline (not a flat-earth approximation),
    so the round trip stays sub-millimetre tens of kilometres out.
    """

    lat0: float
    lon0: float
    h0: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat0", "lon0", "h0"):
            v = getattr(self, name)
            # numpy scalars print as np.float64(...) inside a PROJ string, which PROJ ignores.
            object.__setattr__(self, name, float(v))
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"datum {name} must be finite, got {v!r}")
        if not -90.0 <= self.lat0 <= 90.0:
            raise ValueError(f"datum latitude {self.lat0} outside [-90, 90]")
        if not -180.0 <= self.lon0 <= 180.0:
            raise ValueError(f"datum longitude {self.lon0} outside [-180, 180]")

    @property
    def pipeline(self) -> str:
        return (
            "+proj=pipeline +step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lon_0={self.lon0!r} +lat_0={self.lat0!r} +h_0={self.h0!r}"
        )

    @cached_property
    def _forward(self) -> Transformer:
        return Transformer.from_pipeline(self.pipeline)

    def ecef_R_enu(self) -> np.ndarray:
        """Columns: the east, north and up axes of this ENU frame in ECEF (geodetic latitude, WGS84): what
        turns a direction between two datums' frames, or a satellite's ECEF vector into this frame."""
        la, lo = np.radians(self.lat0), np.radians(self.lon0)
        sl, cl, so, co = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
        return np.array([[-so, -sl * co, cl * co],
                         [co, -sl * so, cl * so],
                         [0.0, cl, sl]])

    def to_enu(self, lat: Any, lon: Any, h: Any = 0.0) -> np.ndarray:
        """Degrees/metres -> local ENU metres, shape (..., 3)."""
        lat_a, lon_a, h_a = np.broadcast_arrays(
            np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64), np.asarray(h, dtype=np.float64)
        )
        # cart expects (lon, lat, h) in degrees.
        e, n, u = self._forward.transform(lon_a.copy(), lat_a.copy(), h_a.copy())
        return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)

    def to_geodetic(self, e: Any, n: Any, u: Any = 0.0) -> np.ndarray:
        """Local ENU metres -> (lat, lon, h), shape (..., 3)."""
        e_a, n_a, u_a = np.broadcast_arrays(
            np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64), np.asarray(u, dtype=np.float64)
        )
        lon, lat, h = self._forward.transform(e_a.copy(), n_a.copy(), u_a.copy(), direction="INVERSE")
        return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(h)], axis=-1)

    def to_dict(self) -> dict[str, Any]:
        return {"lat0": self.lat0, "lon0": self.lon0, "h0": self.h0, "frame": "ENU", "ellipsoid": "WGS84"}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Datum":
        return cls(float(d["lat0"]), float(d["lon0"]), float(d.get("h0", 0.0)))

    @classmethod
    def parse(cls, text: str) -> "Datum":
        """'LAT,LON[,ALT]' as typed on a command line."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) not in (2, 3):
            raise ValueError(f"datum must be LAT,LON[,ALT], got {text!r}")
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise ValueError(f"datum must be numbers LAT,LON[,ALT], got {text!r}") from exc
        return cls(*vals)


def haversine_distance(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance in metres on the mean sphere."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * _EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(a)))


def haversine_bearing(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Initial great-circle course from fix 1 to fix 2, radians clockwise from north.

    The RIT shuttle corrected the GNSS heading with this course; the IMU frontend uses it for
    the initial yaw when nothing reports an absolute heading (ENU yaw = pi/2 - course).
    """
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dl = math.radians(lon2 - lon1)
    x = math.sin(dl) * math.cos(p2)
    y = math.cos(p1) * math.sin(p2) - math.sin(p1) * math.cos(p2) * math.cos(dl)
    return math.atan2(x, y) % (2 * math.pi)
