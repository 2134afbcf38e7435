"""Conversions between graphloc's ``Trajectory`` and evo's ``PoseTrajectory3D``.

ATE and RPE are evo's (``graphloc.eval.metrics``); these helpers are the only place that knows
how the two trajectory types map onto each other, so the metrics stay a few lines of evo calls.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..types import Trajectory

if TYPE_CHECKING:  # evo (and the scipy it pulls in) is imported when a metric runs, not with the CLI
    from evo.core.trajectory import PoseTrajectory3D

__all__ = ["from_evo", "on_so3", "to_evo"]


def to_evo(traj: Trajectory, name: str = "") -> PoseTrajectory3D:
    """An evo trajectory holding copies of ``traj``'s poses and timestamps (evo's align mutates)."""
    from evo.core.trajectory import PoseTrajectory3D

    if len(traj) == 0:
        raise ValueError("empty trajectory")
    return PoseTrajectory3D(poses_se3=[p.copy() for p in traj.poses], timestamps=traj.timestamps.copy(),
                            name=name or None)


def from_evo(traj: PoseTrajectory3D, like: Trajectory) -> Trajectory:
    """Back to a graphloc ``Trajectory``, keeping ``like``'s datum and frame (evo has neither).

    Covariances are dropped: after an alignment they no longer describe the poses.
    """
    return Trajectory(np.asarray(traj.timestamps, dtype=np.float64).copy(), np.stack(traj.poses_se3), None,
                      like.datum, like.frame)


def _orthonormality_error(rotations: np.ndarray) -> np.ndarray:
    """Per rotation, the largest of |det R - 1| and max |R^T R - I| (what evo's is_so3 bounds)."""
    rtr = np.einsum("nji,njk->nik", rotations, rotations)
    off = np.abs(rtr - np.eye(3)).reshape(len(rotations), -1).max(axis=1)
    return np.maximum(off, np.abs(np.linalg.det(rotations) - 1.0))


def on_so3(traj: Trajectory, tol: float = 1e-12) -> Trajectory:
    """``traj`` with every rotation further than ``tol`` from SO(3) replaced by its nearest rotation.

    Why: evo's rotation errors go through ``so3_log``, which raises "matrix is not a valid SO(3)
    group element" once a matrix is more than 1e-6 off orthonormal (evo issues #559, #623). Pose
    files printed with 6-7 significant digits (the KITTI odometry ground truth) come close to
    that, and the relative poses RPE multiplies out of four of them can exceed it. graphloc's own
    RPE took ``arccos`` of the trace and never refused such input, so the projection (polar
    decomposition by SVD, det fixed to +1) keeps those files evaluable. Rotations already within
    ``tol`` are left bit for bit as they are, so evo called directly on the same poses agrees.
    """
    if len(traj) == 0:
        return traj
    bad = _orthonormality_error(traj.rotations) > tol
    if not np.any(bad):
        return traj
    u, _, vt = np.linalg.svd(traj.rotations[bad])
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    poses = traj.poses.copy()
    poses[bad, :3, :3] = u @ vt
    return Trajectory(traj.timestamps.copy(), poses, traj.covariances, traj.datum, traj.frame)
