"""Trajectory error metrics on ``Trajectory`` objects: evo's ATE and RPE, and what evo lacks.

- ATE and RPE are evo's own (``evo.core.metrics.APE`` / ``RPE``, Umeyama alignment by
  ``PoseTrajectory3D.align``, association by ``evo.core.sync.matching_time_indices``, RPE rotation
  angles from evo's per-pair error poses by evo's SO(3) log, over the stack at once), wrapped so
  that a caller gets a typed result (:class:`AteResult`, :class:`RpeResult`) with graphloc
  trajectories in it; a figure here is the figure ``evo_ape`` / ``evo_rpe`` prints for the same
  poses and options (tests check agreement with evo called directly to 1e-6).
- graphloc's own, because evo has no counterpart: the KITTI odometry devkit relative error
  (segments of 100..800 m, % and deg/m) and the same over the 100..3000 m segments of the RIT
  shuttle study (``segment_relative_error``); the RIT one-to-one ordered nearest-neighbour distance,
  for estimates and references that do not share timestamps (``ordered_nn_distance``); the
  Kuemmerle et al. (2009) relation error against a ``.relations`` file's relations
  (``relation_error``; the file is read by ``graphloc.io.relations.read_relations``: metrics
  read no files).

Where graphloc's conventions differ from evo's defaults, the wrapper passes evo the option that
keeps graphloc's figures as they were (see ``associate`` and ``rpe``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..io.relations import Relations
from ..types import Trajectory
from .evo_bridge import from_evo, on_so3, to_evo

if TYPE_CHECKING:  # evo is imported when a metric runs, not with every module that imports this one
    from evo.core.metrics import PE, RPE, Unit
    from evo.core.trajectory import PoseTrajectory3D

__all__ = [
    "ALIGN_MODES",
    "KITTI_SEGMENTS_M",
    "RIT_SEGMENTS_M",
    "RPE_UNITS",
    "AteResult",
    "ErrorStats",
    "RelationErrorResult",
    "RpeResult",
    "SegmentErrorResult",
    "associate",
    "ate",
    "ordered_nn_distance",
    "relation_error",
    "rpe",
    "segment_relative_error",
]

KITTI_SEGMENTS_M: tuple[float, ...] = (100, 200, 300, 400, 500, 600, 700, 800)
RIT_SEGMENTS_M: tuple[float, ...] = tuple(float(x) for x in range(100, 3001, 100))
ALIGN_MODES: tuple[str, ...] = ("se3", "sim3", "none")
RPE_UNITS: tuple[str, ...] = ("frames", "m")


@dataclass
class ErrorStats:
    """The statistics evo reports for an error sequence, under the same names (evo's ``sse`` aside)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        """Statistics of an error array (evo's formulas: RMSE, mean, median, population std, min, max)."""
        e = np.asarray(errors, dtype=np.float64).reshape(-1)
        if e.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, nan, nan, 0)
        return cls(float(np.sqrt(np.mean(e**2))), float(np.mean(e)), float(np.median(e)), float(np.std(e)),
                   float(np.min(e)), float(np.max(e)), int(e.size))

    @classmethod
    def from_evo(cls, metric: PE) -> ErrorStats:
        """The statistics of a processed evo metric, as evo computes them (``get_all_statistics``)."""
        s = metric.get_all_statistics()
        return cls(float(s["rmse"]), float(s["mean"]), float(s["median"]), float(s["std"]), float(s["min"]),
                   float(s["max"]), len(metric.error))

    def to_dict(self) -> dict:
        return asdict(self)


def associate(est: Trajectory, ref: Trajectory, max_dt: float = 0.01) -> tuple[Trajectory, Trajectory]:
    """Pair each estimate pose with the reference pose nearest in time, within ``max_dt``.

    The pairing is evo's ``sync.matching_time_indices`` (nearest stamp by binary search, a tie
    going to the earlier reference pose), called with the estimate's stamps first. Why not
    ``sync.associate_trajectories``: that one starts from whichever trajectory has fewer poses.
    For an estimate no denser than the reference (graphloc's keyframes against a ground truth,
    the usual case) the two agree pose for pose; for an estimate denser than its reference,
    evo's keeps each reference pose once and drops the other estimate poses, where graphloc's
    rule (kept so that figures stay as they were) compares every estimate pose within ``max_dt``
    of a reference pose, a reference pose possibly more than once.
    """
    from evo.core.sync import matching_time_indices

    i_est, i_ref = matching_time_indices(est.timestamps, ref.timestamps, max_diff=max_dt)
    if len(i_est) < 2:
        raise ValueError(
            f"only {len(i_est)} poses match in time within {max_dt} s (estimate "
            f"{_span(est)}, reference {_span(ref)})"
        )
    return est.subset(np.asarray(i_est)), ref.subset(np.asarray(i_ref))


def _span(traj: Trajectory) -> str:
    """The time span for an error message (an empty trajectory has none)."""
    if len(traj) == 0:
        return "empty"
    return f"{traj.timestamps[0]:.3f}..{traj.timestamps[-1]:.3f}"


def _matched(est: Trajectory, ref: Trajectory, max_dt: float, matched: bool) -> tuple[Trajectory, Trajectory]:
    """Associated pairs, or the pair as given when the caller has matched them already."""
    if not matched:
        return associate(est, ref, max_dt)
    if len(est) != len(ref):
        raise ValueError(f"matched trajectories must have equal length, got {len(est)} and {len(ref)}")
    return est, ref


@dataclass
class AteResult:
    """evo's APE of positions (``PoseRelation.translation_part``) after the chosen alignment.

    ``aligned`` is the matched estimate under the alignment, ``reference`` the matched reference,
    ``errors[k]`` the distance between their k-th positions; ``transform`` (4x4) and ``scale`` map
    estimate positions p to ``scale * R p + t``, what evo applies (``Trajectory.transformed``
    applies it to any other poses of the same estimate).
    """

    stats: ErrorStats
    errors: np.ndarray = field(repr=False)
    aligned: Trajectory = field(repr=False)
    reference: Trajectory = field(repr=False)
    transform: np.ndarray = field(repr=False)
    scale: float = 1.0
    align: str = "se3"


def _check_align(align: str) -> None:
    if align not in ALIGN_MODES:
        raise ValueError(f"unknown alignment {align!r}: use {', '.join(ALIGN_MODES)}")


def _align(est: PoseTrajectory3D, ref: PoseTrajectory3D, align: str) -> tuple[np.ndarray, float]:
    """Align ``est`` onto ``ref`` in place with evo's Umeyama (``with_scale`` for sim3).

    evo's ``align(correct_scale=True)`` scales the estimate's positions by s, then applies (R, t);
    so the returned 4x4 transform and scale act as ``s * R p + t``. A degenerate geometry (all
    positions on a line) is a ``ValueError``, so the CLI reports it as one line.
    """
    from evo.core.geometry import GeometryException

    if align == "none":
        return np.eye(4), 1.0
    try:
        r, t, s = est.align(ref, correct_scale=(align == "sim3"))
    except GeometryException as exc:
        raise ValueError(f"{align} alignment is not possible: {exc}") from exc
    T = np.eye(4)
    T[:3, :3] = r
    T[:3, 3] = t
    return T, float(s)


def ate(est: Trajectory, ref: Trajectory, align: str = "se3", max_dt: float = 0.01, matched: bool = False) -> AteResult:
    """Absolute trajectory error of positions, evo's APE after Umeyama alignment ('se3', 'sim3' or 'none').

    The same as ``evo_ape`` with ``--pose_relation trans_part`` and ``-a`` (se3) / ``-as`` (sim3)
    or neither (none), on the poses ``associate`` pairs within ``max_dt`` (or on ``est``/``ref``
    as given with ``matched=True``).
    """
    from evo.core.metrics import APE, PoseRelation

    _check_align(align)
    e, r = _matched(est, ref, max_dt, matched)
    ref_evo, est_evo = to_evo(r, "reference"), to_evo(e, "estimate")
    transform, scale = _align(est_evo, ref_evo, align)
    ape = APE(PoseRelation.translation_part)
    ape.process_data((ref_evo, est_evo))
    aligned = e if align == "none" else from_evo(est_evo, like=e)
    return AteResult(ErrorStats.from_evo(ape), np.asarray(ape.error, dtype=np.float64), aligned, r, transform, scale,
                     align)


@dataclass
class RpeResult:
    """evo's RPE over consecutive pose pairs ``delta`` frames (or metres of reference path) apart.

    ``pairs`` (k x 2) are the matched-pose indices compared; ``translation_errors`` (m) and
    ``rotation_errors_deg`` the per-pair errors, of which ``translation`` / ``rotation_deg`` are
    the statistics.
    """

    translation: ErrorStats
    rotation_deg: ErrorStats
    delta: float
    unit: str
    pairs: np.ndarray = field(repr=False)
    translation_errors: np.ndarray = field(repr=False)
    rotation_errors_deg: np.ndarray = field(repr=False)


def _rpe_delta(delta: float, unit: str) -> float:
    """The delta evo is given: a whole number of frames >= 1, or a positive distance in metres.

    evo refuses a fractional frame delta; a zero distance would pair every pose with the next.
    """
    if unit == "frames":
        if float(delta) != int(delta) or int(delta) < 1:
            raise ValueError(f"RPE delta in frames must be a whole number >= 1, not {delta}")
        return int(delta)
    if unit == "m":
        if not float(delta) > 0:
            raise ValueError(f"RPE delta in metres must be > 0, not {delta}")
        return float(delta)
    raise ValueError(f"unknown RPE unit {unit!r}: use {' or '.join(RPE_UNITS)}")


def _evo_unit(unit: str) -> Unit:
    """evo's name for a graphloc RPE unit ('frames' or 'm')."""
    from evo.core.metrics import Unit

    return Unit.frames if unit == "frames" else Unit.meters


def _rpe_pairs(ref: PoseTrajectory3D, delta: float, unit: str) -> np.ndarray:
    """The index pairs evo's RPE compares (its ``id_pairs_from_delta``, consecutive, along the reference)."""
    from evo.core.filters import FilterException
    from evo.core.metrics import id_pairs_from_delta

    try:
        pairs = id_pairs_from_delta(ref.poses_se3, delta, _evo_unit(unit), all_pairs=False)
    except FilterException as exc:
        raise ValueError(f"trajectory too short for one RPE pair ({exc})") from exc
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def _rpe_translation(ref: PoseTrajectory3D, est: PoseTrajectory3D, delta: float, unit: str) -> RPE:
    """evo's RPE of the translation part, processed: its ``E`` holds the per-pair error poses."""
    from evo.core.metrics import RPE, PoseRelation

    metric = RPE(PoseRelation.translation_part, delta=delta, delta_unit=_evo_unit(unit), all_pairs=False,
                 pairs_from_reference=True)
    metric.process_data((ref, est))
    return metric


def _rotation_angles_deg(E: list[np.ndarray]) -> np.ndarray:
    """|log R| in degrees of each error pose, as evo's ``PoseRelation.rotation_angle_deg`` computes it.

    evo's RPE for that relation recomputes every E and then calls ``lie.so3_log_angle`` one matrix
    at a time (an ``is_so3`` check and a scipy ``Rotation`` each, ~0.2 ms a pair: seconds on a
    dense log, where graphloc's RPE took milliseconds). This takes the E of the translation pass and the same scipy conversion evo's
    ``lie.sst_rotation_from_matrix`` makes, over the whole stack at once; ``on_so3`` has already
    put the rotations where evo's check would pass them. A test checks it against evo's own.
    """
    from evo.core.lie_algebra import sst_rotation_from_matrix

    rot = np.stack(E)[:, :3, :3]
    return np.degrees(np.linalg.norm(sst_rotation_from_matrix(rot).as_rotvec(), axis=1))


def rpe(est: Trajectory, ref: Trajectory, delta: float = 1, unit: str = "frames", max_dt: float = 0.01,
        matched: bool = False) -> RpeResult:
    """Relative pose error, evo's RPE: per pair E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), Q reference, P estimate.

    Consecutive pairs (0, d), (d, 2d), ... for frames (``evo_rpe --delta d --delta_unit f``); for
    metres, the next pair starts where the last ended, at the first pose whose path distance from
    it reaches ``delta``. That distance is measured along the **reference** (evo's
    ``pairs_from_reference=True``; evo's default measures along the estimate): graphloc has always
    measured it on the reference, as the KITTI devkit does, so an estimate's scale error cannot
    change which poses are compared. Rotations are put on SO(3) first (``evo_bridge.on_so3``:
    evo's rotation angle refuses matrices more than 1e-6 off orthonormal). A fractional frame
    delta is a ``ValueError``, as it is in evo.
    """
    d = _rpe_delta(delta, unit)
    e, r = _matched(est, ref, max_dt, matched)
    ref_evo, est_evo = to_evo(on_so3(r), "reference"), to_evo(on_so3(e), "estimate")
    pairs = _rpe_pairs(ref_evo, d, unit)
    trans = _rpe_translation(ref_evo, est_evo, d, unit)
    rot_deg = _rotation_angles_deg(trans.E)
    return RpeResult(ErrorStats.from_evo(trans), ErrorStats.of(rot_deg), float(delta), unit, pairs,
                     np.asarray(trans.error, dtype=np.float64), rot_deg)


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b for stacks of 4x4 rigid transforms."""
    ra = np.transpose(a[:, :3, :3], (0, 2, 1))
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, :3, :3] = ra @ b[:, :3, :3]
    out[:, :3, 3] = np.einsum("nij,nj->ni", ra, b[:, :3, 3] - a[:, :3, 3])
    return out


def _rotation_angle(T: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of stacks of 4x4 transforms, from the trace (the devkit's formula)."""
    tr = T[:, 0, 0] + T[:, 1, 1] + T[:, 2, 2]
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


@dataclass
class SegmentErrorResult:
    """Devkit-style relative error: mean over all (start frame, length) segments, and per length."""

    translation_pct: float
    rotation_deg_per_m: float
    n_segments: int
    per_length: dict[float, tuple[float, float, int]]  # length -> (t %, r deg/m, count)

    @property
    def rotation_deg_per_100m(self) -> float:
        return 100.0 * self.rotation_deg_per_m

    def to_dict(self) -> dict:
        return {"translation_pct": self.translation_pct, "rotation_deg_per_m": self.rotation_deg_per_m,
                "rotation_deg_per_100m": self.rotation_deg_per_100m, "n_segments": self.n_segments,
                "per_length": {str(k): {"translation_pct": v[0], "rotation_deg_per_m": v[1], "n": v[2]}
                               for k, v in self.per_length.items()}}


def segment_relative_error(est: Trajectory, ref: Trajectory, lengths: Sequence[float] = KITTI_SEGMENTS_M,
                           step: int = 10, max_dt: float = 0.01, matched: bool = False) -> SegmentErrorResult:
    """The KITTI odometry devkit's relative error (evaluate_odometry.cpp), any segment lengths.

    For every ``step``-th first frame and every length L, the last frame is the first whose
    reference path distance exceeds the first's by L; the error is
    (P_f^-1 P_l)^-1 (Q_f^-1 Q_l), its translation norm and rotation angle divided by L.
    Lengths longer than the route give no segments and are left out of the mean.
    """
    e, r = _matched(est, ref, max_dt, matched)
    n = len(r)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(r.positions, axis=0), axis=1))])
    firsts = np.arange(0, n, step)
    t_all, r_all, per = [], [], {}
    for L in lengths:
        last = np.searchsorted(dist, dist[firsts] + L, side="right")
        ok = last < n
        if not np.any(ok):
            continue
        f, l = firsts[ok], last[ok]
        err = _relative(_relative(e.poses[f], e.poses[l]), _relative(r.poses[f], r.poses[l]))
        t_err = np.linalg.norm(err[:, :3, 3], axis=1) / L
        r_err = _rotation_angle(err) / L
        t_all.append(t_err)
        r_all.append(r_err)
        per[float(L)] = (float(100 * t_err.mean()), float(np.degrees(r_err.mean())), int(ok.sum()))
    if not t_all:
        raise ValueError(f"route of {dist[-1]:.1f} m is shorter than the shortest segment ({min(lengths)} m)")
    t_cat, r_cat = np.concatenate(t_all), np.concatenate(r_all)
    return SegmentErrorResult(float(100 * t_cat.mean()), float(np.degrees(r_cat.mean())), int(t_cat.size), per)


def ordered_nn_distance(est_xyz: np.ndarray, ref_xyz: np.ndarray, planar: bool = True,
                        max_cells: int = 60_000_000) -> tuple[ErrorStats, np.ndarray]:
    """RIT's one-to-one ordered nearest-neighbour distance, for tracks that share no timestamps.

    Each point of the shorter track is matched to a distinct point of the longer one, in the
    same order along both (a monotone one-to-one assignment), choosing the assignment with the
    least total distance (dynamic programming, O(N*M)). Unlike a plain nearest neighbour, an
    out-and-back route cannot match its outbound leg to the return leg. Returns the statistics
    of the matched distances and the matched index into the longer track for each point.
    """
    a = np.asarray(est_xyz, dtype=np.float64)[:, : 2 if planar else 3]
    b = np.asarray(ref_xyz, dtype=np.float64)[:, : 2 if planar else 3]
    if len(a) > len(b):
        a, b = b, a
    n, m = len(a), len(b)
    if n == 0:
        raise ValueError("empty track")
    if n * m > max_cells:
        raise ValueError(f"{n}x{m} assignment exceeds {max_cells} cells; subsample the tracks first")
    back = np.zeros((n, m), dtype=np.int32)
    prev = np.linalg.norm(b - a[0], axis=1)
    for i in range(1, n):
        # best[j] = min over k < j of prev[k], with its argmin
        shifted = np.concatenate([[np.inf], prev[:-1]])
        best = np.minimum.accumulate(shifted)
        is_new = shifted <= best
        idx = np.where(is_new, np.arange(m) - 1, 0)
        arg = np.maximum.accumulate(idx)
        back[i] = arg
        prev = best + np.linalg.norm(b - a[i], axis=1)
    j = int(np.argmin(prev))
    if not np.isfinite(prev[j]):
        raise ValueError("no one-to-one ordered assignment exists")
    match = np.empty(n, dtype=np.int64)
    for i in range(n - 1, -1, -1):
        match[i] = j
        j = int(back[i, j])
    d = np.linalg.norm(b[match] - a, axis=1)
    return ErrorStats.of(d), match


@dataclass
class RelationErrorResult:
    """Kuemmerle et al. 2009: errors of relative motions against manually verified relations.

    ``*_abs`` are mean/std of |error| (the paper's tables); ``*_sq`` of squared errors (the
    metric's definition, as the Freiburg evaluator prints with squared errors on).
    """

    translation_abs: ErrorStats
    rotation_abs_deg: ErrorStats
    translation_sq: ErrorStats
    rotation_sq_deg2: ErrorStats
    n_used: int
    n_missing: int

    def to_dict(self) -> dict:
        return {k: (v.to_dict() if isinstance(v, ErrorStats) else v) for k, v in self.__dict__.items()}


def _se3_from_deltas(delta: np.ndarray) -> np.ndarray:
    """4x4 transforms of relation rows ``dx dy dz droll dpitch dyaw`` (fixed-axis roll, pitch, yaw)."""
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (len(delta), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("xyz", delta[:, 3:6]).as_matrix()
    T[:, :3, 3] = delta[:, :3]
    return T


def _nearest_within(ts: np.ndarray, t: np.ndarray, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``t``, the index of the nearest of ``ts`` (any order) and whether it is within ``max_dt``."""
    order = np.argsort(ts)
    ts_sorted = ts[order]
    if len(ts_sorted) == 1:
        k = np.zeros(len(t), dtype=np.int64)
    else:
        k = np.clip(np.searchsorted(ts_sorted, t), 1, len(ts_sorted) - 1)
        left, right = ts_sorted[k - 1], ts_sorted[k]
        k = np.where(np.abs(t - left) <= np.abs(right - t), k - 1, k)
    return order[k], np.abs(ts_sorted[k] - t) <= max_dt


def relation_error(est: Trajectory, relations: Relations | np.ndarray, max_dt: float = 1e-3) -> RelationErrorResult:
    """Relation error of ``est`` at the relation stamps (matched within ``max_dt``; misses counted).

    ``relations`` is what ``graphloc.io.relations.read_relations`` returns (or its Nx8 rows).
    Per relation, error = delta_gt^-1 (P_t1^-1 P_t2); a stamp with no estimate pose within
    ``max_dt`` leaves its relation out and counts it in ``n_missing`` rather than comparing
    against a pose from another time.
    """
    rel = relations if isinstance(relations, Relations) else Relations.from_rows(relations)
    if len(rel) == 0 or len(est) == 0:
        raise ValueError("no relations or no estimate poses to compare")
    i1, ok1 = _nearest_within(est.timestamps, rel.t1, max_dt)
    i2, ok2 = _nearest_within(est.timestamps, rel.t2, max_dt)
    ok = ok1 & ok2
    if not np.any(ok):
        raise ValueError("no relation timestamps match the estimate")
    rel_est = _relative(est.poses[i1[ok]], est.poses[i2[ok]])
    err = _relative(_se3_from_deltas(rel.delta[ok]), rel_est)
    t_err = np.linalg.norm(err[:, :3, 3], axis=1)
    r_err = np.degrees(_rotation_angle(err))
    return RelationErrorResult(ErrorStats.of(t_err), ErrorStats.of(r_err), ErrorStats.of(t_err**2), ErrorStats.of(r_err**2),
                               int(ok.sum()), int((~ok).sum()))
