"""One rotation at a time, through GTSAM's Rot3: matrix <-> quaternion (x, y, z, w) and the exponential map.

scipy's ``Rotation`` is built for arrays: for a single rotation its input checks cost 30-240 us
a call on this machine (``from_matrix`` is the slowest), against 2-8 us here. The daemon converts
every pose it publishes and every AHRS sample it reads, hundreds a second, on the path a pose's
latency is measured on. Batches of rotations stay with scipy.
"""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = ["quat_xyzw", "matrix_from_xyzw", "exp_so3"]


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (the ROS and scipy order)."""
    q = gtsam.Rot3(np.asarray(R, dtype=np.float64)).toQuaternion()
    return np.array([q.x(), q.y(), q.z(), q.w()])


def matrix_from_xyzw(q) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); normalised first, as a driver's may not be exactly unit."""
    x, y, z, w = (float(v) for v in q)
    n = (x * x + y * y + z * z + w * w) ** 0.5
    if not n > 0:
        raise ValueError("zero or non-finite quaternion")
    return gtsam.Rot3.Quaternion(w / n, x / n, y / n, z / n).matrix()


def exp_so3(rotvec) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis times angle, rad)."""
    return gtsam.Rot3.Expmap(np.asarray(rotvec, dtype=np.float64)).matrix()
