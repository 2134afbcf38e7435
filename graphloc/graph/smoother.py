"""Batch smoother: Levenberg-Marquardt over the whole graph, then the pose marginals.

The incremental smoothers (iSAM2, fixed-lag) for the daemon sit beside this one and take the
same PoseGraph; the pipeline picks one by config.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import gtsam
import numpy as np

from ..types import Trajectory
from .pose_graph import PoseGraph, X

__all__ = ["BatchSmoother", "SmootherResult"]


@dataclass
class SmootherResult:
    values: gtsam.Values
    initial_error: float
    final_error: float
    iterations: int

    def trajectory(self, pg: PoseGraph, covariances: Optional[np.ndarray] = None, datum=None) -> Trajectory:
        poses = np.stack([self.values.atPose3(X(i)).matrix() for i in range(len(pg))])
        return Trajectory(np.asarray(pg.times), poses, covariances, datum=datum)


class BatchSmoother:
    def __init__(self, max_iterations: int = 100, relative_error_tol: float = 1e-6, verbose: bool = False) -> None:
        self.params = gtsam.LevenbergMarquardtParams()
        self.params.setMaxIterations(int(max_iterations))
        self.params.setRelativeErrorTol(float(relative_error_tol))
        self.params.setAbsoluteErrorTol(1e-9)
        if verbose:
            self.params.setVerbosityLM("SUMMARY")

    def optimise(self, pg: PoseGraph, initial: Optional[gtsam.Values] = None) -> SmootherResult:
        init = initial if initial is not None else pg.values
        opt = gtsam.LevenbergMarquardtOptimizer(pg.graph, init, self.params)
        e0 = pg.graph.error(init)
        values = opt.optimize()
        return SmootherResult(values, float(e0), float(pg.graph.error(values)), int(opt.iterations()))

    @staticmethod
    def pose_covariances(pg: PoseGraph, values: gtsam.Values) -> Optional[np.ndarray]:
        """6x6 marginal covariance of every pose ([rot, trans], body-frame tangent, GTSAM's order)."""
        try:
            marg = gtsam.Marginals(pg.graph, values)
            return np.stack([marg.marginalCovariance(X(i)) for i in range(len(pg))])
        except RuntimeError:
            return None  # indeterminate system (e.g. an unobserved yaw): report no covariance
