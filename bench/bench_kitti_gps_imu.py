"""KITTI GPS + IMU (real, from the gtsam wheel): fuse with every fifth fix held out, RMSE at the held-out fixes.

Reference figures measured on this machine: linear interpolation between the used
fixes 0.70 m; GTSAM's own IMUKittiExampleGPS.py adapted to gtsam 4.3: 0.227 m. Goal: 0.20 m or less.
Run: .venv/bin/python bench/bench_kitti_gps_imu.py
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from graphloc.config import load_config  # noqa: E402
from graphloc.io.gtsam_kitti import GtsamKittiSource  # noqa: E402
from graphloc.pipeline import OfflinePipeline  # noqa: E402
from graphloc.types import LocalPositionFix  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "kitti_gps_imu.yaml"


def run(holdout_every: int = 5) -> dict:
    data = Path(gtsam.findExampleDataFile("KittiEquivBiasedImu.txt")).parent
    msgs = GtsamKittiSource(data).read_all()
    fixes = [m for m in msgs if isinstance(m, LocalPositionFix)]
    held = {id(f) for k, f in enumerate(fixes) if k > 0 and k % holdout_every == 0}
    used = [m for m in msgs if id(m) not in held]
    held_fixes = [f for f in fixes if id(f) in held]
    t0 = time.perf_counter()
    res = OfflinePipeline(load_config(CONFIG), ["imu", "gnss"]).run(used)
    dt = time.perf_counter() - t0
    tr = res.trajectory
    ht = np.array([f.t for f in held_fixes])
    inside = (ht >= tr.timestamps[0]) & (ht <= tr.timestamps[-1])
    est = tr.interpolate(ht[inside]).positions
    truth = np.stack([f.position for f in held_fixes])[inside]
    err = np.linalg.norm(est - truth, axis=1)
    # baseline: linear interpolation between the fixes that were used
    uf = [f for f in fixes if id(f) not in held]
    ut, up = np.array([f.t for f in uf]), np.stack([f.position for f in uf])
    lin = np.column_stack([np.interp(ht[inside], ut, up[:, k]) for k in range(3)])
    lin_err = np.linalg.norm(lin - truth, axis=1)
    return {"held_out": int(inside.sum()), "rmse_m": float(np.sqrt(np.mean(err**2))),
            "rmse_horizontal_m": float(np.sqrt(np.mean(np.sum((est - truth)[:, :2] ** 2, axis=1)))),
            "linear_interp_rmse_m": float(np.sqrt(np.mean(lin_err**2))), "max_m": float(err.max()),
            "keyframes": len(res.graph), "optimise_s": round(dt, 2), "rejected": res.rejected()}


if __name__ == "__main__":
    out = run()
    print(json.dumps(out, indent=2))
    print(f"KITTI GPS+IMU, every 5th fix held out: RMSE {out['rmse_m']:.3f} m at {out['held_out']} held-out fixes "
          f"(linear interpolation {out['linear_interp_rmse_m']:.3f} m; GTSAM example 0.227 m; goal <= 0.20 m)")
