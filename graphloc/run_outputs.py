"""Everything `graphloc optimise` leaves in its output folder, written from a PipelineResult."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .eval import metrics as M
from .eval.report import factor_residuals, write_report
from .io.trajectory_files import write_trajectory
from .types import Trajectory

__all__ = ["write_run_outputs"]


def _write_cone_map(fe, values, out: Path, datum) -> dict[str, str]:
    """The landmark map (CSV with covariances and colours; GeoJSON when the run has a datum)."""
    cmap = fe.cone_map(values)
    files = {"cone_map_csv": str(cmap.write_csv(out / "cone_map.csv"))}
    if datum is not None:
        files["cone_map_geojson"] = str(cmap.write_geojson(out / "cone_map.geojson", datum))
    return files


def _write_maps(lidar, values, out: Path, datum=None) -> dict[str, str]:
    """PLY point cloud and occupancy grid from the LiDAR keyframes at their optimised poses."""
    from .io.map_files import world_points, write_occupancy_grid, write_ply_map

    poses = lidar.world_T_sensor(values)
    planar = bool(lidar.summary().get("planar"))
    voxel = 0.5 * float(lidar.kiss_config.mapping.voxel_size)
    pts = world_points(lidar.keyframe_points, poses, voxel)
    files = {"map_ply": str(write_ply_map(pts, out / "map.ply"))}
    if datum is not None:  # local coordinates always travel with their datum
        (out / "map.ply.datum.json").write_text(json.dumps(datum.to_dict(), indent=2) + "\n")
    scans = [(poses[k][:3, 3], p.astype(np.float64) @ poses[k][:3, :3].T + poses[k][:3, 3])
             for k, p in lidar.keyframe_points.items()]
    res = 0.05 if planar else 0.2
    try:
        files["occupancy_png"] = str(write_occupancy_grid(scans, out / "occupancy.png", resolution=res,
                                                         band=None if planar else (-1.0, 1.0),
                                                         datum=datum.to_dict() if datum is not None else None))
        files["occupancy_yaml"] = str(out / "occupancy.yaml")
    except ValueError as exc:  # an empty or huge grid is reported, not fatal
        files["occupancy_error"] = str(exc)
    return files


def write_run_outputs(result, out: Path, extra: Optional[dict[str, Any]] = None,
                      reference: Optional[Trajectory] = None, buildings=()) -> dict[str, Any]:
    """Trajectory (TUM, KITTI, and GeoJSON when a datum exists), summary.json, report.html."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    traj = result.trajectory
    files = {"tum": str(write_trajectory(traj, out / "trajectory.tum")),
             "kitti": str(write_trajectory(traj, out / "trajectory.kitti"))}
    if traj.datum is not None:
        files["geojson"] = str(write_trajectory(traj, out / "trajectory.geojson"))
    summary = result.summary()
    summary.update(extra or {})
    errors = None
    if reference is not None:
        a = M.ate(traj, reference, align="none", max_dt=0.05)
        summary["ate_rmse_m"] = a.stats.rmse
        summary["ate_m"] = a.stats.to_dict()
        errors = (a.aligned.timestamps, a.errors)
    gnss = result.frontends.get("gnss")
    fixes = None
    if gnss is not None and gnss.attached():
        fixes = np.stack([f.enu for f in gnss.attached()])
        r = gnss.residuals(result.values)
        summary["gnss_residual_horizontal_rms_m"] = float(np.sqrt(np.mean(np.sum(r[:, :2] ** 2, axis=1))))
    lidar = result.frontends.get("lidar")
    if lidar is not None and lidar.keyframe_points:
        files.update(_write_maps(lidar, result.values, out, traj.datum))
    landmarks = result.frontends.get("landmarks")
    if landmarks is not None:
        files.update(_write_cone_map(landmarks, result.values, out, traj.datum))
    buildings_fe = result.frontends.get("buildings")
    if buildings_fe is not None:
        summary["building_offsets"] = buildings_fe.offsets(result.values, result.graph)
        if traj.datum is not None:
            from .lines.export import matched_lines_geojson

            p = out / "building_matches.geojson"
            p.write_text(json.dumps(matched_lines_geojson(buildings_fe, result.values, traj.datum)))
            files["building_matches_geojson"] = str(p)
    fronts = {}
    for name, fe in result.frontends.items():
        try:
            fronts[name] = json.loads(json.dumps(fe.summary(), default=float))
        except (TypeError, ValueError) as exc:  # a summary that cannot be written is reported, not fatal
            fronts[name] = {"error": f"summary not serialisable: {exc}"}
    summary["frontends"] = fronts
    summary["files"] = files
    res = factor_residuals(result.graph, result.values)
    summary["residual_rms_sigma"] = {k: float(np.sqrt(np.mean(v**2))) for k, v in res.items() if len(v)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    write_report(out / "report.html", summary, traj, res, buildings=buildings, fixes=fixes, reference=reference, errors=errors)
    files["summary"] = str(out / "summary.json")
    files["report"] = str(out / "report.html")
    return summary
