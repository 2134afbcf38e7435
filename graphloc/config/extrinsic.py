"""body_T_sensor as config data: one model for the estimator, the simulator and the landmark frontend."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

__all__ = ["Extrinsic"]


class Extrinsic(BaseModel):
    """Translation in metres, rotation as roll, pitch, yaw in radians (R = Rz Ry Rx, ROS static_transform order)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self):
        import numpy as np
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", self.rpy).as_matrix()
        T[:3, 3] = self.xyz
        return T

    def pose3(self):
        """body_T_sensor as a gtsam.Pose3 (the same R = Rz Ry Rx as ``matrix``)."""
        import gtsam

        r, p, y = (float(v) for v in self.rpy)
        return gtsam.Pose3(gtsam.Rot3.Ypr(y, p, r), gtsam.Point3(*(float(v) for v in self.xyz)))
