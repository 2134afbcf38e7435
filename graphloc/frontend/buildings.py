"""OSM building lines: facade segments from each keyframe's LiDAR scan, matched to a prior, as factors.

Extraction (virtual scan -> RDP -> segments, :mod:`graphloc.lines`) runs in ``on_keyframe`` for the
scan whose time equals the keyframe's. Association needs the pose in the world frame, so:

- batch (``OfflinePipeline``): the pipeline moves the dead-reckoned guess into the world only after
  the whole stream, so matching happens in ``after_optimise``. It walks the keyframes in time order
  (``association.track_corrections``, :mod:`graphloc.lines.tracking`): each is matched at the pose its
  predecessors' line alignments imply, not at the estimate, which may have drifted metres past the
  distance gate through a GNSS outage; on the first round the tracked poses also seed the next
  optimisation (``seed_from_tracking``). Every round re-matches every keyframe (``reassociate``) and
  swaps the factors whose matches changed;
- online (the daemon): with ``associate_on_keyframe="always"``, or ``"auto"`` while the driver
  sets ``context.world_anchored = True`` (GNSS has tied the graph to the world), the new
  keyframe is matched against its current estimate ``pg.values[X(i)]`` (the smoothed pose when
  its work was deferred), through the same per-edge gates as the batch tracker: a causal tracker
  carries the covariance since the last keyframe with facades (``_match_live``).

The prior is ``context.prior`` (a :class:`priors.BuildingPrior`, set by the CLI's
``--prior``) or else ``cfg.prior_path``; its datum must be the world datum. The published map's
offset from the true world is one Pose2 variable per area (``cfg.offset``) with a prior, so a map
drawn a few metres off moves the offset, not the trajectory.
"""

from __future__ import annotations

import json
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import gtsam
import numpy as np

from ..config.buildings import BuildingLinesConfig
from ..config.extrinsic import Extrinsic
from ..geo import Datum
from ..graph import noise
from ..graph.pose_graph import PoseGraph, V, X
from ..lines.aligned_pose import aligned_pose, map_frame_prior_covariance, offset_about_centre
from ..lines.association import AssociationResult, associate
from ..lines.factor import LineMeasurements, line_factor, pose_correction
from ..lines.segments import Segments, extract_segments
from ..lines.tracking import LineTracker
from ..lines.virtual_scan import virtual_scan
from ..types import LidarScan, Stamped
from .base import Export, Frontend, FrontendContext
from .sweep import scan_at, sensor_twist

__all__ = ["BuildingLinesFrontend", "KeyframeLines", "O"]

O = gtsam.symbol_shorthand.O  # map offset variable per area (Pose2 about its centre: point_to_line)
M = gtsam.symbol_shorthand.M  # world_T_published of an area (Pose3, planar: aligned_pose)


@dataclass
class KeyframeLines:
    """What one keyframe holds: its segments (sensor frame), current matches and factor slot."""

    segments: Segments
    pts_body: np.ndarray  # (K, 3) the virtual scan in the body frame
    matches: Optional[AssociationResult] = None
    factor_index: Optional[int] = None
    areas: tuple[int, ...] = ()


class BuildingLinesFrontend(Frontend):
    kind = "lidar"
    tag = "buildings"
    is_absolute = True

    def __init__(self, cfg: BuildingLinesConfig, context: FrontendContext, mount: Optional[Extrinsic] = None) -> None:
        """``mount``: body_T_lidar when the section names none (the registry passes the LiDAR odometry's)."""
        super().__init__(context)
        self.cfg = cfg
        self.body_T_sensor = (cfg.extrinsic or mount or Extrinsic()).pose3()
        self._Tbs = self.body_T_sensor.matrix()
        self._last: Optional[LidarScan] = None
        self.keyframes: dict[int, KeyframeLines] = {}
        self.segment_counts: Counter = Counter()
        self.match_counts: Counter = Counter()
        self.timing_s: Counter = Counter()
        self.n_timed = Counter()
        self._prior = None
        self._areas: dict[tuple[int, int], int] = {}  # tile -> area id (O(id))
        self._area_centre: dict[int, np.ndarray] = {}
        self._last_values: Optional[gtsam.Values] = None
        self._last_pg: Optional[PoseGraph] = None
        self._last_cut: Optional[int] = None  # the last keyframe whose sweep was cut into lines
        self._forgotten: Counter = Counter()  # what forget_before dropped, for the whole-run summary
        # (keyframe, sweep, sensor twist) waiting for the daemon's idle time (context.defer_work)
        self._deferred: deque[tuple[int, LidarScan, Optional[np.ndarray]]] = deque()
        self._live: Optional[LineTracker] = None  # the daemon's causal tracker (covariance only)

    # -- prior -------------------------------------------------------------------------------

    @property
    def prior(self):
        """The building prior (context.prior first, then cfg.prior_path), loaded once, datum checked."""
        if self._prior is None:
            p = self.context.prior
            if p is None and self.cfg.prior_path:
                from priors import load_prior

                p = load_prior(self.cfg.prior_path)
            if p is None:
                return None
            d = self.context.datum
            if d is not None and (abs(d.lat0 - p.datum.lat0) > 1e-9 or abs(d.lon0 - p.datum.lon0) > 1e-9
                                  or abs(d.h0 - p.datum.h0) > 1e-6):
                raise ValueError(f"building prior datum {p.datum} is not the world datum {d}: pass the prior's "
                                 "datum to the pipeline (prior.datum)")
            p.build_index()
            self._prior = p
        return self._prior

    # -- stream ------------------------------------------------------------------------------

    def push(self, msg: Stamped) -> None:
        if not isinstance(msg, LidarScan):
            self.rejections.add("not a LidarScan", msg.origin)
            return
        if msg.n_points == 0:
            self.rejections.add("empty scan", msg.origin)
            return
        self._last = msg

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        s = scan_at(self._last, pg.times[i], self.cfg.scan_time_tol_s)
        if s is None:
            return  # keyframe made by another sensor: no scan of its own
        self._last = None
        if not self._far_enough(pg, i):
            self.segment_counts["keyframes within min_spacing_m"] += 1
            return
        self._last_cut = i
        twist = sensor_twist(pg, i, self.body_T_sensor, self.cfg.deskew_max_dt_s) if self.cfg.deskew else None
        if not self.context.defer_work:
            self._process(pg, i, s, twist)
            return
        self._deferred.append((i, s, twist))

    def _far_enough(self, pg: PoseGraph, i: int) -> bool:
        """Whether keyframe i lies min_spacing_m of predicted travel from the last keyframe lines were cut from."""
        j = self._last_cut
        if j is None or self.cfg.min_spacing_m <= 0 or not (pg.values.exists(X(j)) and pg.values.exists(X(i))):
            return True
        d = pg.values.atPose3(X(j)).translation() - pg.values.atPose3(X(i)).translation()
        return float(np.linalg.norm(d)) >= self.cfg.min_spacing_m

    def forget_before(self, t: float, i_keep: int) -> int:
        """The daemon's memory bound: keyframes before i_keep keep their factors, not their segments and scan."""
        old = [i for i in self.keyframes if i < i_keep]
        for i in old:
            kf = self.keyframes.pop(i)
            self._forgotten["keyframes_with_scan"] += 1
            if kf.factor_index is not None:
                self._forgotten["keyframes_with_factor"] += 1
            if kf.matches is not None:
                self.match_counts.update(kf.matches.counts)  # the summary's totals stay whole-run totals
                self._forgotten["matched"] += len(kf.matches)
                self._forgotten["keyframes_matched"] += 1
        return len(old)

    def pending_work(self) -> int:
        return len(self._deferred)

    def run_deferred(self, pg: PoseGraph, before: Optional[int] = None) -> bool:
        """One waiting keyframe's lines, matched at its current (smoothed) estimate rather than its prediction."""
        if not self._deferred or (before is not None and self._deferred[0][0] >= before):
            return False
        i, s, twist = self._deferred.popleft()
        if i < len(pg) and pg.values.exists(X(i)):
            self._process(pg, i, s, twist)
        return True

    def _process(self, pg: PoseGraph, i: int, s: LidarScan, twist: Optional[np.ndarray]) -> None:
        """Virtual scan, segments and (once the graph is in the world) matching of keyframe i's sweep."""
        t0 = time.perf_counter()
        times = s.point_times if self.cfg.deskew else None
        vs = virtual_scan(s.points, self.cfg.scan, times, pg.times[i], twist)
        t1 = time.perf_counter()
        seg = extract_segments(vs, self.cfg.segments)
        t2 = time.perf_counter()
        self.timing_s["virtual_scan"] += t1 - t0
        self.timing_s["segments"] += t2 - t1
        self.n_timed["extract"] += 1
        self.segment_counts.update(seg.counts)
        pts_body = vs.points @ self._Tbs[:3, :3].T + self._Tbs[:3, 3]
        self.keyframes[i] = KeyframeLines(seg, pts_body)
        self.accepted += 1
        mode = self.cfg.associate_on_keyframe
        if mode == "always" or (mode == "auto" and self.context.world_anchored):
            self._match_live(pg, i)

    def _new_tracker(self) -> LineTracker:
        ac = self.cfg.association
        return LineTracker(ac.track_sigma_xy, np.radians(ac.track_sigma_yaw_deg), ac.track_drift_xy,
                           np.radians(ac.track_drift_yaw_deg), ac.track_gate_chi2)

    def _match_live(self, pg: PoseGraph, i: int) -> None:
        """Causal matching of keyframe i at its current estimate, with the tracker's per-edge gates.

        Keyframes reach here in time order (the deferred queue is first in, first out), so the
        tracker's covariance grows over a stretch without facades and the returning walls are
        matched through a widened gate, as the batch tracker does; the smoother applies the
        correction, so the tracker keeps only the covariance (LineTracker.update apply=False).
        """
        ac = self.cfg.association
        if not ac.track_corrections:
            self._match_keyframe(pg, i, pg.values, insert_into=None)
            return
        if self._live is None:
            self._live = self._new_tracker()
        tr = self._live
        T = pg.values.atPose3(X(i))
        tr.predict(T)
        gates = lambda nrm: tr.edge_gates(nrm, ac.max_distance, ac.track_recover_max_distance)  # noqa: E731
        self._match_keyframe(pg, i, pg.values, insert_into=None, edge_gates=gates)
        self._tracker_update(tr, T, self.keyframes[i], pg.values, apply=False)

    def _tracker_update(self, tr: LineTracker, T: gtsam.Pose3, kf: Optional[KeyframeLines], values: gtsam.Values,
                        apply: bool) -> None:
        """Fuse keyframe kf's current matches into the tracker (timed, refusals counted)."""
        m = self.measurements(kf) if kf is not None else None
        if m is None:
            return
        ac, fc = self.cfg.association, self.cfg.factor
        t0 = time.perf_counter()
        mm, offs, centres = self._per_area(m, values)
        robust_k = fc.robust_k if fc.robust != "none" else None
        if not tr.update(T, offs, centres, mm, robust_k, tr.step_limit(ac.max_distance, ac.track_recover_max_distance),
                         apply=apply):
            self.match_counts["tracking: alignment refused or ill-posed"] += 1
        self.timing_s["tracking"] += time.perf_counter() - t0
        self.n_timed["tracking"] += 1

    def after_optimise(self, pg: PoseGraph, values: gtsam.Values, covariances) -> bool:
        self._last_values, self._last_pg = values, pg
        if self.prior is None:
            return False
        ac = self.cfg.association
        first = all(kf.matches is None for kf in self.keyframes.values())
        if not ac.track_corrections:
            changed = False
            for i in sorted(self.keyframes):
                if (self.keyframes[i].matches is None or self.cfg.reassociate) and values.exists(X(i)):
                    changed |= self._match_keyframe(pg, i, values, insert_into=values)
            return changed
        changed, tracked = self._track(pg, values)
        if first and ac.seed_from_tracking and tracked:
            self._seed(pg, values, tracked)
            changed = True
        return changed

    def _track(self, pg: PoseGraph, values: gtsam.Values) -> tuple[bool, dict[int, gtsam.Pose3]]:
        """Sequential matching (graphloc.lines.tracking): every keyframe in time order, matched at the pose
        its predecessors' line alignments imply; returns whether any matches changed and the tracked poses."""
        ac = self.cfg.association
        tr = self._new_tracker()
        changed = False
        tracked: dict[int, gtsam.Pose3] = {}
        for i in range(len(pg)):
            if not values.exists(X(i)):
                continue
            T = values.atPose3(X(i))
            pred = tr.predict(T)
            kf = self.keyframes.get(i)
            if kf is not None and (kf.matches is None or self.cfg.reassociate):
                gates = lambda nrm: tr.edge_gates(nrm, ac.max_distance, ac.track_recover_max_distance)  # noqa: E731
                changed |= self._match_keyframe(pg, i, values, insert_into=values, pose=pred, edge_gates=gates)
            self._tracker_update(tr, T, kf, values, apply=True)
            tracked[i] = tr.C.compose(T)
        self.match_counts["tracking: keyframes corrected"] += tr.updates
        return changed, tracked

    def _seed(self, pg: PoseGraph, values: gtsam.Values, tracked: dict[int, gtsam.Pose3]) -> None:
        """Start the next optimisation from the tracked poses (velocities turned with them)."""
        for i, P in tracked.items():
            if pg.has_nav_states and values.exists(V(i)):
                dR = P.rotation().compose(values.atPose3(X(i)).rotation().inverse())
                values.update(V(i), dR.rotate(values.atVector(V(i))))
            values.update(X(i), P)

    # -- matching ----------------------------------------------------------------------------

    def _area_of(self, xy: np.ndarray) -> np.ndarray:
        """Area id of each world point (tiles of cfg.offset.tile_m; one area when 0)."""
        t = self.cfg.offset.tile_m
        if t <= 0 and (0, 0) in self._areas:
            return np.zeros(len(xy), np.int64)
        keys = [(0, 0)] * min(len(xy), 1) if t <= 0 else [tuple(v) for v in np.floor(xy / t).astype(np.int64).tolist()]
        out = np.zeros(len(xy), np.int64)
        for j, k in enumerate(keys):
            if k not in self._areas:
                a = len(self._areas)
                self._areas[k] = a
                e = self.prior.edges
                self._area_centre[a] = (e[:, :2].mean(0) + e[:, 2:].mean(0)) / 2 if t <= 0 else (np.array(k) + 0.5) * t
            out[j] = self._areas[k]
        return out

    def _aligned(self) -> bool:
        return self.cfg.factor.mode == "aligned_pose"

    def _ensure_map_frame(self, pg: PoseGraph, a: int, extra: Optional[gtsam.Values]) -> None:
        """Area a's world_T_published variable, with the offset prior expressed about the area centre."""
        if not pg.values.exists(M(a)):
            oc = self.cfg.offset
            rot = np.radians(oc.prior_sigma_rot_deg if oc.rotation else oc.fixed_rot_sigma_deg)
            cov = map_frame_prior_covariance(self._area_centre[a], oc.prior_sigma, rot, np.radians(oc.fixed_rot_sigma_deg))
            pg.values.insert(M(a), gtsam.Pose3())
            pg.add(gtsam.PriorFactorPose3(M(a), gtsam.Pose3(), noise.from_covariance(cov)), "buildings_offset", area=a)
        if extra is not None and not extra.exists(M(a)):
            extra.insert(M(a), pg.values.atPose3(M(a)))

    def _ensure_offset(self, pg: PoseGraph, a: int, extra: Optional[gtsam.Values]) -> None:
        if self._aligned():
            self._ensure_map_frame(pg, a, extra)
            return
        if pg.values.exists(O(a)):
            if extra is not None and not extra.exists(O(a)):
                extra.insert(O(a), pg.values.atPose2(O(a)))
            return
        oc = self.cfg.offset
        rot = np.radians(oc.prior_sigma_rot_deg if oc.rotation else oc.fixed_rot_sigma_deg)
        pg.values.insert(O(a), gtsam.Pose2())
        if extra is not None and not extra.exists(O(a)):
            extra.insert(O(a), gtsam.Pose2())
        pg.add(gtsam.PriorFactorPose2(O(a), gtsam.Pose2(), noise.from_sigmas([oc.prior_sigma, oc.prior_sigma, rot])),
               "buildings_offset", area=a)

    def _offset(self, values: gtsam.Values, a: int) -> gtsam.Pose2:
        """Area a's offset D (published minus true, about its centre) in the current estimate."""
        if self._aligned():
            return offset_about_centre(values.atPose3(M(a)), self._area_centre[a])[0] if values.exists(M(a)) \
                else gtsam.Pose2()
        return values.atPose2(O(a)) if values.exists(O(a)) else gtsam.Pose2()

    def _edges_in_world(self, idx: np.ndarray, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
        """Prior edges idx moved into the world by their area's offset (inverse of m = c + R_D (w - c) + t_D)."""
        e = self.prior.edges[idx]
        mid = 0.5 * (e[:, :2] + e[:, 2:])
        area = self._area_of(mid)
        out = e.copy()
        if self.cfg.offset.enabled and self.cfg.factor.mode in ("point_to_line", "aligned_pose"):
            for a in np.unique(area):
                D = self._offset(values, int(a))
                c = self._area_centre[int(a)]
                RD = D.rotation().matrix()
                tD = np.array([D.x(), D.y()])
                sel = area == a
                for k in (0, 2):
                    out[sel, k:k + 2] = (e[sel, k:k + 2] - c - tD) @ RD + c
        return out, area

    def _match_keyframe(self, pg: PoseGraph, i: int, values: gtsam.Values, insert_into: Optional[gtsam.Values],
                        pose: Optional[gtsam.Pose3] = None, edge_gates=None) -> bool:
        """(Re)match keyframe i at ``pose`` (default: its estimate in ``values``); swap its factor if the matches changed.
        ``edge_gates(normals) -> (K,)``: each candidate edge's distance gate (the tracker's, wide after a gap)."""
        kf = self.keyframes[i]
        prior = self.prior
        if prior is None or not values.exists(X(i)):
            return False
        t0 = time.perf_counter()
        seg = kf.segments
        T = (pose if pose is not None else values.atPose3(X(i))).compose(self.body_T_sensor)
        M = T.matrix()
        a3, b3 = seg.endpoints3()
        a_w = a3 @ M[:2, :3].T + M[:2, 3]
        b_w = b3 @ M[:2, :3].T + M[:2, 3]
        sensor = M[:2, 3]
        cand = prior.edges_within(sensor, self.cfg.association.search_radius + self.cfg.offset.prior_sigma)
        ew, _ = self._edges_in_world(cand, values)
        ac = self.cfg.association
        limits = None
        if edge_gates is not None and len(ew):
            d = ew[:, 2:] - ew[:, :2]
            limits = edge_gates(np.column_stack([d[:, 1], -d[:, 0]]) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None])
            if np.all(limits <= ac.max_distance):
                limits = None
            else:
                self.match_counts["tracking: keyframes matched with a widened gate"] += 1
        res = associate(a_w, b_w, sensor, ew, cand, ac, max_distance=limits)
        self.timing_s["association"] += time.perf_counter() - t0
        self.n_timed["association"] += 1
        old = kf.matches
        kf.matches = res
        if old is not None and old.pairs() == res.pairs():
            return False
        if kf.factor_index is not None:
            pg.remove(kf.factor_index)
            kf.factor_index = None
        t1 = time.perf_counter()
        added = self._add_factor(pg, i, kf, values, insert_into)
        self.timing_s["factor"] += time.perf_counter() - t1
        self.n_timed["factor"] += 1
        return added or old is not None

    def measurements(self, kf: KeyframeLines) -> Optional[LineMeasurements]:
        """The point-to-line measurements of a keyframe's current matches (None if there are none)."""
        res, seg, fc = kf.matches, kf.segments, self.cfg.factor
        if res is None or len(res) < fc.min_matches:
            return None
        pts, nrm, anc, sig, area, sid = [], [], [], [], [], []
        e = self.prior.edges
        normals = self.prior.normals
        for j, (s, k) in enumerate(zip(res.segment, res.edge)):
            if fc.residual_points == "endpoints":
                p0, p1 = seg.endpoints3()
                p = np.stack([p0[s], p1[s]]) @ self._Tbs[:3, :3].T + self._Tbs[:3, 3]
                sg = fc.sigma
            else:
                body = kf.pts_body[seg.first[s]: seg.last[s] + 1]
                pick = np.unique(np.linspace(0, len(body) - 1, fc.points_per_segment).round().astype(int))
                p = body[pick]
                sg = fc.sigma * np.sqrt(len(p) / 2.0)
            pts.append(p)
            nrm.append(np.repeat(normals[k][None], len(p), 0))
            anc.append(np.repeat(e[k, :2][None], len(p), 0))
            sig.append(np.full(len(p), sg))
            area.append(np.full(len(p), k))
            sid.append(np.full(len(p), j))
        edge_of_point = np.concatenate(area)
        mid = 0.5 * (e[edge_of_point, :2] + e[edge_of_point, 2:])
        return LineMeasurements(np.concatenate(pts), np.concatenate(nrm), np.concatenate(anc), np.concatenate(sig),
                                self._area_of(mid), np.concatenate(sid))

    def _per_area(self, m: LineMeasurements, values: gtsam.Values) -> tuple[LineMeasurements, list, np.ndarray]:
        """The measurements with their areas renumbered 0..A-1, and those areas' current offsets and centres:
        what a planar alignment over the areas a keyframe's matches touch takes."""
        areas = tuple(int(a) for a in np.unique(m.area))
        local = np.searchsorted(np.array(areas), m.area)
        mm = LineMeasurements(m.points, m.normal, m.anchor, m.sigma, local, m.segment)
        offs = [self._offset(values, a) for a in areas] if self.cfg.offset.enabled else []
        return mm, offs, np.stack([self._area_centre[a] for a in areas])

    def _add_factor(self, pg: PoseGraph, i: int, kf: KeyframeLines, values: gtsam.Values,
                    insert_into: Optional[gtsam.Values]) -> bool:
        m = self.measurements(kf)
        if m is None:
            return False
        fc = self.cfg.factor
        areas = tuple(int(a) for a in np.unique(m.area))
        if fc.mode == "aligned_pose":
            return self._add_aligned_factor(pg, i, kf, m, values, insert_into)
        if fc.mode == "pose_correction":
            mm, offs, centres = self._per_area(m, values)
            out = pose_correction(values.atPose3(X(i)), offs, centres, mm, fc.correction_loose_sigma)
            if out is None or len(kf.matches) < fc.correction_min_matches:
                self.match_counts["correction: lines do not fix x, y, yaw"] += 1
                return False
            pose, cov = out
            nm = noise.robust(noise.from_covariance(cov), fc.robust if fc.robust != "none" else "none", fc.robust_k)
            kf.factor_index = pg.add(gtsam.PriorFactorPose3(X(i), pose, nm), self.tag, keyframe=i,
                                     matches=len(kf.matches))
            return True
        if self.cfg.offset.enabled:
            for a in areas:
                self._ensure_offset(pg, a, insert_into)
            local = np.searchsorted(np.array(areas), m.area)
            keys = [O(a) for a in areas]
            centres = np.stack([self._area_centre[a] for a in areas])
        else:
            local, keys, centres = np.zeros(len(m), np.int64), [], np.zeros((0, 2))
        mm = LineMeasurements(m.points, m.normal, m.anchor, m.sigma, local, m.segment)
        f = line_factor(X(i), keys, centres, mm, fc.robust, fc.robust_k)
        kf.factor_index = pg.add(f, self.tag, keyframe=i, matches=len(kf.matches), residuals=len(mm))
        kf.areas = areas
        return True

    def _add_aligned_factor(self, pg: PoseGraph, i: int, kf: KeyframeLines, m: LineMeasurements,
                            values: gtsam.Values, insert_into: Optional[gtsam.Values]) -> bool:
        """One BetweenFactorPose3(M(a), X(i)) from the alignment of the keyframe's lines in the published frame.

        A keyframe whose matches span several areas (tiled offsets) uses the area with the most points.
        """
        fc = self.cfg.factor
        areas, n = np.unique(m.area, return_counts=True)
        a = int(areas[np.argmax(n)])
        sel = m.area == a
        mm = LineMeasurements(m.points[sel], m.normal[sel], m.anchor[sel], m.sigma[sel], np.zeros(int(sel.sum()), np.int64),
                              m.segment[sel])
        self._ensure_map_frame(pg, a, insert_into)
        Ma = values.atPose3(M(a)) if values.exists(M(a)) else pg.values.atPose3(M(a))
        building = self.prior.data.edge_building[np.asarray(kf.matches.edge)[mm.segment]]  # segment j -> its edge
        robust_k = fc.robust_k if fc.robust != "none" else None
        out = aligned_pose(Ma.inverse().compose(values.atPose3(X(i))), mm, building, fc.building_sigma, fc.free_sigma,
                           robust_k=robust_k)
        if out is None:
            return False
        Z, cov = out
        nm = noise.robust(noise.from_covariance(cov), fc.robust, fc.robust_k)
        kf.factor_index = pg.add(gtsam.BetweenFactorPose3(M(a), X(i), Z, nm), self.tag, keyframe=i,
                                 matches=len(kf.matches), residuals=len(mm))
        kf.areas = (a,)
        return True

    # -- outputs -----------------------------------------------------------------------------

    def offsets(self, values: Optional[gtsam.Values] = None, pg: Optional[PoseGraph] = None) -> list[dict[str, Any]]:
        """Per area: centre, offset estimate (published minus true, m; rotation deg) and its 3x3 covariance."""
        values = values if values is not None else self._last_values
        pg = pg if pg is not None else self._last_pg
        if values is None:
            return []
        marg = None
        if pg is not None and self._areas:
            try:
                marg = gtsam.Marginals(pg.graph, values)
            except RuntimeError:
                marg = None
        out = []
        for a in sorted(self._area_centre):
            if self._aligned():
                if not values.exists(M(a)):
                    continue
                D, c3 = offset_about_centre(values.atPose3(M(a)), self._area_centre[a],
                                            marg.marginalCovariance(M(a)) if marg is not None else None)
                cov = c3.tolist() if c3 is not None else None
            else:
                if not values.exists(O(a)):
                    continue
                D = values.atPose2(O(a))
                cov = marg.marginalCovariance(O(a)).tolist() if marg is not None else None
            out.append({"area": a, "centre_enu": [float(v) for v in self._area_centre[a]],
                        "offset_m": [D.x(), D.y()], "rotation_deg": float(np.degrees(D.theta())),
                        "covariance_xy_theta": cov})
        return out

    def export(self, pg: PoseGraph, values: gtsam.Values, out_dir: Path, datum: Optional[Datum]) -> Export:
        """The area offsets into the summary; the matched lines as GeoJSON when the run has a datum; each
        matched building's shift (``building_shifts.json``, :mod:`graphloc.lines.building_shifts`), which
        ``graphloc building-table`` pools over runs."""
        out = Export(summary={"building_offsets": self.offsets(values, pg)})
        matched = self.matched_world_edges(values)
        if len(matched):
            out.report["matched_edges"] = matched
        from ..lines.export import matched_lines_geojson, matched_segments

        rows = matched_segments(self, values)  # one walk over the matches for both files
        if datum is not None:
            p = Path(out_dir) / "building_matches.geojson"
            p.write_text(json.dumps(matched_lines_geojson(self, values, datum, rows)))
            out.files["building_matches_geojson"] = str(p)
        if self.prior is not None:
            from ..lines.building_shifts import run_building_shifts

            shifts = run_building_shifts(self, values, rows=rows)
            shifts["prior"] = {"source": str(self.prior.data.provenance.get("source", "")),
                               "datum": self.prior.datum.to_dict()}
            shifts["offsets"] = out.summary["building_offsets"]
            p = Path(out_dir) / "building_shifts.json"
            p.write_text(json.dumps(shifts, indent=1))
            out.files["building_shifts_json"] = str(p)
            out.summary["buildings_with_shift"] = len(shifts["buildings"])
        return out

    def matched_world_edges(self, values: gtsam.Values) -> np.ndarray:
        """(K, 4) every prior edge some keyframe is matched to, once, moved into the world by its area's offset:
        the facades the report draws on the route."""
        idx = sorted({int(e) for kf in self.keyframes.values() if kf.matches is not None for e in kf.matches.edge})
        if self.prior is None or not idx:
            return np.zeros((0, 4))
        ew, _ = self._edges_in_world(np.asarray(idx, np.int64), values)
        return ew

    def stage_ms(self) -> dict[str, float]:
        return {k: 1e3 * v / max(1, self.n_timed["extract" if k in ("virtual_scan", "segments") else k])
                for k, v in self.timing_s.items()}

    def summary(self) -> dict[str, Any]:
        f = self._forgotten
        matched = [len(k.matches) for k in self.keyframes.values() if k.matches is not None]
        n_matched = len(matched) + f["keyframes_matched"]
        ms = self.stage_ms()
        return {
            "accepted": self.accepted,
            "rejected": self.rejections.to_dict(),
            "keyframes_with_scan": len(self.keyframes) + f["keyframes_with_scan"],
            "segments": dict(self.segment_counts),
            "matches": dict(sum((k.matches.counts for k in self.keyframes.values() if k.matches is not None),
                                Counter()) + self.match_counts),
            "matched_per_keyframe_mean": float((sum(matched) + f["matched"]) / n_matched) if n_matched else 0.0,
            "keyframes_with_factor": sum(1 for k in self.keyframes.values() if k.factor_index is not None)
            + f["keyframes_with_factor"],
            "deferred_waiting": self.pending_work(),
            "ms_per_keyframe": ms,
            "offsets": self.offsets(),
            "mode": self.cfg.factor.mode,
        }
