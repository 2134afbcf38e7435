"""Building lines on a simulated urban drive with a GNSS outage: ATE with and without, map errors.

    .venv/bin/python bench/bench_lines_urban.py --sim DIR [--make-sim] [--length 1500] [--outage 600]
        [--gnss sim|white] [--maps exact shift2m_rot1deg missing20_extra5] [--rit] [--no-tracking]

Default (``--odometry gt-perturbed``): keyframes every second sweep of the simulator's bag (VLP-16),
segments extracted by the buildings frontend (cached in DIR/lines_cache.pkl), odometry made from
ground truth with a KISS-ICP-like drift that scales with distance (1 % scale, 1e-4 rad/m yaw bias,
white noise per sqrt(m)), IMU gravity attitude on roll/pitch, and the bag's GNSS fixes (altitude
off: the sim's is biased ~+20 m by NLOS). The same graph is optimised without building lines, then
with them against each published map (exact; shifted 2 m + rotated 1 deg; 20 % missing + 5 %
extra), and with the exact map and no offset variable (a map known to be right). Prints, per row,
ATE over the whole run and over the outage (3D and horizontal, unaligned), the map offset error,
ms per keyframe, and the improvement ratios with and without lines.

``--gnss white`` replaces each fix by the truth plus white noise of its reported covariance: a
control that separates what the lines do from the sim GNSS's mean error over the drive (its
Gauss-Markov errors, correlated over a minute, do not average out in the 3 minutes before the
outage, and the map offset is only observable against GNSS). ``--no-tracking`` matches every
keyframe against the estimate at once (the first version's batch matching) for comparison.
``--odometry kiss-icp`` runs the whole OfflinePipeline on the bag instead (slow: ~10 min).
Use --make-sim to simulate first (Helsinki, true world = OSM minus 5 % of the buildings that the
published map still shows).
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

from graphloc.config import Extrinsic, GraphlocConfig
from graphloc.graph.pose_graph import X
from graphloc.graph.smoother import BatchSmoother
from graphloc.io.rosbag import RosbagSource
from graphloc.io.trajectory_files import read_trajectory
from graphloc.lines.evaluation import outage_ate, prior_from_polygons
from graphloc.pipeline import OfflinePipeline

REPO = Path(__file__).resolve().parents[1]


def make_sim(out: Path, length: float, outage: float) -> None:
    from graphloc.config.sim import DiscrepancyConfig, RouteConfig, UrbanSimConfig, lidar_preset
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
    base_values = gtsam.Values(r.values)  # after_optimise may re-seed r.values in place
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


def load_keyframes(a) -> dict:
    """Keyframes every second sweep (on the 5 Hz GNSS epochs): times, ground-truth poses, the buildings
    frontend's extracted segments, and the bag's fixes in ENU. Cached next to the sim (``lines_cache.pkl``):
    extraction is the slow part and does not depend on the odometry model or the map."""
    import pickle

    from graphloc.config.buildings import BuildingLinesConfig
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.buildings import BuildingLinesFrontend
    from graphloc.geo import Datum
    from graphloc.graph.pose_graph import PoseGraph

    cache = a.sim / "lines_cache.pkl"
    if cache.exists() and not a.no_cache:
        return pickle.loads(cache.read_bytes())
    man = json.loads((a.sim / "manifest.json").read_text())
    datum = Datum.from_dict(man["datum"])
    gt = read_trajectory(a.sim / "ground_truth.tum")
    mount = tuple(man["config"]["lidar"]["mount"]["xyz"])
    fe = BuildingLinesFrontend(BuildingLinesConfig(extrinsic=Extrinsic(xyz=mount)), FrontendContext(datum=datum))
    pg = PoseGraph()
    times, poses, fixes = [], [], []
    n_scan = 0
    t0 = time.perf_counter()
    for m in RosbagSource(a.sim / "bag"):
        if m.kind == "gnss":
            if np.isfinite(m.lat):
                cov = m.covariance_enu if m.covariance_enu is not None else np.eye(3) * 4.0
                fixes.append((m.t, datum.to_enu(m.lat, m.lon, m.alt), np.asarray(cov)))
            continue
        if m.kind != "lidar":
            continue
        n_scan += 1
        if (n_scan - 1) % 2:
            continue
        if m.t > gt.timestamps[-1]:
            break
        T = gt_pose(gt, m.t)
        pg.add_keyframe(m.t, gtsam.Pose3(T))
        fe.push(m)
        fe.on_keyframe(pg, len(pg) - 1)
        times.append(m.t)
        poses.append(T)
    data = {"times": np.array(times), "gt": np.stack(poses), "keyframes": fe.keyframes, "fixes": fixes,
            "segments": dict(fe.segment_counts), "timing_s": dict(fe.timing_s), "n_timed": dict(fe.n_timed),
            "n_scan": n_scan, "read_s": time.perf_counter() - t0}
    cache.write_bytes(pickle.dumps(data))
    return data


def perturbed_graph(a, data, datum, lever):
    """The pose graph: KISS-ICP-like odometry made from ground truth, IMU gravity attitude, the bag's fixes.

    Odometry drift scales with the distance travelled, never with time or the keyframe count (a LiDAR
    odometry standing at a junction does not wander): a scale error, a yaw bias per metre, and white
    noise of ``--trans-sigma`` m and ``--rot-sigma`` rad per square-root metre. Roll and pitch are held by
    the IMU's gravity direction (``--attitude-sigma-deg``, as graphloc's imu frontend adds it); without
    it (0) pitch wanders and the height with it, which no facade can correct.
    """
    from graphloc.graph import noise
    from graphloc.graph.pose_graph import PoseGraph

    rng = np.random.default_rng(11)
    pg = PoseGraph()
    gtp = [gtsam.Pose3(T) for T in data["gt"]]
    dens = np.array([a.rot_sigma] * 3 + [a.trans_sigma] * 3)
    est = gtp[0]
    att = np.radians(a.attitude_sigma_deg)
    up = np.array([0.0, 0.0, 1.0])
    for k, t in enumerate(data["times"]):
        if k:
            d = gtp[k - 1].between(gtp[k])
            dist = float(np.linalg.norm(d.translation()))
            xi = rng.normal(0, 1, 6) * dens * np.sqrt(dist)
            xi[2] += a.yaw_bias_per_m * dist
            d = gtsam.Pose3(d.rotation(), d.translation() * (1 + a.scale_error)).compose(gtsam.Pose3.Expmap(xi))
            est = est.compose(d)
            sig = dens * np.sqrt(max(dist, 0.05)) + np.array([0, 0, a.yaw_bias_per_m * dist, 0, 0, 0])
            pg.add_keyframe(float(t), est)
            pg.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), d, noise.from_sigmas(sig)), "lidar")
        else:
            pg.add_keyframe(float(t), est)
        if att > 0:
            R = gtp[k].rotation().compose(gtsam.Rot3.Expmap(np.array([*rng.normal(0, att, 2), 0.0])))
            pg.add(gtsam.AttitudeFactorPose3(X(k), gtsam.Unit3(up), noise.from_sigmas([att, att]),
                                             gtsam.Unit3(R.matrix().T @ up)), "imu_attitude")
    n_fix = 0
    for t, enu, cov in data["fixes"]:
        i, dt = pg.nearest(t)
        if abs(dt) > 0.01:
            continue
        cov = np.array(cov, dtype=np.float64)
        if a.gnss == "white":  # controlled experiment: the truth plus white noise of the reported covariance
            enu = gtp[i].transformFrom(lever) + rng.multivariate_normal(np.zeros(3), cov)
        if a.gnss_vertical == "weak":  # as graphloc's gnss frontend does with vertical: weak
            cov[2, 2] = max(cov[2, 2], 30.0 ** 2)
        elif a.gnss_vertical == "off":  # ... and with vertical: off (the start height anchors z)
            cov[2, 2] = 1e8
        nm = noise.robust(noise.from_covariance(cov, 0.5), "huber", 1.5)
        pg.add(gtsam.GPSFactorArm(X(i), enu, lever, nm), "gnss")
        n_fix += 1
    z0 = 0.5 if a.gnss_vertical == "off" else 5.0
    pg.add(gtsam.PriorFactorPose3(X(0), pg.pose(0), noise.from_sigmas([0.05, 0.05, 0.2, 5.0, 5.0, z0])), "prior")
    return pg, n_fix


def gt_odometry(a) -> None:
    """The lidar+gnss(+imu attitude) graph, without and with building lines against each published map."""
    import copy

    from graphloc.config.buildings import BuildingLinesConfig
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.buildings import BuildingLinesFrontend
    from graphloc.geo import Datum

    man = json.loads((a.sim / "manifest.json").read_text())
    datum = Datum.from_dict(man["datum"])
    maps, pivot = scenarios(man, datum, a.sim)
    gt = read_trajectory(a.sim / "ground_truth.tum")
    data = load_keyframes(a)
    mount = tuple(man["config"]["lidar"]["mount"]["xyz"])
    lever = np.array(man["config"]["gnss"]["mount"]["xyz"])
    print(f"read {data['n_scan']} sweeps, {len(data['times'])} keyframes, {len(data['fixes'])} fixes "
          f"in {data['read_s']:.0f} s (cached in {a.sim / 'lines_cache.pkl'})")
    pg, n_fix = perturbed_graph(a, data, datum, lever)
    print(f"{n_fix} fixes attached; odometry drift: scale {a.scale_error:+.3f}, yaw bias {a.yaw_bias_per_m:.1e} rad/m, "
          f"white {a.trans_sigma} m/sqrt(m), {a.rot_sigma} rad/sqrt(m); attitude {a.attitude_sigma_deg} deg; "
          f"GNSS {a.gnss}, vertical {a.gnss_vertical}")
    fx = np.array([f[1][:2] for f in data["fixes"]])
    gxy = np.array([gt_pose(gt, f[0])[:2, 3] for f in data["fixes"]])
    if a.gnss == "sim":
        print(f"sim fixes minus truth (body origin, lever {lever[:2]} ignored): mean {np.mean(fx - gxy, 0).round(2)} m, "
              f"median {np.median(fx - gxy, 0).round(2)} m: the absolute frame the map offset is judged against")
    cfg = BuildingLinesConfig(extrinsic=Extrinsic(xyz=mount))
    if a.no_tracking:
        cfg.association.track_corrections = False
    fe = BuildingLinesFrontend(cfg, FrontendContext(datum=datum, prior=maps["exact"]))
    fe.keyframes = copy.deepcopy(data["keyframes"])
    fe.segment_counts.update(data["segments"])
    fe.timing_s.update(data["timing_s"])
    fe.n_timed.update(data["n_timed"])
    s = fe.summary()
    print("segments", s["segments"], "\nms/keyframe (extraction)", {k: round(v, 2) for k, v in s["ms_per_keyframe"].items()})

    class R:  # the shape rebuild() expects
        graph = pg

    rows = {}
    rows["dead reckoning"] = outage_ate(traj(pg, pg.values, datum), gt, man)
    which = [m for m in maps if m in a.maps]
    for name in which:
        prior = maps[name]
        fe.timing_s.pop("association", None), fe.timing_s.pop("factor", None), fe.timing_s.pop("tracking", None)
        fe.n_timed.pop("association", None), fe.n_timed.pop("factor", None), fe.n_timed.pop("tracking", None)
        fe.match_counts.clear()
        t0 = time.perf_counter()
        base_v, v, nr = rebuild(R, fe, prior, a.rounds)
        el = time.perf_counter() - t0
        if "odometry+gnss (no lines)" not in rows:
            rows["odometry+gnss (no lines)"] = outage_ate(traj(pg, base_v, datum), gt, man)
        rows[name] = outage_ate(traj(pg, v, datum), gt, man)
        summ = fe.summary()
        print(f"{name}: {nr} rounds in {el:.0f} s; ms/keyframe", {k: round(v_, 2) for k, v_ in summ["ms_per_keyframe"].items()},
              f"keyframes with a line factor {summ['keyframes_with_factor']}/{len(fe.keyframes)}", flush=True)
        off = fe.offsets(v, pg)
        rows[name].update(rounds=nr, offset=off, matches=summ["matches"])
        if off:
            c = np.array(off[0]["centre_enu"])
            expect = true_offset(c, pivot) if name == "shift2m_rot1deg" else np.zeros(2)
            rows[name]["offset_true_at_centre"] = expect.tolist()
            rows[name]["offset_error_m"] = float(np.linalg.norm(np.array(off[0]["offset_m"]) - expect))
            rows[name]["rotation_error_deg"] = off[0]["rotation_deg"] - (1.0 if name == "shift2m_rot1deg" else 0.0)
        if name == "exact":
            from graphloc.lines.export import matched_lines_geojson

            gj = matched_lines_geojson(fe, v, datum)
            print(f"GeoJSON: {len(gj['features'])} features")
            if a.figure:
                figure(a.figure, pg, v, base_v, gt, maps["exact"], man)
    if "exact" in which and not a.no_trusted:
        # the same exact map with no offset variable: what a surveyed map (known to be right) gives; with the
        # offset free, the map follows the GNSS's mean error over the drive instead
        fe.cfg.offset.enabled = False
        _, v, nr = rebuild(R, fe, maps["exact"], a.rounds)
        rows["exact, offset off (map trusted)"] = outage_ate(traj(pg, v, datum), gt, man)
        fe.cfg.offset.enabled = True
    if a.rit:
        for name in [m for m in ("exact", "shift2m_rot1deg") if m in which]:
            _, v, nr = rebuild(R, fe, maps[name], a.rounds, mode="pose_correction")
            rows[f"{name}, RIT pose correction"] = outage_ate(traj(pg, v, datum), gt, man)
        fe.cfg.factor.mode = "point_to_line"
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
    def xy(vals):
        return np.array([vals.atPose3(X(i)).translation()[:2] for i in range(len(pg))])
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
    print(f"{'':34s} {'ATE':>8s} {'outage ATE':>11s} {'horiz.':>8s} {'max':>8s}")
    for k, r in rows.items():
        extra = (f"   offset err {r['offset_error_m']:.2f} m, rot err {r['rotation_error_deg']:+.2f} deg"
                 if "offset_error_m" in r else "")
        nan = float("nan")
        o, oh = r["ate_outage_rmse_m"], r["ate_outage_horizontal_rmse_m"]
        print(f"{k:34s} {r['ate_rmse_m']:7.2f}m {o if o is not None else nan:10.2f}m {oh if oh is not None else nan:7.2f}m"
              f" {r.get('ate_outage_max_m', nan):7.2f}m ({r['outage_poses']} poses){extra}")
    base = rows.get("odometry+gnss (no lines)", {}).get("ate_outage_rmse_m")
    for k in ("exact", "shift2m_rot1deg", "missing20_extra5"):
        if k in rows and base:
            print(f"{k}: outage ATE {rows[k]['ate_outage_rmse_m']:.2f} m, {base / rows[k]['ate_outage_rmse_m']:.1f}x smaller "
                  f"than without lines ({base:.2f} m)")
    if "exact" in rows:
        for k in ("shift2m_rot1deg", "missing20_extra5"):
            if k in rows:
                print(f"{k}: ATE {rows[k]['ate_rmse_m'] - rows['exact']['ate_rmse_m']:+.2f} m whole run, "
                      f"{rows[k]['ate_outage_rmse_m'] - rows['exact']['ate_outage_rmse_m']:+.2f} m outage vs the exact map")
    print(json.dumps({k: {kk: vv for kk, vv in r.items() if kk != "matches"} for k, r in rows.items()}, default=float))
    for k, r in rows.items():
        if "matches" in r:
            print(k, "matches", r["matches"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--odometry", choices=["gt-perturbed", "kiss-icp"], default="gt-perturbed")
    ap.add_argument("--scale-error", type=float, default=0.01)
    ap.add_argument("--yaw-bias-per-m", type=float, default=1e-4)
    ap.add_argument("--trans-sigma", type=float, default=0.02, help="odometry white noise, m per sqrt(m)")
    ap.add_argument("--rot-sigma", type=float, default=0.001, help="odometry white noise, rad per sqrt(m)")
    ap.add_argument("--attitude-sigma-deg", type=float, default=0.5, help="IMU gravity roll/pitch; 0: none")
    ap.add_argument("--maps", nargs="+", default=["exact", "shift2m_rot1deg", "missing20_extra5"])
    ap.add_argument("--rit", action="store_true", help="also the RIT pose-correction mode")
    ap.add_argument("--no-tracking", action="store_true", help="batch matching against the estimate, no sequential pass")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--no-trusted", action="store_true", help="skip the exact map with the offset variable off")
    ap.add_argument("--gnss", choices=["sim", "white"], default="sim",
                    help="sim: the bag's fixes (NLOS, Gauss-Markov: biased over minutes); white: truth + white noise "
                         "of each fix's reported covariance (a controlled experiment)")
    ap.add_argument("--gnss-vertical", choices=["full", "weak", "off"], default="off",
                    help="the sim's fix altitude is biased ~+20 m by NLOS: off (graphloc's gnss.vertical: off) "
                         "leaves z to odometry, IMU attitude and the start height; weak: >= 30 m sigma")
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
    cfg.sensors.buildings.extrinsic = Extrinsic(xyz=mount)
    cfg.keyframes.min_interval_s = 0.19  # every second sweep: GNSS at 5 Hz lands on keyframes
    cfg.smoother.gating_rounds = a.rounds
    pipe = OfflinePipeline(cfg, ["lidar", "gnss", "buildings"], datum=exact.datum)
    pipe.ctx.prior = exact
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
