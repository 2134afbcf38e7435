"""The graph: keyframe keys, initial values and factors, each factor tagged with the sensor that made it.

Keys follow GTSAM's shorthand: X(i) world_T_body at keyframe i, V(i) world velocity, B(i) IMU bias.
Frontends add factors only through this class, so the pipeline can report residuals per sensor
and remove factors (GNSS gating) without knowing what any frontend did.
"""

from __future__ import annotations

import bisect
from array import array
from dataclasses import dataclass, field
from typing import Optional

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

__all__ = ["PoseGraph", "X", "V", "B"]


@dataclass
class PoseGraph:
    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    # a packed float64 array, not a list of float objects: 8 bytes a keyframe, not 32, on a daemon's long drive
    times: array = field(default_factory=lambda: array("d"))
    tags: list[str] = field(default_factory=list)  # sensor tag per factor index
    meta: list[dict] = field(default_factory=list)  # per factor: measurement details for residual reports
    has_nav_states: bool = False

    def __len__(self) -> int:
        return len(self.times)

    def add_keyframe(self, t: float, pose: gtsam.Pose3, velocity: Optional[np.ndarray] = None,
                     bias: Optional[gtsam.imuBias.ConstantBias] = None) -> int:
        if self.times and t <= self.times[-1]:
            raise ValueError(f"keyframe time {t:.6f} not after the last ({self.times[-1]:.6f})")
        i = len(self.times)
        self.times.append(float(t))
        self.values.insert(X(i), pose)
        if velocity is not None:
            self.values.insert(V(i), np.asarray(velocity, dtype=np.float64))
            self.has_nav_states = True
        if bias is not None:
            self.values.insert(B(i), bias)
        return i

    def add(self, factor: gtsam.NonlinearFactor, tag: str, **meta) -> int:
        self.graph.add(factor)
        self.tags.append(tag)
        self.meta.append(meta)
        return len(self.tags) - 1

    def remove(self, index: int) -> None:
        """Drop a factor (NonlinearFactorGraph keeps the slot as null, indices stay valid)."""
        self.graph.remove(index)
        self.tags[index] = self.tags[index] + ":removed"

    def pose(self, i: int, values: Optional[gtsam.Values] = None) -> gtsam.Pose3:
        return (values or self.values).atPose3(X(i))

    def nearest(self, t: float) -> tuple[int, float]:
        """Index of the keyframe nearest in time and the signed offset t - t_i."""
        if not self.times:
            raise ValueError("no keyframes yet")
        k = bisect.bisect_left(self.times, t)
        cands = [c for c in (k - 1, k) if 0 <= c < len(self.times)]
        best = min(cands, key=lambda c: abs(self.times[c] - t))
        return best, t - self.times[best]

    def count_by_tag(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for tg in self.tags:
            out[tg] = out.get(tg, 0) + 1
        return out
