"""Simulated urban drive (real Helsinki OSM geometry, canyon GNSS): odometry-only, GNSS-only and fused.

Prints ATE and the RIT relative error for each. Goals (issue): fused ATE 0.5 m or less, and at least
15 times smaller than odometry alone (the RIT fusion gained 14x).
Run: .venv/bin/python bench/bench_urban_fusion.py [--length 3000] [--sim-dir DIR] [--outage 0]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from graphloc.config import load_config  # noqa: E402
from graphloc.eval import metrics as M  # noqa: E402
from graphloc.geo import Datum  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.io.trajectory_files import read_trajectory  # noqa: E402
from graphloc.pipeline import OfflinePipeline  # noqa: E402

RUNS = {
    "odometry_only": (["lidar", "imu", "odom"], "se3"),
    "gnss_only": (["gnss", "imu"], "none"),
    "fused": (["lidar", "imu", "odom", "gnss"], "none"),
    # the floor of any fusion with this receiver: odometry without error (the ground truth's own motion at
    # 10 Hz, fused as wheel-odometry poses with 0.1 mm / 0.01 mrad steps) and the same fixes through the same
    # GNSS frontend; what it leaves is the part of the fixes' error that relative motion cannot tell apart
    "oracle_odometry": (["odom", "gnss"], "none"),
}


def oracle_messages(msgs: list, gt) -> list:
    """The log's GNSS fixes plus wheel-odometry poses taken from the ground truth at 10 Hz."""
    from graphloc.types import GnssFix, WheelOdometry

    t = np.arange(gt.timestamps[0], gt.timestamps[-1], 0.1)
    poses = gt.interpolate(t).poses
    odo = [WheelOdometry(float(ti), origin=f"ground_truth#{k}", pose=P) for k, (ti, P) in enumerate(zip(t, poses))]
    return sorted([m for m in msgs if isinstance(m, GnssFix)] + odo, key=lambda m: m.t)


def simulate(out: Path, length: float, outage: float) -> Path:
    from graphloc.sim import UrbanSimConfig, simulate_urban

    cfg = UrbanSimConfig()
    cfg.route.length = length
    cfg.gnss.outage_length = outage or None
    simulate_urban(out, osm=REPO / "data" / "osm" / "Helsinki.osm.pbf", config=cfg)
    return out


def evaluate_run(sim: Path, name: str) -> dict:
    sensors, align = RUNS[name]
    man = json.loads((sim / "manifest.json").read_text())
    msgs = open_source(sim / "bag").read_all()
    gt = read_trajectory(sim / "ground_truth.tum")
    cfg = load_config(REPO / "data" / "configs" / "sim_urban.yaml")
    if name == "gnss_only":
        cfg.keyframes.trigger = "gnss"
        cfg.sensors.imu.preintegration = True
    if name == "oracle_odometry":
        msgs = oracle_messages(msgs, gt)
        cfg.keyframes.trigger = "odom"
        o = cfg.sensors.odom
        o.use = "pose"
        o.sigma_translation_per_m = o.sigma_lateral_per_m = 1e-5
        o.sigma_translation_min = 1e-4
        o.sigma_rotation_per_rad = 1e-5
        o.sigma_rotation_min = o.sigma_roll_pitch = 1e-5
    t0 = time.perf_counter()
    res = OfflinePipeline(cfg, sensors, datum=Datum.from_dict(man["datum"])).run(msgs)
    dt = time.perf_counter() - t0
    est = res.trajectory
    a = M.ate(est, gt, align=align, max_dt=0.003)
    e, g = M.associate(est, gt, 0.003)
    ali = e.align_to(g, align)[0]
    rit = M.segment_relative_error(ali, g, M.RIT_SEGMENTS_M, step=1, matched=True) if g.path_length() > 100 else None
    d = a.aligned.positions - a.reference.positions
    return {"sensors": sensors, "align": align, "ate_rmse_m": a.stats.rmse, "ate_max_m": a.stats.max,
            "ate_horizontal_rmse_m": float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))),
            "ate_vertical_rmse_m": float(np.sqrt(np.mean(d[:, 2] ** 2))),
            "rit_translation_pct": rit.translation_pct if rit else None, "seconds": round(dt, 1),
            "keyframes": len(res.graph), "rejected": res.rejected()}


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--length", type=float, default=3000.0)
    ap.add_argument("--outage", type=float, default=0.0)
    ap.add_argument("--sim-dir", type=Path, default=None)
    ap.add_argument("--runs", default=",".join(RUNS))
    args = ap.parse_args()
    sim = args.sim_dir or Path("/tmp") / f"graphloc_bench_urban_{int(args.length)}"
    if not (sim / "manifest.json").exists():
        simulate(sim, args.length, args.outage)
    out = {name: evaluate_run(sim, name) for name in args.runs.split(",")}
    print(json.dumps(out, indent=2, default=float))
    for name, r in out.items():
        print(f"{name:14s} ATE {r['ate_rmse_m']:.2f} m (max {r['ate_max_m']:.1f}; horizontal {r['ate_horizontal_rmse_m']:.2f}, "
              f"vertical {r['ate_vertical_rmse_m']:.2f}), RIT relative error "
              f"{r['rit_translation_pct'] if r['rit_translation_pct'] is None else round(r['rit_translation_pct'], 3)} %")
    if "fused" in out and "odometry_only" in out:
        print(f"fused vs odometry-only ATE: {out['odometry_only']['ate_rmse_m'] / out['fused']['ate_rmse_m']:.1f}x")
