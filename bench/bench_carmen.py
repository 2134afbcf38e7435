"""ACES and Intel CARMEN logs: KISS-ICP (odometry as motion prior) and laser + wheel odometry fused.

Figures: Kuemmerle relation error on ACES (aces.relations), end-to-start distance on Intel (the robot
ends 0.07 m from its start). Reference (issue): wheel odometry 0.549 ± 2.67 m; KISS-ICP with the odometry
prior 0.10-0.25 m; a plain two-source Pose2 graph 0.13-0.21 m. Goal 0.10 m or less.
Loop closing is on by default (config section ``loops``), so these runs close loops; bench_loop_closure.py
prints each log with and without.
Run: .venv/bin/python bench/bench_carmen.py [path/to/radish_2d_laser]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from graphloc.config import load_config  # noqa: E402
from graphloc.eval.evaluate import evaluate_relations  # noqa: E402
from graphloc.io.odometry_track import odometry_trajectory  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.pipeline import OfflinePipeline  # noqa: E402


def run(folder: Path) -> dict:
    cfg = load_config(REPO / "data" / "configs" / "carmen_2d.yaml")
    out = {}
    for log in ("aces", "intel"):
        path = folder / f"{log}.clf.bz2"
        msgs = open_source(path, **cfg.input.options).read_all()
        odom = odometry_trajectory(open_source(path, **cfg.input.options))
        row = {"wheel_end_to_start_m": float(np.linalg.norm(odom.positions[-1, :2] - odom.positions[0, :2]))}
        for name, sensors in (("kiss_icp", ["lidar"]), ("fused", ["lidar", "odom"])):
            t0 = time.perf_counter()
            res = OfflinePipeline(cfg, sensors).run(msgs)
            dense = res.dense_trajectory()
            row[name] = {"seconds": round(time.perf_counter() - t0, 1), "keyframes": len(res.graph),
                         "end_to_start_m": float(np.linalg.norm(dense.positions[-1, :2] - dense.positions[0, :2]))}
            if log == "aces":
                r = evaluate_relations(dense, folder / "aces.relations")
                row[name]["relation_m"] = (r["translation_abs"]["mean"], r["translation_abs"]["std"])
                row[name]["relation_deg"] = (r["rotation_abs_deg"]["mean"], r["rotation_abs_deg"]["std"])
        if log == "aces":
            r = evaluate_relations(odom, folder / "aces.relations")
            row["wheel_relation_m"] = (r["translation_abs"]["mean"], r["translation_abs"]["std"])
        out[log] = row
    return out


if __name__ == "__main__":
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO.parent / "shared" / "data" / "radish_2d_laser"
    res = run(folder)
    a = res["aces"]
    print(f"ACES relation error: wheel odometry {a['wheel_relation_m'][0]:.3f} ± {a['wheel_relation_m'][1]:.3f} m; "
          f"KISS-ICP {a['kiss_icp']['relation_m'][0]:.4f} ± {a['kiss_icp']['relation_m'][1]:.4f} m "
          f"({a['kiss_icp']['relation_deg'][0]:.2f} deg); fused {a['fused']['relation_m'][0]:.4f} ± "
          f"{a['fused']['relation_m'][1]:.4f} m ({a['fused']['relation_deg'][0]:.2f} deg)")
    i = res["intel"]
    print(f"Intel end-to-start: wheel odometry {i['wheel_end_to_start_m']:.2f} m; KISS-ICP "
          f"{i['kiss_icp']['end_to_start_m']:.2f} m; fused {i['fused']['end_to_start_m']:.2f} m (true 0.07 m)")
    print(res)
