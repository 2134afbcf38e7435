"""Footprints -> facade line segments (RDP) and a densified outline point cloud, vectorised.

Edges come from the Douglas-Peucker simplified rings (``shapely.simplify(...,
preserve_topology=False)``: facades are flat, so a large epsilon merges the many nearly collinear
OSM vertices into one line per wall). Rings are oriented first (exterior counter-clockwise, holes
clockwise) so the building's material is always on the left of an edge and the right-hand
normal ``(dy, -dx)`` points out of the wall, into the street or the courtyard.

Points are sampled from the unsimplified (repaired) rings at equal arc-length steps no longer than
``spacing``, every ring on its own, so each point lies on the mapped outline.
"""

from __future__ import annotations

import numpy as np
import shapely

__all__ = ["polygon_rings", "ring_segments", "facade_edges", "densify_outlines"]


def polygon_rings(polys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All rings (exterior and interior) of (Multi)Polygons, and the index of the owning row."""
    pieces, owner = shapely.get_parts(polys, return_index=True)
    rings, k = shapely.get_rings(pieces, return_index=True)
    return rings, owner[k]


def ring_segments(rings: np.ndarray, ring_owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive vertex pairs of closed rings -> (M, 4) [x0, y0, x1, y1] and owner index (M,)."""
    xy, r = shapely.get_coordinates(rings, return_index=True)
    same = r[:-1] == r[1:]  # drops the wrap from one ring's closing vertex to the next ring
    seg = np.hstack([xy[:-1][same], xy[1:][same]])
    owner = ring_owner[r[:-1][same]]
    nonzero = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) > 1e-9
    return seg[nonzero], owner[nonzero].astype(np.int32)


def facade_edges(polys: np.ndarray, rdp_eps: float) -> tuple[np.ndarray, np.ndarray]:
    """RDP-simplified outline edges of every footprint, material on the left.

    A ring that Douglas-Peucker collapses (a light well narrower than ``rdp_eps``) disappears; a
    footprint that collapses entirely keeps its unsimplified rings rather than vanishing.
    """
    oriented = shapely.orient_polygons(polys, exterior_cw=False)
    simple = shapely.simplify(oriented, rdp_eps, preserve_topology=False) if rdp_eps > 0 else oriented
    collapsed = shapely.is_empty(simple) | (shapely.area(simple) <= 0)
    simple = np.where(collapsed, oriented, simple)
    # GEOS keeps ring orientation through simplify, re-orient anyway (cheap, and it is the contract)
    simple = shapely.orient_polygons(simple, exterior_cw=False)
    rings, owner = polygon_rings(simple)
    return ring_segments(rings, owner)


def densify_outlines(polys: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every <= ``spacing`` m along every ring (ring start included): (K, 2) and owner (K,)."""
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    rings, ring_owner = polygon_rings(polys)
    xy, r = shapely.get_coordinates(rings, return_index=True)
    same = r[:-1] == r[1:]
    a, b, seg_ring = xy[:-1][same], xy[1:][same], r[:-1][same]
    seg_len = np.hypot(*(b - a).T)
    cum_end = np.cumsum(seg_len)
    cum_start = cum_end - seg_len
    n_rings = len(rings)
    ring_len = np.bincount(seg_ring, weights=seg_len, minlength=n_rings)
    first_seg = np.searchsorted(seg_ring, np.arange(n_rings))  # segments are grouped by ring
    ring_start = cum_start[np.minimum(first_seg, len(cum_start) - 1)] if len(cum_start) else np.zeros(n_rings)
    n_pts = np.maximum(np.ceil(ring_len / spacing).astype(np.int64), 1) * (ring_len > 0)
    pr = np.repeat(np.arange(n_rings), n_pts)  # ring of each point
    k = np.arange(len(pr)) - np.repeat(np.cumsum(n_pts) - n_pts, n_pts)  # index within its ring
    s = ring_start[pr] + k * (ring_len[pr] / n_pts[pr])  # global arc length of each point
    si = np.searchsorted(cum_end, s, side="right")
    last_seg = first_seg + np.bincount(seg_ring, minlength=n_rings) - 1
    si = np.clip(si, first_seg[pr], last_seg[pr])  # float round-off at ring ends stays in the ring
    frac = np.clip((s - cum_start[si]) / np.where(seg_len[si] > 0, seg_len[si], 1.0), 0.0, 1.0)
    pts = a[si] + frac[:, None] * (b[si] - a[si])
    return pts, ring_owner[pr].astype(np.int32)
