"""Building lines on a simulated urban drive with a GNSS outage: ATE with and without, map errors.

    .venv/bin/python bench/bench_lines_urban.py --sim DIR [--make-sim] [--length 1500] [--outage 600]

One batch run ``OfflinePipeline(cfg, ["lidar", "gnss", "buildings"], datum=prior.datum)`` on the
simulator's bag (VLP-16 preset, KISS-ICP odometry) gives the graph; the same graph without its
building factors is the lidar+gnss baseline (building factors only enter after the first
optimisation, so the baseline's first estimate is exactly what a run without them gives). Then the
building factors are rebuilt against each published map (exact, shifted 2 m + rotated 1 deg,
20 % missing + 5 % extra) from the stored segments, and re-optimised. Prints ATE (whole run and
over the outage), the offset estimate and ms per keyframe. Use --make-sim to simulate first
(Helsinki, true world = OSM minus 5 % of the buildings that the published map still shows).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gtsam
import numpy as np
import shapely
from shapely import affinity

from graphloc.config import GraphlocConfig
from graphloc.graph.pose_graph import X
from graphloc.graph.smoother import BatchSmoother
from graphloc.io.rosbag import RosbagSource
from graphloc.io.trajectory_files import read_trajectory
from graphloc.lines.evaluation import outage_ate, prior_from_polygons
from graphloc.pipeline import OfflinePipeline

REPO = Path(__file__).resolve().parents[1]


def make_sim(out: Path, length: float, outage: float) -> None:
    from graphloc.sim.config import DiscrepancyConfig, RouteConfig, UrbanSimConfig, lidar_preset
    from graphloc.sim.urban import simulate_urban

    cfg = UrbanSimConfig(seed=0, route=RouteConfig(length=length), lidar=lidar_preset("vlp16"),
                         discrepancy=DiscrepancyConfig(global_shift=(0.0, 0.0), global_rotation_deg=0.0,
                                                       building_shift_sigma=0.0, missing_fraction=0.0,
                                                       extra_fraction=0.05))
    cfg.gnss.outage_length = outage
    simulate_urban(out, osm=REPO / "data" / "osm" / "Helsinki.osm.pbf", config=cfg)


def polygons(path: Path, datum) -> tuple[list, list]:
    gj = json.loads(path.read_text())
    out, ids = [], []
    for f in gj["features"]:
        g = shapely.geometry.shape(f["geometry"])
        g = shapely.transform(g, lambda ll: datum.to_enu(ll[:, 1], ll[:, 0], np.zeros(len(ll)))[:, :2])
        out.append(g)
        ids.append(f["properties"].get("osm_id") or f["properties"].get("id"))
    return out, ids


def rebuild(res, fe, prior, rounds: int, mode: str = "point_to_line"):
    """Drop the building factors, re-match every keyframe against ``prior`` and re-optimise."""
    pg = res.graph
    for k, tag in enumerate(pg.tags):
        if tag in ("buildings", "buildings_offset"):
            pg.remove(k)
    init = gtsam.Values(pg.values)
    for k in list(init.keys()):
        if gtsam.Symbol(k).chr() == ord("O"):
            init.erase(k)
            pg.values.erase(k)
    fe._prior, fe._areas, fe._area_centre = prior.build_index(), {}, {}
    fe.cfg.factor.mode = mode
    for kf in fe.keyframes.values():
        kf.matches, kf.factor_index = None, None
    sm = BatchSmoother(100, 1e-6)
    r = sm.optimise(pg, init)
    base_values = r.values
    n_round = 0
    for n_round in range(rounds):
        if not fe.after_optimise(pg, r.values, None):
            break
        r = sm.optimise(pg, r.values)
    return base_values, r.values, n_round + 1


def gt_pose(gt, t: float) -> np.ndarray:
    """Ground truth at t (interpolating on the few samples around t: the full 200 Hz track is slow to slerp)."""
    k = int(np.searchsorted(gt.timestamps, t))
    sel = np.arange(max(0, k - 2), min(len(gt), k + 2))
    return gt.subset(sel).interpolate(np.array([t])).poses[0]


def traj(pg, values, datum):
    from graphloc.types import Trajectory

    return Trajectory(np.asarray(pg.times), np.stack([values.atPose3(X(i)).matrix() for i in range(len(pg))]), datum=datum)


def scenarios(man, datum, sim: Path):
    """The published maps to test: exact, shifted 2 m + rotated 1 deg about the pivot, 20 % missing + 5 % extra."""
    true_polys, _ = polygons(sim / "map_true.geojson", datum)
    pub_polys, _ = polygons(sim / "map_published.geojson", datum)
    rng = np.random.default_rng(5)
    pivot = np.array(man["stats"]["world"]["discrepancy_pivot_enu"])
    shifted = [affinity.translate(affinity.rotate(p, 1.0, origin=tuple(pivot)), 2.0, 0.0) for p in true_polys]
    keep = rng.random(len(true_polys)) >= 0.2
    true_set = {shapely.to_wkb(p) for p in true_polys}
    extras = [p for p in pub_polys if shapely.to_wkb(p) not in true_set]
    damaged = [p for p, k in zip(true_polys, keep) if k] + extras
    print(f"maps: {len(true_polys)} true buildings; shifted copy; {int((~keep).sum())} missing + {len(extras)} extra")
    return {"exact": prior_from_polygons(true_polys, datum), "shift2m_rot1deg": prior_from_polygons(shifted, datum),
            "missing20_extra5": prior_from_polygons(damaged, datum)}, pivot


def true_offset(centre: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    R = np.array([[np.cos(np.radians(1)), -np.sin(np.radians(1))], [np.sin(np.radians(1)), np.cos(np.radians(1))]])
    return R @ (centre - pivot) + pivot + np.array([2.0, 0.0]) - centre


def gt_odometry(a) -> None:
    """Keyframes every second sweep; between factors = ground truth perturbed (noise + scale and yaw bias);
    the bag's GNSS fixes (robust, lever arm); the buildings frontend fed the bag's sweeps."""
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.buildings import BuildingLinesFrontend
    from graphloc.frontend.buildings_config import BuildingLinesConfig
    from graphloc.geo import Datum
    from graphloc.graph import noise
    from graphloc.graph.pose_graph import PoseGraph

    man = json.loads((a.sim / "manifest.json").read_text())
    datum = Datum.from_dict(man["datum"])
    maps, pivot = scenarios(man, datum, a.sim)
    gt = read_trajectory(a.sim / "ground_truth.tum")
    mount = tuple(man["config"]["lidar"]["mount"]["xyz"])
    lever = np.array(man["config"]["gnss"]["mount"]["xyz"])
    fe = BuildingLinesFrontend(BuildingLinesConfig(extrinsic_xyz=mount),
                               FrontendContext(datum=datum, extras={"prior": maps["exact"]}))
    pg = PoseGraph()
    rng = np.random.default_rng(11)
    sig = np.array([a.rot_sigma, a.rot_sigma, a.rot_sigma, a.trans_sigma, a.trans_sigma, a.trans_sigma])
    odo = noise.from_sigmas(sig)
    est = None
    prev_T = None
    n_scan = 0
    fixes = []
    t0 = time.perf_counter()
    for m in RosbagSource(a.sim / "bag"):
        if m.kind == "gnss":
            fixes.append(m)
            continue
        if m.kind != "lidar":
            continue
        n_scan += 1
        if (n_scan - 1) % 2:  # sweeps 0, 2, 4, ...: on the 5 Hz GNSS epochs
            continue
        if m.t > gt.timestamps[-1]:
            break
        T = gtsam.Pose3(gt_pose(gt, m.t))
        if prev_T is None:
            est = T
        else:
            d = prev_T.between(T)
            dist = np.linalg.norm(d.translation())
            # KISS-ICP-like drift: 1 % scale, a yaw bias per metre, white noise
            xi = rng.normal(0, 1, 6) * sig
            xi[2] += a.yaw_bias_per_m * dist
            d = gtsam.Pose3(d.rotation(), d.translation() * (1 + a.scale_error)).compose(gtsam.Pose3.Expmap(xi))
            est = est.compose(d)
            pg.add(gtsam.BetweenFactorPose3(X(len(pg) - 1), X(len(pg)), d, odo), "lidar")
        pg.add_keyframe(m.t, est)
        fe.push(m)
        fe.on_keyframe(pg, len(pg) - 1)
        prev_T = T
    print(f"read {n_scan} sweeps, {len(pg)} keyframes, {len(fixes)} fixes in {time.perf_counter() - t0:.0f} s")
    n_fix = 0
    for f in fixes:
        i, dt = pg.nearest(f.t)
        if abs(dt) > 0.01 or not np.isfinite(f.lat):
            continue
        cov = f.covariance_enu if f.covariance_enu is not None else np.eye(3) * 4.0
        nm = noise.robust(noise.from_covariance(cov, 0.5), "huber", 1.5)
        pg.add(gtsam.GPSFactorArm(X(i), datum.to_enu(f.lat, f.lon, f.alt), lever, nm), "gnss")
        n_fix += 1
    pg.add(gtsam.PriorFactorPose3(X(0), pg.pose(0), noise.from_sigmas([0.05, 0.05, 0.2, 5.0, 5.0, 5.0])), "prior")
    print(f"{n_fix} fixes attached; odometry drift: scale {a.scale_error:+.3f}, yaw bias {a.yaw_bias_per_m:.1e} rad/m")
    s = fe.summary()
    print("segments", s["segments"], "\nms/keyframe (extraction)", {k: round(v, 2) for k, v in s["ms_per_keyframe"].items()})

    class R:  # the shape rebuild() expects
        graph = pg

    rows = {}
    dr = outage_ate(traj(pg, pg.values, datum), gt, man)
    rows["dead reckoning"] = dr
    for name, prior in maps.items():
        base_v, v, nr = rebuild(R, fe, prior, a.rounds)
        if "odometry+gnss (no lines)" not in rows:
            rows["odometry+gnss (no lines)"] = outage_ate(traj(pg, base_v, datum), gt, man)
        rows[name] = outage_ate(traj(pg, v, datum), gt, man)
        print(name, {k: rows[name][k] for k in ("ate_rmse_m", "ate_outage_rmse_m")},
              "no lines:", rows["odometry+gnss (no lines)"]["ate_outage_rmse_m"], flush=True)
        off = fe.offsets(v, pg)
        rows[name].update(rounds=nr, offset=off, matches=fe.summary()["matches"])
        if off:
            c = np.array(off[0]["centre_enu"])
            expect = true_offset(c, pivot) if name == "shift2m_rot1deg" else np.zeros(2)
            rows[name]["offset_true_at_centre"] = expect.tolist()
            rows[name]["offset_error_m"] = float(np.linalg.norm(np.array(off[0]["offset_m"]) - expect))
        if name == "exact":
            from graphloc.lines.export import matched_lines_geojson

            gj = matched_lines_geojson(fe, v, datum)
            print(f"GeoJSON: {len(gj['features'])} features")
            if a.figure:
                figure(a.figure, pg, v, base_v, gt, maps["exact"], man)
    _, v, nr = rebuild(R, fe, maps["exact"], a.rounds, mode="pose_correction")
    rows["exact, RIT pose correction"] = outage_ate(traj(pg, v, datum), gt, man)
    _, v, nr = rebuild(R, fe, maps["shift2m_rot1deg"], a.rounds, mode="pose_correction")
    rows["shift2m_rot1deg, RIT pose corr."] = outage_ate(traj(pg, v, datum), gt, man)
    report(rows)


def figure(path, pg, v, base_v, gt, prior, man):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 9))
    for p in prior.outline_rings():
        ax.fill(p[:, 0], p[:, 1], color="0.85", lw=0)
    g = gt.positions
    ax.plot(g[:, 0], g[:, 1], "k-", lw=1, label="ground truth")
    xy = lambda vals: np.array([vals.atPose3(X(i)).translation()[:2] for i in range(len(pg))])
    ax.plot(*xy(base_v).T, "-", lw=1, label="odometry + GNSS")
    ax.plot(*xy(v).T, "-", lw=1, label="+ building lines")
    from graphloc.lines.evaluation import outage_window_times

    w = outage_window_times(gt, man)
    sel = (gt.timestamps >= w[0]) & (gt.timestamps <= w[1])
    ax.plot(g[sel, 0], g[sel, 1], "r:", lw=3, alpha=0.5, label="GNSS outage")
    ax.set_aspect("equal")
    ax.legend()
    ax.set_xlim(g[:, 0].min() - 60, g[:, 0].max() + 60)
    ax.set_ylim(g[:, 1].min() - 60, g[:, 1].max() + 60)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    print("figure", path)


def report(rows) -> None:
    for k, r in rows.items():
        extra = f"   offset err {r['offset_error_m']:.2f} m" if "offset_error_m" in r else ""
        o = r["ate_outage_rmse_m"]
        print(f"{k:34s} ATE {r['ate_rmse_m']:7.2f} m   outage ATE {o if o is not None else float('nan'):7.2f} m"
              f" ({r['outage_poses']} poses){extra}")
    print(json.dumps({k: {kk: vv for kk, vv in r.items() if kk != "matches"} for k, r in rows.items()}, default=float))
    for k, r in rows.items():
        if "matches" in r:
            print(k, "matches", r["matches"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--odometry", choices=["gt-perturbed", "kiss-icp"], default="gt-perturbed")
    ap.add_argument("--scale-error", type=float, default=0.01)
    ap.add_argument("--yaw-bias-per-m", type=float, default=1e-4)
    ap.add_argument("--trans-sigma", type=float, default=0.02)
    ap.add_argument("--rot-sigma", type=float, default=0.001)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--sim", type=Path, required=True)
    ap.add_argument("--make-sim", action="store_true")
    ap.add_argument("--length", type=float, default=1500.0)
    ap.add_argument("--outage", type=float, default=600.0)
    ap.add_argument("--rounds", type=int, default=6)
    a = ap.parse_args()
    if a.make_sim:
        make_sim(a.sim, a.length, a.outage)
    if a.odometry == "gt-perturbed":
        return gt_odometry(a)
    man = json.loads((a.sim / "manifest.json").read_text())
    from graphloc.geo import Datum

    datum = Datum.from_dict(man["datum"])
    true_polys, _ = polygons(a.sim / "map_true.geojson", datum)
    pub_polys, _ = polygons(a.sim / "map_published.geojson", datum)
    exact = prior_from_polygons(true_polys, datum)
    gt = read_trajectory(a.sim / "ground_truth.tum")

    cfg = GraphlocConfig()
    mount = tuple(man["config"]["lidar"]["mount"]["xyz"])
    cfg.sensors.lidar.extrinsic.xyz = mount
    cfg.sensors.buildings.extrinsic_xyz = mount
    cfg.keyframes.min_interval_s = 0.19  # every second sweep: GNSS at 5 Hz lands on keyframes
    cfg.smoother.gating_rounds = a.rounds
    pipe = OfflinePipeline(cfg, ["lidar", "gnss", "buildings"], datum=exact.datum)
    pipe.ctx.extras["prior"] = exact
    t0 = time.perf_counter()
    res = pipe.run(iter(RosbagSource(a.sim / "bag")))
    print(f"pipeline {time.perf_counter() - t0:.0f} s, {len(res.graph)} keyframes, factors {res.graph.count_by_tag()}")
    fe = res.frontends["buildings"]
    s = fe.summary()
    print("segments", s["segments"], "\nmatches", s["matches"], "\nms/keyframe", {k: round(v, 2) for k, v in s["ms_per_keyframe"].items()})
    print("offset exact map", s["offsets"])
    m_pipe = outage_ate(res.trajectory, gt, man)
    print("pipeline result (lidar+gnss+buildings, exact map):", json.dumps(m_pipe))

    # scenarios, from the same graph
    rng = np.random.default_rng(5)
    pivot = np.array(man["stats"]["world"]["discrepancy_pivot_enu"])
    shifted = [affinity.translate(affinity.rotate(p, 1.0, origin=tuple(pivot)), 2.0, 0.0) for p in true_polys]
    keep = rng.random(len(true_polys)) >= 0.2
    true_set = {shapely.to_wkb(p) for p in true_polys}
    extras = [p for p in pub_polys if shapely.to_wkb(p) not in true_set]
    damaged = [p for p, k in zip(true_polys, keep) if k] + extras
    scen = {"exact": exact, "shift2m_rot1deg": prior_from_polygons(shifted, datum),
            "missing20_extra5": prior_from_polygons(damaged, datum)}
    print(f"maps: {len(true_polys)} true, shifted, {int((~keep).sum())} missing + {len(extras)} extra")
    rows = {}
    for name, prior in scen.items():
        base_v, v, nr = rebuild(res, fe, prior, a.rounds)
        if "lidar+gnss" not in rows:
            rows["lidar+gnss"] = outage_ate(traj(res.graph, base_v, datum), gt, man)
        rows[name] = outage_ate(traj(res.graph, v, datum), gt, man)
        off = fe.offsets(v, res.graph)
        rows[name]["rounds"] = nr
        rows[name]["offset"] = off
        if name == "shift2m_rot1deg" and off:
            c = np.array(off[0]["centre_enu"])
            R = np.array([[np.cos(np.radians(1)), -np.sin(np.radians(1))], [np.sin(np.radians(1)), np.cos(np.radians(1))]])
            expect = R @ (c - pivot) + pivot + np.array([2.0, 0.0]) - c
            rows[name]["offset_true_at_centre"] = expect.tolist()
            rows[name]["offset_error_m"] = float(np.linalg.norm(np.array(off[0]["offset_m"]) - expect))
    _, v, nr = rebuild(res, fe, exact, a.rounds, mode="pose_correction")
    rows["exact (RIT pose correction)"] = outage_ate(traj(res.graph, v, datum), gt, man)
    for k, r in rows.items():
        extra = f" offset err {r['offset_error_m']:.2f} m" if "offset_error_m" in r else ""
        print(f"{k:30s} ATE {r['ate_rmse_m']:6.2f} m   outage ATE {r['ate_outage_rmse_m'] or float('nan'):6.2f} m"
              f" ({r['outage_poses']} poses){extra}")
    print(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
