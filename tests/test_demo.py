import json

from graphloc.demo import run_demo


def test_demo_runs_offline_and_reports(tmp_path):
    s = run_demo(tmp_path / "demo")
    assert s["husky_fusion"]["odom_imu_to_ekf_m"] < 1.0452
    assert abs(s["husky_fusion"]["fused_closure_m"] - 13.45) < 2.0
    assert s["prior"]["counts"]["footprints"] == 450
    sim = s["sim_urban"]
    assert sim["ate_odometry_m"] < 3.0  # 300 m of KISS-ICP + IMU + wheels, SE3-aligned
    assert sim["ate_fused_horizontal_m"] < sim["gnss_horizontal_rms_m"]  # better than the canyon fixes themselves
    assert s["sim_track"]["topics"]["/points"] > 100
    assert json.loads((tmp_path / "demo" / "summary.json").read_text())["steps"]
    for f in ("husky_fused/report.html", "husky_fused/trajectory.geojson", "helsinki_buildings.geojson"):
        assert (tmp_path / "demo" / f).exists()
