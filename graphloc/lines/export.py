"""Matched building lines per keyframe as WGS84 GeoJSON, for report.html and GIS tools.

Each match gives two LineStrings: the scan segment placed by the estimated pose
(``kind: scan_segment``) and the prior edge it was matched to, moved into the world by the
estimated map offset (``kind: map_edge``); both carry the keyframe, segment, edge and cost.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

from ..geo import Datum
from ..graph.pose_graph import X

__all__ = ["matched_lines_geojson", "matched_segments"]


def matched_segments(frontend, values: gtsam.Values) -> list[tuple[dict[str, Any], np.ndarray, np.ndarray]]:
    """Every keyframe's current matches in the world frame: (properties, scan segment (2, 2), prior edge
    (2, 2)) per match (``frontend``: a BuildingLinesFrontend). The one walk over the matches that the
    GeoJSON export and the daemon's live view both read."""
    out: list[tuple[dict[str, Any], np.ndarray, np.ndarray]] = []
    if frontend.prior is None:
        return out
    for i, kf in sorted(frontend.keyframes.items()):
        res = kf.matches
        if res is None or not len(res) or not values.exists(X(i)):
            continue
        M = values.atPose3(X(i)).compose(frontend.body_T_sensor).matrix()
        a3, b3 = kf.segments.endpoints3()
        ew, _ = frontend._edges_in_world(res.edge, values)
        for j, (s, e) in enumerate(zip(res.segment, res.edge)):
            seg = np.stack([a3[s], b3[s]]) @ M[:2, :3].T + M[:2, 3]
            props = {"keyframe": int(i), "segment": int(s), "edge": int(e), "cost_m": float(res.cost[j]),
                     "length_m": float(kf.segments.length[s]), "rms_m": float(kf.segments.rms[s])}
            out.append((props, seg, ew[j].reshape(2, 2)))
    return out


def matched_lines_geojson(frontend, values: gtsam.Values, datum: Datum, rows=None) -> dict[str, Any]:
    """FeatureCollection of every keyframe's current matches (``frontend``: a BuildingLinesFrontend; ``rows``:
    its :func:`matched_segments` when the caller already has them)."""
    feats: list[dict] = []

    def lonlat(xy: np.ndarray) -> list[list[float]]:
        g = datum.to_geodetic(xy[:, 0], xy[:, 1], np.zeros(len(xy)))
        lat, lon = g[:, 0], g[:, 1]
        return [[float(a), float(b)] for a, b in zip(lon, lat)]

    for props, seg, edge in (matched_segments(frontend, values) if rows is None else rows):
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": lonlat(seg)},
                      "properties": {**props, "kind": "scan_segment"}})
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": lonlat(edge)},
                      "properties": {**props, "kind": "map_edge"}})
    return {"type": "FeatureCollection", "features": feats}
