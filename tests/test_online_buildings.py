"""The daemon's estimator matches building lines once GNSS has tied it to the world (same frontend as batch)."""

from __future__ import annotations

import pytest
from conftest import bavaria_drive, sim_urban_config

from graphloc.eval import metrics as M
from graphloc.io.source import open_source
from graphloc.io.trajectory_files import read_trajectory
from graphloc.online.estimator import OnlineEstimator


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return bavaria_drive(tmp_path_factory.mktemp("sim_online_lines"), 120.0)


def _run(drive, prior, sensors, checks=None):
    cfg = sim_urban_config()
    est = OnlineEstimator(cfg, sensors, datum=prior.datum, prior=prior)
    n_kf = 0
    for m in open_source(drive.bag):
        before = est.pg.count_by_tag().get("buildings", 0) if checks is not None else 0
        est.push(m)
        if checks is None or len(est.pg) == n_kf:
            continue
        n_kf = len(est.pg)
        fe = est.frontends["buildings"]
        # the new keyframe's lines wait (its pose is out without them); an older keyframe's never do
        checks["pending_max"] = max(checks.get("pending_max", 0), fe.pending_work())
        checks["cut_with_pose"] = checks.get("cut_with_pose", 0) + int((n_kf - 1) in fe.keyframes)
        if n_kf % 2 == 0:  # half the keyframes get idle time (the worker's path), half wait for the next keyframe
            while est.idle():
                pass
            checks["idle_factors"] = checks.get("idle_factors", 0) + int(
                est.pg.count_by_tag().get("buildings", 0) > before)
    return est


def test_building_lines_enter_the_online_graph(drive):
    from priors import load_prior

    prior = load_prior(drive.files["map_published_prior"])
    checks: dict = {}
    est = _run(drive, prior, ["lidar", "imu", "gnss", "buildings"], checks)
    assert est.frame == "world" and est.builder.ctx.world_anchored is True
    # the daemon defers the lines: at most the newest keyframe waits, its pose is never held back by them
    # (no keyframe's sweep was cut in the push that made it), and idle time adds factors
    assert est.builder.ctx.defer_work is True and checks["pending_max"] == 1
    assert checks["cut_with_pose"] == 0 and checks["idle_factors"] >= 30
    s = est.frontends["buildings"].summary()
    # most keyframes after alignment see a facade of the Bavarian extract and get a line factor
    # before the estimator told the frontend it was anchored, no keyframe ever got one (0 of 210)
    # (sweeps cut once per min_spacing_m = 1 m of the 120 m drive: at most ~120, half of them at least)
    assert s["keyframes_with_scan"] >= 60 and s["keyframes_with_factor"] >= 0.5 * s["keyframes_with_scan"]
    assert s["matches"]["accepted"] >= 200
    counts = est.pg.count_by_tag()
    assert counts.get("buildings", 0) == s["keyframes_with_factor"] and counts.get("buildings_offset", 0) == 1
    # the map-offset variable went through the smoother without killing it
    assert "smoother_update_failed" not in est.rejections.counts
    # the daemon's /metrics stages: each of the lines' stages timed, and the smoother's update
    stages = est.status()["stage_ms"]
    assert set(stages["buildings"]) >= {"virtual_scan", "segments", "association", "factor"}
    assert all(v > 0 for v in stages["buildings"].values()) and stages["smoother"]["update"] > 0
    gt = read_trajectory(drive.ground_truth)
    without = _run(drive, prior, ["lidar", "imu", "gnss"]).trajectory()
    # the shape (SE3-aligned ATE) must not suffer from the lines: measured 2.05 m with, 2.13 m without
    a = M.ate(est.trajectory(), gt, align="se3", max_dt=0.02)
    b = M.ate(without, gt, align="se3", max_dt=0.02)
    assert a.stats.rmse <= b.stats.rmse + 0.1
    # the world placement is the canyon GNSS's (7 m, biased for minutes), which 120 m of facades cannot
    # correct; measured 7.47 m with lines, 6.79 m without (the daemon's 10-iteration ICP; 7.39 / 6.82 m
    # with KISS-ICP's 500): a tenth of that error either way is GNSS noise, metres would be the lines
    a = M.ate(est.trajectory(), gt, align="none", max_dt=0.02)
    b = M.ate(without, gt, align="none", max_dt=0.02)
    assert a.stats.rmse <= b.stats.rmse + 1.0
