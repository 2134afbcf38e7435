"""Real KITTI GPS + IMU (gtsam/Data): preintegrated IMU between 10 Hz poses, fixes held out."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from bench_kitti_gps_imu import run  # noqa: E402


def test_held_out_fixes_within_goal():
    out = run(holdout_every=5)
    assert out["held_out"] == 93
    assert abs(out["linear_interp_rmse_m"] - 0.70) < 0.01  # linear interpolation of the neighbours: the baseline, same hold-out
    assert out["rmse_m"] < 0.20  # goal (GTSAM's own example: 0.227 m)
    assert out["rmse_m"] < 0.5 * out["linear_interp_rmse_m"]
