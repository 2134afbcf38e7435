import numpy as np
import pytest

from conftest import make_drive
from graphloc.eval import metrics as M
from graphloc.io.trajectory_files import write_trajectory
from graphloc.types import Trajectory


def _evo_traj(tr):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(tr.poses), timestamps=tr.timestamps)


@pytest.mark.parametrize("align", ["se3", "sim3", "none"])
def test_ate_and_rpe_agree_with_evo(tmp_path, align):
    """Same files, same figures as evo's own APE/RPE (to 1e-6)."""
    from evo.core import metrics as em
    from evo.core import sync
    from evo.tools import file_interface

    gt, est = make_drive(500, seed=3)
    # a different clock phase and rate on the estimate: association matters
    est = est.subset(np.arange(0, len(est), 2))
    est = Trajectory(est.timestamps + 0.004, est.poses)
    pe, pg = write_trajectory(est, tmp_path / "est.tum"), write_trajectory(gt, tmp_path / "gt.tum")

    from graphloc.io.trajectory_files import read_trajectory

    ours_est, ours_gt = read_trajectory(pe), read_trajectory(pg)
    res = M.ate(ours_est, ours_gt, align=align)
    rp = M.rpe(ours_est, ours_gt, delta=5)

    ref = file_interface.read_tum_trajectory_file(str(pg))
    e = file_interface.read_tum_trajectory_file(str(pe))
    ref, e = sync.associate_trajectories(ref, e, max_diff=0.01)
    if align != "none":
        e.align(ref, correct_scale=(align == "sim3"))
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, e))
    for stat in ("rmse", "mean", "median", "max", "std"):
        assert abs(getattr(res.stats, stat) - ape.get_statistic(getattr(em.StatisticsType, stat))) < 1e-6

    ref2 = file_interface.read_tum_trajectory_file(str(pg))
    e2 = file_interface.read_tum_trajectory_file(str(pe))
    ref2, e2 = sync.associate_trajectories(ref2, e2, max_diff=0.01)
    for rel, ours in ((em.PoseRelation.translation_part, rp.translation), (em.PoseRelation.rotation_angle_deg, rp.rotation_deg)):
        r = em.RPE(rel, delta=5, delta_unit=em.Unit.frames, all_pairs=False)
        r.process_data((ref2, e2))
        assert abs(ours.rmse - r.get_statistic(em.StatisticsType.rmse)) < 1e-6
        assert abs(ours.mean - r.get_statistic(em.StatisticsType.mean)) < 1e-6
        assert ours.n == len(r.error)


def test_ate_recovers_a_rigid_offset():
    gt, _ = make_drive(300)
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.4).as_matrix()
    T[:3, 3] = [10, -5, 2]
    moved = gt.transformed(T)
    assert M.ate(moved, gt, "se3").stats.rmse < 1e-9
    assert M.ate(moved, gt, "none").stats.rmse > 5.0
    scaled = gt.transformed(np.eye(4), 1.5)
    r = M.ate(scaled, gt, "sim3")
    assert r.stats.rmse < 1e-9 and abs(r.scale - 1 / 1.5) < 1e-9


def _straight(n=3000, step=1.0):
    t = np.arange(n, dtype=float)
    return Trajectory.from_positions(t, np.column_stack([step * t, np.zeros(n), np.zeros(n)]))


def test_segment_error_of_a_scale_error_is_that_scale():
    gt = _straight(1200)
    est = gt.transformed(np.eye(4), 1.01)
    k = M.segment_relative_error(est, gt, M.KITTI_SEGMENTS_M)
    assert abs(k.translation_pct - 1.0) < 0.02
    assert k.rotation_deg_per_m < 1e-9
    assert set(k.per_length) == set(float(x) for x in M.KITTI_SEGMENTS_M)
    # RIT segments up to 3000 m: a 1199 m route yields only lengths up to 1100 m
    r = M.segment_relative_error(est, gt, M.RIT_SEGMENTS_M)
    assert max(r.per_length) == 1100.0 and abs(r.translation_pct - 1.0) < 0.02


def test_segment_error_of_a_yaw_drift():
    gt = _straight(900)
    est_poses = gt.poses.copy()
    from scipy.spatial.transform import Rotation

    yaw = np.radians(0.01) * np.arange(900)  # 0.01 deg per metre
    est_poses[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    k = M.segment_relative_error(Trajectory(gt.timestamps, est_poses), gt)
    assert abs(k.rotation_deg_per_m - 0.01) < 2e-4


def test_ordered_nn_on_out_and_back():
    """Plain nearest neighbour would match the return leg to the outbound one; ordered NN does not."""
    s = np.linspace(0, 100, 201)
    ref = np.column_stack([np.concatenate([s, s[::-1]]), np.concatenate([np.zeros(201), np.full(201, 4.0)]), np.zeros(402)])
    est = ref[::3].copy()
    est[:, 1] += 0.5  # 0.5 m lateral offset on both legs
    stats, match = M.ordered_nn_distance(est, ref)
    assert abs(stats.mean - 0.5) < 1e-9 and stats.n == len(est)
    assert np.all(np.diff(match) > 0)  # one-to-one and ordered
    # a shifted estimate that would pair with the wrong leg under plain NN
    est2 = ref[::3].copy()
    est2[:, 1] += 2.1
    stats2, _ = M.ordered_nn_distance(est2, ref)
    assert abs(stats2.mean - 2.1) < 1e-9  # plain NN would give 1.9 on the outbound leg


def test_relation_error_known_answer():
    gt = _straight(50)
    rel = []
    for i in range(0, 45, 5):
        rel.append([float(i), float(i + 5), 5.0, 0, 0, 0, 0, 0])
    rel = np.asarray(rel)
    r = M.relation_error(gt, rel)
    assert r.translation_abs.mean < 1e-12 and r.n_used == 9 and r.n_missing == 0
    rel_bad = rel.copy()
    rel_bad[:, 3] = 0.3  # every relation claims 0.3 m sideways
    rel_bad[-1, 0] = 1000.5  # no pose at that time: counted, not used
    r2 = M.relation_error(gt, rel_bad)
    assert abs(r2.translation_abs.mean - 0.3) < 1e-12 and r2.n_missing == 1 and r2.n_used == 8
    assert abs(r2.translation_sq.mean - 0.09) < 1e-12
