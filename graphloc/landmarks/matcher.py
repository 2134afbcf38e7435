"""A keyframe's detections against the confirmed landmarks: which detection is which landmark.

The candidates are the confirmed landmarks within range of the pose, predicted into its body frame;
their covariances come from their sightings (or, with ``use_marginals``, from the estimate's
marginals, with the pose's own added to the fixed pose sigmas); colour is a constraint (pairings
whose class distributions agree too little are not allowed). ICNN, JCBB or the hybrid
(``graphloc.landmarks.association``) then assign, and the loop-closure class (big orange start
cones) is re-found with a wider Euclidean gate, which closes the lap when drift exceeds the normal
gate. The estimate is read only, through the :class:`~graphloc.landmarks.estimate_view.EstimateView`
it is given.
"""

from __future__ import annotations

from collections import Counter
from typing import Optional

import gtsam
import numpy as np

from ..config.landmarks import LandmarkConfig
from ..graph.pose_graph import X
from . import CLASSES
from .association import AssociationProblem, associate
from .estimate_view import EstimateView
from .lifecycle import LandmarkBook
from .observation import Obs
from .sightings import inv2_all, rotated_to_body, yaw_of

__all__ = ["KeyframeMatcher"]


class KeyframeMatcher:
    """Association of one keyframe's detections (body frame) with the book's confirmed landmarks."""

    def __init__(self, cfg: LandmarkConfig, stats: Counter) -> None:
        self.cfg = cfg
        self.stats = stats

    def associate(self, book: LandmarkBook, view: EstimateView, T: gtsam.Pose3, z: np.ndarray, Rz: np.ndarray,
                  obs: list[Obs], k_pose: Optional[int] = None) -> np.ndarray:
        """The landmark id of each detection (z (n, 2) with covariances Rz (n, 2, 2), seen from pose T
        of keyframe ``k_pose``), -1 where none."""
        ac = self.cfg.association
        lms, xyz = book.confirmed_array()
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
            # moves by metres in between, so candidates are read from the estimate now
            book.refresh(view, lms)
            xyz = np.array([lm.xyz for lm in lms])
            h3 = (xyz - tw) @ Rw
            keep = np.flatnonzero(np.hypot(h3[:, 0], h3[:, 1]) < self.cfg.detection.max_range + 3.0)
            if not len(keep):
                return out
            lms = [lms[n] for n in keep]
            h = h3[keep, :2]
        else:
            h = h3[near, :2]
        c, s = np.cos(yaw_of(Rw)), np.sin(yaw_of(Rw))
        R2 = np.array([[c, -s], [s, c]])
        pose_cov = np.diag([ac.pose_sigma_xy_m ** 2, ac.pose_sigma_xy_m ** 2, ac.pose_sigma_yaw_rad ** 2])
        if ac.use_marginals and k_pose is not None and view.holds(X(k_pose)):
            C = view.marginal(X(k_pose))  # [rot, trans] in the body frame
            idx = [3, 4, 2]
            pose_cov = pose_cov + C[np.ix_(idx, idx)]
            P = np.array([R2.T @ (view.marginal(lm.isam_key)[:2, :2] if view.holds(lm.isam_key) else lm.cov2)
                          @ R2 for lm in lms])
        else:
            P = rotated_to_body(inv2_all(np.array([lm.info for lm in lms]) + np.eye(2) * 1e-9), c, s)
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
        self._loop_closures(assign, obs, z, h, lms)
        return np.array([lms[a].j if a >= 0 else -1 for a in assign], dtype=int)

    def _loop_closures(self, assign: np.ndarray, obs: list[Obs], z: np.ndarray, h: np.ndarray, lms: list) -> None:
        """The unique start cones (``loop_closure_label``) left unassigned re-found with a wider,
        Euclidean gate (``assign`` updated in place)."""
        lab = self.cfg.association.loop_closure_label
        if lab is None:
            return
        ci = CLASSES.index(lab)
        conf = self.cfg.colour.min_confidence
        used = set(int(a) for a in assign if a >= 0)
        for a, o in enumerate(obs):
            if assign[a] >= 0 or o.probs is None or o.probs[ci] < conf:
                continue
            d = np.linalg.norm(h - z[a], axis=1)
            for b in np.argsort(d):
                if d[b] > self.cfg.association.loop_closure_gate_m:
                    break
                if b not in used and lms[b].probs[ci] >= conf:
                    assign[a] = b
                    used.add(int(b))
                    self.stats["loop_closures"] += 1
                    break
