"""Landmark frontend: cones (or trees) as variables L(j) seen from keyframe poses X(i).

What it does per keyframe, and which room of ``graphloc.landmarks`` does it:

1. Detections (from LiDAR scans via ``detection``, or LandmarkObservation messages from an upstream
   detector) become body-frame points at their own time (``observation``).
   With camera frames in the log (``colour.camera``), each detection is also projected into the
   nearest frame, cut and classified by the camera CNN, its colour fused with the intensity
   classifier's when its keyframe comes (``camera_colour``; what could not be cut is counted).
2. They wait until the keyframe after their own time exists, then are moved into the frame of the
   keyframe before it, by where inside that step each was made (``placement``: the step the new
   keyframe's odometry factor predicts, followed inside the step as the raw odometry moved, from the
   ``motion_many`` hint).
3. Association needs the current estimate, not the dead-reckoned guess (after a lap the odometry is
   metres off), so the frontend keeps its own iSAM2 over every factor in the PoseGraph plus its own
   (``local_estimate``; one incremental update per keyframe). Detections are associated (ICNN, JCBB
   or the hybrid, ``matcher`` and ``association``) against confirmed landmarks, read through a
   read-only view of that estimate, with colour as a constraint.
4. An unmatched detection starts or extends a tentative landmark; after ``confirm_after`` sightings
   it becomes a variable with all its sightings as factors (``lifecycle``). A cone is placed as a
   small or a big one by what its landmark's sightings showed.
5. Localize mode loads a saved cone map as landmarks with priors of their covariance and never adds
   one: what does not match the map is counted, not mapped.

Factors are ``gtsam.BearingRangeFactor3D`` with the detection covariance carried into bearing/range
space at the predicted point, under a robust kernel (``sightings``).
"""

from __future__ import annotations

import bisect
import time
from collections import Counter
from pathlib import Path
from typing import Any, ClassVar, Optional, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L

from ..config.landmarks import LandmarkConfig
from ..geo import Datum
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..io.cone_map_files import read_cone_map, write_cone_map_csv, write_cone_map_geojson
from ..landmarks import CLASSES
from ..landmarks.cone_map import ConeMap
from ..landmarks.lifecycle import Landmark, LandmarkBook
from ..landmarks.local_estimate import LocalEstimate
from ..landmarks.matcher import KeyframeMatcher
from ..landmarks.observation import Obs, ObservationIntake
from ..landmarks.placement import StepPlacement
from ..landmarks.sightings import SightingModel
from ..types import CameraFrame, LandmarkObservation, LidarScan, Stamped
from .base import Export, Frontend, FrontendContext

__all__ = ["LandmarkFrontend"]


class LandmarkFrontend(Frontend):
    kind = "lidar"
    tag = "landmarks"
    is_absolute = False
    consumes: ClassVar[tuple[str, ...]] = ("motion_many",)  # where inside a keyframe step a detection was made

    def __init__(self, cfg: LandmarkConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.kinds = tuple(cfg.inputs) + (("camera",) if cfg.colour.camera is not False and "lidar" in cfg.inputs else ())
        self.camera = None  # CameraColour, made at the first frame (torch and the CNN load then)
        self._camera_failed = False
        self.is_absolute = cfg.mode == "localize"
        self.stats: Counter = Counter()
        self.map: Optional[ConeMap] = read_cone_map(cfg.map_path) if cfg.mode == "localize" else None
        self._map_loaded = False
        first = int(self.map.ids.max()) + 1 if self.map is not None and len(self.map) else 0
        self.sightings = SightingModel(cfg)
        self.intake = ObservationIntake(cfg, self.rejections, self.stats)
        self.placement = StepPlacement(cfg)
        self.book = LandmarkBook(cfg, self.sightings, self.stats, self.rejections, first_id=first)
        self.estimate = LocalEstimate(cfg, self.tag, self.stats)
        self.matcher = KeyframeMatcher(cfg, self.stats)
        self.pending: list[Obs] = []
        self.det_ms: list[float] = []
        self.update_ms: list[float] = []
        self._det_acc = 0.0
        self.associations: list[tuple[int, int, np.ndarray, Optional[int]]] = []  # (keyframe, j, body xy, true id)
        self._values: Optional[gtsam.Values] = None
        self._map_cov: dict[int, np.ndarray] = {}

    @property
    def lms(self) -> dict[int, Landmark]:
        """The confirmed landmarks by id."""
        return self.book.lms

    # -- input -------------------------------------------------------------------------------------
    def push(self, msg: Stamped) -> None:
        if isinstance(msg, LidarScan) and "lidar" in self.kinds:
            t0 = time.perf_counter()
            self.pending.extend(self.intake.from_scan(msg))
            dt = (time.perf_counter() - t0) * 1e3
            self.det_ms.append(dt)
            self._det_acc += dt
            self.accepted += 1
        elif isinstance(msg, CameraFrame) and "camera" in self.kinds:
            cam = self._camera_colour()
            if cam is not None and cam.push(msg):
                self.accepted += 1
        elif isinstance(msg, LandmarkObservation) and "landmark" in self.kinds:
            o = self.intake.from_message(msg)
            if o is not None:
                self.pending.append(o)
                self.accepted += 1

    # -- keyframes ---------------------------------------------------------------------------------
    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        t0 = time.perf_counter()
        est = self.estimate
        self.placement.on_keyframe(pg, i)
        if self.map is not None and not self._map_loaded:
            self._load_map(pg)
        covered = est.sync(pg, self.placement.note_factor)
        est.ensure_pose(pg, i, covered)
        ti = pg.times[i]
        ready = [o for o in self.pending if o.t < ti]
        self.pending = [o for o in self.pending if o.t >= ti]
        if self.camera is not None and ready:
            self.camera.colour(ready, self.hints.motion_many)
            self.camera.forget_before(min(o.t for o in ready))
        groups: dict[int, list[Obs]] = {}
        for o in ready:
            k = bisect.bisect_right(pg.times, o.t) - 1
            if k < 0:
                self.rejections.add("before_first_keyframe", o.origin)
                continue
            groups.setdefault(k, []).append(o)
        if self.cfg.predict_step and i > 0 and self.placement.predict_step(pg, i):
            self.stats["predicted_steps"] += 1
        for k in sorted(groups):
            self._process(pg, k, groups[k])
        est.update()
        self.placement.forget(i)
        if est.holds(X(i)):
            pose = self._latest_pose(i)
            est.est_pose = {i: pose}
            self.placement.estimated(i, pose)
            pg.values.update(X(i), pose)
        if i % 50 == 0:
            self.book.refresh(est.view())
        w = self.cfg.isam_window_keyframes
        if w and est.holds(X(i)) and i - est.since >= w:
            est.rebase(i, self.book)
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
        prev = self.estimate.est_pose.get(i - 1)
        step = self.placement.step.get(i - 1)
        if prev is not None and step is not None and i % self.cfg.estimate_every:
            self.stats["predicted_poses"] += 1
            return prev.compose(step)
        pose = self.estimate.solve_pose(i)
        # cheap now: the update's delta is fresh
        self.placement.calibration = self.estimate.vectors(self.placement.calibration_keys)
        return pose

    def finalize(self, pg: PoseGraph) -> None:
        covered = self.estimate.sync(pg, self.placement.note_factor)
        n = len(pg)
        if n:
            self.estimate.ensure_pose(pg, n - 1, covered)
        rest = self.pending
        self.pending = []
        if self.camera is not None and rest:
            self.camera.colour(rest, self.hints.motion_many)
        groups: dict[int, list[Obs]] = {}
        for o in rest:
            if not n or o.t - pg.times[-1] > self.cfg.max_keyframe_dt_s:
                self.rejections.add("after_last_keyframe", o.origin)
                continue
            groups.setdefault(n - 1, []).append(o)
        for k in sorted(groups):
            self._process(pg, k, groups[k])
        self.estimate.update()
        self.book.drop_tentative()
        self.estimate.write_back(pg, self.book)

    def _camera_colour(self):
        """The camera colouring, built at the first frame: None (counted once) when its weights do not load,
        unless ``colour.camera`` is True, which makes that an error."""
        if self.camera is None and not self._camera_failed:
            from ..landmarks.camera_classifier import DEFAULT_CAMERA_WEIGHTS, CameraConeClassifier
            from ..landmarks.camera_colour import CameraColour

            cc = self.cfg.colour
            try:
                clf = CameraConeClassifier(cc.camera_weights or DEFAULT_CAMERA_WEIGHTS)
            except (FileNotFoundError, RuntimeError) as exc:
                if cc.camera:
                    raise
                self._camera_failed = True
                self.rejections.add("camera_classifier_not_loaded", str(exc))
                return None
            big = self.cfg.big_cone.height if self.cfg.big_cone is not None else None
            self.camera = CameraColour(clf, self.cfg.cone.height, big,
                                       cc.camera_mount.matrix() if cc.camera_mount is not None else None,
                                       cc.camera_max_frame_dt_s, cc.camera_min_window_px, cc.min_confidence)
        return self.camera

    def _load_map(self, pg: PoseGraph) -> None:
        floor = self.cfg.map_sigma_floor_m
        for a, (lid, xyz, cov, pr) in enumerate(zip(self.map.ids, self.map.xyz, self.map.cov, self.map.probs)):
            j = int(lid)
            c = cov + np.eye(3) * floor ** 2
            p = np.asarray(xyz, dtype=np.float64)
            pg.values.insert(L(j), p)
            f = gtsam.PriorFactorPoint3(L(j), p, noise.from_covariance(c))
            pg.add(f, self.tag + ":map", landmark=j)
            self.estimate.insert(L(j), p)
            self.estimate.add(f)
            self.book.add_from_map(j, p, c, pr, self.map.size_of(a))
        self.estimate.mark_synced(pg)
        self._map_loaded = True

    # -- association and the landmarks' lives --------------------------------------------------------
    def _process(self, pg: PoseGraph, k: int, obs: list[Obs]) -> None:
        T = self.estimate.pose(pg, k)
        keep = self.placement.place(pg, k, obs, self.hints.motion_many, self.rejections)
        if not keep:
            return
        self.stats["detections"] += len(keep)
        if self.cfg.association.method == "given":
            for o in keep:
                lm, ready = self.book.sight_given(k, T, o)
                if lm.confirmed:
                    self._add_sightings(pg, k, T, [(lm, o)])
                elif ready:
                    self._confirm(pg, lm)
            return
        z = np.array([o.p[:2] for o in keep])
        Rz = np.array([o.cov[:2, :2] for o in keep])
        assign = self.matcher.associate(self.book, self.estimate.view(), T, z, Rz, keep, k)
        self._add_sightings(pg, k, T, [(self.book.lms[j], o) for o, j in zip(keep, assign) if j >= 0])
        for o, j in zip(keep, assign):
            if j >= 0:
                continue
            if self.map is not None:
                self.rejections.add("no_map_match", o.origin)
                continue
            lm = self.book.sight_unmatched(k, T, o)
            if lm is not None:
                self._confirm(pg, lm)
        self.book.expire(k)

    def _add_sightings(self, pg: PoseGraph, k: int, T: gtsam.Pose3, pairs: Sequence[tuple[Landmark, Obs]]) -> None:
        """Keyframe k's detections matched to confirmed landmarks (``pairs``): each gated on its predicted
        range, counted into its landmark, and made a factor; predictions, covariances and Jacobians of
        all of them together (one sighting at a time they were 0.2 ms of small numpy calls each)."""
        if not pairs:
            return
        S = self.sightings.predicted_all([o for _, o in pairs], T, np.array([lm.xyz for lm, _ in pairs], dtype=np.float64))
        keep = []
        for (lm, o), s in zip(pairs, S):
            if self.sightings.beyond_range(s):
                self.rejections.add("beyond_max_range_predicted", o.origin)
                continue
            key = self.estimate.sighting_key(lm, k)
            self.book.observe(lm, k, T, o)
            keep.append((lm, o, s, key))
        self._emit_sightings(pg, [(k, lm, o, s, key) for lm, o, s, key in keep])
        self.stats["matched"] += len(keep)

    def _confirm(self, pg: PoseGraph, lm: Landmark) -> None:
        """A tentative landmark with enough sightings: a variable in the graph (and the estimate) with
        every sighting the lifecycle kept as a factor."""
        keep = self.book.confirm(lm)
        if not keep:
            return
        pg.values.insert(L(lm.j), lm.xyz)
        if any(self.estimate.takes(X(k)) for k, _, _ in keep):
            self.estimate.insert(L(lm.j), lm.xyz)
        else:  # all its sightings are from before the iSAM2 restarted: held at its estimate there
            self.estimate.hold_at_estimate(lm)
        self._emit_sightings(pg, [(k, lm, o, s, lm.isam_key) for k, o, s in keep])
        self.stats["confirmed"] += 1

    def _emit_sightings(self, pg: PoseGraph, items: Sequence[tuple[int, Landmark, Obs, Optional[np.ndarray], int]]) -> None:
        """Factors of sightings (keyframe, landmark, detection, its predicted sensor-frame point, the
        landmark's variable in the estimate), weighed and linearised together, into the graph and the estimate."""
        if not items:
            return
        sm = self.sightings
        obs, S = [o for _, _, o, _, _ in items], [s for _, _, _, s, _ in items]
        P = np.array([self.book.placed(lm, o) for _, lm, o, _, _ in items], dtype=np.float64).reshape(len(items), 3)
        fs = sm.factors([k for k, _, _, _, _ in items], [lm.j for _, lm, _, _, _ in items], P,
                        sm.factor_covs(obs, S), [sm.predicted_body(o, s) for o, s in zip(obs, S)])
        for (k, lm, o, _, key), f, p in zip(items, fs, P):
            pg.add(f, self.tag, t=pg.times[k], landmark=lm.j, keyframe=k)
            self.estimate.add_sighting(f, k, lm.j, key)
            self.associations.append((k, lm.j, p[:2].copy(), o.truth))
            self.stats["factors"] += 1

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
                         else ("big" if self.book.is_big(lm) else "small"))
        datum = self.context.datum
        if datum is None and self.cfg.datum is not None:
            datum = Datum(*self.cfg.datum)
        return ConeMap(np.array(ids, dtype=int), np.array(xyz).reshape(-1, 3), np.array(cov).reshape(-1, 3, 3),
                       np.array(probs).reshape(-1, len(CLASSES)), np.array(nobs, dtype=int), datum,
                       sizes=np.array(sizes, dtype=object))

    def write_map(self, path: str) -> list[str]:
        """``map_out``: the cone map as CSV, and as GeoJSON beside it when the datum is known."""
        cm = self.cone_map()
        p = Path(path)
        out = [str(write_cone_map_csv(cm, p.with_suffix(".csv")))]
        if cm.datum is not None:
            out.append(str(write_cone_map_geojson(cm, p.with_suffix(".geojson"))))
        else:
            self.stats["geojson_skipped_no_datum"] += 1
        return out

    def export(self, pg: PoseGraph, values: gtsam.Values, out_dir: Path, datum: Optional[Datum]) -> Export:
        """The run's landmark map: cone_map.csv always, cone_map.geojson when the run has a datum."""
        out_dir = Path(out_dir)
        cmap = self.cone_map(values)
        files = {"cone_map_csv": str(write_cone_map_csv(cmap, out_dir / "cone_map.csv"))}
        if datum is not None:
            files["cone_map_geojson"] = str(write_cone_map_geojson(cmap, out_dir / "cone_map.geojson", datum))
        return Export(files=files)

    def wrong_associations(self) -> Optional[dict[str, int]]:
        """With true ids on the observations: sightings not of their landmark's majority id, and true
        landmarks split over several map landmarks."""
        return self.book.wrong_associations()

    def summary(self) -> dict[str, Any]:
        out = super().summary()
        lat = np.array(self.update_ms) if self.update_ms else np.zeros(1)
        det = np.array(self.det_ms) if self.det_ms else np.zeros(1)
        out.update({
            "mode": self.cfg.mode, "method": self.cfg.association.method,
            "landmarks": len(self.lms), "tentative": len(self.book.tentative),
            "association": {k: int(v) for k, v in sorted(self.stats.items())},
            "wrong_associations": self.wrong_associations(),
            "latency_ms": {"update_p50": float(np.percentile(lat, 50)), "update_p99": float(np.percentile(lat, 99)),
                           "detect_p50": float(np.percentile(det, 50)), "detect_p99": float(np.percentile(det, 99)),
                           "updates": len(self.update_ms)},
            "cone_map": self.cone_map().to_records(),
            "camera": {k: int(v) for k, v in sorted(self.camera.counts.items())} if self.camera is not None else None,
        })
        return out
