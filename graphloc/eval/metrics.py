"""Trajectory error metrics used in this field, each a plain function on ``Trajectory`` objects.

- ATE and RPE as evo computes them (a test checks agreement with evo to 1e-6);
- the KITTI odometry devkit relative error (segments of 100..800 m, % and deg/m);
- the same over the 100..3000 m segments of the RIT shuttle study;
- the RIT one-to-one ordered nearest-neighbour distance, for estimates and references that do
  not share timestamps (laser odometry against a GNSS track);
- the Kuemmerle et al. (2009) relation error for logs with a ``.relations`` file.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence

import numpy as np

from ..types import Trajectory

__all__ = [
    "ErrorStats",
    "associate",
    "ate",
    "rpe",
    "segment_relative_error",
    "KITTI_SEGMENTS_M",
    "RIT_SEGMENTS_M",
    "ordered_nn_distance",
    "relation_error",
    "read_relations",
]

KITTI_SEGMENTS_M: tuple[float, ...] = (100, 200, 300, 400, 500, 600, 700, 800)
RIT_SEGMENTS_M: tuple[float, ...] = tuple(float(x) for x in range(100, 3001, 100))


@dataclass
class ErrorStats:
    """The statistics evo reports for an error sequence, under the same names."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, errors: np.ndarray) -> "ErrorStats":
        e = np.asarray(errors, dtype=np.float64).reshape(-1)
        if e.size == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, nan, nan, 0)
        return cls(float(np.sqrt(np.mean(e**2))), float(np.mean(e)), float(np.median(e)), float(np.std(e)),
                   float(np.min(e)), float(np.max(e)), int(e.size))

    def to_dict(self) -> dict:
        return asdict(self)


def associate(est: Trajectory, ref: Trajectory, max_dt: float = 0.01) -> tuple[Trajectory, Trajectory]:
    """Pair poses by nearest timestamp within ``max_dt`` (evo's matching, so figures agree with evo)."""
    from evo.core.sync import matching_time_indices

    i_est, i_ref = matching_time_indices(est.timestamps, ref.timestamps, max_diff=max_dt)
    if len(i_est) < 2:
        raise ValueError(
            f"only {len(i_est)} poses match in time within {max_dt} s (estimate "
            f"{est.timestamps[0]:.3f}..{est.timestamps[-1]:.3f}, reference {ref.timestamps[0]:.3f}..{ref.timestamps[-1]:.3f})"
        )
    return est.subset(np.asarray(i_est)), ref.subset(np.asarray(i_ref))


@dataclass
class AteResult:
    stats: ErrorStats
    errors: np.ndarray = field(repr=False)
    aligned: Trajectory = field(repr=False)
    reference: Trajectory = field(repr=False)
    transform: np.ndarray = field(repr=False)
    scale: float = 1.0


def ate(est: Trajectory, ref: Trajectory, align: str = "se3", max_dt: float = 0.01, matched: bool = False) -> AteResult:
    """Absolute trajectory error of positions after Umeyama alignment ('se3', 'sim3' or 'none')."""
    e, r = (est, ref) if matched else associate(est, ref, max_dt)
    aligned, T, s = e.align_to(r, align)
    err = np.linalg.norm(aligned.positions - r.positions, axis=1)
    return AteResult(ErrorStats.of(err), err, aligned, r, T, s)


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b for stacks of 4x4 rigid transforms."""
    ra = np.transpose(a[:, :3, :3], (0, 2, 1))
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, :3, :3] = ra @ b[:, :3, :3]
    out[:, :3, 3] = np.einsum("nij,nj->ni", ra, b[:, :3, 3] - a[:, :3, 3])
    return out


def _rotation_angle(T: np.ndarray) -> np.ndarray:
    tr = T[:, 0, 0] + T[:, 1, 1] + T[:, 2, 2]
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


@dataclass
class RpeResult:
    translation: ErrorStats
    rotation_deg: ErrorStats
    delta: float
    unit: str


def rpe(est: Trajectory, ref: Trajectory, delta: float = 1, unit: str = "frames", max_dt: float = 0.01,
        matched: bool = False) -> RpeResult:
    """Relative pose error over pose pairs ``delta`` frames (or metres of reference path) apart.

    Per pair: E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), Q the reference, P the estimate, as evo does;
    consecutive pairs (0, d), (d, 2d), ... for frames.
    """
    e, r = (est, ref) if matched else associate(est, ref, max_dt)
    n = len(r)
    if unit == "frames":
        d = int(delta)
        if d < 1:
            raise ValueError("RPE delta in frames must be >= 1")
        ids = np.arange(0, n, d)
        i, j = ids[:-1], ids[1:]
    elif unit == "m":
        dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(r.positions, axis=0), axis=1))])
        i_list, j_list, k = [], [], 0
        while k < n:
            j_k = int(np.searchsorted(dist, dist[k] + delta, side="left"))
            if j_k >= n:
                break
            i_list.append(k)
            j_list.append(j_k)
            k = j_k
        i, j = np.asarray(i_list, int), np.asarray(j_list, int)
    else:
        raise ValueError(f"unknown RPE unit {unit!r}: use frames or m")
    if len(i) == 0:
        raise ValueError("trajectory too short for one RPE pair")
    E = _relative(_relative(r.poses[i], r.poses[j]), _relative(e.poses[i], e.poses[j]))
    return RpeResult(ErrorStats.of(np.linalg.norm(E[:, :3, 3], axis=1)), ErrorStats.of(np.degrees(_rotation_angle(E))),
                     float(delta), unit)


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
    e, r = (est, ref) if matched else associate(est, ref, max_dt)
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


def read_relations(path) -> np.ndarray:
    """Kuemmerle ``.relations`` file: rows ``t1 t2 dx dy dz droll dpitch dyaw``."""
    from ..io.errors import LogReadError

    rows = []
    with open(path, "r") as fh:
        for lineno, line in enumerate(fh, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != 8:
                raise LogReadError(path, f"expected 8 columns, found {len(parts)}", record=f"line {lineno}")
            try:
                rows.append([float(x) for x in parts])
            except ValueError as exc:
                raise LogReadError(path, f"not a number ({exc})", record=f"line {lineno}") from exc
    if not rows:
        raise LogReadError(path, "no relations in file")
    return np.asarray(rows)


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


def _se3_from_rel(row: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", row[5:8]).as_matrix()  # droll dpitch dyaw
    T[:3, 3] = row[2:5]
    return T


def relation_error(est: Trajectory, relations: np.ndarray, max_dt: float = 1e-3) -> RelationErrorResult:
    """Relation error of ``est`` at the relation stamps (matched within ``max_dt``; misses counted)."""
    ts = est.timestamps
    order = np.argsort(ts)
    ts_sorted = ts[order]

    def lookup(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = np.clip(np.searchsorted(ts_sorted, t), 1, len(ts_sorted) - 1)
        left, right = ts_sorted[k - 1], ts_sorted[k]
        k = np.where(np.abs(t - left) <= np.abs(right - t), k - 1, k)
        return order[k], np.abs(ts_sorted[k] - t) <= max_dt

    i1, ok1 = lookup(relations[:, 0])
    i2, ok2 = lookup(relations[:, 1])
    ok = ok1 & ok2
    if not np.any(ok):
        raise ValueError("no relation timestamps match the estimate")
    rel_est = _relative(est.poses[i1[ok]], est.poses[i2[ok]])
    rel_gt = np.stack([_se3_from_rel(r) for r in relations[ok]])
    err = _relative(rel_gt, rel_est)
    t_err = np.linalg.norm(err[:, :3, 3], axis=1)
    r_err = np.degrees(_rotation_angle(err))
    return RelationErrorResult(ErrorStats.of(t_err), ErrorStats.of(r_err), ErrorStats.of(t_err**2), ErrorStats.of(r_err**2),
                               int(ok.sum()), int((~ok).sum()))
