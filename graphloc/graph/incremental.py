"""iSAM2 inside a fixed-lag smoother, fed the PoseGraph's new factors and values as they appear.

Why a wrapper: the PoseGraph (what the frontends write to) only ever grows, while the smoother
must see each factor exactly once, each variable once with its initial value, and a timestamp
per variable so that everything older than ``lag_s`` is marginalised and memory stays flat. The
wrapper keeps the index of the first factor not yet sent, and refuses (counts) a factor that
names a variable the smoother has already marginalised: adding it would raise inside GTSAM.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Iterable, Optional

import gtsam
import numpy as np

from ..core.rejections import Rejections
from .pose_graph import PoseGraph, X

__all__ = ["IncrementalSmoother", "SyncResult"]


@dataclass
class SyncResult:
    """What one smoother update took in: factor indices sent, variables added, and its timing."""

    factors: list[int]
    new_keys: list[int]
    refused: list[int]
    update_s: float


def _key_index(key: int) -> tuple[str, int]:
    s = gtsam.Symbol(key)
    return chr(s.chr()), int(s.index())


class IncrementalSmoother:
    """``gtsam.IncrementalFixedLagSmoother`` over a PoseGraph that grows at its end."""

    def __init__(self, lag_s: float = 10.0, relinearize_threshold: float = 0.05, relinearize_skip: int = 1,
                 extra_iterations: int = 0, factorization: str = "QR", keep_map_variables: bool = True) -> None:
        p = gtsam.ISAM2Params()
        # QR, not GTSAM's default Cholesky: IMU bias random walks make the information matrix span
        # ~1e14 (bias steps 1e12, a loose X(0) prior 1e-4), where Cholesky finds a negative pivot and
        # throws IndeterminateLinearSystem on a well-posed problem; QR never forms H = A^T A.
        p.setFactorization(factorization)
        p.setRelinearizeThreshold(relinearize_threshold)
        p.relinearizeSkip = int(relinearize_skip)
        # reuse the slots of marginalised factors: without it iSAM2's factor list only grows, and each
        # update slows down over hours (gtsam issues #1452, #1935); bench/bench_online_soak.py shows it
        p.findUnusedFactorSlots = True
        self.lag_s = float(lag_s)
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, p)
        self.extra_iterations = int(extra_iterations)
        self.next_factor = 0  # first PoseGraph factor index not yet handed over
        # variables added and not yet forgotten; keyframe variables (x, v, b) that left the window
        # are folded into a per-letter watermark so the set stays the size of the window
        self.sent_keys: set[int] = set()
        self._gone_below: dict[str, int] = {}
        # landmarks (l) and map offsets (o) never leave the window: a cone seen again a lap later is
        # the loop closure, and marginalising it after lag_s would refuse every later sighting. They
        # are a map's worth of variables (hundreds), not a trajectory's; re-stamped at each update.
        self.keep_map_variables = bool(keep_map_variables)
        self._map_keys: set[int] = set()
        self.rejections = Rejections()
        self.updates = 0
        self.update_s = 0.0
        self._estimate: Optional[gtsam.Values] = None

    # -- feeding -----------------------------------------------------------------------------

    def _key_time(self, pg: PoseGraph, key: int, fallback: float) -> float:
        c, i = _key_index(key)
        if c in "xvb" or c in "XVB":
            if 0 <= i < len(pg.times):
                return pg.times[i]
        return fallback  # landmarks and others: stamped with the newest keyframe that sees them

    def window_keys(self) -> set[int]:
        return set(int(k) for k in self.smoother.timestamps().keys())

    def sync(self, pg: PoseGraph) -> SyncResult:
        """Send every factor added to ``pg`` since the last call, with the variables it introduces."""
        t0 = time.perf_counter()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        in_window = self.window_keys()
        t_new = pg.times[-1] if pg.times else 0.0
        sent, refused, new_keys = [], [], []
        end = pg.graph.size()
        for idx in range(self.next_factor, end):
            f = pg.graph.at(idx)
            if f is None:  # removed before it was ever sent (gated)
                continue
            keys = [int(k) for k in f.keys()]
            stale = [k for k in keys if (k in self.sent_keys and k not in in_window) or self._forgotten(k)]
            missing = [k for k in keys if k not in self.sent_keys and not stale and not pg.values.exists(k)]
            if stale or missing:
                reason = "key_outside_lag" if stale else "key_without_value"
                self.rejections.add(reason, f"factor {idx} ({pg.tags[idx]})")
                refused.append(idx)
                continue
            for k in keys:
                if k not in self.sent_keys and not self._forgotten(k) and not values.exists(k):
                    values.insert(k, pg.values.atPose3(k) if _key_index(k)[0] in "xX" else _copy_value(pg.values, k))
                    new_keys.append(k)
                stamps[k] = self._key_time(pg, k, t_new)
            graph.add(f)
            sent.append(idx)
        self.next_factor = end
        if self.keep_map_variables:
            self._map_keys.update(k for k in new_keys if _key_index(k)[0] in "lLoOmM")
        # keyframes that no factor names yet still enter (with their timestamp) when a factor does
        if graph.size() or values.size():
            for k in self._map_keys:
                stamps[k] = t_new
            self.smoother.update(graph, values, stamps)
            for _ in range(self.extra_iterations):
                self.smoother.update()
            self.sent_keys.update(new_keys)
            self.updates += 1
            self._estimate = None
            if self.updates % 100 == 0:
                self._fold_marginalised()
        dt = time.perf_counter() - t0
        self.update_s += dt
        return SyncResult(sent, new_keys, refused, dt)

    def _forgotten(self, key: int) -> bool:
        c, i = _key_index(key)
        return i < self._gone_below.get(c, 0)

    def _fold_marginalised(self) -> None:
        """Move keyframe variables that left the window out of ``sent_keys`` into the watermark.

        Marginalisation follows time, and keyframe indices follow time, so every x/v/b index below
        the oldest one still in the window is gone for good; landmarks stay in the set (a map's worth).
        """
        window = self.window_keys()
        oldest: dict[str, int] = {}
        for k in window:
            c, i = _key_index(k)
            if c in "xvb":
                oldest[c] = min(oldest.get(c, i), i)
        gone = []
        for k in self.sent_keys:
            c, i = _key_index(k)
            if c in oldest and i < oldest[c] and k not in window:
                gone.append(k)
        for k in gone:
            c, i = _key_index(k)
            self._gone_below[c] = max(self._gone_below.get(c, 0), i + 1)
            self.sent_keys.discard(k)

    # -- reading -----------------------------------------------------------------------------

    def estimate(self) -> gtsam.Values:
        if self._estimate is None:
            self._estimate = self.smoother.calculateEstimate()
        return self._estimate

    def write_back_map_frames(self, values: gtsam.Values) -> None:
        """Copy the estimated building-map offsets (o: Pose2, m: Pose3; one per area) into ``values``.

        Why: the frontends match against the PoseGraph's values, which hold only each variable's initial
        guess; a keyframe's pose is written back as it is published, and a map offset must be too, or
        every later keyframe is matched against the map where it was first assumed to be."""
        est = self.estimate()
        for k in self._map_keys:
            c = _key_index(k)[0]
            if c in "oOmM" and est.exists(k) and values.exists(k):
                values.update(k, est.atPose2(k) if c in "oO" else est.atPose3(k))

    def has(self, key: int) -> bool:
        return key in self.sent_keys and self.estimate().exists(key)

    def pose(self, i: int) -> gtsam.Pose3:
        return self.estimate().atPose3(X(i))

    def covariance(self, key: int) -> np.ndarray:
        """Marginal covariance of one variable still inside the window (Pose3: [rot, trans])."""
        return np.asarray(self.smoother.marginalCovariance(key))

    def marginalised(self, keys: Iterable[int]) -> list[int]:
        w = self.window_keys()
        return [k for k in keys if (k in self.sent_keys and k not in w) or self._forgotten(k)]


def _copy_value(values: gtsam.Values, key: int):
    c, _ = _key_index(key)
    if c in "vVsSwW":  # velocities, wheel calibration, odometry drift rates: vectors
        return values.atVector(key)
    if c in "bB":
        return values.atConstantBias(key)
    if c in "oO":  # a map-offset variable (building lines: Pose2 per area)
        return values.atPose2(key)
    if c in "mM":  # an area's published-map frame (building lines, aligned_pose: Pose3)
        return values.atPose3(key)
    if c in "lL":
        try:
            return values.atPoint3(key)
        except RuntimeError:
            return values.atPoint2(key)
    raise TypeError(f"no value reader for key {gtsam.DefaultKeyFormatter(key)}")
