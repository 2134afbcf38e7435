"""``simulate_urban``: a drive through a real OSM area with ground truth, as a ROS 2 MCAP bag.

The chain, one module per step: buildings (priors package) and drivable streets (osmnx) ->
published-vs-true maps (discrepancy) -> terrain with camber and curbs -> route and speed profile
(route) -> furniture -> one RaycastingScene (world) -> IMU, wheel, GNSS with canyon (imu, wheel,
gnss) -> LiDAR sweeps cast column by column (lidar) -> bag, TUM ground truth, GeoJSON and prior
maps, manifest (bagwriter, outputs). Every random stream has its own seed derived from the run's
seed, so changing one sensor's settings never changes another sensor's noise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import shapely

from ..config.sim import UrbanSimConfig
from ..core.rejections import LogReadError, Rejections
from ..geo import Datum
from .discrepancy import Building, MapPair, make_map_pair
from .streams import rng_for

__all__ = ["simulate_urban", "SimResult", "UrbanScene", "build_urban_scene"]

Progress = Callable[[str, float, float], None]  # (task, done, total)

def _noop(task: str, done: float, total: float) -> None:
    pass


@dataclass
class SimResult:
    """What a simulation wrote, and its figures (the manifest holds the same figures and the config)."""

    out_dir: Path
    bag: Path
    ground_truth: Path
    manifest: Path
    files: dict[str, Path]
    stats: dict
    elapsed_s: dict = field(default_factory=dict)


@dataclass
class UrbanScene:
    """Everything before the sensors: maps, terrain, streets, drive, world."""

    datum: Datum
    maps: MapPair
    streets: object
    terrain: object
    drive: object
    world: object
    furniture: list
    info: dict
    rejections: Rejections


def _buildings(osm: Optional[Path], prior: Optional[Path], cfg: UrbanSimConfig):
    """Buildings in ENU and their datum, from an OSM file or a prior (the priors package reads both)."""
    from priors import IngestParams, ingest_file, read_prior

    if prior is not None:
        data = read_prior(prior)
        src = data.provenance.get("source")
    else:
        data = ingest_file(osm, params=IngestParams(default_height=cfg.default_building_height,
                                                    level_height=cfg.level_height))
        src = str(osm)
    out = []
    for poly, t, i, h, hs in zip(data.polygons, data.osm_type, data.osm_id, data.height, data.height_source):
        g = poly
        if g.geom_type == "MultiPolygon" and len(g.geoms) == 1:
            g = g.geoms[0]
        out.append(Building(g, float(h), f"{t}/{int(i)}", str(hs)))
    return out, data.datum, src, data


def build_urban_scene(cfg: UrbanSimConfig, osm: Optional[Path] = None, prior: Optional[Path] = None,
                      streets_osm: Optional[Path] = None, progress: Progress = _noop) -> UrbanScene:
    """Maps, streets, terrain, route and the world mesh (no sensors yet)."""
    from .furniture import place_furniture
    from .meshes import Mesh
    from .osm import load_drive_graph
    from .route import Drive, plan_street_route
    from .streets import StreetNetwork
    from .terrain import Terrain
    from .world import World, building_meshes, furniture_meshes

    if (osm is None) == (prior is None):
        raise ValueError("give exactly one of osm= or prior=")
    rej = Rejections()
    progress("buildings", 0, 1)
    buildings, datum, src, _ = _buildings(Path(osm) if osm else None, Path(prior) if prior else None, cfg)
    street_src = Path(streets_osm) if streets_osm else (Path(osm) if osm else (Path(src) if src else None))
    if street_src is None or not street_src.is_file():
        raise LogReadError(prior or osm, f"no OSM file for the street graph (prior source {src!r} not found); "
                                         "pass streets_osm= / --streets", field="provenance.source")
    progress("streets", 0, 1)
    G = load_drive_graph(street_src, rej)
    streets = StreetNetwork.from_graph(G, datum)
    dseed = cfg.seed if cfg.discrepancy.seed is None else cfg.discrepancy.seed
    maps = make_map_pair(buildings, cfg.discrepancy, rng_for(dseed, "discrepancy"))
    terrain = Terrain(cfg.terrain, cfg.seed, streets)
    progress("route", 0, 1)
    rr = rng_for(cfg.seed, "route")
    path = plan_street_route(streets, cfg.route, rr)
    drive = Drive(path, cfg.route, terrain.height, lambda xy: streets.nearest(xy)[1],
                  length=cfg.route.length if cfg.route.mode == "ab" else None)
    s = np.arange(0.0, drive.length, 2.0)
    route_xy = drive.position_xy(s)
    true_union = shapely.union_all([b.polygon for b in maps.true]) if maps.true else None
    road_union = streets.road_polygon()
    furn, refused = place_furniture(streets, true_union, road_union, route_xy, cfg.terrain.corridor,
                                    cfg.furniture, rng_for(cfg.seed, "furniture"))
    for reason, n in refused.items():
        if n:
            rej.counts[f"furniture slot refused: {reason}"] += n
    progress("world mesh", 0, 1)
    c = cfg.terrain.corridor
    bounds = (route_xy[:, 0].min() - c, route_xy[:, 1].min() - c, route_xy[:, 0].max() + c, route_xy[:, 1].max() + c)
    ground = terrain.mesh(bounds, route_xy, obj=0)
    bmeshes, _ = building_meshes(maps.true, terrain, first_obj=1)
    fmeshes = furniture_meshes(furn, terrain, cfg.furniture, first_obj=1 + len(maps.true))
    mesh = Mesh.concat([ground, *bmeshes, *fmeshes])
    world = World(mesh)
    kinds = {k: sum(1 for f in furn if f.kind == k) for k in ("pole", "tree", "car")}
    info = {
        "source": str(Path(osm or prior).resolve()), "street_source": str(street_src.resolve()),
        "buildings_osm": len(buildings), "buildings_true": len(maps.true), "buildings_published": len(maps.published),
        "buildings_missing_from_map": maps.missing, "buildings_extra_in_map": maps.extra,
        "discrepancy_pivot_enu": list(maps.pivot),
        "street_edges": len(streets.edge_keys), "furniture": kinds, "triangles": world.n_triangles,
        "ground_triangles": int(len(ground.triangles)),
        "route": {"mode": cfg.route.mode, "length_m": drive.length, "duration_s": drive.duration,
                  "junction_stops": drive.n_stops, "nodes": [int(n) for n in path.nodes],
                  "max_speed_mps": float(drive.v_knots.max())},
    }
    return UrbanScene(datum, maps, streets, terrain, drive, world, furn, info, rej)


def simulate_urban(out_dir: Path | str, osm: Optional[Path | str] = None, prior: Optional[Path | str] = None,
                   config: Optional[UrbanSimConfig] = None, streets_osm: Optional[Path | str] = None,
                   progress: Progress = _noop) -> SimResult:
    """Simulate a drive and write ``out_dir``/{bag/, ground_truth.tum, map_true.geojson,
    map_published.geojson, map_published.prior, manifest.json}. ``out_dir/bag`` must not exist."""
    from .gnss import sky_view_factor

    cfg = config or UrbanSimConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "bag").exists():
        raise FileExistsError(f"{out / 'bag'} exists; the simulator never overwrites a bag")
    t0 = time.perf_counter()
    sc = build_urban_scene(cfg, Path(osm) if osm else None, Path(prior) if prior else None,
                           Path(streets_osm) if streets_osm else None, progress)
    elapsed = {"scene": time.perf_counter() - t0}
    drive = sc.drive
    # GNSS outage in the densest canyon: the window of that length with the least open sky
    outage = None
    if cfg.gnss.enabled and cfg.gnss.outage_length:
        L = cfg.gnss.outage_length
        if L >= drive.length:
            raise ValueError(f"GNSS outage of {L:.0f} m is not shorter than the {drive.length:.0f} m route")
        s = np.arange(0.0, drive.length, 5.0)
        ant = _antenna_at_s(drive, s, cfg.gnss.mount.matrix())
        svf = sky_view_factor(sc.world, ant, cfg.gnss)
        n = max(1, int(round(L / 5.0)))
        csum = np.concatenate([[0.0], np.cumsum(svf)])
        mean = (csum[n:] - csum[:-n]) / n
        i = int(np.argmin(mean))
        outage = (float(s[i]), float(s[i] + L), float(mean[i]))
    from .runner import run_sensors

    stats, files = run_sensors(cfg, sc, out, outage, progress, elapsed, camera=None)
    stats["world"] = sc.info
    stats["rejections"] = sc.rejections.to_dict()
    files.update(_write_maps(out, sc))
    from .outputs import write_json

    manifest = {"simulator": "graphloc.sim.urban", "kind": "urban", "seed": cfg.seed,
                "config": cfg.model_dump(mode="json"), "datum": sc.datum.to_dict(), "stats": stats,
                "files": {k: str(Path(v).relative_to(out)) for k, v in files.items()}}
    mpath = write_json(out / "manifest.json", manifest)
    elapsed["total"] = time.perf_counter() - t0
    return SimResult(out, files["bag"], files["ground_truth"], mpath, files, stats, elapsed)


def _antenna_at_s(drive, s: np.ndarray, M: np.ndarray) -> np.ndarray:
    # time at which the drive passes each arc length
    tt = np.linspace(0, drive.duration, max(2, int(drive.duration * 20)))
    ss, _, _ = drive.arc_length(tt)
    t = np.interp(s, ss, tt)
    return drive.sensor_poses(t, M)[:, :3, 3]


def _write_maps(out: Path, sc: UrbanScene) -> dict[str, Path]:
    from .outputs import buildings_geojson, write_json

    status = {i: "unmapped (exists, not in the published map)" for i in sc.maps.missing}
    status.update({i: "demolished (in the published map, not in the world)" for i in sc.maps.extra})
    files = {
        "map_true": write_json(out / "map_true.geojson", buildings_geojson(sc.maps.true, sc.datum, "true_world", status)),
        "map_published": write_json(out / "map_published.geojson",
                                    buildings_geojson(sc.maps.published, sc.datum, "published_map", status)),
    }
    files["map_published_prior"] = _write_prior(out / "map_published.prior", sc)
    return files


def _write_prior(path: Path, sc: UrbanScene) -> Path:
    """The published map as a graphloc building prior, through the priors package's own writer."""
    from priors import PriorData, write_prior
    from priors.lines import densify_outlines, facade_edges

    b = sc.maps.published
    polys = np.array([p.polygon if p.polygon.geom_type == "MultiPolygon" else shapely.MultiPolygon([p.polygon])
                      for p in b], dtype=object)
    types = np.array([x.osm_id.split("/")[0] for x in b])
    ids = np.array([int(x.osm_id.split("/")[1]) for x in b], dtype=np.int64)
    edges, eb = facade_edges(polys, 0.3)
    pts, pb = densify_outlines(polys, 0.5)
    data = PriorData(datum=sc.datum, polygons=polys, osm_id=ids, osm_type=types,
                     kind=np.array(["building"] * len(b)), height=np.array([x.height for x in b]),
                     height_source=np.array([x.height_source for x in b]), n_parts=np.zeros(len(b), np.int32),
                     edges=edges, edge_building=eb, points=pts, point_building=pb,
                     provenance={"source": sc.info["source"], "reader": "graphloc.sim (published map of a simulation)"},
                     params={"rdp_eps": 0.3, "spacing": 0.5})
    return write_prior(data, path)
