"""Which satellites the antenna can see: rays through extruded building footprints, or signal tests.

Map test: every satellite's ray leaves the antenna at (azimuth, elevation); where its horizontal
track crosses a footprint edge at distance t, the ray is at height z_ant + t tan(el), and the
building there is the edge's building height. The prior's footprints are closed rings, so a ray
through a building crosses one of its edges. The map is not exact (OSM outlines and roof heights
are metres off), so the decision has three values: ``NLOS`` where the ray passes an edge, inside
it, more than ``margin`` below the roof; ``UNCERTAIN`` where it passes within ``margin`` of a roof
or of an edge's end; ``LOS`` otherwise. All satellites x all nearby edges in one numpy broadcast.

No map: a satellite is taken as NLOS when its C/N0 is low, or low at low elevation (reflected
signals lose several dB-Hz; low satellites are the ones streets block). The thresholds are config.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LOS", "NLOS", "UNCERTAIN", "DECISION_NAMES", "classify_map", "classify_signal", "skyline"]

LOS, NLOS, UNCERTAIN = 0, 1, 2
DECISION_NAMES = {LOS: "los", NLOS: "nlos", UNCERTAIN: "uncertain"}


def _crossings(ant: np.ndarray, az: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance t along each ray's horizontal track, position u along each edge, edge length: (N, M) each."""
    dx, dy = np.sin(az)[:, None], np.cos(az)[:, None]  # azimuth clockwise from north
    ax, ay = edges[None, :, 0] - ant[0], edges[None, :, 1] - ant[1]
    sx, sy = (edges[:, 2] - edges[:, 0])[None, :], (edges[:, 3] - edges[:, 1])[None, :]
    den = dx * sy - dy * sx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ax * sy - ay * sx) / den
        u = (ax * dy - ay * dx) / den
    length = np.hypot(sx, sy)
    t = np.where(np.abs(den) > 1e-12, t, np.nan)
    return t, u, length


def classify_map(antenna_enu: np.ndarray, az: np.ndarray, el: np.ndarray, edges: np.ndarray,
                 edge_height: np.ndarray, margin_m: float, max_range_m: float = 300.0) -> np.ndarray:
    """LOS / NLOS / UNCERTAIN per satellite; ``edges`` (M, 4) x0 y0 x1 y1 and roof heights (M,) on the
    antenna's vertical datum (z = 0 at the ground of the prior)."""
    ant = np.asarray(antenna_enu, dtype=np.float64).reshape(3)
    az = np.asarray(az, dtype=np.float64).reshape(-1)
    el = np.asarray(el, dtype=np.float64).reshape(-1)
    out = np.full(len(az), LOS, dtype=np.int64)
    if len(az) == 0 or len(edges) == 0:
        return out
    t, u, length = _crossings(ant, az, np.asarray(edges, dtype=np.float64))
    ok = np.isfinite(t) & (t > 0) & (t <= max_range_m)
    ray_z = ant[2] + np.where(ok, t, 0.0) * np.tan(el)[:, None]
    clearance = np.asarray(edge_height, dtype=np.float64)[None, :] - ray_z  # > 0: the roof is above the ray
    du = margin_m / np.maximum(length, 1e-9)
    inside = (u >= du) & (u <= 1 - du)
    near = (u >= -du) & (u <= 1 + du)
    blocked = (ok & inside & (clearance > margin_m)).any(axis=1)
    maybe = (ok & near & (clearance > -margin_m)).any(axis=1)
    out[maybe] = UNCERTAIN
    out[blocked] = NLOS
    return out


def classify_signal(el: np.ndarray, cn0: np.ndarray, cn0_nlos: float, el_low_rad: float,
                    cn0_low_el: float) -> np.ndarray:
    """No map: NLOS where C/N0 < ``cn0_nlos``, or elevation < ``el_low_rad`` with C/N0 < ``cn0_low_el``.

    An unknown elevation (NaN: no ephemeris) leaves the C/N0 test alone; an unknown C/N0, LOS.
    """
    el = np.asarray(el, dtype=np.float64)
    cn0 = np.asarray(cn0, dtype=np.float64)
    weak = np.isfinite(cn0) & (cn0 < cn0_nlos)
    low = np.isfinite(el) & (el < el_low_rad) & np.isfinite(cn0) & (cn0 < cn0_low_el)
    return np.where(weak | low, NLOS, LOS).astype(np.int64)


def skyline(antenna_enu: np.ndarray, edges: np.ndarray, edge_height: np.ndarray, n_az: int = 360,
            max_range_m: float = 300.0) -> tuple[np.ndarray, np.ndarray]:
    """Azimuths and the elevation of the highest building edge along each: the sky plot's skyline."""
    ant = np.asarray(antenna_enu, dtype=np.float64).reshape(3)
    az = np.linspace(0, 2 * np.pi, n_az, endpoint=False)
    if len(edges) == 0:
        return az, np.zeros(n_az)
    t, u, _ = _crossings(ant, az, np.asarray(edges, dtype=np.float64))
    ok = np.isfinite(t) & (t > 0) & (t <= max_range_m) & (u >= 0) & (u <= 1)
    elev = np.arctan2(np.asarray(edge_height, float)[None, :] - ant[2], np.where(ok, t, np.inf))
    return az, np.clip(np.where(ok, elev, 0.0).max(axis=1), 0.0, None)
