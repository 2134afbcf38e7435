"""Landmark frontend: cones (or trees) as variables L(j) seen from keyframe poses X(i).

What it does per keyframe, and why:

1. Detections (from LiDAR scans via ``graphloc.landmarks.detection``, or LandmarkObservation
   messages from an upstream detector) wait until the keyframe after their own time exists, then
   are moved into the frame of the keyframe before it (a sweep spans a metre at racing speed: the
   sweep stamp is not the detection's time): by the step the new keyframe's odometry factor predicts
   at the latest calibration estimate, followed inside the step as the raw odometry moved (braking
   and turning in are not linear in time). A cone is placed as a small or a big one by what its
   landmark's sightings showed (``detection``'s size verdicts).
2. Association needs the current estimate, not the dead-reckoned guess (after a lap the odometry is
   metres off), so the frontend keeps its own iSAM2 over every factor in the PoseGraph plus its own;
   each keyframe costs one incremental update. Detections are associated (ICNN, JCBB or the hybrid,
   ``graphloc.landmarks.association``) against confirmed landmarks with colour as a constraint.
3. An unmatched detection starts or extends a tentative landmark; after ``confirm_after``
   sightings it becomes a variable with all its sightings as factors (a single spurious return
   never enters the graph). The loop-closure class (big orange start cones) is re-found with a
   wider gate, which closes the lap when drift exceeds the normal gate.
4. Localize mode loads a saved cone map as landmarks with priors of their covariance and never adds
   one: what does not match the map is counted, not mapped.

Factors are ``gtsam.BearingRangeFactor3D`` (C++; thousands per lap) with the detection covariance
carried into the bearing/range space of each measurement, under a robust kernel against the wrong
associations that slip through.
"""

from __future__ import annotations

import bisect
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, R

from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..landmarks import CLASSES
from ..landmarks.association import AssociationProblem, associate
from ..landmarks.colour import combine, load_intensity_classifier, planar_probs, profile_features_all, DEFAULT_INTENSITY_WEIGHTS
from ..landmarks.cone_map import ConeMap, read_cone_map
from ..landmarks.detection import centroid_covariances, detect, is_planar
from ..types import LandmarkObservation, LidarScan, Stamped
from .base import Frontend, FrontendContext
from .landmarks_config import LandmarkConfig

__all__ = ["LandmarkFrontend"]


@dataclass
class _Obs:
    """One detection in the body frame at its own time."""

    t: float
    p: np.ndarray
    cov: np.ndarray
    probs: Optional[np.ndarray]
    truth: Optional[int]
    origin: str
    # a LiDAR detection's own terms, so its covariance can be re-evaluated at the predicted range
    # (detection.centroid_covariance): returns in its cluster (0: covariance given, keep it), and the
    # sensor's rotation and origin in the body frame the detection is expressed in
    n: int = 0
    R_s: Optional[np.ndarray] = None
    s0: Optional[np.ndarray] = None
    # the same detection placed as the big cone (body frame), and its own size verdict (detection.Detection)
    p_big: Optional[np.ndarray] = None
    size: Optional[str] = None
    logp: Optional[np.ndarray] = None  # log of probs, clipped (what a sighting adds to its landmark's evidence)


@dataclass
class _Lm:
    j: int
    xyz: np.ndarray
    info: np.ndarray  # 2x2 world information accumulated from sightings
    logp: np.ndarray
    n: int = 0
    last_k: int = -1
    confirmed: bool = False
    from_map: bool = False
    truth: Counter = field(default_factory=Counter)
    pending: list = field(default_factory=list)  # tentative sightings: (keyframe, world xyz, _Obs, pose)
    sizes: Counter = field(default_factory=Counter)  # sightings whose returns said "small" / "big"
    # the variable standing for it in the frontend's own iSAM2 (None: L(j)); a revisit starts a new one
    key: Optional[int] = None
    _probs: Optional[np.ndarray] = field(default=None, repr=False)
    _probs_of: Optional[np.ndarray] = field(default=None, repr=False)

    @property
    def isam_key(self) -> int:
        return L(self.j) if self.key is None else self.key

    @property
    def cov2(self) -> np.ndarray:
        return _inv2(self.info + np.eye(2) * 1e-9)

    @property
    def probs(self) -> np.ndarray:
        """Class probabilities, recomputed only when ``logp`` was replaced (association asks for them for
        every detection against every candidate: 200 000 times on ten small_track laps)."""
        if self._probs_of is not self.logp:
            self._probs, self._probs_of = combine(self.logp), self.logp
        return self._probs


def _inv2(A: np.ndarray) -> np.ndarray:
    """Inverse of a 2x2 matrix in closed form (np.linalg.inv costs 25 us of call overhead, and the
    frontend inverts a few per detection)."""
    a, b, c, d = float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1])
    det = a * d - b * c
    return np.array([[d, -b], [-c, a]]) / det


def _inv2_all(A: np.ndarray) -> np.ndarray:
    """:func:`_inv2` of a stack (m, 2, 2)."""
    out = np.empty_like(A)
    out[:, 0, 0], out[:, 1, 1] = A[:, 1, 1], A[:, 0, 0]
    out[:, 0, 1], out[:, 1, 0] = -A[:, 0, 1], -A[:, 1, 0]
    return out / (A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0])[:, None, None]


def _log_probs(probs: list[Optional[np.ndarray]]) -> list[Optional[np.ndarray]]:
    """Clipped log-probabilities of class distributions (None stays None), all in one numpy call: the
    evidence each sighting adds to its landmark (:func:`~graphloc.landmarks.colour.combine`)."""
    have = [a for a, p in enumerate(probs) if p is not None]
    out: list[Optional[np.ndarray]] = [None] * len(probs)
    if have:
        L_ = np.log(np.clip(np.array([probs[a] for a in have], dtype=np.float64), 1e-3, 1.0))
        for a, row in zip(have, L_):
            out[a] = row
    return out


def _rotated_to_body(C: np.ndarray, c: float, s: float) -> np.ndarray:
    """R^T C R for a stack of symmetric 2x2 world covariances C (m, 2, 2) and the yaw rotation R with
    cos ``c``, sin ``s``: in closed form (a three-operand einsum cost 0.1 ms a keyframe)."""
    a, b, d = C[:, 0, 0], 0.5 * (C[:, 0, 1] + C[:, 1, 0]), C[:, 1, 1]
    out = np.empty_like(C)
    out[:, 0, 0] = c * c * a + 2 * c * s * b + s * s * d
    out[:, 0, 1] = out[:, 1, 0] = -c * s * a + (c * c - s * s) * b + c * s * d
    out[:, 1, 1] = s * s * a - 2 * c * s * b + c * c * d
    return out


def _yaw(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


class LandmarkFrontend(Frontend):
    kind = "lidar"
    tag = "landmarks"
    is_absolute = False

    def __init__(self, cfg: LandmarkConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.kinds = tuple(cfg.inputs)
        self.is_absolute = cfg.mode == "localize"
        self.M = cfg.mount.matrix()
        self.M_obs = cfg.observation_mount.matrix()
        self.scan_height = cfg.detection.scan_height_m if cfg.detection.scan_height_m is not None else cfg.mount.xyz[2]
        self.pending: list[_Obs] = []
        self.lms: dict[int, _Lm] = {}
        self.tentative: dict[int, _Lm] = {}
        self._next_j = 0
        self._revisits = 0  # iSAM2 variables R(n) started by revisits (_revisit_key)
        self._truth_to_j: dict[int, int] = {}
        self.isam = gtsam.ISAM2(self._isam_params(cfg.isam_factorization))
        self._in_isam: set[int] = set()
        self._isam_since = 0  # keyframe the frontend's iSAM2 (re)started at (_rebase)
        self._last_covered: set[int] = set()  # keys of the factors the last _sync brought in
        # the confirmed landmarks and their positions (association's candidates, the new-landmark
        # separation test), rebuilt when the landmarks move or one is added (_landmark_array)
        self._lm_arr: Optional[tuple[list[_Lm], np.ndarray]] = None
        self._synced = 0
        self._anchored = False
        self._est_pose: dict[int, gtsam.Pose3] = {}
        self._est_hist: dict[int, gtsam.Pose3] = {}
        self._odom_rel: dict[int, gtsam.Pose3] = {}
        self._step: dict[int, gtsam.Pose3] = {}  # k -> X(k)^-1 X(k+1) as the odometry factor predicts it
        self._odo_f: dict[int, gtsam.NonlinearFactor] = {}  # i -> the odometry factor X(i-1) -> X(i)
        self._cal: dict[int, np.ndarray] = {}  # its other variables (wheel calibration) at the latest estimate
        self._cal_keys: list[int] = []  # those of the last factor used
        # body(t0)_T_body(t1) from the raw odometry between any two times (the wheel frontend's predict,
        # wired by the estimator): where inside a keyframe step the car was at a detection's time
        self.motion_hint: Optional[Callable[[float, list[float]], list[Optional[gtsam.Pose3]]]] = None
        self._new_f = gtsam.NonlinearFactorGraph()
        self._new_v = gtsam.Values()
        self.stats: Counter = Counter()
        self.det_ms: list[float] = []
        self.update_ms: list[float] = []
        self._det_acc = 0.0
        self.associations: list[tuple[int, int, np.ndarray, Optional[int]]] = []  # (keyframe, j, body xy, true id)
        self._values: Optional[gtsam.Values] = None
        self._map_cov: dict[int, np.ndarray] = {}
        self._classifier = None
        self.map: Optional[ConeMap] = read_cone_map(cfg.map_path) if cfg.mode == "localize" else None
        self._map_loaded = False
        if self.map is not None:
            self._next_j = int(self.map.ids.max()) + 1 if len(self.map) else 0
        if "lidar" in self.kinds:
            # open3d (clusters, ground) and torch (the 3D profile classifier) take seconds to import:
            # here, not inside the first sweep's update (a stall the daemon would publish late)
            import open3d  # noqa: F401

            if cfg.detection.mode != "planar" and cfg.colour.lidar_intensity:
                self._load_classifier()

    # -- input -------------------------------------------------------------------------------------
    def push(self, msg: Stamped) -> None:
        if isinstance(msg, LidarScan) and "lidar" in self.kinds:
            t0 = time.perf_counter()
            planar = is_planar(msg)
            dets = detect(msg, self.cfg.detection, self.cfg.cone, self.scan_height, self.rejections, self.cfg.big_cone,
                          planar)
            if dets:
                # the sweep's detections into the body frame together, one mount for all of them
                R_m, t_m = self.M[:3, :3].copy(), self.M[:3, 3].copy()
                P = np.array([d.position for d in dets]) @ R_m.T + t_m
                C = R_m @ np.array([d.covariance for d in dets]) @ R_m.T
                probs = self._colours(dets, planar)
                logp = _log_probs(probs)
                for a, d in enumerate(dets):
                    p_big = None if d.position_big is None else R_m @ d.position_big + t_m
                    self.pending.append(_Obs(d.t, P[a], C[a], probs[a], None, d.origin, d.n_points, R_m, t_m,
                                             p_big, d.size, logp[a]))
            dt = (time.perf_counter() - t0) * 1e3
            self.det_ms.append(dt)
            self._det_acc += dt
            self.accepted += 1
        elif isinstance(msg, LandmarkObservation) and "landmark" in self.kinds:
            pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
            if pos.shape != (3,) or not np.all(np.isfinite(pos)):
                self.rejections.add("position_not_finite", msg.origin)
                return
            cov = msg.covariance
            if cov is None:
                d = self.cfg.detection
                rng = float(np.hypot(pos[0], pos[1]))
                cov = np.diag([max(d.range_sigma_min, d.range_sigma_rel * rng) ** 2,
                               (rng * d.bearing_sigma_rad) ** 2 + d.centroid_sigma_floor_m ** 2, d.z_sigma_m ** 2])
            cov = np.asarray(cov, dtype=np.float64)
            if cov.shape == (2, 2):
                c3 = np.eye(3) * self.cfg.detection.z_sigma_m ** 2
                c3[:2, :2] = cov
                cov = c3
            if cov.shape != (3, 3) or not np.all(np.isfinite(cov)) or np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() <= 0:
                self.rejections.add("bad_covariance", msg.origin)
                return
            if self.cfg.association.method == "given" and msg.landmark_id is None:
                self.rejections.add("no_landmark_id", msg.origin)
                return
            probs = None
            if msg.label in CLASSES and msg.confidence >= self.cfg.colour.min_confidence:
                probs = np.full(len(CLASSES), (1 - msg.confidence) / (len(CLASSES) - 1))
                probs[CLASSES.index(msg.label)] = msg.confidence
            R, tr = self.M_obs[:3, :3], self.M_obs[:3, 3]
            self.pending.append(_Obs(msg.t, R @ pos + tr, R @ cov @ R.T, probs, msg.landmark_id, msg.origin,
                                     logp=_log_probs([probs])[0]))
            self.accepted += 1

    def _colours(self, dets: list, planar: bool) -> list[Optional[np.ndarray]]:
        """Class probabilities of a sweep's detections; the 3D profile classifier runs once a sweep on
        all of them (one torch call costs ~0.1 ms whatever its batch)."""
        cc = self.cfg.colour
        out: list[Optional[np.ndarray]] = [None] * len(dets)
        if not cc.lidar_intensity:
            return out
        if planar:
            return [None if d.intensity is None else planar_probs(d.intensity, cc.planar_dark_threshold,
                                                                  cc.planar_bright_threshold) for d in dets]
        todo = [a for a, d in enumerate(dets) if d.intensity is not None]
        if not todo or self._load_classifier() is None:
            return out
        probs = self._classifier.predict(profile_features_all([dets[a].heights for a in todo], [dets[a].intensity for a in todo]))
        for a, p in zip(todo, probs):
            out[a] = p if p.max() >= cc.min_confidence else None
        return out

    def _load_classifier(self):
        cc = self.cfg.colour
        if self._classifier is None:
            path = cc.intensity_weights or str(DEFAULT_INTENSITY_WEIGHTS)
            try:
                self._classifier = load_intensity_classifier(path)
            except FileNotFoundError:
                self._classifier = False
                self.stats["no_intensity_classifier"] += 1
        return None if self._classifier is False else self._classifier

    # -- the frontend's own incremental estimate -----------------------------------------------------
    def _value_of(self, pg: PoseGraph, key: int):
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

    def _sync(self, pg: PoseGraph) -> set:
        """Copy the factors other frontends added since the last keyframe into the next iSAM2 batch."""
        n = pg.graph.size()
        covered = set()
        for idx in range(self._synced, n):
            if pg.tags[idx].startswith(self.tag) or pg.tags[idx].endswith(":removed"):
                continue
            f = pg.graph.at(idx)
            if f is None:
                continue
            keys = list(f.keys())
            vals = {}
            ok = True
            for key in keys:
                if self._isam_has(key):
                    continue
                v = self._value_of(pg, key) if pg.values.exists(key) else None
                if v is None:
                    ok = False
                    break
                vals[key] = v
            if not ok:
                self.stats["isam_skipped_factor"] += 1
                continue
            for key, v in vals.items():
                self._new_v.insert(key, v)
                self._weak_nav_prior(key, v)
            covered.update(keys)
            self._new_f.add(f)
            if self.cfg.predict_step and pg.tags[idx] == self.cfg.step_from_tag:
                self._keep_odometry(f, keys)
        self._synced = n
        self._last_covered = covered
        return covered

    def _ensure_pose(self, pg: PoseGraph, k: int, covered: set) -> None:
        """Make X(k) part of the next iSAM2 batch: anchored if it is the first, weakly held if nothing reaches it."""
        key = X(k)
        if key in self._in_isam:
            return
        if not self._new_v.exists(key):
            self._new_v.insert(key, pg.pose(k))
        if not self._anchored:
            self._new_f.add(gtsam.PriorFactorPose3(key, pg.pose(k), noise.from_sigmas([self.cfg.anchor_sigma] * 6)))
            self._anchored = True
        elif key not in covered:
            self._weak_prior(pg, k)

    def _weak_nav_prior(self, key: int, v) -> None:
        """Velocity and bias states reach iSAM2 before the driver's own priors do (those come at the end)."""
        c = chr(gtsam.Symbol(key).chr())
        if c == "v":
            self._new_f.add(gtsam.PriorFactorVector(key, np.asarray(v), noise.from_sigmas([30.0] * 3)))
        elif c == "b":
            self._new_f.add(gtsam.PriorFactorConstantBias(key, v, noise.from_sigmas([1.0] * 6)))

    def _weak_prior(self, pg: PoseGraph, k: int) -> None:
        """A pose no other factor reaches yet (a gap in odometry): keep iSAM2 determined, weigh nothing."""
        self._new_f.add(gtsam.PriorFactorPose3(X(k), pg.pose(k), noise.from_sigmas([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])))
        self.stats["isam_weak_priors"] += 1

    def _pose(self, pg: PoseGraph, k: int) -> gtsam.Pose3:
        """Current estimate of X(k): cached right after the update that last touched it (one
        back-substitution per keyframe, not per query)."""
        if k in self._est_pose:
            return self._est_pose[k]
        if X(k) in self._in_isam:
            return self.isam.calculateEstimatePose3(X(k))
        return pg.pose(k)

    def _isam_has(self, key: int) -> bool:
        """Whether ``key`` is in the frontend's iSAM2 or its next batch (a factor on it may go there)."""
        return key in self._in_isam or self._new_v.exists(key)

    def _update(self) -> None:
        if self._new_f.size() == 0 and self._new_v.size() == 0:
            return
        try:
            self.isam.update(self._new_f, self._new_v)
        except RuntimeError as exc:
            self._refactor_with_qr(exc)
        for key in self._new_v.keys():
            self._in_isam.add(key)
        self._new_f = gtsam.NonlinearFactorGraph()
        self._new_v = gtsam.Values()

    def _isam_params(self, factorization: str) -> gtsam.ISAM2Params:
        """The config's iSAM2 settings with this factorization: built afresh because GTSAM's Python
        ISAM2Params has no copy, and a restart after a QR refactor must not inherit QR."""
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.cfg.isam_relinearize_threshold)
        p.relinearizeSkip = self.cfg.isam_relinearize_skip
        p.setFactorization(factorization)
        return p

    def _refactor_with_qr(self, exc: RuntimeError) -> None:
        """The update Cholesky could not factor, done again by QR: a new iSAM2 over the same factors and
        values, which this window then keeps (the next _rebase goes back to the configured factorization).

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
                or not all(theta.exists(key) for key in self._new_v.keys())):
            raise exc
        held = self.isam.getFactorsUnsafe()
        f = gtsam.NonlinearFactorGraph()
        for k in range(held.size()):
            if held.at(k) is not None:
                f.add(held.at(k))
        self.isam = gtsam.ISAM2(self._isam_params("QR"))
        self.isam.update(f, gtsam.Values(theta))
        self.stats["isam_qr_refactorizations"] += 1

    # -- keyframes ---------------------------------------------------------------------------------
    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        t0 = time.perf_counter()
        if i > 0:
            self._odom_rel[i] = pg.pose(i - 1).between(pg.pose(i))  # the driver's prediction: odometry
        if self.map is not None and not self._map_loaded:
            self._load_map(pg)
        covered = self._sync(pg)
        self._ensure_pose(pg, i, covered)
        ti = pg.times[i]
        ready = [o for o in self.pending if o.t < ti]
        self.pending = [o for o in self.pending if o.t >= ti]
        groups: dict[int, list[_Obs]] = {}
        for o in ready:
            k = bisect.bisect_right(pg.times, o.t) - 1
            if k < 0:
                self.rejections.add("before_first_keyframe", o.origin)
                continue
            groups.setdefault(k, []).append(o)
        if self.cfg.predict_step and i > 0:
            self._predict_step(pg, i)
        for k in sorted(groups):
            self._process(pg, k, groups[k])
        self._update()
        self._step.pop(i - 2, None)
        if X(i) in self._in_isam:
            est = self._latest_pose(i)
            self._est_pose = {i: est}
            self._est_hist[i] = est
            self._est_hist.pop(i - 3, None)
            self._odom_rel.pop(i - 3, None)
            pg.values.update(X(i), est)
        if i % 50 == 0:
            self._refresh_all()
        w = self.cfg.isam_window_keyframes
        if w and X(i) in self._in_isam and i - self._isam_since >= w:
            self._rebase(i)
        self.update_ms.append((time.perf_counter() - t0) * 1e3 + self._det_acc)
        self._det_acc = 0.0

    def _latest_pose(self, i: int) -> gtsam.Pose3:
        """X(i) after this keyframe's update: solved every ``estimate_every`` keyframes, in between the
        last one carried by the step the odometry factor predicts.

        Why not solve every time: iSAM2 back-substitutes lazily, and with relinearization every
        ``isam_relinearize_skip`` updates a keyframe that asks for no estimate costs no back-substitution
        (on ten small_track laps that was 2.7 ms of a 16 ms update). The pose is only where detections
        are associated from and the linearization point of their factors' weights; the predicted step
        is the calibrated odometry, millimetres off over a few keyframes.
        """
        prev = self._est_pose.get(i - 1)
        step = self._step.get(i - 1)
        if prev is not None and step is not None and i % self.cfg.estimate_every:
            self.stats["predicted_poses"] += 1
            return prev.compose(step)
        est = self.isam.calculateEstimatePose3(X(i))
        # cheap now: the update's delta is fresh
        self._cal = {key: np.asarray(self.isam.calculateEstimateVector(key), dtype=np.float64)
                     for key in self._cal_keys if key in self._in_isam}
        return est

    def finalize(self, pg: PoseGraph) -> None:
        covered = self._sync(pg)
        n = len(pg)
        if n:
            self._ensure_pose(pg, n - 1, covered)
        rest = self.pending
        self.pending = []
        groups: dict[int, list[_Obs]] = {}
        for o in rest:
            if not n or o.t - pg.times[-1] > self.cfg.max_keyframe_dt_s:
                self.rejections.add("after_last_keyframe", o.origin)
                continue
            groups.setdefault(n - 1, []).append(o)
        for k in sorted(groups):
            self._process(pg, k, groups[k])
        self._update()
        for lm in self.tentative.values():
            self.rejections.counts["unconfirmed_sighting"] += len(lm.pending)
        self.tentative.clear()
        if self._in_isam:
            est = self.isam.calculateEstimate()
            for key in est.keys():
                c = chr(gtsam.Symbol(key).chr())
                if c == "x" and pg.values.exists(key):
                    pg.values.update(key, est.atPose3(key))
                elif c == "l" and pg.values.exists(key):
                    pg.values.update(key, est.atPoint3(key))
            self._refresh_all(est)
            for lm in self.lms.values():
                if lm.key is not None and pg.values.exists(L(lm.j)):
                    pg.values.update(L(lm.j), np.asarray(lm.xyz, dtype=np.float64))

    def _refresh_all(self, est: Optional[gtsam.Values] = None) -> None:
        self._lm_arr = None
        for lm in self.lms.values():
            key = lm.isam_key
            if key in self._in_isam:
                lm.xyz = est.atPoint3(key) if est is not None else self.isam.calculateEstimatePoint3(key)

    def _rebase(self, i: int) -> None:
        """Start the frontend's iSAM2 afresh at keyframe i: X(i) and the poses and states the latest
        factors reach (wheel calibration, velocity, bias, drift rates) held by priors at their
        estimates and marginals, every landmark a new variable held at its estimate (what a revisit
        does, for all).

        Why: iSAM2's update has a part linear in the variables it holds. On ten FSDS_Training laps the
        frontend's update grew from 1.1 to 10.8 ms p50 while it re-eliminated 24 variables throughout.
        This estimate only says where the car is, for association and the newest pose, and the map
        built so far holds that; the PoseGraph keeps every factor for the batch solution. The priors
        drop the correlations between the carried states, as a revisit drops a landmark's.
        """
        # the poses of the factors synced last carry too: where odometry reaches X(i) only at the next
        # sync (Victoria Park), X(i) alone is held by landmarks and a weak prior, and the chain's
        # roll, pitch and height would then hang on that prior
        carry = sorted({X(i)} | {k for k in self._last_covered
                                 if k in self._in_isam and chr(gtsam.Symbol(k).chr()) not in "lr"})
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
        self._refresh_all()
        self.isam = gtsam.ISAM2(self._isam_params(self.cfg.isam_factorization))
        for lm in self.lms.values():
            self._hold_at_estimate(lm, f, v)
        self.isam.update(f, v)
        self._in_isam = set(v.keys())
        self._isam_since = i
        self.stats["isam_rebases"] += 1

    def _hold_at_estimate(self, lm: _Lm, f: gtsam.NonlinearFactorGraph, v: gtsam.Values) -> int:
        """A new iSAM2 variable R(n) for ``lm`` at its estimate, held by a prior with its covariance
        from its sightings (floored at ``map_sigma_floor_m``), added to ``f`` and ``v``."""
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

    def _load_map(self, pg: PoseGraph) -> None:
        floor = self.cfg.map_sigma_floor_m
        for a, (lid, xyz, cov, pr) in enumerate(zip(self.map.ids, self.map.xyz, self.map.cov, self.map.probs)):
            j = int(lid)
            c = cov + np.eye(3) * floor ** 2
            pg.values.insert(L(j), np.asarray(xyz, dtype=np.float64))
            f = gtsam.PriorFactorPoint3(L(j), np.asarray(xyz, dtype=np.float64), noise.from_covariance(c))
            pg.add(f, self.tag + ":map", landmark=j)
            self._new_v.insert(L(j), np.asarray(xyz, dtype=np.float64))
            self._new_f.add(f)
            lp = np.log(np.clip(pr, 1e-3, 1.0)) * 5 if np.sum(pr) > 0 else np.zeros(len(CLASSES))
            self.lms[j] = _Lm(j, np.asarray(xyz, dtype=np.float64), np.linalg.inv(c[:2, :2]), lp, confirmed=True,
                              from_map=True)
            size = self.map.size_of(a)
            if size:  # the mapping run's verdict, as one sighting's worth (this run's own sightings add to it)
                self.lms[j].sizes[size] += 1
        self._synced = pg.graph.size()
        self._map_loaded = True

    # -- association -------------------------------------------------------------------------------
    def _process(self, pg: PoseGraph, k: int, obs: list[_Obs]) -> None:
        T = self._pose(pg, k)
        if k + 1 < len(pg):
            rel = self._motion_after(pg, k)
            span = pg.times[k + 1] - pg.times[k]
        elif k > 0:
            rel = pg.pose(k - 1).between(pg.pose(k))
            span = pg.times[k] - pg.times[k - 1]
        else:
            rel, span = gtsam.Pose3(), 1.0
        xi = gtsam.Pose3.Logmap(rel)
        z, Rz = [], []
        keep = []
        along = self._within_step(pg, k, rel, [o.t for o in obs]) if k + 1 < len(pg) else [None] * len(obs)
        for o, D in zip(obs, along):
            dt = o.t - pg.times[k]
            if min(abs(dt), abs(pg.times[min(k + 1, len(pg) - 1)] - o.t)) > self.cfg.max_keyframe_dt_s:
                self.rejections.add("far_from_keyframe", o.origin)
                continue
            if D is None:
                D = gtsam.Pose3.Expmap(xi * (dt / span)) if span > 0 else gtsam.Pose3()
            Rd = D.rotation().matrix()
            o.p = D.transformFrom(o.p)
            if o.p_big is not None:
                o.p_big = D.transformFrom(o.p_big)
            o.cov = Rd @ o.cov @ Rd.T
            if o.n:
                o.R_s, o.s0 = Rd @ o.R_s, D.transformFrom(o.s0)
            keep.append(o)
            z.append(o.p[:2])
            Rz.append(o.cov[:2, :2])
        if not keep:
            return
        self.stats["detections"] += len(keep)
        if self.cfg.association.method == "given":
            for o in keep:
                self._given(pg, k, T, o)
            return
        z = np.array(z)
        Rz = np.array(Rz)
        assign = self._associate(T, z, Rz, keep, k)
        self._add_sightings(pg, k, T, [(self.lms[j], o) for o, j in zip(keep, assign) if j >= 0])
        for o, j in zip(keep, assign):
            if j >= 0:
                continue
            if self.map is not None:
                self.rejections.add("no_map_match", o.origin)
            else:
                self._tentative(pg, k, T, o)
        self._expire(k)

    def _within_step(self, pg: PoseGraph, k: int, step: gtsam.Pose3,
                     ts: list[float]) -> list[Optional[gtsam.Pose3]]:
        """body(t_k)_T_body(t) for each t of ``ts`` inside the step k -> k+1: the odometry's own motion
        up to t, its distance and turn rescaled to match ``step`` (None: no odometry, or t not after t_k).

        Why not ``step`` at the time fraction: at 6-8 m/s^2 of braking or acceleration the car is not
        halfway along a 0.1 s step at its midpoint but dt^2 a / 8 = 7.5-10 mm off, and entering a turn
        its heading is not half-turned either; both repeat at every braking point of every lap. Slip
        scales the odometry's distance and the track width its turn, not their shape within one step.
        """
        hint = self.motion_hint
        none: list[Optional[gtsam.Pose3]] = [None] * len(ts)
        if hint is None:
            return none
        t0, t1 = pg.times[k], pg.times[k + 1]
        inside = sorted(set(t for t in ts if t > t0))
        got = hint(t0, inside + [t1])  # one pass over the odometry for the whole sweep
        full = got[-1]
        if full is None:
            return none
        d_full = float(np.linalg.norm(full.translation()))
        a_full = float(np.linalg.norm(gtsam.Rot3.Logmap(full.rotation())))
        if d_full < 1e-3:
            return none
        s_t = float(np.linalg.norm(step.translation())) / d_full
        s_r = float(np.linalg.norm(gtsam.Rot3.Logmap(step.rotation()))) / a_full if a_full > 1e-6 else 1.0
        at = {t: None if part is None else gtsam.Pose3(gtsam.Rot3.Expmap(gtsam.Rot3.Logmap(part.rotation()) * s_r),
                                                       part.translation() * s_t)
              for t, part in zip(inside, got[:-1])}
        return [at.get(t) for t in ts]

    def _keep_odometry(self, f: gtsam.NonlinearFactor, keys: list[int]) -> None:
        """Remember an odometry factor between consecutive keyframes (and, at most, vector states such
        as the wheel calibration: what it can be evaluated at without poses)."""
        poses = sorted(gtsam.Symbol(k).index() for k in keys if chr(gtsam.Symbol(k).chr()) == "x")
        others = [k for k in keys if chr(gtsam.Symbol(k).chr()) != "x"]
        if len(poses) == 2 and poses[1] == poses[0] + 1 and all(chr(gtsam.Symbol(k).chr()) in "sw" for k in others):
            self._odo_f[poses[1]] = f

    def _predict_step(self, pg: PoseGraph, i: int) -> None:
        """The step X(i-1) -> X(i) that keyframe i's odometry factor predicts at the latest estimate of
        its calibration, for placing the detections made in between.

        Why: a detection made between two keyframes is carried to the first by the motion in between
        (up to a metre at racing speed). Every other estimate of that motion is worse: the raw
        odometry step is off by the slip (6 % at 6 m/s^2), and the previous estimated step, rescaled,
        carries the noise of two pose estimates (noise-free FSDS_Training, VLP-16: 13 mm sd at half a
        sweep, 25 mm at a whole one, against 4-6 mm of the detector itself). The factor's own
        prediction is the odometry with its calibrated speed scale, slip and yaw-rate scale. A
        between-type error at identity poses is Logmap(Z^-1), so Z = Expmap(-error): no solve.
        """
        f = self._odo_f.pop(i, None)
        if f is None:
            return
        v = gtsam.Values()
        v.insert(X(i - 1), gtsam.Pose3())
        v.insert(X(i), gtsam.Pose3())
        for key in f.keys():
            if key in (X(i - 1), X(i)):
                continue
            sym = gtsam.Symbol(key)
            # a new calibration segment starts where the last one's estimate is (a random walk between them)
            c = self._cal.get(key, self._cal.get(gtsam.Symbol(chr(sym.chr()), max(sym.index(), 1) - 1).key()))
            if c is None:
                if not pg.values.exists(key):
                    return
                c = np.asarray(pg.values.atVector(key), dtype=np.float64)
            v.insert(key, c)
        e = np.asarray(f.unwhitenedError(v), dtype=np.float64)
        if e.shape != (6,) or not np.all(np.isfinite(e)):
            return
        self._step[i - 1] = gtsam.Pose3.Expmap(-e)
        self._cal_keys = [k for k in f.keys() if k not in (X(i - 1), X(i))]
        self.stats["predicted_steps"] += 1

    def _motion_after(self, pg: PoseGraph, k: int) -> gtsam.Pose3:
        """Body motion from keyframe k to k+1 for placing detections made in between: the odometry
        factor's prediction (:meth:`_predict_step`) where there is one, else the blend below.

        The odometry's own step is wrong by its slip (6 % at 6 m/s^2 in the simulator: 5 cm over a
        sweep); the previous step of the estimate is right but one step old. Their blend: the
        estimated step, scaled by how much longer the odometry says this step is than the last one
        (slip is nearly the same in consecutive steps, so it cancels), with the odometry's rotation.
        """
        step = self._step.get(k)
        if step is not None:
            return step
        odo = self._odom_rel.get(k + 1)
        if odo is None:
            return pg.pose(k).between(pg.pose(k + 1))
        prev_odo = self._odom_rel.get(k)
        a, b = self._est_hist.get(k - 1), self._est_hist.get(k)
        if prev_odo is None or a is None or b is None:
            return odo
        est_prev = a.between(b)
        n_prev = float(np.linalg.norm(prev_odo.translation()))
        if n_prev < 1e-3:
            return odo
        scale = float(np.linalg.norm(odo.translation())) / n_prev
        return gtsam.Pose3(odo.rotation(), est_prev.translation() * scale)

    def _associate(self, T: gtsam.Pose3, z: np.ndarray, Rz: np.ndarray, obs: list[_Obs],
                   k_pose: Optional[int] = None) -> np.ndarray:
        ac = self.cfg.association
        lms, xyz = self._landmark_array()
        out = np.full(len(obs), -1, dtype=int)
        if not lms:
            return out
        Tm = T.matrix()
        Rw, tw = Tm[:3, :3], Tm[:3, 3]
        h3 = (xyz - tw) @ Rw
        near = np.flatnonzero(np.hypot(h3[:, 0], h3[:, 1]) < self.cfg.detection.max_range + ac.refresh_margin_m)
        if not len(near):
            return out
        lms = [lms[n] for n in near]
        if ac.refresh_candidates:
            # the cached positions are refreshed every 50 keyframes; after a loop closure the map
            # moves by metres in between, so candidates are read from iSAM2 now
            for lm in lms:
                if lm.isam_key in self._in_isam:
                    lm.xyz = self.isam.calculateEstimatePoint3(lm.isam_key)
            self._lm_arr = None
            xyz = np.array([lm.xyz for lm in lms])
            h3 = (xyz - tw) @ Rw
            keep = np.flatnonzero(np.hypot(h3[:, 0], h3[:, 1]) < self.cfg.detection.max_range + 3.0)
            if not len(keep):
                return out
            lms = [lms[n] for n in keep]
            h = h3[keep, :2]
        else:
            h = h3[near, :2]
        c, s = np.cos(_yaw(Rw)), np.sin(_yaw(Rw))
        R2 = np.array([[c, -s], [s, c]])
        pose_cov = np.diag([ac.pose_sigma_xy_m ** 2, ac.pose_sigma_xy_m ** 2, ac.pose_sigma_yaw_rad ** 2])
        if ac.use_marginals and k_pose is not None and X(k_pose) in self._in_isam:
            C = self.isam.marginalCovariance(X(k_pose))  # [rot, trans] in the body frame
            idx = [3, 4, 2]
            pose_cov = pose_cov + C[np.ix_(idx, idx)]
            P = np.array([R2.T @ (self.isam.marginalCovariance(lm.isam_key)[:2, :2] if lm.isam_key in self._in_isam else lm.cov2)
                          @ R2 for lm in lms])
        else:
            P = _rotated_to_body(_inv2_all(np.array([lm.info for lm in lms]) + np.eye(2) * 1e-9), c, s)
        allowed = np.ones((len(obs), len(lms)), bool)
        have = [a for a, o in enumerate(obs) if o.probs is not None] if ac.use_colour else []
        seen = np.array([lm.n > 0 for lm in lms])
        if have and seen.any():
            # colour as a constraint: a pairing whose class distributions agree too little is not allowed
            # (landmarks never sighted, e.g. loaded without colour, constrain nothing)
            Lp = np.array([lm.probs if lm.n else np.zeros(len(CLASSES)) for lm in lms])
            agree = np.array([obs[a].probs for a in have]) @ Lp.T
            allowed[have] = ~((agree < ac.min_colour_agreement) & seen[None, :])
        pb = AssociationProblem(z, Rz, h, P, pose_cov, allowed, ac.gate_probability)
        n_cand = pb.candidates()
        assign, ran_jcbb = associate(pb, ac.method, ac.jcbb_max_nodes)
        self.stats["jcbb_runs"] += int(ran_jcbb)
        self.stats["ambiguous_detections"] += int((n_cand > 1).sum())
        # loop closure: the unique start cones are re-found with a wider, Euclidean gate
        lab = ac.loop_closure_label
        if lab is not None:
            ci = CLASSES.index(lab)
            used = set(int(a) for a in assign if a >= 0)
            for a, o in enumerate(obs):
                if assign[a] >= 0 or o.probs is None or o.probs[ci] < self.cfg.colour.min_confidence:
                    continue
                d = np.linalg.norm(h - z[a], axis=1)
                for b in np.argsort(d):
                    if d[b] > ac.loop_closure_gate_m:
                        break
                    if b not in used and lms[b].probs[ci] >= self.cfg.colour.min_confidence:
                        assign[a] = b
                        used.add(int(b))
                        self.stats["loop_closures"] += 1
                        break
        return np.array([lms[a].j if a >= 0 else -1 for a in assign], dtype=int)

    def _landmark_array(self) -> tuple[list[_Lm], np.ndarray]:
        """The confirmed landmarks and their positions (m, 3): a list and an array rebuilt only when a
        landmark is added or they move (every detection of every keyframe looks at all of them)."""
        if self._lm_arr is None or len(self._lm_arr[0]) != len(self.lms):
            lms = [lm for lm in self.lms.values() if lm.confirmed]
            self._lm_arr = (lms, np.array([lm.xyz for lm in lms], dtype=np.float64).reshape(-1, 3))
        return self._lm_arr

    def _world_xy(self, T: gtsam.Pose3, p: np.ndarray) -> np.ndarray:
        return np.asarray(T.transformFrom(p), dtype=np.float64)

    def _info_world(self, T: gtsam.Pose3, cov: np.ndarray) -> np.ndarray:
        """The detection's planar information in the world frame: (R C R^T)^-1 = R C^-1 R^T with R the
        pose's yaw (on floats: two numpy products and an inverse cost more than the arithmetic)."""
        c, s = math.cos(T.rotation().yaw()), math.sin(T.rotation().yaw())
        a, b, d = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
        det = a * d - b * b
        ia, ib, id_ = d / det, -b / det, a / det  # C^-1 (symmetric)
        xx = c * c * ia - 2 * c * s * ib + s * s * id_
        xy = c * s * (ia - id_) + (c * c - s * s) * ib
        yy = s * s * ia + 2 * c * s * ib + c * c * id_
        return np.array([[xx, xy], [xy, yy]])

    def _factor(self, k: int, j: int, p: np.ndarray, cov: np.ndarray,
                at: Optional[np.ndarray] = None) -> gtsam.NonlinearFactor:
        """Bearing-range factor of body-frame point ``p`` with Cartesian covariance ``cov``, carried into
        bearing/range space by the Jacobian at ``at`` (the predicted point; None: ``p`` itself).

        Why at the prediction: mapped at the measured point, a bearing's sigma is the tangential sigma
        over the *measured* range, so each detection's own range error sets the weight of its bearing
        (one that came back 2 % long weighs 4 % more). Weights correlated with the noise bias the
        estimate at second order in the noise: with the RPLidar's 2 % per return the FSDS map came out
        expanded by 2.2e-4 with exact, noise-only detections (noise x0.5: 0.85e-4), and by less than
        0.1e-4 with the Jacobian at the prediction (the same rule as ``centroid_covariance``'s range).
        """
        return self._factors([k], [j], np.asarray(p, dtype=np.float64).reshape(1, 3), np.asarray(cov).reshape(1, 3, 3),
                             [at])[0]

    def _factors(self, ks: Sequence[int], js: Sequence[int], P: np.ndarray, covs: np.ndarray,
                 ats: Sequence[Optional[np.ndarray]]) -> list[gtsam.NonlinearFactor]:
        """:meth:`_factor` of many sightings (X(ks[a]) sees L(js[a]) at P[a]): the Jacobians and
        bearing/range covariances of all of them in one set of numpy calls (a keyframe's sightings
        cost ~45 us each in Python floats), then GTSAM's noise model and factor for each."""
        n = len(ks)
        units = [gtsam.Unit3(p) for p in P]
        Bt = np.array([u.basis() for u in units]).transpose(0, 2, 1)  # (n, 2, 3): the Unit3 tangent basis
        Q = np.array([p if q is None else q for p, q in zip(P, ats)], dtype=np.float64).reshape(n, 3)
        rq = np.sqrt((Q * Q).sum(axis=1))
        bad = ~np.isfinite(rq) | (rq < 1e-3)
        if bad.any():
            Q[bad] = P[bad]
            rq[bad] = np.sqrt((P[bad] ** 2).sum(axis=1))
        N = Q / rq[:, None]
        # J = [B^T (I - n n^T) / rq; n^T]: bearing (Unit3 tangent) and range rows at the prediction
        d = np.einsum("nij,nj->ni", Bt, N)
        J = np.concatenate([(Bt - d[:, :, None] * N[:, None, :]) / rq[:, None, None], N[:, None, :]], axis=1)
        S = J @ covs @ J.transpose(0, 2, 1)
        S = 0.5 * (S + S.transpose(0, 2, 1))
        fb = self.cfg.bearing_sigma_floor_rad ** 2
        S[:, 0, 0] += fb
        S[:, 1, 1] += fb
        S[:, 2, 2] += self.cfg.range_sigma_floor_m ** 2
        r = np.sqrt((P * P).sum(axis=1)).tolist()
        # S is positive definite by construction (a covariance carried by J plus diagonal floors): GTSAM's
        # own Cholesky, without from_covariance's eigenvalue check
        return [gtsam.BearingRangeFactor3D(X(k), L(j), u, rr, noise.robust(gtsam.noiseModel.Gaussian.Covariance(Sa),
                                                                         self.cfg.robust, self.cfg.robust_k))
                for k, j, u, rr, Sa in zip(ks, js, units, r, S)]

    def _record(self, pg: PoseGraph, k: int, j: int, f: gtsam.NonlinearFactor, p: np.ndarray, truth: Optional[int],
                isam_key: Optional[int] = None) -> None:
        """A sighting's factor into the graph, and into iSAM2 on the landmark's variable there."""
        pg.add(f, self.tag, t=pg.times[k], landmark=j, keyframe=k)
        if self._isam_has(X(k)):
            self._new_f.add(f if isam_key is None or isam_key == L(j) else f.rekey([X(k), isam_key]))
        else:  # a sighting from before the frontend's iSAM2 restarted (_rebase): the graph has it
            self.stats["isam_sighting_before_rebase"] += 1
        self.associations.append((k, j, p[:2].copy(), truth))
        self.stats["factors"] += 1

    def _observe(self, lm: _Lm, k: int, T: gtsam.Pose3, o: _Obs) -> None:
        lm.n += 1
        lm.last_k = k
        lm.info = lm.info + self._info_world(T, o.cov)
        if o.probs is not None:
            lm.logp = lm.logp + (o.logp if o.logp is not None else _log_probs([o.probs])[0])
        if o.truth is not None:
            lm.truth[o.truth] += 1
        if o.size is not None:
            lm.sizes[o.size] += 1

    def _is_big(self, lm: _Lm) -> bool:
        """Whether a landmark is the big cone: by the size its sightings' returns showed where they
        decided it (most of them), else by its colour (big_orange from the camera or the 3D profile)."""
        if self.cfg.big_cone is None:
            return False
        if lm.sizes["big"] != lm.sizes["small"]:
            return lm.sizes["big"] > lm.sizes["small"]
        return bool(lm.n or lm.from_map) and float(lm.probs[CLASSES.index("big_orange")]) >= 0.5

    def _placed(self, lm: _Lm, o: _Obs) -> np.ndarray:
        """The detection's point as the landmark's kind of cone."""
        return o.p_big if o.p_big is not None and self._is_big(lm) else o.p

    @staticmethod
    def _in_sensor(o: _Obs, p_body: np.ndarray) -> np.ndarray:
        """A point of the detection's body frame in its sensor's frame."""
        return o.R_s.T @ (np.asarray(p_body, dtype=np.float64) - o.s0)

    def _predicted(self, o: _Obs, T: gtsam.Pose3, xyz: np.ndarray) -> Optional[np.ndarray]:
        """Where the landmark estimate puts a LiDAR detection in its sensor's frame (None: not a LiDAR one)."""
        return self._predicted_all([o], T, np.asarray(xyz, dtype=np.float64).reshape(1, 3))[0]

    def _predicted_all(self, obs: Sequence[_Obs], T: gtsam.Pose3, xyz: np.ndarray) -> list[Optional[np.ndarray]]:
        """:meth:`_predicted` of many detections seen from pose T, their landmarks at ``xyz`` (n, 3)."""
        out: list[Optional[np.ndarray]] = [None] * len(obs)
        lid = [a for a, o in enumerate(obs) if o.n]
        if not lid:
            return out
        Tm = T.matrix()
        body = (xyz[lid] - Tm[:3, 3]) @ Tm[:3, :3]  # T^-1 xyz
        Rs = np.array([obs[a].R_s for a in lid])
        sens = np.einsum("nji,nj->ni", Rs, body - np.array([obs[a].s0 for a in lid]))  # R_s^T (body - s0)
        ok = np.isfinite(sens).all(axis=1) & (sens[:, 0] ** 2 + sens[:, 1] ** 2 > 1e-6)
        for a, row, good in zip(lid, sens, ok.tolist()):
            if good:
                out[a] = row
        return out

    @staticmethod
    def _predicted_body(o: _Obs, s: Optional[np.ndarray]) -> Optional[np.ndarray]:
        """The predicted sensor-frame point ``s`` back in the detection's body frame (None stays None)."""
        return None if s is None else o.R_s @ s + o.s0

    def _factor_cov(self, o: _Obs, s: Optional[np.ndarray]) -> np.ndarray:
        """The detection's covariance at the predicted range ``s``, not the measured one (see
        ``centroid_covariance``: weights from measured ranges bias the map short)."""
        return self._factor_covs([o], [s])[0]

    def _factor_covs(self, obs: Sequence[_Obs], S: Sequence[Optional[np.ndarray]]) -> np.ndarray:
        """:meth:`_factor_cov` of many detections (n, 3, 3), the LiDAR ones' in one set of numpy calls."""
        out = np.array([o.cov for o in obs], dtype=np.float64).reshape(len(obs), 3, 3)
        lid = [a for a, s in enumerate(S) if s is not None]
        if lid:
            Rs = np.array([obs[a].R_s for a in lid])
            C = centroid_covariances(np.array([S[a][:2] for a in lid]), np.array([obs[a].n for a in lid]),
                                     self.cfg.detection)
            out[lid] = Rs @ C @ Rs.transpose(0, 2, 1)
        return out

    def _beyond_range(self, s: Optional[np.ndarray]) -> bool:
        """The max-range gate on the predicted range: detection kept returns to max_range plus the
        noise so this gate, free of the measurement's own noise, decides (no short-range bias)."""
        return s is not None and float(np.hypot(s[0], s[1])) > self.cfg.detection.max_range

    def _add_sighting(self, pg: PoseGraph, k: int, T: gtsam.Pose3, lm: _Lm, o: _Obs) -> None:
        self._add_sightings(pg, k, T, [(lm, o)])

    def _add_sightings(self, pg: PoseGraph, k: int, T: gtsam.Pose3, pairs: Sequence[tuple[_Lm, _Obs]]) -> None:
        """Keyframe k's detections matched to confirmed landmarks (``pairs``): each gated on its predicted
        range, counted into its landmark, and made a factor; predictions, covariances and Jacobians of
        all of them together (one sighting at a time they were 0.2 ms of small numpy calls each)."""
        if not pairs:
            return
        S = self._predicted_all([o for _, o in pairs], T, np.array([lm.xyz for lm, _ in pairs], dtype=np.float64))
        keep = []
        for (lm, o), s in zip(pairs, S):
            if self._beyond_range(s):
                self.rejections.add("beyond_max_range_predicted", o.origin)
                continue
            key = self._revisit_key(lm, k)
            self._observe(lm, k, T, o)
            keep.append((lm, o, s, key))
        self._emit_sightings(pg, [(k, lm, o, s, key) for lm, o, s, key in keep])
        self.stats["matched"] += len(keep)

    def _emit_sightings(self, pg: PoseGraph, items: Sequence[tuple[int, _Lm, _Obs, Optional[np.ndarray], int]]) -> None:
        """Factors of sightings (keyframe, landmark, detection, its predicted sensor-frame point, the
        landmark's iSAM2 variable), weighed and linearised together, into the graph and iSAM2."""
        if not items:
            return
        obs, S = [o for _, _, o, _, _ in items], [s for _, _, _, s, _ in items]
        P = np.array([self._placed(lm, o) for _, lm, o, _, _ in items], dtype=np.float64).reshape(len(items), 3)
        fs = self._factors([k for k, _, _, _, _ in items], [lm.j for _, lm, _, _, _ in items], P,
                           self._factor_covs(obs, S), [self._predicted_body(o, s) for o, s in zip(obs, S)])
        for (k, lm, o, _, key), f, p in zip(items, fs, P):
            self._record(pg, k, lm.j, f, p, o.truth, key)

    def _revisit_key(self, lm: _Lm, k: int) -> int:
        """The iSAM2 variable a sighting of ``lm`` at keyframe k goes to: the landmark's current one, or,
        when it comes back into view after ``isam_revisit_gap_keyframes``, a new one held by a prior at
        the landmark's estimate (its covariance from its sightings, floored at ``map_sigma_floor_m``).

        Why: this iSAM2 only says where the car is for association. Tied to the variable it had a lap
        ago, each sighting re-eliminates every clique from that landmark's to the root: on ten
        small_track laps the update grew from 1.2 ms in the first lap to 10 ms from the fifth. With a
        new variable per visit the frontend localizes against the map it already built (what the
        KTH car was to do after its first lap) and each update stays at first-lap cost. The PoseGraph,
        and so the batch solution and the cone map, keep one variable per landmark with every sighting.
        """
        key = lm.isam_key
        gap = self.cfg.isam_revisit_gap_keyframes
        if not gap or lm.last_k < 0 or k - lm.last_k <= gap or key not in self._in_isam:
            return key
        new = self._hold_at_estimate(lm, self._new_f, self._new_v)
        self.stats["isam_revisits"] += 1
        return new

    def _tentative(self, pg: PoseGraph, k: int, T: gtsam.Pose3, o: _Obs) -> None:
        ac = self.cfg.association
        w = self._world_xy(T, o.p)
        d = self._landmark_array()[1][:, :2] - w[:2]
        if len(d) and float(np.min(d[:, 0] ** 2 + d[:, 1] ** 2)) < ac.new_landmark_min_separation_m ** 2:
            self.rejections.add("outside_gate_near_landmark", o.origin)
            return
        best, best_d = None, np.inf
        gate = 9.21  # chi2(2 dof, 0.99): tentatives are matched on their own spread
        for lm in self.tentative.values():
            d = w[:2] - lm.xyz[:2]
            S = lm.cov2 + np.linalg.inv(self._info_world(T, o.cov)) + np.eye(2) * ac.pose_sigma_xy_m ** 2
            m = float(d @ np.linalg.solve(S, d))
            if m < gate and m < best_d and (o.probs is None or lm.n == 0 or not ac.use_colour
                                            or float(o.probs @ lm.probs) >= ac.min_colour_agreement):
                best, best_d = lm, m
        if best is None:
            if o.n and self._beyond_range(self._in_sensor(o, o.p)):
                self.rejections.add("beyond_max_range", o.origin)  # a new cone starts inside the range
                return
            best = _Lm(self._next_j, w.copy(), np.zeros((2, 2)), np.zeros(len(CLASSES)))
            self._next_j += 1
            self.tentative[best.j] = best
            self.stats["tentative_started"] += 1
        self._observe(best, k, T, o)
        best.pending.append((k, w, o, T))
        best.xyz = np.mean([q[1] for q in best.pending], axis=0)
        if len(best.pending) >= ac.confirm_after:
            self._confirm(pg, best)

    def _confirm(self, pg: PoseGraph, lm: _Lm) -> None:
        del self.tentative[lm.j]
        if self._is_big(lm):  # its tentative position is the mean of small-cone placements
            lm.xyz = np.mean([self._world_xy(T, self._placed(lm, o)) for _, _, o, T in lm.pending], axis=0)
        keep = []
        for k, _, o, T in lm.pending:
            s = self._predicted(o, T, lm.xyz)
            if self._beyond_range(s):
                self.rejections.add("beyond_max_range_predicted", o.origin)
            else:
                keep.append((k, o, s))
        lm.pending = []
        if not keep:  # every sighting beyond the range once placed: no factor would hold the variable
            self.stats["tentative_dropped"] += 1
            return
        lm.confirmed = True
        self.lms[lm.j] = lm
        if self._is_big(lm):
            self.stats["big_cones"] += 1
        pg.values.insert(L(lm.j), lm.xyz)
        if any(self._isam_has(X(k)) for k, _, _ in keep):
            self._new_v.insert(L(lm.j), lm.xyz)
        else:  # all its sightings are from before the iSAM2 restarted: held at its estimate there
            self._hold_at_estimate(lm, self._new_f, self._new_v)
        self._emit_sightings(pg, [(k, lm, o, s, lm.isam_key) for k, o, s in keep])
        self.stats["confirmed"] += 1

    def _given(self, pg: PoseGraph, k: int, T: gtsam.Pose3, o: _Obs) -> None:
        j = self._truth_to_j.get(o.truth)
        if j is None:
            j = self._next_j
            self._next_j += 1
            self._truth_to_j[o.truth] = j
            self.tentative[j] = _Lm(j, np.zeros(3), np.zeros((2, 2)), np.zeros(len(CLASSES)))
        lm = self.lms.get(j) or self.tentative[j]
        if lm.confirmed:
            self._add_sighting(pg, k, T, lm, o)
            return
        w = self._world_xy(T, o.p)
        self._observe(lm, k, T, o)
        lm.pending.append((k, w, o, T))
        lm.xyz = np.mean([q[1] for q in lm.pending], axis=0)
        if len(lm.pending) >= self.cfg.association.confirm_after:
            self._confirm(pg, lm)

    def _expire(self, k: int) -> None:
        if self.cfg.association.method == "given":
            return
        old = [j for j, lm in self.tentative.items() if lm.last_k < k - self.cfg.association.tentative_timeout_keyframes]
        for j in old:
            self.rejections.counts["unconfirmed_sighting"] += len(self.tentative[j].pending)
            self.stats["tentative_dropped"] += 1
            del self.tentative[j]

    # -- results -----------------------------------------------------------------------------------
    def after_optimise(self, pg: PoseGraph, values: gtsam.Values, covariances) -> bool:
        self._values = values
        self._map_cov = {}
        try:
            marg = gtsam.Marginals(pg.graph, values)
            for j in self.lms:
                if values.exists(L(j)):
                    self._map_cov[j] = marg.marginalCovariance(L(j))
        except RuntimeError:
            self.stats["marginals_failed"] += 1
        if self.cfg.map_out and self.cfg.mode == "slam":
            self.write_map(self.cfg.map_out)
        return False

    def cone_map(self, values: Optional[gtsam.Values] = None) -> ConeMap:
        """The landmarks as a ConeMap: positions from ``values`` (the optimised graph) when given."""
        values = values if values is not None else self._values
        ids, xyz, cov, probs, nobs, sizes = [], [], [], [], [], []
        for j, lm in sorted(self.lms.items()):
            p = values.atPoint3(L(j)) if values is not None and values.exists(L(j)) else lm.xyz
            c = self._map_cov.get(j)
            if c is None:
                c = np.eye(3) * self.cfg.detection.z_sigma_m ** 2
                c[:2, :2] = lm.cov2
            ids.append(j)
            xyz.append(np.asarray(p, dtype=np.float64))
            cov.append(c)
            probs.append(lm.probs if lm.n else np.zeros(len(CLASSES)))
            nobs.append(lm.n)
            sizes.append("" if self.cfg.big_cone is None or lm.sizes["big"] == lm.sizes["small"]
                         else ("big" if self._is_big(lm) else "small"))
        datum = self.context.datum
        if datum is None and self.cfg.datum is not None:
            from ..geo import Datum

            datum = Datum(*self.cfg.datum)
        return ConeMap(np.array(ids, dtype=int), np.array(xyz).reshape(-1, 3), np.array(cov).reshape(-1, 3, 3),
                       np.array(probs).reshape(-1, len(CLASSES)), np.array(nobs, dtype=int), datum,
                       sizes=np.array(sizes, dtype=object))

    def write_map(self, path: str) -> list[str]:
        from pathlib import Path

        cm = self.cone_map()
        p = Path(path)
        out = [str(cm.write_csv(p.with_suffix(".csv")))]
        if cm.datum is not None:
            out.append(str(cm.write_geojson(p.with_suffix(".geojson"))))
        else:
            self.stats["geojson_skipped_no_datum"] += 1
        return out

    def wrong_associations(self) -> Optional[dict[str, int]]:
        """With true ids on the observations: sightings not of their landmark's majority id, and true
        landmarks split over several map landmarks."""
        lms = [lm for lm in self.lms.values() if lm.truth]
        if not lms:
            return None
        wrong = sum(sum(lm.truth.values()) - max(lm.truth.values()) for lm in lms)
        owners = Counter(lm.truth.most_common(1)[0][0] for lm in lms)
        return {"wrong_sightings": int(wrong), "sightings": int(sum(sum(lm.truth.values()) for lm in lms)),
                "split_landmarks": int(sum(n - 1 for n in owners.values())), "true_landmarks": len(owners)}

    def summary(self) -> dict[str, Any]:
        out = super().summary()
        lat = np.array(self.update_ms) if self.update_ms else np.zeros(1)
        det = np.array(self.det_ms) if self.det_ms else np.zeros(1)
        out.update({
            "mode": self.cfg.mode, "method": self.cfg.association.method,
            "landmarks": len(self.lms), "tentative": len(self.tentative),
            "association": {k: int(v) for k, v in sorted(self.stats.items())},
            "wrong_associations": self.wrong_associations(),
            "latency_ms": {"update_p50": float(np.percentile(lat, 50)), "update_p99": float(np.percentile(lat, 99)),
                           "detect_p50": float(np.percentile(det, 50)), "detect_p99": float(np.percentile(det, 99)),
                           "updates": len(self.update_ms)},
            "cone_map": self.cone_map().to_records(),
        })
        return out
