"""Facade segments on real scans and ms per keyframe on simulated sweeps.

    .venv/bin/python bench/bench_lines_real.py [--sim DIR] [--scans 100]

1. fast_gicp scan pair (../shared/data/lidar_scan_pair_fast_gicp): segment counts, lengths, fit RMS
   per scan, and how far scan B's segments, moved by relative.txt, lie from scan A's (defaults and a
   relaxed setting for this sparse, facade-poor scene).
2. Ouster OS1-128 pcap: needs ouster-sdk (not installed here): reported as skipped.
3. With --sim (a bench_lines_urban simulation): ms per keyframe for virtual scan, segments,
   association and factor, on the bag's sweeps at their ground-truth poses (world anchored).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gtsam
import numpy as np

from graphloc.frontend.buildings_config import BuildingLinesConfig

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _pcd(path: Path) -> np.ndarray:
    b = path.read_bytes()
    i = b.index(b"DATA binary\n") + len(b"DATA binary\n")
    a = np.frombuffer(b[i:], np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    return a[np.linalg.norm(a, axis=1) > 0]


def real_pair() -> None:
    from graphloc.lines.realscans import compare_pair

    d = DATA / "lidar_scan_pair_fast_gicp"
    a, b = _pcd(d / "251370668.pcd"), _pcd(d / "251371071.pcd")
    T = np.loadtxt(d / "relative.txt")
    relaxed = BuildingLinesConfig()
    relaxed.scan.azimuth_bins = 720
    relaxed.segments.max_rms = 0.15
    relaxed.segments.min_length = 3.0
    for name, cfg in (("defaults", BuildingLinesConfig()), ("relaxed (720 bins, rms 0.15, length 3)", relaxed)):
        o = compare_pair(a, b, T, cfg)
        print(f"fast_gicp pair, {name}: A {o['segments_a']} segments {o['a']['length_m']} m, rms {o['a']['rms_m']};"
              f" B {o['segments_b']} segments {o['b']['length_m']} m, rms {o['b']['rms_m']};"
              f" {o['pairs']} pairs, median {o['median_distance_m']:.3f} m, max {o['max_distance_m']:.3f} m")
        print("   candidates A:", o["a"]["candidates"])
    try:
        import ouster.sdk  # noqa: F401
        print("ouster-sdk present: decoding the OS1-128 pcap is not wired in this bench yet")
    except ImportError:
        print("Ouster OS1-128 pcap: skipped (ouster-sdk not installed)")


def speed(sim: Path, n: int) -> None:
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.buildings import BuildingLinesFrontend
    from graphloc.geo import Datum
    from graphloc.graph.pose_graph import PoseGraph
    from graphloc.io.rosbag import RosbagSource
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.lines.evaluation import prior_from_polygons
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_lines_urban import gt_pose, polygons

    man = json.loads((sim / "manifest.json").read_text())
    datum = Datum.from_dict(man["datum"])
    prior = prior_from_polygons(polygons(sim / "map_true.geojson", datum)[0], datum)
    gt = read_trajectory(sim / "ground_truth.tum")
    cfg = BuildingLinesConfig(extrinsic_xyz=tuple(man["config"]["lidar"]["mount"]["xyz"]))
    fe = BuildingLinesFrontend(cfg, FrontendContext(datum=datum, extras={"prior": prior, "world_anchored": True}))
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
    if a.sim is not None:
        speed(a.sim, a.scans)


if __name__ == "__main__":
    main()
