import json

import numpy as np
from conftest import make_drive
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.io.trajectory_files import write_trajectory

runner = CliRunner()


def test_eval_two_files_prints_and_writes_json(tmp_path):
    gt, est = make_drive(3000, seed=5)  # 2.4 km: KITTI segments exist, RIT ones up to 2.3 km
    write_trajectory(gt, tmp_path / "gt.tum")
    write_trajectory(est, tmp_path / "est.csv")
    r = runner.invoke(app, ["eval", str(tmp_path / "est.csv"), str(tmp_path / "gt.tum"), "--json", str(tmp_path / "r.json"),
                            "--plot", str(tmp_path / "e.png")])
    assert r.exit_code == 0, r.output
    assert "ATE SE3-aligned RMSE" in r.output and "ATE absolute (unaligned, no datum) RMSE" in r.output
    assert "KITTI rel. error" in r.output
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["n_matched"] == 3000
    assert 0.2 < res["ate_m"]["rmse"] < 2.0
    assert res["kitti_relative"]["n_segments"] > 0 and res["rit_relative"]["n_segments"] > 0
    assert (tmp_path / "e.png").stat().st_size > 10_000


def test_eval_relations_on_the_aces_log(real_data, tmp_path):
    d = real_data / "radish_2d_laser"
    r = runner.invoke(app, ["eval", str(d / "aces.clf.bz2"), str(d / "aces.relations"), "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "r.json").read_text())
    # the wheel odometry of ACES against its 1279 relations: 0.549 ± 2.67 m as measured independently
    assert res["n_used"] == 1279 and res["n_missing"] == 0
    assert abs(res["translation_abs"]["mean"] - 0.549) < 0.005
    assert abs(res["translation_abs"]["std"] - 2.67) < 0.01


def test_eval_errors_are_one_line(tmp_path):
    (tmp_path / "a.tum").write_text("0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")
    (tmp_path / "b.tum").write_text("100 0 0 0 0 0 0 1\n101 1 0 0 0 0 0 1\n")
    r = runner.invoke(app, ["eval", str(tmp_path / "a.tum"), str(tmp_path / "b.tum")])
    assert r.exit_code == 2 and "match in time" in r.output
    r = runner.invoke(app, ["eval", str(tmp_path / "a.tum"), str(tmp_path / "b.tum"), "--align", "foo"])
    assert r.exit_code == 2 and "--align" in r.output


def test_info_counts_and_rejections(real_data):
    r = runner.invoke(app, ["info", str(real_data / "gnss_nmea_gpsd_testlogs" / "triton400.log")])
    assert r.exit_code == 0, r.output
    assert "bad_checksum" in r.output


def test_eval_figures_are_evos_on_the_same_files(tmp_path):
    """`graphloc eval` prints what evo_ape -as / evo_rpe --delta_unit m compute on the same two files."""
    from evo.core import metrics as em
    from evo.core import sync
    from evo.tools import file_interface

    gt, est = make_drive(1500, seed=8)
    est = est.subset(np.arange(0, len(est), 2))
    write_trajectory(gt, tmp_path / "gt.tum")
    write_trajectory(est, tmp_path / "est.tum")
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--align", "sim3",
                            "--rpe-delta", "25", "--rpe-unit", "m", "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "r.json").read_text())

    def pair():
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
        e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
        return sync.associate_trajectories(ref, e, max_diff=0.01)

    ref, e = pair()
    e.align(ref, correct_scale=True)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, e))
    assert res["n_matched"] == len(ape.error) == 750
    for stat in ("rmse", "mean", "median", "std", "min", "max"):
        assert abs(res["ate_m"][stat] - ape.get_statistic(em.StatisticsType[stat])) < 1e-6
    ref, e = pair()
    for rel, key in ((em.PoseRelation.translation_part, "translation_m"), (em.PoseRelation.rotation_angle_deg, "rotation_deg")):
        rpe = em.RPE(rel, delta=25.0, delta_unit=em.Unit.meters, pairs_from_reference=True)
        rpe.process_data((ref, e))
        assert res["rpe"][key]["n"] == len(rpe.error)
        assert abs(res["rpe"][key]["rmse"] - rpe.get_statistic(em.StatisticsType.rmse)) < 1e-6
    assert res["rpe"]["unit"] == "m" and res["rpe"]["delta"] == 25.0


def test_eval_fractional_frame_delta_is_one_line(tmp_path):
    gt, est = make_drive(100)
    write_trajectory(gt, tmp_path / "gt.tum")
    write_trajectory(est, tmp_path / "est.tum")
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--rpe-delta", "2.5"])
    assert r.exit_code == 2 and "whole number" in r.output


def test_absolute_and_se3_figures_are_evos(tmp_path):
    """Both ATE figures `graphloc eval` prints are evo_ape's: without alignment, and with -a (SE3)."""
    from evo.core import metrics as em
    from evo.core import sync
    from evo.tools import file_interface

    gt, est = make_drive(800, seed=11)
    write_trajectory(gt, tmp_path / "gt.tum")
    write_trajectory(est, tmp_path / "est.tum")
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum"), "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "r.json").read_text())["ate"]
    for key, align in (("absolute", False), ("se3", True)):
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
        e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
        ref, e = sync.associate_trajectories(ref, e, max_diff=0.01)
        if align:
            e.align(ref)
        ape = em.APE(em.PoseRelation.translation_part)
        ape.process_data((ref, e))
        for stat in ("rmse", "mean", "max"):
            assert abs(res[key][stat] - ape.get_statistic(em.StatisticsType[stat])) < 1e-6
    assert res["absolute"]["rmse"] > 1.5 * res["se3"]["rmse"]
