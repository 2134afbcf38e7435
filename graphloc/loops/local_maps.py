"""Local maps from the keyframe scans, as map-closures' own pipeline and KISS-SLAM build them.

Place recognition compares maps, not scans: one 2D laser scan or one 3D sweep has too little
structure for a density image to hold distinctive corners. The keyframe scans are accumulated at
their (pre-closure) estimated poses into map-closures' ``VoxelMap`` in the frame of the local map's
first keyframe; after ``split_m`` of displacement the map is closed, handed to ``MapClosures``, and
the next one starts from the points still within range (the carried-over part that gives
consecutive density maps their shared context: without it no ACES map found a partner).

Verification needs maps with no scan in common (else a map matches itself through the carried
points), so it rebuilds each map from the keyframes within ``window_m`` of path length of its origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["KeyframeScans", "LocalMap", "path_lengths", "window_points"]


@dataclass
class KeyframeScans:
    """Each keyframe's scan in its own body frame, and whether the scans are planar (2D laser, z = 0)."""

    points: dict[int, np.ndarray]  # keyframe index -> Nx3 float64, body frame
    planar: bool

    @classmethod
    def from_sensor_frame(cls, points: dict[int, np.ndarray], body_T_sensor: dict[int, np.ndarray]) -> "KeyframeScans":
        """``points`` in the sensor frame, ``body_T_sensor`` per keyframe (4x4). Planar when every point has z = 0
        in the sensor frame: the LiDAR frontend's own rule for a 2D scan."""
        planar = bool(points) and all(np.all(p[:, 2] == 0.0) for p in points.values())
        out = {}
        for k, p in points.items():
            T = body_T_sensor[k]
            out[k] = np.asarray(p, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        return cls(out, planar)


@dataclass
class LocalMap:
    """A local map: its origin keyframe (the frame its points are in) and the keyframes it was built from."""

    id: int
    anchor: int
    keyframes: list[int] = field(default_factory=list)


def path_lengths(poses: np.ndarray) -> np.ndarray:
    """Distance travelled up to each keyframe (m), from the estimated positions."""
    pos = np.asarray(poses)[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])


def window_points(scans: KeyframeScans, poses: np.ndarray, anchor: int, lengths: np.ndarray,
                  window_m: float) -> np.ndarray:
    """Points of the keyframes within ``window_m`` of path length of ``anchor``, in the anchor's body frame."""
    A_inv = np.linalg.inv(poses[anchor])
    ks = np.flatnonzero(np.abs(lengths - lengths[anchor]) <= window_m)
    parts = []
    for k in ks:
        p = scans.points.get(int(k))
        if p is None or not len(p):
            continue
        T = A_inv @ poses[k]
        parts.append(p @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(parts) if parts else np.zeros((0, 3))
