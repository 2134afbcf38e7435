"""Facade segments on real scans and ms per keyframe on simulated sweeps.

    .venv/bin/python bench/bench_lines_real.py [--sim DIR] [--scans 100]

1. fast_gicp scan pair (../shared/data/lidar_scan_pair_fast_gicp): segment counts, lengths, fit RMS
   per scan, and how far scan B's segments, moved by relative.txt, lie from scan A's (defaults and a
   relaxed setting for this sparse, facade-poor scene).
2. Ouster OS1-128 pcap (../shared/data/ouster_os1_128_3scans, 3 consecutive 1024x128 scans at 10 Hz
   and KISS-ICP reference poses): the scans are read with ouster-sdk's own pcap reader and XYZ
   lookup table (sensor frame, zero ranges dropped, one time per column); each scan is deskewed to
   its mid-column time (the poses' time, ouster-sdk ``make_kiss_traj_poses``) with the constant twist
   of the step into it (graphloc's frontend rule, scan 0 takes the step out of it); per scan: points,
   virtual-scan points, segments (length, points, fit RMS), ms for deskew + virtual scan and for
   segments; per pair: the point-cloud nearest-neighbour median under the poses (a check of the
   poses' frame) and the agreement of the segments, raw and deskewed.
   ouster-sdk 1.0.1 pins rosbags==0.9.23 while graphloc needs rosbags 0.11.x, so it is never a
   dependency of graphloc: the bench takes it from a side directory appended to sys.path
   (after the venv's own packages, so nothing there is shadowed), $GRAPHLOC_OUSTER_SDK or by
   default .venv/ouster_sdk, installed with
       .venv/bin/pip install --no-deps --no-compile --target .venv/ouster_sdk ouster-sdk==1.0.1 more-itertools
   (more-itertools is the one module the pcap reader needs that the venv lacks; numpy, scipy, lz4,
   apsw, ruamel and rosbags 0.11.9, which it also imports, come from the venv and it reads the pcap
   with them). Without that directory the section prints "Ouster skipped: ouster-sdk not found at ...".
3. With --sim (a bench_lines_urban simulation): ms per keyframe for virtual scan, segments,
   association and factor, on the bag's sweeps at their ground-truth poses (world anchored).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Optional

import gtsam
import numpy as np

from graphloc.config.buildings import BuildingLinesConfig
from graphloc.config.extrinsic import Extrinsic
from graphloc.lines.virtual_scan import deskew_points

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
OUSTER_SDK = Path(os.environ.get("GRAPHLOC_OUSTER_SDK", ROOT / ".venv" / "ouster_sdk"))
OUSTER_DATA = DATA / "ouster_os1_128_3scans"


def _pcd(path: Path) -> np.ndarray:
    b = path.read_bytes()
    i = b.index(b"DATA binary\n") + len(b"DATA binary\n")
    a = np.frombuffer(b[i:], np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    return a[np.linalg.norm(a, axis=1) > 0]


def _relaxed() -> BuildingLinesConfig:
    """The relaxed setting for facade-poor scenes: 0.5 deg bins, fit RMS 0.15 m, segments from 3 m."""
    relaxed = BuildingLinesConfig()
    relaxed.scan.azimuth_bins = 720
    relaxed.segments.max_rms = 0.15
    relaxed.segments.min_length = 3.0
    return relaxed


CONFIGS = (("defaults", BuildingLinesConfig), ("relaxed (720 bins, rms 0.15, length 3)", _relaxed))


def real_pair() -> None:
    from graphloc.lines.realscans import compare_pair

    d = DATA / "lidar_scan_pair_fast_gicp"
    a, b = _pcd(d / "251370668.pcd"), _pcd(d / "251371071.pcd")
    T = np.loadtxt(d / "relative.txt")
    for name, make in CONFIGS:
        o = compare_pair(a, b, T, make())
        print(f"fast_gicp pair, {name}: A {o['segments_a']} segments {o['a']['length_m']} m, rms {o['a']['rms_m']};"
              f" B {o['segments_b']} segments {o['b']['length_m']} m, rms {o['b']['rms_m']};"
              f" {o['pairs']} pairs, median {o['median_distance_m']:.3f} m, max {o['max_distance_m']:.3f} m")
        print("   candidates A:", o["a"]["candidates"])


def ouster_scans(d: Path) -> list[dict]:
    """The pcap's scans through ouster-sdk: frame id, (N, 3) sensor-frame points, per-point and mid times (s),
    each point's row (beam) and column.

    Only ouster-sdk's API: ``PcapFrameSetSource`` assembles the lidar packets into frames with the
    json metadata, ``XYZLut`` maps RANGE to points in the sensor frame (lidar-to-sensor transform
    applied, metres); a pixel's time is its column's timestamp (staggered layout = measurement order).
    """
    from ouster.sdk import core
    from ouster.sdk.pcap import PcapFrameSetSource

    src = PcapFrameSetSource(str(d / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"),
                             meta=[str(d / "OS-1-128_v2.3.0_1024x10.json")])
    lut = core.XYZLut(src.sensor_info[0])
    out = []
    for fs in src:
        for f in fs:
            if f is None:
                continue
            rng = f.field(core.ChanField.RANGE)
            ok = rng > 0
            ts = np.asarray(f.timestamp, dtype=np.float64) * 1e-9
            t = np.broadcast_to(ts[None, :], rng.shape)[ok]
            row, col = np.indices(rng.shape)
            out.append({"frame_id": int(f.frame_id), "points": np.asarray(lut(f), dtype=np.float64)[ok],
                        "times": t, "t_mid": float(ts[f.w // 2]), "row": row[ok], "col": col[ok], "w": int(f.w)})
    return out


def _twists(poses: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
    """Sensor-frame twist [omega, v] of the step into each scan (scan 0: the step out of it)."""
    out = []
    for i in range(len(poses)):
        a, b = (i - 1, i) if i else (0, 1)
        d = gtsam.Pose3(poses[a]).between(gtsam.Pose3(poses[b]))
        out.append(gtsam.Pose3.Logmap(d) / (t[b] - t[a]))
    return out


def _seam(a: dict, b: dict, b_T_a: np.ndarray, wa: Optional[np.ndarray], wb: Optional[np.ndarray]) -> float:
    """Median distance of one beam's return in a's last column and in b's first (0.1 ms apart), in b's frame.

    The two returns are taken from one sensor pose, so however each scan is deskewed to its own mid time,
    moved by the poses into one frame they must meet again (a few cm: the next column looks 0.35 deg on):
    deskewed with the right sign, the poses and the correction cancel; raw, they are a step apart; with
    the wrong sign, two steps.
    """
    pa = a["points"][a["col"] == a["w"] - 1]
    pb = b["points"][b["col"] == 0]
    ra, rb = a["row"][a["col"] == a["w"] - 1], b["row"][b["col"] == 0]
    ta, tb = a["times"][a["col"] == a["w"] - 1], b["times"][b["col"] == 0]
    common, ia, ib = np.intersect1d(ra, rb, return_indices=True)
    qa = deskew_points(pa[ia], ta[ia], a["t_mid"], wa)
    qb = deskew_points(pb[ib], tb[ib], b["t_mid"], wb)
    qa = qa @ b_T_a[:3, :3].T + b_T_a[:3, 3]
    return float(np.median(np.linalg.norm(qa - qb, axis=1))) if len(common) else float("nan")


def _mmm(v) -> str:
    """min / median / max of a list, or '-' when empty."""
    return f"{min(v):g}/{np.median(v):g}/{max(v):g}" if len(v) else "-"


def ouster(d: Path = OUSTER_DATA, sdk: Path = OUSTER_SDK, repeats: int = 5) -> None:
    """Facade segments of the Ouster OS1-128 scans and their agreement under the reference poses."""
    if not (sdk / "ouster" / "sdk").is_dir():
        print(f"Ouster skipped: ouster-sdk not found at {sdk} (see the docstring to install it)")
        return
    if str(sdk) not in sys.path:
        sys.path.append(str(sdk))  # after the venv: its rosbags etc. stay the ones graphloc uses
    from ouster.sdk.util.pose_util import load_kitti_poses
    from scipy.spatial import cKDTree

    from graphloc.lines.realscans import compare_pair, segment_stats
    from graphloc.lines.segments import extract_segments
    from graphloc.lines.virtual_scan import virtual_scan

    scans = ouster_scans(d)
    poses = load_kitti_poses(str(d / "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"))
    if len(poses) != len(scans):
        print(f"Ouster: {len(scans)} scans but {len(poses)} poses: pair check skipped")
        poses = None
    pairs = [(i, j) for i, j in ((0, 1), (1, 2), (0, 2)) if j < len(scans)] if poses is not None else []
    rel = {(i, j): np.linalg.inv(poses[i]) @ poses[j] for i, j in pairs}  # scan j in scan i's frame
    t_mid = np.array([s["t_mid"] for s in scans])
    tw = _twists(poses, t_mid) if poses is not None else [None] * len(scans)
    print(f"Ouster OS1-128 ({d.name}): {len(scans)} scans, frame ids {[s['frame_id'] for s in scans]}, "
          f"mid-scan steps {np.round(np.diff(t_mid) * 1e3, 2).tolist()} ms")
    for s, w in zip(scans, tw):
        s["deskewed"] = deskew_points(s["points"], s["times"], s["t_mid"], w)
        if w is not None:
            print(f"   frame {s['frame_id']}: twist v {np.round(w[3:], 3).tolist()} m/s, "
                  f"omega {np.round(np.degrees(w[:3]), 2).tolist()} deg/s")
    def _columns() -> BuildingLinesConfig:
        c = BuildingLinesConfig()
        c.scan.azimuth_bins = scans[0]["w"]
        return c

    for name, make in CONFIGS + ((f"defaults with {scans[0]['w']} bins (one per column)", _columns),):
        cfg = make()
        print(f"Ouster, {name}:")
        for s, w in zip(scans, tw):
            for kind in ("raw", "deskewed"):
                best_vs, best_seg = np.inf, np.inf
                for _ in range(repeats):  # best of `repeats`: the machine is shared
                    t0 = time.perf_counter()
                    # deskewed as the frontend does it: the band's returns only, inside virtual_scan
                    vs = virtual_scan(s["points"], cfg.scan) if kind == "raw" else \
                        virtual_scan(s["points"], cfg.scan, s["times"], s["t_mid"], w)
                    t1 = time.perf_counter()
                    seg = extract_segments(vs, cfg.segments)
                    t2 = time.perf_counter()
                    best_vs, best_seg = min(best_vs, t1 - t0), min(best_seg, t2 - t1)
                st = segment_stats(seg)
                print(f"   frame {s['frame_id']} {kind}: {len(s['points'])} points, {len(vs)} virtual-scan points, "
                      f"{st['segments']} segments (total {st['total_length_m']:.1f} m); length m "
                      f"{_mmm(st['length_m'])}, points {_mmm(st['points'])}, rms m {_mmm(st['rms_m'])} "
                      f"(min/median/max); ms: {'' if kind == 'raw' else 'deskew+'}virtual scan "
                      f"{best_vs * 1e3:.1f}, segments {best_seg * 1e3:.1f}")
                print(f"      lengths {st['length_m']}, points {st['points']}, rms {st['rms_m']}; "
                      f"candidates {st['candidates']}")
        for i, j in pairs:
            T = rel[i, j]
            for kind in ("raw", "deskewed"):
                o = compare_pair(scans[i]["points" if kind == "raw" else "deskewed"],
                                 scans[j]["points" if kind == "raw" else "deskewed"], T, cfg)
                print(f"   pair {scans[i]['frame_id']}-{scans[j]['frame_id']} ({kind}): {o['segments_a']} / "
                      f"{o['segments_b']} segments, {o['pairs']} pairs, median {o['median_distance_m']:.3f} m, "
                      f"max {o['max_distance_m']:.3f} m")
    # the poses' frame and direction: scan j moved by inv(P_i) P_j onto scan i, nearest-neighbour distance of
    # every 4th point; with the translation negated (the sensor driving the other way) it must be worse
    for i, j in pairs:
        T = rel[i, j]
        Tn = T.copy()
        Tn[:3, 3] *= -1
        tree = cKDTree(scans[i]["deskewed"])
        q = scans[j]["deskewed"][::4]
        dp = tree.query(q @ T[:3, :3].T + T[:3, 3])[0]
        dn = tree.query(q @ Tn[:3, :3].T + Tn[:3, 3])[0]
        di = tree.query(q)[0]
        print(f"   points {scans[i]['frame_id']}-{scans[j]['frame_id']}: nearest-neighbour median "
              f"{np.median(dp) * 100:.1f} cm under the poses, {np.median(di) * 100:.1f} cm unmoved, "
              f"{np.median(dn) * 100:.1f} cm with the translation negated")
    # the deskew sign: the seam between consecutive scans (see _seam)
    for i in range(len(scans) - 1 if poses is not None else 0):
        b_T_a = rel[i, i + 1] if (i, i + 1) in rel else None
        if b_T_a is None:
            continue
        b_T_a = np.linalg.inv(b_T_a)
        got = {k: _seam(scans[i], scans[i + 1], b_T_a, sa, sb) for k, sa, sb in
               (("raw", None, None), ("deskewed", tw[i], tw[i + 1]), ("negated twist", -tw[i], -tw[i + 1]))}
        print(f"   seam {scans[i]['frame_id']}-{scans[i + 1]['frame_id']} (last column / first column, same beam, "
              f"under the poses): median " + ", ".join(f"{k} {v * 100:.1f} cm" for k, v in got.items()))


def speed(sim: Path, n: int) -> None:
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.buildings import BuildingLinesFrontend
    from graphloc.geo import Datum
    from graphloc.graph.pose_graph import PoseGraph
    from graphloc.io.rosbag import RosbagSource
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.lines.evaluation import prior_from_polygons

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_lines_urban import gt_pose, polygons

    man = json.loads((sim / "manifest.json").read_text())
    datum = Datum.from_dict(man["datum"])
    prior = prior_from_polygons(polygons(sim / "map_true.geojson", datum)[0], datum)
    gt = read_trajectory(sim / "ground_truth.tum")
    cfg = BuildingLinesConfig(extrinsic=Extrinsic(xyz=tuple(man["config"]["lidar"]["mount"]["xyz"])))
    fe = BuildingLinesFrontend(cfg, FrontendContext(datum=datum, prior=prior, world_anchored=True))
    pg = PoseGraph()
    npts = []
    k = 0
    for m in RosbagSource(sim / "bag"):
        if m.kind != "lidar":
            continue
        k += 1
        if k % 10:  # every tenth sweep along the drive
            continue
        P = gt_pose(gt, m.t)
        pg.add_keyframe(m.t, gtsam.Pose3(P))
        fe.push(m)
        fe.on_keyframe(pg, len(pg) - 1)
        npts.append(m.n_points)
        if len(pg) >= n:
            break
    s = fe.summary()
    ms = s["ms_per_keyframe"]
    print(f"speed: {len(pg)} sweeps, {np.mean(npts):.0f} points each; ms per keyframe "
          + ", ".join(f"{k} {v:.2f}" for k, v in ms.items()) + f"; total {sum(ms.values()):.2f} ms")
    print(f"   segments {s['segments']}; matches {s['matches']}; matched/keyframe {s['matched_per_keyframe_mean']:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=Path, default=None)
    ap.add_argument("--scans", type=int, default=100)
    a = ap.parse_args()
    real_pair()
    ouster()
    if a.sim is not None:
        speed(a.sim, a.scans)


if __name__ == "__main__":
    main()
