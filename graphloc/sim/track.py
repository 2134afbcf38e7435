"""``simulate_track``: laps of a Formula Student cone track with ground truth, as a ROS 2 MCAP bag.

Layout CSV -> cones (FS sizes and colours, striped) on gently uneven tarmac -> centre line (midpoint
of the blue and yellow boundaries) driven ``laps`` times at racing speeds (lateral acceleration,
acceleration and braking limits of a FS car) -> a 2D RPLidar-class scanner (``/scan``,
sensor_msgs/LaserScan), a 3D LiDAR (``/points``), camera frames (``/camera/image_raw`` with
``/camera/camera_info``; the patches around the true cones on ``/camera/cone_patches``, for training),
IMU, wheel odometry and GNSS -> bag, TUM ground truth, cone map (GeoJSON, WGS84), manifest.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..config.sim import TrackSimConfig
from ..geo import Datum
from .streams import rng_for
from .urban import SimResult, UrbanScene, _noop

__all__ = ["simulate_track", "build_track_scene"]


def build_track_scene(layout_path: Path, cfg: TrackSimConfig):
    from ..core.rejections import Rejections
    from .cones import CONE_MODELS, centre_line, cone_meshes, read_layout
    from .meshes import Mesh, material
    from .route import Drive, PlannedPath
    from .terrain import Terrain
    from .world import World

    layout = read_layout(layout_path)
    centre = centre_line(layout, smoothing=cfg.route.smoothing)
    lap = float(np.linalg.norm(np.diff(centre, axis=0), axis=1).sum())
    path_xy = np.vstack([centre] + [centre[1:]] * (cfg.laps - 1))
    path = PlannedPath(path_xy, np.full(len(path_xy), cfg.route.max_speed))
    terrain = Terrain(cfg.terrain, cfg.seed)
    route_cfg = cfg.route.model_copy(update={"lane_offset": 0.0, "stop_prob": 0.0})
    drive = Drive(path, route_cfg, terrain.height)
    lo = layout.xy.min(axis=0) - 15.0
    hi = layout.xy.max(axis=0) + 15.0
    ground = terrain.mesh((lo[0], lo[1], hi[0], hi[1]), None, obj=0)
    ground.materials[:] = material("asphalt")
    cones = cone_meshes(layout, terrain.height, first_obj=1)
    world = World(Mesh.concat([ground, *cones]))
    datum = Datum(*cfg.datum)
    heights = np.array([CONE_MODELS[str(t)].height for t in layout.tags])
    info = {"source": str(layout_path), "cones": {t: int((layout.tags == t).sum()) for t in sorted(set(layout.tags))},
            "lap_length_m": lap, "laps": cfg.laps, "triangles": world.n_triangles,
            "route": {"length_m": drive.length, "duration_s": drive.duration, "max_speed_mps": float(drive.v_knots.max()),
                      "mean_speed_mps": drive.length / drive.duration}}
    rej = Rejections()
    rej.merge(layout.rejections)
    sc = UrbanScene(datum, None, None, terrain, drive, world, [], info, rej)
    return sc, layout, heights


def simulate_track(out_dir: Path | str, layout: Path | str, config: Optional[TrackSimConfig] = None,
                   progress=_noop) -> SimResult:
    """Simulate ``config.laps`` laps and write ``out_dir``/{bag/, ground_truth.tum, cones.geojson,
    camera_patches.json, manifest.json}."""
    from .camera import TrackCamera
    from .outputs import write_json
    from .runner import run_sensors

    cfg = config or TrackSimConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "bag").exists():
        raise FileExistsError(f"{out / 'bag'} exists; the simulator never overwrites a bag")
    t0 = time.perf_counter()
    progress("track", 0, 1)
    sc, lay, heights = build_track_scene(Path(layout), cfg)
    elapsed = {"scene": time.perf_counter() - t0}
    lidars = []
    if cfg.lidar_3d is not None:
        lidars.append((cfg.lidar_3d, cfg.topics["lidar"], "lidar"))
    if cfg.lidar_2d is not None:
        lidars.append((cfg.lidar_2d, cfg.topics["scan"], "laser"))
    cam = None
    if cfg.camera.enabled:
        z = sc.terrain.height(lay.xy)
        cam = TrackCamera(cfg.camera, sc.world, np.column_stack([lay.xy, z]), lay.tags, heights, sc.terrain.height,
                          rng_for(cfg.seed, "camera"))
    stats, files = run_sensors(cfg, sc, out, None, progress, elapsed, camera=cam, lidars=lidars)
    stats["world"] = sc.info
    stats["rejections"] = sc.rejections.to_dict()
    if cam is not None:
        stats["camera"] = {"cones_too_small_skipped": cam.skipped_small, "cone_windows_rendered": cam.cone_windows}
    lla = sc.datum.to_geodetic(lay.xy[:, 0], lay.xy[:, 1], sc.terrain.height(lay.xy))
    feats = [{"type": "Feature", "geometry": {"type": "Point", "coordinates": [round(float(lo), 9), round(float(la), 9)]},
              "properties": {"cone": i, "tag": str(t), "x": float(x), "y": float(y)}}
             for i, (t, (x, y), (la, lo, _)) in enumerate(zip(lay.tags, lay.xy, lla))]
    files["cones"] = write_json(out / "cones.geojson", {"type": "FeatureCollection", "name": "cones",
                                                        "graphloc_datum": sc.datum.to_dict(), "features": feats})
    manifest = {"simulator": "graphloc.sim.track", "kind": "track", "seed": cfg.seed,
                "config": cfg.model_dump(mode="json"), "datum": sc.datum.to_dict(), "stats": stats,
                "files": {k: str(Path(v).relative_to(out)) for k, v in files.items()}}
    mpath = write_json(out / "manifest.json", manifest)
    elapsed["total"] = time.perf_counter() - t0
    return SimResult(out, files["bag"], files["ground_truth"], mpath, files, stats, elapsed)
