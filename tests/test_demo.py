import json

from graphloc.demo import run_demo


def test_demo_runs_offline_and_reports(tmp_path):
    s = run_demo(tmp_path / "demo")
    assert s["husky_fusion"]["odom_imu_to_ekf_m"] < 1.0452
    assert abs(s["husky_fusion"]["fused_closure_m"] - 13.45) < 2.0
    assert s["prior"]["counts"]["footprints"] == 450
    sim = s["sim_urban"]
    # odometry-only and fused, each under one alignment at a time (measured: SE3-aligned 0.78 / 0.61 m,
    # absolute 84.8 / 3.49 m: odometry alone starts at the datum's origin and cannot know where it is)
    assert sim["ate_fused_se3_m"] < sim["ate_odometry_se3_m"] < 3.0  # 300 m of KISS-ICP + IMU + wheels
    assert sim["ate_fused_absolute_m"] < sim["ate_odometry_absolute_m"]
    assert sim["ate_fused_absolute_horizontal_m"] < sim["gnss_horizontal_rms_m"]  # better than the canyon fixes themselves
    for run in ("odometry", "fused"):  # the demo's figures are the run folder's, at a tighter pairing
        f = sim["figures"][run]
        assert abs(f["absolute"]["rmse"] - f["run_summary_ate"]["absolute"]["rmse"]) < 0.05
        assert abs(f["se3"]["rmse"] - f["run_summary_ate"]["se3"]["rmse"]) < 0.05
    assert s["sim_track"]["topics"]["/points"] > 100
    assert json.loads((tmp_path / "demo" / "summary.json").read_text())["steps"]
    for f in ("husky_fused/report.html", "husky_fused/trajectory.geojson", "helsinki_buildings.geojson",
              "sim_fused/keyframes.tum", "sim_fused/trajectory.tum"):
        assert (tmp_path / "demo" / f).exists()
