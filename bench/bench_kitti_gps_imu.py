"""KITTI GPS + IMU (real, from the gtsam wheel): fuse with every fifth fix held out, RMSE at the held-out fixes.

Reference figures measured on this machine: linear interpolation between the used
fixes 0.70 m; GTSAM's own IMUKittiExampleGPS.py adapted to gtsam 4.3: 0.227 m. Goal: 0.20 m or less.
Run: .venv/bin/python bench/bench_kitti_gps_imu.py [--split]

The config's accelerometer noise density is 10x the datasheet's (a rule for a car: vibration and
the unmodelled lever arm). ``--split`` checks that rule the honest way: the drive is cut in two
halves in time, the multiplier (1, 3, 10, 30, 100 x datasheet) is chosen by held-out RMSE on the first
half only, and the figure is reported on the second half, with the rule's own figure beside it.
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


DATASHEET_ACCEL = 0.01  # m/s^2/sqrt(Hz), KittiEquivBiasedImu_metadata.txt


def run(holdout_every: int = 5, accel_multiplier: float | None = None, half: int | None = None) -> dict:
    """``half`` 0 / 1: only the first / second half of the drive in time (None: all of it)."""
    data = Path(gtsam.findExampleDataFile("KittiEquivBiasedImu.txt")).parent
    msgs = GtsamKittiSource(data).read_all()
    if half is not None:
        tm = 0.5 * (msgs[0].t + msgs[-1].t)
        msgs = [m for m in msgs if (m.t < tm) == (half == 0)]
    cfg = load_config(CONFIG)
    if accel_multiplier is not None:
        cfg.sensors.imu.accel_noise_density = accel_multiplier * DATASHEET_ACCEL
    fixes = [m for m in msgs if isinstance(m, LocalPositionFix)]
    held = {id(f) for k, f in enumerate(fixes) if k > 0 and k % holdout_every == 0}
    used = [m for m in msgs if id(m) not in held]
    held_fixes = [f for f in fixes if id(f) in held]
    t0 = time.perf_counter()
    res = OfflinePipeline(cfg, ["imu", "gnss"]).run(used)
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


def split() -> None:
    mults = (1.0, 3.0, 10.0, 30.0, 100.0)
    first = {m: run(accel_multiplier=m, half=0)["rmse_m"] for m in mults}
    for m in mults:
        print(f"first half, accel density {m:g} x datasheet: held-out RMSE {first[m]:.3f} m")
    best = min(first, key=first.get)
    second = run(accel_multiplier=best, half=1)
    rule = second if best == 10.0 else run(accel_multiplier=10.0, half=1)
    print(f"chosen on the first half: {best:g} x; second half (not seen when choosing): RMSE {second['rmse_m']:.3f} m "
          f"at {second['held_out']} held-out fixes (the config's 10 x rule: {rule['rmse_m']:.3f} m; linear interpolation "
          f"{second['linear_interp_rmse_m']:.3f} m)")


if __name__ == "__main__":
    if "--split" in sys.argv[1:]:
        split()
        raise SystemExit
    out = run()
    print(json.dumps(out, indent=2))
    print(f"KITTI GPS+IMU, every 5th fix held out: RMSE {out['rmse_m']:.3f} m at {out['held_out']} held-out fixes "
          f"(linear interpolation {out['linear_interp_rmse_m']:.3f} m; GTSAM example 0.227 m; goal <= 0.20 m)")
