import numpy as np
import pytest
from conftest import make_drive

from graphloc.core.rejections import LogReadError
from graphloc.eval import metrics as M
from graphloc.eval.evo_bridge import on_so3, to_evo
from graphloc.io.relations import Relations, read_relations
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
        for stat in ("rmse", "mean", "median", "max", "min", "std"):
            assert abs(getattr(ours, stat) - r.get_statistic(getattr(em.StatisticsType, stat))) < 1e-6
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


def _evo_pair(est, gt, max_dt=0.01):
    from evo.core import sync

    return sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=max_dt)


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_ate_result_is_evos_alignment_and_errors(align):
    """The typed result carries evo's Umeyama transform, evo's aligned poses and evo's per-pose errors."""
    from evo.core import metrics as em

    gt, est = make_drive(400, seed=7)
    if align == "sim3":
        est = est.transformed(np.eye(4), 0.9)  # and a scale for sim3 to find
    res = M.ate(est, gt, align=align)
    ref_evo, est_evo = _evo_pair(est, gt)
    r, t, s = est_evo.align(ref_evo, correct_scale=(align == "sim3"))
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref_evo, est_evo))
    np.testing.assert_allclose(res.transform[:3, :3], r, atol=1e-12)
    np.testing.assert_allclose(res.transform[:3, 3], t, atol=1e-9)
    assert abs(res.scale - s) < 1e-12 and res.align == align
    np.testing.assert_allclose(res.errors, ape.error, atol=1e-9)
    np.testing.assert_allclose(res.aligned.poses, np.stack(est_evo.poses_se3), atol=1e-9)
    np.testing.assert_array_equal(res.aligned.timestamps, est_evo.timestamps)
    np.testing.assert_array_equal(res.reference.timestamps, ref_evo.timestamps)
    # the transform maps any estimate poses as it mapped the matched ones
    np.testing.assert_allclose(est.transformed(res.transform, res.scale).positions, res.aligned.positions, atol=1e-9)


def test_ate_of_a_known_rigid_offset_is_zero_after_alignment():
    """A rigidly moved copy of the reference: se3 finds the inverse motion; none reports the offset."""
    from scipy.spatial.transform import Rotation

    gt, _ = make_drive(300)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.4, 0.05, -0.02]).as_matrix()
    T[:3, 3] = [10, -5, 2]
    moved = gt.transformed(T)
    res = M.ate(moved, gt, "se3")
    assert res.stats.rmse < 1e-9 and res.stats.max < 1e-9 and res.stats.n == len(gt)
    np.testing.assert_allclose(res.transform, np.linalg.inv(T), atol=1e-9)
    np.testing.assert_allclose(res.aligned.rotations, gt.rotations, atol=1e-9)  # orientations come back too
    # no alignment: every position is off by exactly |T p - p|
    expected = np.linalg.norm(moved.positions - gt.positions, axis=1)
    none = M.ate(moved, gt, "none")
    np.testing.assert_allclose(none.errors, expected, atol=1e-12)
    assert none.aligned is not None and np.array_equal(none.transform, np.eye(4)) and none.scale == 1.0


def test_association_is_evos_for_an_estimate_no_denser_than_the_reference():
    gt, est = make_drive(500, seed=2)
    est = Trajectory(est.timestamps[::3] + 0.003, est.poses[::3])
    e, r = M.associate(est, gt, 0.01)
    ref_evo, est_evo = _evo_pair(est, gt)
    np.testing.assert_array_equal(e.timestamps, est_evo.timestamps)
    np.testing.assert_array_equal(r.timestamps, ref_evo.timestamps)


def test_association_keeps_every_estimate_pose_when_the_estimate_is_denser():
    """evo's associate_trajectories keeps each of the sparser reference's poses once; graphloc's rule
    (evo's matching_time_indices from the estimate's side) pairs every estimate pose within max_dt."""
    gt, est = make_drive(800, seed=3)
    ref = gt.subset(np.arange(0, 800, 3))  # 0.3 s apart, estimate 0.1 s apart
    e, r = M.associate(est, ref, 0.11)
    ref_evo, _ = _evo_pair(est, ref, 0.11)
    assert len(e) == 800 and len(np.unique(r.timestamps)) == len(ref) == ref_evo.num_poses


def test_rpe_in_metres_agrees_with_evo_measured_along_the_reference():
    from evo.core import metrics as em

    gt, est = make_drive(600, seed=4)
    est = est.transformed(np.eye(4), 1.05)  # a scale error: pairs along the estimate would differ
    rp = M.rpe(est, gt, delta=20.0, unit="m")
    ref_evo, est_evo = _evo_pair(est, gt)
    for rel, ours in ((em.PoseRelation.translation_part, rp.translation), (em.PoseRelation.rotation_angle_deg, rp.rotation_deg)):
        r = em.RPE(rel, delta=20.0, delta_unit=em.Unit.meters, all_pairs=False, pairs_from_reference=True)
        r.process_data((ref_evo, est_evo))
        for stat in ("rmse", "mean", "median", "max", "min", "std"):
            assert abs(getattr(ours, stat) - r.get_statistic(getattr(em.StatisticsType, stat))) < 1e-6
        assert ours.n == len(r.error)
    assert rp.pairs[:, 1].tolist() == r.delta_ids
    steps = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)
    for i, j in rp.pairs:  # each pair spans the first pose at least 20 m of reference path on
        assert steps[i:j].sum() >= 20.0 > steps[i:j - 1].sum()
    evo_default = em.RPE(em.PoseRelation.translation_part, delta=20.0, delta_unit=em.Unit.meters)
    evo_default.process_data((ref_evo, est_evo))
    assert len(evo_default.error) != rp.translation.n  # along the 5 % longer estimate: more pairs


def test_rpe_known_answers():
    gt = _straight(101)  # 1 m steps along x
    longer = gt.transformed(np.eye(4), 1.1)  # every metre travelled is 1.1 m in the estimate
    f = M.rpe(longer, gt, delta=5)
    assert f.translation.n == 20 and f.pairs[:3].tolist() == [[0, 5], [5, 10], [10, 15]]
    np.testing.assert_allclose(f.translation_errors, 0.5, atol=1e-12)  # 0.1 m per metre, 5 m pairs
    assert f.rotation_deg.max < 1e-9 and f.unit == "frames" and f.delta == 5
    m = M.rpe(longer, gt, delta=10.0, unit="m")
    assert m.pairs[:, 0].tolist() == list(range(0, 100, 10)) and m.translation.n == 10
    np.testing.assert_allclose(m.translation_errors, 1.0, atol=1e-12)
    # a yaw that turns 0.2 deg a frame while the reference goes straight: 0.2 deg per frame of delta
    from scipy.spatial.transform import Rotation

    poses = gt.poses.copy()
    poses[:, :3, :3] = Rotation.from_euler("z", np.radians(0.2) * np.arange(101)[:, None]).as_matrix()
    turned = M.rpe(Trajectory(gt.timestamps, poses), gt, delta=3)
    np.testing.assert_allclose(turned.rotation_errors_deg, 0.6, atol=1e-9)
    assert abs(turned.rotation_deg.rmse - 0.6) < 1e-9


def test_rpe_refuses_what_evo_refuses_as_a_value_error():
    gt, est = make_drive(50)
    with pytest.raises(ValueError, match="whole number"):
        M.rpe(est, gt, delta=1.5)
    with pytest.raises(ValueError, match="whole number"):
        M.rpe(est, gt, delta=0)
    with pytest.raises(ValueError, match="> 0"):
        M.rpe(est, gt, delta=0.0, unit="m")
    with pytest.raises(ValueError, match="unknown RPE unit"):
        M.rpe(est, gt, delta=1, unit="s")
    with pytest.raises(ValueError, match="too short"):
        M.rpe(est, gt, delta=1e6, unit="m")
    with pytest.raises(ValueError, match="unknown alignment"):
        M.ate(est, gt, align="origin")
    with pytest.raises(ValueError, match="equal length"):
        M.ate(est, gt.subset(np.arange(10)), matched=True)
    line = Trajectory.from_positions(gt.timestamps, np.column_stack([np.arange(50.0), np.zeros(50), np.zeros(50)]))
    with pytest.raises(ValueError, match="alignment is not possible"):
        M.ate(line, line, align="se3")  # all positions on a line: Umeyama has no unique rotation


def test_rpe_on_rotations_printed_with_few_digits():
    """Rotations rounded to 5 decimals (as in pose files printed with few digits) are more than 1e-6 off
    SO(3): evo's own RPE rotation angle refuses them; ours projects them back first."""
    from evo.core import metrics as em
    from evo.core.lie_algebra import LieAlgebraException

    gt, est = make_drive(200, seed=9)
    rounded = Trajectory(est.timestamps, np.round(est.poses, 5))
    ref_evo, est_evo = _evo_pair(rounded, gt)
    r = em.RPE(em.PoseRelation.rotation_angle_deg, delta=1, delta_unit=em.Unit.frames)
    with pytest.raises(LieAlgebraException):
        r.process_data((ref_evo, est_evo))
    ours, exact = M.rpe(rounded, gt, delta=1), M.rpe(est, gt, delta=1)
    assert abs(ours.rotation_deg.rmse - exact.rotation_deg.rmse) < 1e-3
    assert abs(ours.translation.rmse - exact.translation.rmse) < 1e-4
    assert on_so3(est) is est  # rotations already on SO(3) are passed through untouched


def test_relations_reader_is_one_and_metrics_read_no_files(tmp_path):
    from graphloc.io import carmen

    assert carmen.read_relations is read_relations and carmen.Relations is Relations
    assert not hasattr(M, "read_relations")
    p = tmp_path / "r.relations"
    p.write_text("# t1 t2 dx dy dz droll dpitch dyaw\n0 5 5 0 0 0 0 0\n5 10 5 0.3 0 0 0 0.1\n")
    rel = read_relations(p)
    assert len(rel) == 2 and rel.t2.tolist() == [5.0, 10.0]
    np.testing.assert_array_equal(Relations.from_rows(rel.rows()).delta, rel.delta)
    (tmp_path / "empty.relations").write_text("# nothing\n")
    with pytest.raises(LogReadError, match="no relations"):
        read_relations(tmp_path / "empty.relations")
    with pytest.raises(LogReadError, match="field dpitch"):
        (tmp_path / "bad.relations").write_text("0 5 5 0 0 0 nan 0\n")
        read_relations(tmp_path / "bad.relations")


def test_relation_error_takes_the_readers_relations(tmp_path):
    gt = _straight(50)
    rows = np.asarray([[float(i), float(i + 5), 5.0, 0.3, 0, 0, 0, 0] for i in range(0, 45, 5)])
    p = tmp_path / "r.relations"
    p.write_text("".join(" ".join(f"{v:g}" for v in r) + "\n" for r in rows))
    a, b = M.relation_error(gt, read_relations(p)), M.relation_error(gt, rows)
    assert a.to_dict() == b.to_dict() and abs(a.translation_abs.mean - 0.3) < 1e-12
