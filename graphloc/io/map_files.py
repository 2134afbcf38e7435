"""Map files from an optimised run: a PLY point cloud and an occupancy grid in ROS map_server format.

Both are built from the LiDAR keyframes placed with their optimised poses, so a wrong pose shows
up as a doubled wall, which is what a person looks for first.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..core.rejections import LogReadError

__all__ = ["world_points", "write_ply_map", "write_occupancy_grid", "write_keyframe_maps", "read_point_map"]


def world_points(keyframe_points: dict[int, np.ndarray], world_T_sensor: dict[int, np.ndarray],
                 voxel: float) -> np.ndarray:
    """Every keyframe's points in the world, voxel-downsampled (one point per voxel)."""
    chunks = [pts.astype(np.float64) @ world_T_sensor[k][:3, :3].T + world_T_sensor[k][:3, 3]
              for k, pts in keyframe_points.items() if k in world_T_sensor and len(pts)]
    if not chunks:
        return np.zeros((0, 3))
    from kiss_icp.voxelization import voxel_down_sample

    return np.asarray(voxel_down_sample(np.vstack(chunks), float(voxel)))


def write_ply_map(points: np.ndarray, path: Path) -> Path:
    """Binary PLY through open3d (opens in CloudCompare, MeshLab, Open3D)."""
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.t.io.write_point_cloud(str(path), pc, write_ascii=False):
        raise OSError(f"{path}: open3d could not write the point cloud")
    return path


def write_occupancy_grid(scans: Sequence[tuple[np.ndarray, np.ndarray]], path_png: Path, resolution: float = 0.1,
                         max_rays: int = 720, margin_m: float = 5.0, band: Optional[tuple[float, float]] = None,
                         datum: Optional[dict] = None) -> Path:
    """Occupancy grid from (sensor origin xyz, hit points Nx3) pairs in the world frame.

    Cells hit are occupied; cells crossed by a ray on its way to a hit are free; the rest unknown.
    ``band`` keeps hits whose height above the sensor lies in [lo, hi] (None: all, as for 2D scans).
    Written as PNG (0 occupied, 254 free, 205 unknown) plus the YAML map_server reads.
    """
    import cv2
    import yaml

    kept = []
    for origin, pts in scans:
        p = np.asarray(pts, dtype=np.float64)
        if band is not None:
            dz = p[:, 2] - origin[2]
            p = p[(dz >= band[0]) & (dz <= band[1])]
        if len(p) > max_rays:
            p = p[np.linspace(0, len(p) - 1, max_rays).astype(int)]
        if len(p):
            kept.append((np.asarray(origin, dtype=np.float64), p))
    if not kept:
        raise ValueError("no points to build an occupancy grid from")
    allxy = np.vstack([np.vstack([o[None, :2], p[:, :2]]) for o, p in kept])
    lo = allxy.min(axis=0) - margin_m
    hi = allxy.max(axis=0) + margin_m
    w, h = (np.ceil((hi - lo) / resolution).astype(int) + 1).tolist()
    if w * h > 50_000_000:
        raise ValueError(f"occupancy grid of {w}x{h} cells is too large; use a coarser resolution")
    free = np.zeros((h, w), np.uint8)
    hits = np.zeros((h, w), np.int32)

    def cell(xy: np.ndarray) -> np.ndarray:
        c = np.floor((xy - lo) / resolution).astype(int)
        return np.column_stack([c[:, 0], h - 1 - c[:, 1]])  # image rows grow southwards

    for origin, p in kept:
        o = cell(origin[None, :2])[0]
        cp = cell(p[:, :2])
        for x, y in cp:
            cv2.line(free, (int(o[0]), int(o[1])), (int(x), int(y)), 1, 1)
        np.add.at(hits, (cp[:, 1], cp[:, 0]), 1)
    img = np.full((h, w), 205, np.uint8)
    img[free > 0] = 254
    img[hits > 0] = 0
    path_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path_png), img)
    meta = {"image": path_png.name, "resolution": float(resolution), "origin": [float(lo[0]), float(lo[1]), 0.0],
            "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary"}
    if datum is not None:
        meta["graphloc_datum"] = datum  # map_server ignores unknown keys
    path_png.with_suffix(".yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return path_png


def read_point_map(path) -> np.ndarray:
    """Points (N, 3) of a PLY/PCD map through open3d; a clear error for a missing or empty file."""
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise LogReadError(p, "no such point-cloud map")
    pc = o3d.t.io.read_point_cloud(str(p))
    if "positions" not in pc.point or len(pc.point.positions) == 0:
        raise LogReadError(p, "point-cloud map has no points (not a PLY/PCD open3d can read?)")
    pts = pc.point.positions.numpy().astype(np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 100:
        raise LogReadError(p, f"point-cloud map has {len(pts)} finite points; need at least 100")
    return pts


def write_keyframe_maps(keyframe_points: dict[int, np.ndarray], world_T_sensor: dict[int, np.ndarray], out: Path,
                        datum=None, planar: bool = False, voxel: float = 0.5) -> dict[str, str]:
    """PLY point cloud (with its datum beside it) and occupancy grid from keyframe scans at their poses.

    ``keyframe_points`` are sensor-frame clouds; a planar (2D laser) run gets a 5 cm grid of every
    return, a 3D run a 20 cm grid of the returns within 1 m of the sensor's height.
    """
    import json

    files = {"map_ply": str(write_ply_map(world_points(keyframe_points, world_T_sensor, voxel), out / "map.ply"))}
    if datum is not None:  # local coordinates always travel with their datum
        (out / "map.ply.datum.json").write_text(json.dumps(datum.to_dict(), indent=2) + "\n")
    poses = world_T_sensor
    scans = [(poses[k][:3, 3], p.astype(np.float64) @ poses[k][:3, :3].T + poses[k][:3, 3])
             for k, p in keyframe_points.items()]
    res = 0.05 if planar else 0.2
    try:
        files["occupancy_png"] = str(write_occupancy_grid(scans, out / "occupancy.png", resolution=res,
                                                         band=None if planar else (-1.0, 1.0),
                                                         datum=datum.to_dict() if datum is not None else None))
        files["occupancy_yaml"] = str(out / "occupancy.yaml")
    except ValueError as exc:  # an empty or huge grid is reported, not fatal
        files["occupancy_error"] = str(exc)
    return files
