"""Loop candidates: map-closures place recognition over local maps, and revisits the marginals allow.

``MapClosures`` (PRBonn) turns each local map into a bird's-eye density image, matches ORB features
against every earlier map (skipping the three before it) and aligns the matches with 2D RANSAC: a
candidate is (reference map, query map, query_T_ref, inliers). Planar scans have no ground to align
to, so their maps are passed with normals straight up (the library's overload taking voxel means and
normals), which makes its ground alignment the identity instead of a fit to points with no z extent.

A revisit place recognition misses (a corridor seen the other way round) is still a candidate when
the estimate puts two local maps' origins within ``distance_gate_sigma`` of their marginal
uncertainty: the registration then starts from the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from .local_maps import KeyframeScans, LocalMap

__all__ = ["Candidate", "place_recognition", "distance_candidates"]


@dataclass
class Candidate:
    ref: LocalMap
    query: LocalMap
    guess: np.ndarray  # 4x4 ref_T_query (body frames of the two anchors)
    source: Literal["place_recognition", "distance", "injected"]
    inliers: int = 0


def place_recognition(scans: KeyframeScans, poses: np.ndarray, split_m: float, resolution: float,
                      max_range: float, inliers_threshold: int, hamming: int,
                      top_k: int) -> tuple[list[LocalMap], list[Candidate]]:
    """Local maps every ``split_m`` of displacement and map-closures' best ``top_k`` candidates for each.

    The accumulation follows map-closures' own pipeline (``map_closures/pipeline.py``): integrate each
    keyframe's scan at its pose relative to the map origin; at the split, query, keep the points within
    ``max_range`` of the current pose, re-express them in the new origin's frame.
    """
    from map_closures.config import MapClosuresConfig
    from map_closures.map_closures import MapClosures
    from map_closures.voxel_map import VoxelMap

    detector = MapClosures(MapClosuresConfig(density_map_resolution=float(resolution), inliers_threshold=inliers_threshold,
                                             hamming_distance_threshold=int(hamming)))
    voxels = VoxelMap(float(resolution), float(max_range))
    maps: list[LocalMap] = []
    cands: list[Candidate] = []
    n = len(poses)
    anchor, members = 0, []
    for k in range(n):
        rel = np.linalg.inv(poses[anchor]) @ poses[k]
        members.append(k)
        p = scans.points.get(k)
        if p is not None and len(p):
            voxels.integrate_frame(p, rel)
        if np.linalg.norm(rel[:3, 3]) <= split_m and k != n - 1:
            continue
        pts = voxels.point_cloud()
        lm = LocalMap(len(maps), anchor, members)
        maps.append(lm)
        if len(pts) >= 10:
            if scans.planar:
                up = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
                found = detector.get_top_k_closures(lm.id, pts, int(top_k), pts, up)
            else:
                found = detector.get_top_k_closures(lm.id, pts, int(top_k))
            for c in found:
                if c.number_of_inliers >= inliers_threshold:
                    query_T_ref = np.asarray(c.pose)
                    cands.append(Candidate(maps[c.source_id], lm, np.linalg.inv(query_T_ref), "place_recognition",
                                           int(c.number_of_inliers)))
        voxels.remove_far_away_points(rel[:3, 3])
        keep = voxels.point_cloud()
        voxels.clear()
        if len(keep):
            voxels.integrate_frame(keep, np.linalg.inv(rel))
        anchor, members = k, [k]
    return maps, cands


def distance_candidates(maps: list[LocalMap], poses: np.ndarray, lengths: np.ndarray, covariances: Optional[np.ndarray],
                        min_gap_m: float, gate_sigma: float, floor_m: float, per_map: int,
                        taken: set[tuple[int, int]]) -> list[Candidate]:
    """Pairs of local maps at least ``min_gap_m`` apart along the path whose origins the estimate puts within
    ``max(floor_m, gate_sigma * sqrt(tr S_a + tr S_b))`` (S: marginal position covariances; without marginals the
    floor alone), nearest ``per_map`` per query map, skipping pairs already in ``taken``."""
    if per_map <= 0 or len(maps) < 2:
        return []
    anchors = np.array([m.anchor for m in maps])
    pos = poses[anchors, :3, 3]
    tr = np.zeros(len(maps)) if covariances is None else np.array([np.trace(covariances[a][3:, 3:]) for a in anchors])
    out = []
    for q in range(len(maps)):
        gap = lengths[anchors[q]] - lengths[anchors[:q]]
        d = np.linalg.norm(pos[:q] - pos[q], axis=1)
        radius = np.maximum(floor_m, gate_sigma * np.sqrt(tr[:q] + tr[q]))
        ok = np.flatnonzero((gap > min_gap_m) & (d <= radius))
        for r in ok[np.argsort(d[ok])]:
            if (int(r), q) in taken:
                continue
            guess = np.linalg.inv(poses[anchors[r]]) @ poses[anchors[q]]
            out.append(Candidate(maps[int(r)], maps[q], guess, "distance"))
            taken.add((int(r), q))
            if sum(1 for c in out if c.query.id == q) >= per_map:
                break
    return out
