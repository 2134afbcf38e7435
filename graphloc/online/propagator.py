"""IMU-rate pose between keyframes: GTSAM preintegration from the newest smoothed navigation state.

Why separate from the smoother: a keyframe update (KISS-ICP plus iSAM2) takes tens of
milliseconds and holds the GIL, while an IMU sample must be answered in well under a
millisecond. The propagator needs only the last keyframe's state (pose, velocity, bias,
covariance) and the samples since then, so the server runs it in its own process and the
estimator process only sends it new states.
"""

from __future__ import annotations

from collections import deque
from typing import Optional

import gtsam
import numpy as np

from ..config import ImuConfig
from ..types import ImuSample
from .state import PoseOut

__all__ = ["ImuPropagator", "imu_params"]


def imu_params(cfg: ImuConfig) -> gtsam.PreintegrationParams:
    """The same noise densities and extrinsic the IMU frontend preintegrates with."""
    p = gtsam.PreintegrationParams.MakeSharedU(cfg.gravity)
    p.setAccelerometerCovariance(np.eye(3) * cfg.accel_noise_density**2)
    p.setGyroscopeCovariance(np.eye(3) * cfg.gyro_noise_density**2)
    p.setIntegrationCovariance(np.eye(3) * max(cfg.integration_sigma, 1e-9) ** 2)
    bTi = cfg.extrinsic.pose3()
    if not bTi.equals(gtsam.Pose3(), 1e-12):
        p.setBodyPSensor(bTi)
    return p


class ImuPropagator:
    """Predicts world_T_body at each IMU sample from the newest keyframe state (None until one arrives)."""

    def __init__(self, cfg: ImuConfig, max_gap_s: Optional[float] = None, history_s: float = 5.0) -> None:
        self.params = imu_params(cfg)
        self.max_gap_s = float(max_gap_s if max_gap_s is not None else cfg.max_gap_s)
        self.history_s = float(history_s)
        self.samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self.state: Optional[PoseOut] = None
        self._nav: Optional[gtsam.NavState] = None
        self._bias = gtsam.imuBias.ConstantBias()
        self._pim: Optional[gtsam.PreintegratedImuMeasurements] = None
        self._t_last = 0.0
        self.predictions = 0

    def reset(self, state: PoseOut) -> None:
        """A new keyframe estimate: re-integrate the samples buffered since its time."""
        self.state = state
        self._nav = gtsam.NavState(gtsam.Pose3(state.pose), np.asarray(state.velocity, float))
        b = np.asarray(state.bias, float)
        self._bias = gtsam.imuBias.ConstantBias(b[:3], b[3:])
        self._pim = gtsam.PreintegratedImuMeasurements(self.params, self._bias)
        self._t_last = state.t
        while self.samples and self.samples[0][0] < state.t - self.history_s:
            self.samples.popleft()
        for t, acc, gyr in self.samples:
            if t > state.t:
                self._integrate(t, acc, gyr)

    def _integrate(self, t: float, acc: np.ndarray, gyr: np.ndarray) -> bool:
        dt = t - self._t_last
        if dt <= 0:
            return False
        if dt > self.max_gap_s:
            return False
        self._pim.integrateMeasurement(acc, gyr, dt)
        self._t_last = t
        return True

    def add(self, msg: ImuSample) -> Optional[PoseOut]:
        acc, gyr = np.asarray(msg.accel, float), np.asarray(msg.gyro, float)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyr))):
            return None
        self.samples.append((msg.t, acc, gyr))
        if self.state is None or msg.t <= self.state.t:
            return None
        if not self._integrate(msg.t, acc, gyr):
            return None
        nav = self._pim.predict(self._nav, self._bias)
        cov = None
        if self.state.cov is not None:
            # preintegration covariance is [rot, pos, vel] in the keyframe body frame: add its pose
            # block to the keyframe's marginal (first order; the keyframe's velocity error is in it)
            P = np.asarray(self._pim.preintMeasCov())
            cov = np.array(self.state.cov, float)
            cov[:3, :3] += P[:3, :3]
            cov[3:, 3:] += P[3:6, 3:6]
        self.predictions += 1
        return PoseOut(msg.t, nav.pose().matrix(), cov, np.asarray(nav.velocity(), float), self.state.bias,
                       source="imu", frame=self.state.frame, keyframe=self.state.keyframe)
