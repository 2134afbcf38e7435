"""Spatial queries on a building prior for the estimator and the simulator.

:class:`BuildingPrior` wraps a :class:`~priors.prior_file.PriorData` with shapely STRtrees
(built lazily, once) over the facade edges and the footprints. All queries take and return local
ENU metres in the prior's datum, and all are vectorised over their inputs:

- :meth:`BuildingPrior.edges_within` - edges within a radius of a position;
- :meth:`BuildingPrior.nearest_edges` - nearest edge to many points at once: edge index,
  distance, closest point on the edge and the edge's outward normal;
- :meth:`BuildingPrior.expected_scan` - the 2D range scan a sensor at (x, y, yaw) would see,
  rays cast against the edges near the pose (numpy ray-segment intersection);
- :meth:`BuildingPrior.building_at` - which footprint contains each point (-1 outside).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import shapely

from graphloc.geo import Datum

from .prior_file import PriorData, read_prior

__all__ = ["BuildingPrior", "NearestEdges", "load_prior"]


@dataclass(frozen=True)
class NearestEdges:
    """Per query point: edge index (-1 if none within ``max_distance``), distance (inf if none),
    closest point on that edge (N, 2) and the edge's unit outward normal (N, 2)."""

    index: np.ndarray
    distance: np.ndarray
    closest: np.ndarray
    normal: np.ndarray


class BuildingPrior:
    """Building footprints and facade lines in a local ENU frame, with spatial indexes."""

    def __init__(self, data: PriorData):
        self.data = data

    # ---- plain views -------------------------------------------------------------------------
    @property
    def datum(self) -> Datum:
        return self.data.datum

    @property
    def polygons(self) -> np.ndarray:
        return self.data.polygons

    @property
    def edges(self) -> np.ndarray:
        """(M, 4) x0, y0, x1, y1 in ENU metres; building material on the left."""
        return self.data.edges

    @cached_property
    def normals(self) -> np.ndarray:
        """(M, 2) unit outward (right-hand) normals of the edges."""
        d = self.edges[:, 2:] - self.edges[:, :2]
        return np.stack([d[:, 1], -d[:, 0]], axis=1) / np.hypot(d[:, 0], d[:, 1])[:, None]

    @cached_property
    def edge_lines(self) -> np.ndarray:
        return shapely.linestrings(self.edges.reshape(-1, 2, 2))

    @cached_property
    def edge_tree(self) -> shapely.STRtree:
        return shapely.STRtree(self.edge_lines)

    @cached_property
    def footprint_tree(self) -> shapely.STRtree:
        return shapely.STRtree(self.polygons)

    def outline_rings(self) -> list[np.ndarray]:
        """Exterior rings of every footprint as (K, 2) arrays, for plotting under a trajectory."""
        parts = shapely.get_parts(self.polygons)
        return [np.asarray(shapely.get_coordinates(shapely.get_exterior_ring(p))) for p in parts]

    def build_index(self) -> "BuildingPrior":
        """Build both trees now (they are otherwise built on first use)."""
        _ = self.edge_tree, self.footprint_tree, self.normals
        return self

    def __len__(self) -> int:
        return len(self.data)

    def __repr__(self) -> str:
        c = self.data.counts()
        return f"BuildingPrior({c['footprints']} footprints, {c['edges']} edges, datum={self.datum})"

    # ---- queries -----------------------------------------------------------------------------
    def edges_within(self, xy: np.ndarray | tuple[float, float], radius: float) -> np.ndarray:
        """Sorted indices of edges at distance <= ``radius`` from the position ``xy``."""
        p = shapely.points(np.asarray(xy, dtype=np.float64).reshape(2))
        return np.sort(self.edge_tree.query(p, predicate="dwithin", distance=float(radius)))

    def nearest_edges(self, points: np.ndarray, max_distance: float | None = None) -> NearestEdges:
        """Nearest edge to each of (N, 2) points, with its closest point and outward normal."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        n = len(pts)
        index = np.full(n, -1, dtype=np.int64)
        if n and len(self.edges):
            qi, ei = self.edge_tree.query_nearest(shapely.points(pts), max_distance=max_distance, all_matches=False)
            index[qi] = ei
        found = index >= 0
        closest = np.full((n, 2), np.nan)
        normal = np.full((n, 2), np.nan)
        distance = np.full(n, np.inf)
        if found.any():
            e = self.edges[index[found]]
            a, b, p = e[:, :2], e[:, 2:], pts[found]
            ab = b - a
            t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
            c = a + t[:, None] * ab
            closest[found] = c
            distance[found] = np.hypot(*(p - c).T)
            normal[found] = self.normals[index[found]]
        return NearestEdges(index=index, distance=distance, closest=closest, normal=normal)

    def expected_scan(
        self, x: float, y: float, yaw: float, angles: np.ndarray, max_range: float, chunk: int = 4_000_000
    ) -> np.ndarray:
        """Ranges (m) along beams at body-frame ``angles`` (rad) from pose (x, y, yaw); inf = no hit.

        Only edges within ``max_range`` of the pose (STRtree) are intersected; a hit exactly at
        ``max_range`` counts. The work is an (rays x edges) numpy broadcast, chunked over rays.
        """
        ang = np.asarray(angles, dtype=np.float64).reshape(-1)
        ranges = np.full(len(ang), np.inf)
        cand = self.edges_within((x, y), max_range)
        if len(cand) == 0 or len(ang) == 0:
            return ranges
        e = self.edges[cand]
        ax, ay = e[:, 0] - x, e[:, 1] - y  # segment start relative to the sensor
        sx, sy = e[:, 2] - e[:, 0], e[:, 3] - e[:, 1]
        step = max(1, chunk // len(cand))
        for lo in range(0, len(ang), step):
            th = yaw + ang[lo : lo + step, None]
            dx, dy = np.cos(th), np.sin(th)
            den = dx * sy - dy * sx  # cross(d, s)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (ax * sy - ay * sx) / den  # cross(a, s) / cross(d, s): distance along the ray
                u = (ax * dy - ay * dx) / den  # cross(a, d) / cross(d, s): position along the edge
            ok = (np.abs(den) > 1e-12) & (t >= 0) & (t <= max_range) & (u >= 0) & (u <= 1)
            r = np.where(ok, t, np.inf).min(axis=1)
            ranges[lo : lo + step] = r
        return ranges

    def building_at(self, points: np.ndarray) -> np.ndarray:
        """Footprint row containing each of (N, 2) points, -1 where none (first match if several)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(pts), -1, dtype=np.int64)
        qi, bi = self.footprint_tree.query(shapely.points(pts), predicate="within")
        first = np.unique(qi, return_index=True)[1]
        out[qi[first]] = bi[first]
        return out


def load_prior(path: Path | str) -> BuildingPrior:
    """Read a prior file (see :mod:`priors.prior_file`) into a queryable :class:`BuildingPrior`."""
    return BuildingPrior(read_prior(path))
