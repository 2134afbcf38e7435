"""The landmark frontend's own incremental estimate: an iSAM2 over every factor in the PoseGraph plus
the frontend's own sightings, one update per keyframe.

Why a second solver beside the driver's smoother: association needs the *current* estimate of the
pose a keyframe's detections were made from and of the landmarks near it, not the dead-reckoned
guess in the PoseGraph's values (after a lap the odometry is metres off, while the cones are
0.5-1.5 m apart). The offline driver's smoother is batch and solves once, after the whole log, so
nothing else has that estimate while the frontend associates; and in the daemon the fixed-lag
smoother marginalises what a loop needs again. This estimate only says where the car is, for
association, the newest pose and the linearisation point of the sightings' weights: the PoseGraph
keeps every factor, and the batch solution and the cone map come from the driver's smoother.

Its cost is kept flat over laps by starting a landmark that comes back into view as a new variable
held at its estimate (:meth:`LocalEstimate.sighting_key`) and by restarting the whole estimate every
``isam_window_keyframes`` from its newest pose and map (:meth:`LocalEstimate.rebase`); an update that
Cholesky finds indeterminate is refactored by QR (:meth:`LocalEstimate.update`). Association reads it
only through :meth:`LocalEstimate.view` (``graphloc.landmarks.estimate_view``).
"""

from __future__ import annotations

from collections import Counter
from typing import Callable, Optional

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, R

from ..config.landmarks import LandmarkConfig
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from .estimate_view import EstimateView
from .lifecycle import Landmark, LandmarkBook

__all__ = ["LocalEstimate"]


class _View:
    """:class:`EstimateView` of a LocalEstimate (or of a full solution ``values`` it returned)."""

    def __init__(self, est: "LocalEstimate", values: Optional[gtsam.Values] = None) -> None:
        self._est, self._values = est, values

    def holds(self, key: int) -> bool:
        return key in self._est.in_isam

    def point(self, key: int) -> np.ndarray:
        return self._values.atPoint3(key) if self._values is not None else self._est.isam.calculateEstimatePoint3(key)

    def marginal(self, key: int) -> np.ndarray:
        return self._est.isam.marginalCovariance(key)


class LocalEstimate:
    """The frontend's iSAM2, the batch it takes in at the next update, and what it holds."""

    def __init__(self, cfg: LandmarkConfig, tag: str, stats: Counter) -> None:
        self.cfg = cfg
        self.tag = tag  # factors with this tag are the frontend's own: they come in through add_sighting
        self.stats = stats
        self.isam = gtsam.ISAM2(self.params(cfg.isam_factorization))
        self.in_isam: set[int] = set()
        self.since = 0  # keyframe the iSAM2 (re)started at (rebase)
        self.last_covered: set[int] = set()  # keys of the factors the last sync brought in
        self.synced = 0  # PoseGraph factors looked at so far
        self.anchored = False
        self.est_pose: dict[int, gtsam.Pose3] = {}
        self.new_f = gtsam.NonlinearFactorGraph()
        self.new_v = gtsam.Values()
        self._revisits = 0  # variables R(n) started by revisits and restarts (hold_at_estimate)

    def params(self, factorization: str) -> gtsam.ISAM2Params:
        """The config's iSAM2 settings with this factorization: built afresh because GTSAM's Python
        ISAM2Params has no copy, and a restart after a QR refactor must not inherit QR."""
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.cfg.isam_relinearize_threshold)
        p.relinearizeSkip = self.cfg.isam_relinearize_skip
        p.setFactorization(factorization)
        return p

    # -- what it holds -------------------------------------------------------------------------------
    def holds(self, key: int) -> bool:
        """Whether ``key`` is in the iSAM2 (solved at the last update)."""
        return key in self.in_isam

    def takes(self, key: int) -> bool:
        """Whether ``key`` is in the iSAM2 or its next batch (a factor on it may go there)."""
        return key in self.in_isam or self.new_v.exists(key)

    def view(self, values: Optional[gtsam.Values] = None) -> EstimateView:
        """A read-only view (of the iSAM2, or of ``values`` it returned, for the variables it holds)."""
        return _View(self, values)

    def pose(self, pg: PoseGraph, k: int) -> gtsam.Pose3:
        """Current estimate of X(k): cached right after the update that last touched it (one
        back-substitution per keyframe, not per query)."""
        if k in self.est_pose:
            return self.est_pose[k]
        if X(k) in self.in_isam:
            return self.isam.calculateEstimatePose3(X(k))
        return pg.pose(k)

    def solve_pose(self, i: int) -> gtsam.Pose3:
        return self.isam.calculateEstimatePose3(X(i))

    def vectors(self, keys: list[int]) -> dict[int, np.ndarray]:
        """Vector states (wheel calibration) at their estimate, those the iSAM2 holds."""
        return {key: np.asarray(self.isam.calculateEstimateVector(key), dtype=np.float64)
                for key in keys if key in self.in_isam}

    # -- the next batch ------------------------------------------------------------------------------
    @staticmethod
    def value_of(pg: PoseGraph, key: int):
        c = chr(gtsam.Symbol(key).chr())
        if c == "x":
            return pg.values.atPose3(key)
        if c == "l":
            return pg.values.atPoint3(key)
        if c == "v":
            return pg.values.atVector(key)
        if c == "b":
            return pg.values.atConstantBias(key)
        if c in "ws":  # odometry yaw drift rate (landmarks.victoria_park), wheel calibration (frontend.wheel_calibration)
            return pg.values.atVector(key)
        return None

    def sync(self, pg: PoseGraph, on_factor: Optional[Callable[[str, gtsam.NonlinearFactor, list], None]] = None) -> set:
        """Copy the factors other frontends added since the last keyframe into the next batch (each
        one taken also to ``on_factor(tag, factor, keys)``); the keys they reach."""
        n = pg.graph.size()
        covered = set()
        for idx in range(self.synced, n):
            if pg.tags[idx].startswith(self.tag) or pg.tags[idx].endswith(":removed"):
                continue
            f = pg.graph.at(idx)
            if f is None:
                continue
            keys = list(f.keys())
            vals = {}
            ok = True
            for key in keys:
                if self.takes(key):
                    continue
                v = self.value_of(pg, key) if pg.values.exists(key) else None
                if v is None:
                    ok = False
                    break
                vals[key] = v
            if not ok:
                self.stats["isam_skipped_factor"] += 1
                continue
            for key, v in vals.items():
                self.new_v.insert(key, v)
                self._weak_nav_prior(key, v)
            covered.update(keys)
            self.new_f.add(f)
            if on_factor is not None:
                on_factor(pg.tags[idx], f, keys)
        self.synced = n
        self.last_covered = covered
        return covered

    def mark_synced(self, pg: PoseGraph) -> None:
        """The PoseGraph's factors so far are in (the frontend put them there itself: a loaded map)."""
        self.synced = pg.graph.size()

    def ensure_pose(self, pg: PoseGraph, k: int, covered: set) -> None:
        """Make X(k) part of the next batch: anchored if it is the first, weakly held if nothing reaches it."""
        key = X(k)
        if key in self.in_isam:
            return
        if not self.new_v.exists(key):
            self.new_v.insert(key, pg.pose(k))
        if not self.anchored:
            self.new_f.add(gtsam.PriorFactorPose3(key, pg.pose(k), noise.from_sigmas([self.cfg.anchor_sigma] * 6)))
            self.anchored = True
        elif key not in covered:
            # a pose no other factor reaches yet (a gap in odometry): keep iSAM2 determined, weigh nothing
            self.new_f.add(gtsam.PriorFactorPose3(key, pg.pose(k), noise.from_sigmas([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])))
            self.stats["isam_weak_priors"] += 1

    def _weak_nav_prior(self, key: int, v) -> None:
        """Velocity and bias states reach iSAM2 before the driver's own priors do (those come at the end)."""
        c = chr(gtsam.Symbol(key).chr())
        if c == "v":
            self.new_f.add(gtsam.PriorFactorVector(key, np.asarray(v), noise.from_sigmas([30.0] * 3)))
        elif c == "b":
            self.new_f.add(gtsam.PriorFactorConstantBias(key, v, noise.from_sigmas([1.0] * 6)))

    def insert(self, key: int, value) -> None:
        self.new_v.insert(key, value)

    def add(self, f: gtsam.NonlinearFactor) -> None:
        self.new_f.add(f)

    def add_sighting(self, f: gtsam.NonlinearFactor, k: int, j: int, isam_key: Optional[int] = None) -> bool:
        """A sighting's factor X(k) -> L(j) into the next batch, on the landmark's variable here
        (``isam_key``); False when X(k) is from before the iSAM2 restarted (the graph has it anyway)."""
        if self.takes(X(k)):
            self.new_f.add(f if isam_key is None or isam_key == L(j) else f.rekey([X(k), isam_key]))
            return True
        self.stats["isam_sighting_before_rebase"] += 1
        return False

    def sighting_key(self, lm: Landmark, k: int) -> int:
        """The variable a sighting of ``lm`` at keyframe k goes to: the landmark's current one, or, when
        it comes back into view after ``isam_revisit_gap_keyframes``, a new one held by a prior at the
        landmark's estimate (its covariance from its sightings, floored at ``map_sigma_floor_m``).

        Why: this iSAM2 only says where the car is for association. Tied to the variable it had a lap
        ago, each sighting re-eliminates every clique from that landmark's to the root: on ten
        small_track laps the update grew from 1.2 ms in the first lap to 10 ms from the fifth. With a
        new variable per visit the frontend localizes against the map it already built (what the
        KTH car was to do after its first lap) and each update stays at first-lap cost. The PoseGraph,
        and so the batch solution and the cone map, keep one variable per landmark with every sighting.
        """
        key = lm.isam_key
        gap = self.cfg.isam_revisit_gap_keyframes
        if not gap or lm.last_k < 0 or k - lm.last_k <= gap or key not in self.in_isam:
            return key
        new = self.hold_at_estimate(lm)
        self.stats["isam_revisits"] += 1
        return new

    def hold_at_estimate(self, lm: Landmark, f: Optional[gtsam.NonlinearFactorGraph] = None,
                         v: Optional[gtsam.Values] = None) -> int:
        """A new variable R(n) for ``lm`` at its estimate, held by a prior with its covariance from its
        sightings (floored at ``map_sigma_floor_m``), added to ``f`` and ``v`` (default: the next batch)."""
        f = self.new_f if f is None else f
        v = self.new_v if v is None else v
        new = R(self._revisits)
        self._revisits += 1
        fl = self.cfg.map_sigma_floor_m ** 2
        C = np.eye(3) * (self.cfg.detection.z_sigma_m ** 2 + fl)
        C[:2, :2] = (lm.cov2 if lm.n or lm.from_map else np.zeros((2, 2))) + np.eye(2) * fl
        xyz = np.asarray(lm.xyz, dtype=np.float64)
        v.insert(new, xyz)
        f.add(gtsam.PriorFactorPoint3(new, xyz, noise.from_covariance(C)))
        lm.key = new
        return new

    # -- solving -------------------------------------------------------------------------------------
    def update(self) -> None:
        """The next batch into the iSAM2 (nothing to do when it is empty)."""
        if self.new_f.size() == 0 and self.new_v.size() == 0:
            return
        try:
            self.isam.update(self.new_f, self.new_v)
        except RuntimeError as exc:
            self._refactor_with_qr(exc)
        for key in self.new_v.keys():
            self.in_isam.add(key)
        self.new_f = gtsam.NonlinearFactorGraph()
        self.new_v = gtsam.Values()

    def _refactor_with_qr(self, exc: RuntimeError) -> None:
        """The update Cholesky could not factor, done again by QR: a new iSAM2 over the same factors and
        values, which this window then keeps (the next rebase goes back to the configured factorization).

        Why: GTSAM's Cholesky squares the system's condition number. On real Victoria Park with the
        window and revisit defaults, 265 keyframes after a restart the frontend's Hessian spans
        2.3e-4 (the block's common position, held only by the restart's metres-wide priors) to 7.5e6
        (the 1 mm flat-ground ties), and Cholesky reports it indeterminate; QR factors the Jacobian
        itself and solves it. ISAM2 takes a batch's factors and values in before it eliminates, so
        both are read back from it. Anything else (QR failing too: a truly underdetermined system,
        or an error before elimination) goes on to the caller.
        """
        theta = self.isam.getLinearizationPoint()
        if (self.isam.params().getFactorization() == "QR" or "Indeterminate" not in str(exc)
                or not all(theta.exists(key) for key in self.new_v.keys())):
            raise exc
        held = self.isam.getFactorsUnsafe()
        f = gtsam.NonlinearFactorGraph()
        for k in range(held.size()):
            if held.at(k) is not None:
                f.add(held.at(k))
        self.isam = gtsam.ISAM2(self.params("QR"))
        self.isam.update(f, gtsam.Values(theta))
        self.stats["isam_qr_refactorizations"] += 1

    def rebase(self, i: int, book: LandmarkBook) -> None:
        """Start the iSAM2 afresh at keyframe i: X(i) and the poses and states the latest factors reach
        (wheel calibration, velocity, bias, drift rates) held by priors at their estimates and
        marginals, every landmark a new variable held at its estimate (what a revisit does, for all).

        Why: iSAM2's update has a part linear in the variables it holds. On ten FSDS_Training laps the
        frontend's update grew from 1.1 to 10.8 ms p50 while it re-eliminated 24 variables throughout.
        This estimate only says where the car is, for association and the newest pose, and the map
        built so far holds that; the PoseGraph keeps every factor for the batch solution. The priors
        drop the correlations between the carried states, as a revisit drops a landmark's.
        """
        # the poses of the factors synced last carry too: where odometry reaches X(i) only at the next
        # sync (Victoria Park), X(i) alone is held by landmarks and a weak prior, and the chain's
        # roll, pitch and height would then hang on that prior
        carry = sorted({X(i)} | {k for k in self.last_covered
                                 if k in self.in_isam and chr(gtsam.Symbol(k).chr()) not in "lr"})
        f, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for key in carry:
            C = np.asarray(self.isam.marginalCovariance(key), dtype=np.float64)
            c = chr(gtsam.Symbol(key).chr())
            if c == "x":
                val = self.isam.calculateEstimatePose3(key)
                f.add(gtsam.PriorFactorPose3(key, val, noise.from_covariance(C)))
            elif c == "b":
                val = self.isam.calculateEstimateConstantBias(key)
                f.add(gtsam.PriorFactorConstantBias(key, val, noise.from_covariance(C)))
            else:
                val = np.asarray(self.isam.calculateEstimateVector(key), dtype=np.float64)
                f.add(gtsam.PriorFactorVector(key, val, noise.from_covariance(C)))
            v.insert(key, val)
        book.refresh(self.view())
        self.isam = gtsam.ISAM2(self.params(self.cfg.isam_factorization))
        for lm in book.lms.values():
            self.hold_at_estimate(lm, f, v)
        self.isam.update(f, v)
        self.in_isam = set(v.keys())
        self.since = i
        self.stats["isam_rebases"] += 1

    def write_back(self, pg: PoseGraph, book: LandmarkBook) -> None:
        """The stream ended: the PoseGraph's poses and landmarks start the driver's smoother from this
        estimate (a landmark on a revisit variable from its newest one)."""
        if not self.in_isam:
            return
        est = self.isam.calculateEstimate()
        for key in est.keys():
            c = chr(gtsam.Symbol(key).chr())
            if c == "x" and pg.values.exists(key):
                pg.values.update(key, est.atPose3(key))
            elif c == "l" and pg.values.exists(key):
                pg.values.update(key, est.atPoint3(key))
        book.refresh(self.view(est))
        for lm in book.lms.values():
            if lm.key is not None and pg.values.exists(L(lm.j)):
                pg.values.update(L(lm.j), np.asarray(lm.xyz, dtype=np.float64))
