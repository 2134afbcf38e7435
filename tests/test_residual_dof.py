"""The per-dimension residual statistic: a factor's free dimensions (sigma 1e3) are not counted."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graphloc.eval.report import residual_rms_per_dof
from graphloc.graph import noise
from graphloc.graph.pose_graph import PoseGraph, X


def test_per_dof_rms_counts_only_measured_dimensions():
    pg = PoseGraph()
    pg.values.insert(X(0), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(0.3, -0.4, 50.0)))
    pg.values.insert(X(1), gtsam.Pose3(gtsam.Rot3.Yaw(0.02), gtsam.Point3(1.0, 0.0, 0.0)))
    # like a facade alignment: z, roll, pitch free; x, y at 0.5 m, yaw at 0.01 rad (full covariance path)
    cov = np.diag([1e3, 1e3, 0.01, 0.5, 0.5, 1e3]) ** 2
    pg.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), noise.from_covariance(cov)), "buildings")
    # an ordinary 3-dof-per-axis factor (diagonal path): translation error 0.1 m on x at sigma 0.1
    pg.add(gtsam.PriorFactorPose3(X(1), gtsam.Pose3(gtsam.Rot3.Yaw(0.02), gtsam.Point3(0.9, 0.0, 0.0)),
                                  noise.from_sigmas([0.1] * 6)), "gnss")
    got = residual_rms_per_dof(pg, pg.values)
    # buildings: (0.3/0.5)^2 + (0.4/0.5)^2 = 1.0, plus (50/1000)^2 from the free z, over 3 measured dimensions
    assert got["buildings"] == pytest.approx(np.sqrt((1.0 + 0.0025) / 3.0), rel=1e-6)
    # gnss: (0.1/0.1)^2 = 1 over 6 dimensions
    assert got["gnss"] == pytest.approx(np.sqrt(1.0 / 6.0), rel=1e-6)
