"""Detections as the landmark frontend keeps them: one point in the body frame at its own time.

Two sources: LiDAR sweeps, detected here (``detection``) and coloured by the intensity of their
returns (``colour``), and LandmarkObservation messages from an upstream detector (Victoria Park
trees, a camera pipeline), checked field by field. Either becomes an :class:`Obs`; a bad message is
counted in the rejections, never raised.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config.landmarks import LandmarkConfig
from ..core.rejections import Rejections
from ..types import LandmarkObservation, LidarScan
from . import CLASSES
from .colour import DEFAULT_INTENSITY_WEIGHTS, load_intensity_classifier, planar_probs, profile_features_all
from .detection import detect, is_planar

__all__ = ["Obs", "ObservationIntake", "log_probs"]


@dataclass
class Obs:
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


def log_probs(probs: list[Optional[np.ndarray]]) -> list[Optional[np.ndarray]]:
    """Clipped log-probabilities of class distributions (None stays None), all in one numpy call: the
    evidence each sighting adds to its landmark (:func:`~graphloc.landmarks.colour.combine`)."""
    have = [a for a, p in enumerate(probs) if p is not None]
    out: list[Optional[np.ndarray]] = [None] * len(probs)
    if have:
        L_ = np.log(np.clip(np.array([probs[a] for a in have], dtype=np.float64), 1e-3, 1.0))
        for a, row in zip(have, L_):
            out[a] = row
    return out


class ObservationIntake:
    """LiDAR sweeps and LandmarkObservation messages -> :class:`Obs` in the body frame."""

    def __init__(self, cfg: LandmarkConfig, rejections: Rejections, stats: Counter) -> None:
        self.cfg = cfg
        self.rejections = rejections
        self.stats = stats
        self.M = cfg.mount.matrix()
        self.M_obs = cfg.observation_mount.matrix()
        self.scan_height = cfg.detection.scan_height_m if cfg.detection.scan_height_m is not None else cfg.mount.xyz[2]
        self._classifier = None
        if "lidar" in cfg.inputs:
            # open3d (clusters, ground) and torch (the 3D profile classifier) take seconds to import:
            # here, not inside the first sweep's update (a stall the daemon would publish late)
            import open3d  # noqa: F401

            if cfg.detection.mode != "planar" and cfg.colour.lidar_intensity:
                self._load_classifier()

    def from_scan(self, msg: LidarScan) -> list[Obs]:
        """A sweep's detections, into the body frame together (one mount for all of them)."""
        planar = is_planar(msg)
        dets = detect(msg, self.cfg.detection, self.cfg.cone, self.scan_height, self.rejections, self.cfg.big_cone,
                      planar)
        out: list[Obs] = []
        if dets:
            R_m, t_m = self.M[:3, :3].copy(), self.M[:3, 3].copy()
            P = np.array([d.position for d in dets]) @ R_m.T + t_m
            C = R_m @ np.array([d.covariance for d in dets]) @ R_m.T
            probs = self._colours(dets, planar)
            logp = log_probs(probs)
            for a, d in enumerate(dets):
                p_big = None if d.position_big is None else R_m @ d.position_big + t_m
                out.append(Obs(d.t, P[a], C[a], probs[a], None, d.origin, d.n_points, R_m, t_m, p_big, d.size, logp[a]))
        return out

    def from_message(self, msg: LandmarkObservation) -> Optional[Obs]:
        """An upstream detection checked (finite position, positive definite covariance, an id where
        association is ``given``) and moved into the body frame; None when rejected (counted)."""
        pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            self.rejections.add("position_not_finite", msg.origin)
            return None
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
            return None
        if self.cfg.association.method == "given" and msg.landmark_id is None:
            self.rejections.add("no_landmark_id", msg.origin)
            return None
        probs = None
        if msg.label in CLASSES and msg.confidence >= self.cfg.colour.min_confidence:
            probs = np.full(len(CLASSES), (1 - msg.confidence) / (len(CLASSES) - 1))
            probs[CLASSES.index(msg.label)] = msg.confidence
        R, tr = self.M_obs[:3, :3], self.M_obs[:3, 3]
        return Obs(msg.t, R @ pos + tr, R @ cov @ R.T, probs, msg.landmark_id, msg.origin, logp=log_probs([probs])[0])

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
