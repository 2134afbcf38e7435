"""The life of a landmark: tentative, confirmed, or expired.

An unmatched detection starts or extends a tentative landmark (matched on its own spread, gated
chi-square 2 dof at 0.99, colours compatible); after ``confirm_after`` sightings it is confirmed and
becomes a variable with all its sightings as factors, so a single spurious return never enters the
graph. A tentative one unseen for more than ``tentative_timeout_keyframes`` expires, its sightings
counted as ``unconfirmed_sighting``. With association ``given`` the message's id says which
landmark a detection is, and nothing expires. Map landmarks (localize mode) are confirmed from the
start.

The book holds the landmarks and their evidence (position, planar information, colour, size
verdicts, true ids for scoring); turning a confirmation into factors is the frontend's job.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Optional

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L

from ..config.landmarks import LandmarkConfig
from ..core.rejections import Rejections
from . import CLASSES
from .colour import combine
from .observation import Obs, log_probs
from .sightings import SightingModel, info_world, inv2, world_point

__all__ = ["Landmark", "LandmarkBook"]

# a tentative landmark is matched on its own spread: chi2(2 dof, 0.99)
TENTATIVE_GATE = 9.21


@dataclass
class Landmark:
    j: int
    xyz: np.ndarray
    info: np.ndarray  # 2x2 world information accumulated from sightings
    logp: np.ndarray
    n: int = 0
    last_k: int = -1
    confirmed: bool = False
    from_map: bool = False
    truth: Counter = field(default_factory=Counter)
    pending: list = field(default_factory=list)  # tentative sightings: (keyframe, world xyz, Obs, pose)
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
        return inv2(self.info + np.eye(2) * 1e-9)

    @property
    def probs(self) -> np.ndarray:
        """Class probabilities, recomputed only when ``logp`` was replaced (association asks for them for
        every detection against every candidate: 200 000 times on ten small_track laps)."""
        if self._probs_of is not self.logp:
            self._probs, self._probs_of = combine(self.logp), self.logp
        return self._probs


class LandmarkBook:
    """Every landmark by id: ``lms`` the confirmed ones, ``tentative`` those not yet."""

    def __init__(self, cfg: LandmarkConfig, sightings: SightingModel, stats: Counter, rejections: Rejections,
                 first_id: int = 0) -> None:
        self.cfg = cfg
        self.sightings = sightings
        self.stats = stats
        self.rejections = rejections
        self.lms: dict[int, Landmark] = {}
        self.tentative: dict[int, Landmark] = {}
        self.next_j = first_id
        self._truth_to_j: dict[int, int] = {}
        # the confirmed landmarks and their positions (association's candidates, the new-landmark
        # separation test), rebuilt when the landmarks move or one is added (confirmed_array)
        self._arr: Optional[tuple[list[Landmark], np.ndarray]] = None

    # -- the confirmed landmarks ---------------------------------------------------------------------
    def confirmed_array(self) -> tuple[list[Landmark], np.ndarray]:
        """The confirmed landmarks and their positions (m, 3): a list and an array rebuilt only when a
        landmark is added or they move (every detection of every keyframe looks at all of them)."""
        if self._arr is None or len(self._arr[0]) != len(self.lms):
            lms = [lm for lm in self.lms.values() if lm.confirmed]
            self._arr = (lms, np.array([lm.xyz for lm in lms], dtype=np.float64).reshape(-1, 3))
        return self._arr

    def refresh(self, view, lms=None) -> None:
        """Landmark positions (all confirmed ones, or ``lms``) read from an estimate view wherever it
        holds their variable."""
        self._arr = None
        for lm in (self.lms.values() if lms is None else lms):
            key = lm.isam_key
            if view.holds(key):
                lm.xyz = view.point(key)

    def add_from_map(self, j: int, xyz: np.ndarray, cov: np.ndarray, probs: np.ndarray, size: str) -> Landmark:
        """A landmark of a saved map, confirmed from the start; its colour weighs as five sightings and
        its size verdict as one (this run's own sightings add to both)."""
        lp = np.log(np.clip(probs, 1e-3, 1.0)) * 5 if np.sum(probs) > 0 else np.zeros(len(CLASSES))
        lm = Landmark(j, np.asarray(xyz, dtype=np.float64), np.linalg.inv(cov[:2, :2]), lp, confirmed=True,
                      from_map=True)
        if size:
            lm.sizes[size] += 1
        self.lms[j] = lm
        return lm

    # -- evidence ------------------------------------------------------------------------------------
    def observe(self, lm: Landmark, k: int, T: gtsam.Pose3, o: Obs) -> None:
        lm.n += 1
        lm.last_k = k
        lm.info = lm.info + info_world(T, o.cov)
        if o.probs is not None:
            lm.logp = lm.logp + (o.logp if o.logp is not None else log_probs([o.probs])[0])
        if o.truth is not None:
            lm.truth[o.truth] += 1
        if o.size is not None:
            lm.sizes[o.size] += 1

    def is_big(self, lm: Landmark) -> bool:
        """Whether a landmark is the big cone: by the size its sightings' returns showed where they
        decided it (most of them), else by its colour (big_orange from the camera or the 3D profile)."""
        if self.cfg.big_cone is None:
            return False
        if lm.sizes["big"] != lm.sizes["small"]:
            return lm.sizes["big"] > lm.sizes["small"]
        return bool(lm.n or lm.from_map) and float(lm.probs[CLASSES.index("big_orange")]) >= 0.5

    def placed(self, lm: Landmark, o: Obs) -> np.ndarray:
        """The detection's point as the landmark's kind of cone."""
        return o.p_big if o.p_big is not None and self.is_big(lm) else o.p

    # -- tentative -> confirmed ----------------------------------------------------------------------
    def sight_unmatched(self, k: int, T: gtsam.Pose3, o: Obs) -> Optional[Landmark]:
        """A detection no confirmed landmark took: it extends the closest compatible tentative landmark
        or starts one (not within ``new_landmark_min_separation_m`` of a confirmed one, not beyond the
        range). Returns the landmark when it has ``confirm_after`` sightings (the caller confirms it)."""
        ac = self.cfg.association
        w = world_point(T, o.p)
        d = self.confirmed_array()[1][:, :2] - w[:2]
        if len(d) and float(np.min(d[:, 0] ** 2 + d[:, 1] ** 2)) < ac.new_landmark_min_separation_m ** 2:
            self.rejections.add("outside_gate_near_landmark", o.origin)
            return None
        best, best_d = None, np.inf
        for lm in self.tentative.values():
            d = w[:2] - lm.xyz[:2]
            S = lm.cov2 + np.linalg.inv(info_world(T, o.cov)) + np.eye(2) * ac.pose_sigma_xy_m ** 2
            m = float(d @ np.linalg.solve(S, d))
            if m < TENTATIVE_GATE and m < best_d and (o.probs is None or lm.n == 0 or not ac.use_colour
                                                      or float(o.probs @ lm.probs) >= ac.min_colour_agreement):
                best, best_d = lm, m
        if best is None:
            if o.n and self.sightings.beyond_range(self.sightings.in_sensor(o, o.p)):
                self.rejections.add("beyond_max_range", o.origin)  # a new cone starts inside the range
                return None
            best = Landmark(self.next_j, w.copy(), np.zeros((2, 2)), np.zeros(len(CLASSES)))
            self.next_j += 1
            self.tentative[best.j] = best
            self.stats["tentative_started"] += 1
        return best if self._sighted(best, k, T, o, w) else None

    def sight_given(self, k: int, T: gtsam.Pose3, o: Obs) -> tuple[Landmark, bool]:
        """A detection whose message says which landmark it is (association ``given``): the landmark,
        and whether it is a tentative one that now has enough sightings to be confirmed. A confirmed
        landmark is returned untouched (the caller adds the sighting)."""
        j = self._truth_to_j.get(o.truth)
        if j is None:
            j = self.next_j
            self.next_j += 1
            self._truth_to_j[o.truth] = j
            self.tentative[j] = Landmark(j, np.zeros(3), np.zeros((2, 2)), np.zeros(len(CLASSES)))
        lm = self.lms.get(j) or self.tentative[j]
        if lm.confirmed:
            return lm, False
        return lm, self._sighted(lm, k, T, o, world_point(T, o.p))

    def _sighted(self, lm: Landmark, k: int, T: gtsam.Pose3, o: Obs, w: np.ndarray) -> bool:
        """One more tentative sighting (world point ``w``); whether the landmark may now be confirmed."""
        self.observe(lm, k, T, o)
        lm.pending.append((k, w, o, T))
        lm.xyz = np.mean([q[1] for q in lm.pending], axis=0)
        return len(lm.pending) >= self.cfg.association.confirm_after

    def confirm(self, lm: Landmark) -> list[tuple[int, Obs, Optional[np.ndarray]]]:
        """Make a tentative landmark confirmed: placed as its kind of cone, its sightings gated on the
        range it predicts. Returns those sightings (keyframe, detection, predicted sensor-frame point);
        none left: it is dropped, not confirmed (no factor would hold its variable)."""
        del self.tentative[lm.j]
        if self.is_big(lm):  # its tentative position is the mean of small-cone placements
            lm.xyz = np.mean([world_point(T, self.placed(lm, o)) for _, _, o, T in lm.pending], axis=0)
        keep = []
        for k, _, o, T in lm.pending:
            s = self.sightings.predicted(o, T, lm.xyz)
            if self.sightings.beyond_range(s):
                self.rejections.add("beyond_max_range_predicted", o.origin)
            else:
                keep.append((k, o, s))
        lm.pending = []
        if not keep:
            self.stats["tentative_dropped"] += 1
            return keep
        lm.confirmed = True
        self.lms[lm.j] = lm
        if self.is_big(lm):
            self.stats["big_cones"] += 1
        return keep

    def expire(self, k: int) -> None:
        """Drop the tentative landmarks unseen since ``tentative_timeout_keyframes`` before keyframe k."""
        if self.cfg.association.method == "given":
            return
        old = [j for j, lm in self.tentative.items() if lm.last_k < k - self.cfg.association.tentative_timeout_keyframes]
        for j in old:
            self.rejections.counts["unconfirmed_sighting"] += len(self.tentative[j].pending)
            self.stats["tentative_dropped"] += 1
            del self.tentative[j]

    def drop_tentative(self) -> None:
        """The stream ended: what is still tentative never becomes a landmark (its sightings counted)."""
        for lm in self.tentative.values():
            self.rejections.counts["unconfirmed_sighting"] += len(lm.pending)
        self.tentative.clear()

    # -- scoring -------------------------------------------------------------------------------------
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
