"""Sequential line tracking: match each keyframe from where the previous keyframes' facades put it.

Why: a batch estimate that drifted through a GNSS outage is metres off by the time it reaches the
middle of the outage; matching every keyframe against that estimate at once finds nothing past the
distance gate, and the few matches left cannot pull the trajectory back. Walking the keyframes in
time order instead, each one is predicted from the previous, already corrected one (the estimate's
own relative motion, i.e. the odometry), matched, and corrected, so the error the gate sees is only
the drift since the last keyframe with facades.

The state is a planar correction ``C`` (world frame, applied as ``C * T_i`` to the estimate) and its
3x3 covariance over ``[dx, dy, dyaw]`` about the body origin. It is a small extended Kalman filter:

- predict: the covariance grows with the distance travelled (``drift_xy`` m and ``drift_yaw`` rad
  per metre, added to the standard deviation: odometry drift is a bias far more than a random walk),
  and a yaw uncertainty becomes a position uncertainty as the vehicle moves away;
- update: Gauss-Newton on the matched points' point-to-line residuals plus the prediction as a
  prior, with Cauchy weights (a wrong match is down-weighted, not trusted). In a straight canyon the
  lines fix only the cross-street position and the yaw; the along-street axis keeps the prediction.
  A correction the prediction does not allow (Mahalanobis distance past ``gate_chi2``, 3 dof) is
  refused and counted: one wrong match under an arcade must not turn the heading by ten degrees;
- recovery after a gap: after a stretch with no facade (a park, a square) the drift may exceed the
  association's fixed distance gate, and the walls that come back would all be refused. Each
  candidate edge's gate is therefore 3 sigma of the prediction along that edge's normal (never
  below the fixed gate, capped): wide after a gap, narrow again by itself once corrections shrink
  the covariance, and wide only across the directions the walls have not pinned (a corridor's
  along-street axis does not widen the gate of its side walls). The ambiguity and facing tests, not
  the gate, keep a wide gate from matching the wrong facade.

The map offset variables are held at their current values here; the smoother estimates them.

Online (the daemon) the smoother itself applies each keyframe's line factor before the next keyframe
is predicted, so the tracker there keeps ``C`` at identity and carries only the covariance
(``update(..., apply=False)``): it grows with the distance since the last keyframe with facades and
shrinks to the alignment's after each one, which is all the per-edge gates need.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import gtsam
import numpy as np

from .factor import LineMeasurements, apply_correction, planar_alignment

__all__ = ["planar_alignment", "apply_correction", "LineTracker"]  # the alignment lives in .factor


@dataclass
class LineTracker:
    """The correction carried along the drive (see the module docstring) and its covariance."""

    sigma_xy: float = 2.0
    sigma_yaw: float = 0.03
    drift_xy: float = 0.02
    drift_yaw: float = 0.0003
    gate_chi2: float = 16.27  # 3 dof, 99.9 %
    C: gtsam.Pose3 = field(default_factory=gtsam.Pose3)
    P: Optional[np.ndarray] = None
    _last_xy: Optional[np.ndarray] = None
    updates: int = 0
    rejected: int = 0

    def __post_init__(self) -> None:
        if self.P is None:
            self.P = np.diag([self.sigma_xy ** 2, self.sigma_xy ** 2, self.sigma_yaw ** 2])

    def predict(self, T: gtsam.Pose3) -> gtsam.Pose3:
        """The corrected pose of the estimate ``T``; grows the covariance by the distance since the last call."""
        pred = self.C.compose(T)
        xy = pred.translation()[:2]
        if self._last_xy is not None:
            d = xy - self._last_xy
            dist = float(np.hypot(*d))
            F = np.array([[1.0, 0.0, -d[1]], [0.0, 1.0, d[0]], [0.0, 0.0, 1.0]])  # yaw error moves the new origin
            P = F @ self.P @ F.T
            s = np.sqrt(np.diag(P))
            grow = np.array([self.drift_xy, self.drift_xy, self.drift_yaw]) * dist
            P += np.diag((s + grow) ** 2 - s ** 2)
            self.P = 0.5 * (P + P.T)
        self._last_xy = xy
        return pred

    def edge_gates(self, normals: np.ndarray, base: float, cap: float) -> np.ndarray:
        """Distance gate per candidate edge (``normals`` (K, 2) unit): 3 sigma of the predicted position along
        the edge's normal, between ``base`` and ``cap``. Before the first correction the start's sigma is
        the map offset's, which the offset variable carries: the gate stays ``base``."""
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 2)
        if self.updates == 0:
            return np.full(len(normals), base)
        var = np.einsum("ki,ij,kj->k", normals, self.P[:2, :2], normals)
        return np.clip(3.0 * np.sqrt(np.maximum(var, 0.0)), base, max(base, cap))

    def step_limit(self, base: float, cap: float) -> float:
        """The largest position correction one update may make: the widest gate any edge could have."""
        if self.updates == 0:
            return base
        return float(np.clip(3.0 * np.sqrt(np.linalg.eigvalsh(self.P[:2, :2]).max()), base, max(base, cap)))

    def update(self, T: gtsam.Pose3, offsets: Sequence[gtsam.Pose2], centres: np.ndarray, m: LineMeasurements,
               robust_k: Optional[float], max_step: float, apply: bool = True) -> bool:
        """Fuse one keyframe's matched lines (measured at the predicted pose ``C * T``); False if not used.

        ``apply=False`` (online): the covariance takes the alignment's, the correction stays with the
        smoother, which fuses the same lines as a factor."""
        pred = self.C.compose(T)
        out = planar_alignment(pred, offsets, centres, m, prior_cov=self.P, robust_k=robust_k)
        if out is None:
            return False
        x, A = out
        if np.hypot(x[0], x[1]) > max_step or float(x @ np.linalg.solve(self.P, x)) > self.gate_chi2:
            self.rejected += 1
            return False  # a jump the prediction does not allow: the matches were not what they seemed
        corrected = apply_correction(pred, x)
        if apply:
            self.C = corrected.compose(T.inverse())
        self.P = np.linalg.inv(A)
        self.P = 0.5 * (self.P + self.P.T)
        self._last_xy = (corrected if apply else pred).translation()[:2]
        self.updates += 1
        return True
