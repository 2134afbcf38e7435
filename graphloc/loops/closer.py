"""Batch loop closing: candidates -> verified registrations -> gated, robust closure factors -> re-optimised graph.

Runs after the first optimisation, on its estimate: local maps are built from the keyframe scans at
those poses, so a map is as straight as the odometry over ``split_m``, not over the whole loop.

The back end (why two steps): a robust kernel alone cannot close a loop that starts far off (13 m
on Intel), because a kernel gives a residual of hundreds of sigmas almost no weight; a Gaussian
alone lets one wrong closure bend the map. So the verified closures are first added as Gaussian
between factors to a copy of the graph; after each optimisation the worst closure whose residual
exceeds the chi-square gate (and any within a factor of two of it) is removed and the copy
re-optimised from the pre-closure estimate,
until every closure left agrees with the rest of the graph. Only those survivors go into the graph,
under the robust kernel of ``loops.robust``, for the final optimisation. A wrong closure is thus
counted in ``inconsistent_with_graph`` and the map is as it would be without it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import gtsam
import numpy as np
from scipy.stats import chi2

from ..config import GraphlocConfig
from ..core.rejections import Rejections
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..graph.smoother import BatchSmoother, SmootherResult
from .candidates import Candidate, distance_candidates, place_recognition
from .local_maps import KeyframeScans, LocalMap, path_lengths, window_points
from .verify import PreparedMap, VerifySettings, prepare, verify

__all__ = ["Closure", "LoopClosureResult", "LoopSettings", "close_loops", "gate_and_add", "merge_summaries",
           "resolve_settings", "TAG"]

TAG = "loop"


@dataclass(frozen=True)
class LoopSettings:
    """Every number of a run, resolved from ``loops`` and ``sensors.lidar`` by the rules in config/loops.py."""

    split_m: float
    resolution: float
    window_m: float
    max_range: float
    verify: VerifySettings
    sigma_floor_m: float
    planar_sigma: float


def resolve_settings(cfg: GraphlocConfig, planar: bool) -> LoopSettings:
    lc, li = cfg.loops, cfg.sensors.lidar
    voxel = li.voxel_size or li.max_range / 100.0
    res = lc.density_resolution_m or 0.5 * voxel
    split = lc.split_m or li.max_range / 3.0
    fine = lc.max_correspondence_m or float(np.sqrt(3.0)) * res
    vs = VerifySettings(resolution=res, max_correspondence=fine, coarse_factor=lc.coarse_factor,
                        max_iterations=lc.max_iterations, overlap_threshold=lc.overlap_threshold,
                        residual_threshold=lc.residual_threshold or res, planar=planar,
                        cov_neighbours=li.cov_neighbours, cov_max_points=li.cov_max_points,
                        cov_sigma_floor=li.cov_sigma_floor_m)
    return LoopSettings(split, res, lc.window_m or split, li.max_range, vs, lc.sigma_floor_m or 0.5 * res,
                        li.planar_sigma)


@dataclass
class Closure:
    """A verified closure between two keyframes: ``ref_T_query`` with its 6x6 covariance ([rot, trans])."""

    ref: int
    query: int
    ref_T_query: np.ndarray
    covariance: np.ndarray
    source: str = "place_recognition"
    status: str = "verified"  # then "accepted" or "inconsistent_with_graph"
    chi2: float = float("nan")


@dataclass
class LoopClosureResult:
    values: gtsam.Values
    rejections: Rejections
    candidates: dict[str, int]
    closures: list[Closure]
    local_maps: int
    before_xy: np.ndarray
    after_xy: np.ndarray
    seconds: float
    smoother: Optional[SmootherResult] = None
    settings: dict[str, Any] = field(default_factory=dict)
    outcomes: list[tuple[str, int, int, str]] = field(default_factory=list)  # (source, ref, query, verdict) a candidate

    def outcome(self, ref: int, query: int) -> Optional[str]:
        """What became of the candidate between keyframes ``ref`` and ``query``: a rejection reason, or the
        closure's status ("accepted", "inconsistent_with_graph"); None if there was no such candidate."""
        status = {(c.ref, c.query): c.status for c in self.closures}
        for _, r, q, verdict in self.outcomes:
            if (r, q) == (ref, query):
                return status.get((r, q), verdict)
        return None

    @property
    def accepted(self) -> list[Closure]:
        return [c for c in self.closures if c.status == "accepted"]

    def summary(self, max_edges: int = 500, max_track: int = 1500) -> dict[str, Any]:
        """Counts for summary.json, plus what report.html draws: the closure edges and the track before closing."""
        step = max(1, int(np.ceil(len(self.before_xy) / max_track)))
        edges = [[c.ref, c.query, c.status, *np.round(self.after_xy[c.ref], 3).tolist(),
                  *np.round(self.after_xy[c.query], 3).tolist()] for c in self.closures[:max_edges]]
        return {"local_maps": self.local_maps, "candidates": dict(self.candidates),
                "verified": len(self.closures), "accepted": len(self.accepted),
                "rejected": dict(self.rejections.counts), "seconds": round(self.seconds, 3),
                "settings": self.settings, "edges": edges,
                "before_xy": np.round(self.before_xy[::step], 3).tolist()}


def _closure_model(c: Closure, planar: bool, planar_sigma: float, floor_m: float, floor_rad: float,
                   scale: float) -> gtsam.noiseModel.Base:
    cov = scale * np.array(c.covariance, dtype=np.float64)
    measured = (2, 3, 4) if planar else tuple(range(6))
    for k in measured:
        floor = floor_rad if k < 3 else floor_m
        cov[k, k] += max(0.0, floor**2 - cov[k, k])
    if planar:
        for k in (0, 1, 5):  # roll, pitch, z: held by the plane, as between the LiDAR keyframes
            cov[k, :] = cov[:, k] = 0.0
            cov[k, k] = planar_sigma**2
    cov = 0.5 * (cov + cov.T)
    return noise.from_covariance(cov)


def gate_and_add(pg: PoseGraph, values: gtsam.Values, closures: Sequence[Closure], cfg: GraphlocConfig,
                 smoother: BatchSmoother, planar: bool, rejections: Rejections,
                 settings: Optional[LoopSettings] = None) -> Optional[SmootherResult]:
    """The back end of the module docstring: gate ``closures`` on a copy of the graph, add the survivors to ``pg``
    under the robust kernel, optimise from ``values`` (the pre-closure estimate). Statuses are set on the closures.
    None when no closure survives: ``pg`` is then untouched and the pre-closure estimate stands as it was."""
    lc = cfg.loops
    st = settings or resolve_settings(cfg, planar)
    dof = 3 if planar else 6
    gate = float(chi2.ppf(lc.chi2_quantile, dof))
    trial = PoseGraph(gtsam.NonlinearFactorGraph(pg.graph), pg.values, pg.times, list(pg.tags), list(pg.meta))
    usable, models = [], []
    for c in closures:
        try:
            models.append(_closure_model(c, planar, st.planar_sigma, st.sigma_floor_m, lc.sigma_floor_rad, lc.cov_scale))
            usable.append(c)
        except ValueError:  # a covariance that is not positive definite: counted, never a crash
            c.status = "bad_covariance"
            rejections.add("bad_covariance", f"keyframes {c.ref}-{c.query}")
    closures = usable
    idx = [trial.add(gtsam.BetweenFactorPose3(X(c.ref), X(c.query), gtsam.Pose3(c.ref_T_query), m), TAG)
           for c, m in zip(closures, models)]
    live = list(range(len(closures)))
    res = smoother.optimise(trial, values) if closures else None
    rounds = 0
    while live and res is not None:
        errs = np.array([2.0 * trial.graph.at(idx[j]).error(res.values) for j in live])
        for j, e in zip(live, errs):
            closures[j].chi2 = float(e)
        bad = errs > gate
        if not bad.any():
            break
        # the worst, and with it any within a factor of two of it (one LM run per round is the cost on a long
        # drive with IMU factors); after gate_rounds rounds every closure still above the gate at once
        worst = float(errs.max())
        drop = [j for j, e in zip(live, errs) if e > gate and (e >= 0.5 * worst or rounds >= lc.gate_rounds)]
        for j in drop:
            trial.remove(idx[j])
            closures[j].status = "inconsistent_with_graph"
            rejections.add("inconsistent_with_graph", f"keyframes {closures[j].ref}-{closures[j].query} "
                           f"chi2={closures[j].chi2:.1f}")
            live.remove(j)
        rounds += 1
        res = smoother.optimise(trial, values)
    for j in live:
        c = closures[j]
        c.status = "accepted"
        model = noise.robust(models[j], lc.robust, lc.robust_k)
        pg.add(gtsam.BetweenFactorPose3(X(c.ref), X(c.query), gtsam.Pose3(c.ref_T_query), model), TAG,
               source=c.source, chi2=c.chi2, ref=c.ref, query=c.query)
    if not live or res is None:
        return None
    return smoother.optimise(pg, res.values)


def close_loops(cfg: GraphlocConfig, pg: PoseGraph, values: gtsam.Values, scans: KeyframeScans,
                smoother: BatchSmoother, covariances: Optional[np.ndarray] = None,
                injected: Sequence[tuple[int, int, np.ndarray]] = ()) -> LoopClosureResult:
    """Find, verify and add the loop closures of a whole run; ``values`` is the pre-closure estimate.

    ``injected``: extra candidates (ref keyframe, query keyframe, ref_T_query guess) that go through the same
    verification and gate: how the tests and benches show a wrong candidate changes nothing.
    """
    t0 = time.perf_counter()
    st = resolve_settings(cfg, scans.planar)
    lc = cfg.loops
    rej = Rejections()
    n = len(pg)
    poses = np.stack([values.atPose3(X(i)).matrix() for i in range(n)])
    lengths = path_lengths(poses)
    maps, cands = place_recognition(scans, poses, st.split_m, st.resolution, st.max_range, lc.inliers_threshold,
                                    lc.hamming_distance_threshold, lc.top_k)
    min_gap = 2.0 * st.window_m
    taken = {(c.ref.id, c.query.id) for c in cands}
    if lc.distance_candidates:
        cands += distance_candidates(maps, poses, lengths, covariances, min_gap, lc.distance_gate_sigma,
                                     lc.distance_gate_floor_m or 0.5 * st.window_m, lc.max_distance_candidates, taken)
    for r, q, guess in injected:
        cands.append(Candidate(LocalMap(-1, int(r), [int(r)]), LocalMap(-1, int(q), [int(q)]),
                               np.asarray(guess, dtype=np.float64), "injected"))
    counts = {"place_recognition": 0, "distance": 0, "injected": 0}
    cache: dict[int, Optional[PreparedMap]] = {}

    def pts(anchor: int) -> Optional[PreparedMap]:
        if anchor not in cache:
            cache[anchor] = prepare(window_points(scans, poses, anchor, lengths, st.window_m), st.resolution)
        return cache[anchor]

    closures: list[Closure] = []
    outcomes: list[tuple[str, int, int, str]] = []
    have = {(m.get("ref"), m.get("query")) for tag, m in zip(pg.tags, pg.meta) if tag == TAG}  # an earlier round's
    for c in cands:
        counts[c.source] += 1
        a, b = c.ref.anchor, c.query.anchor
        where = f"keyframes {a}-{b} ({c.source})"
        if (a, b) in have:
            rej.add("already_closed", where)
            outcomes.append((c.source, a, b, "already_closed"))
            continue
        have.add((a, b))
        if abs(lengths[b] - lengths[a]) <= min_gap:
            rej.add("too_close_along_path", where)  # the two windows share scans: nothing a closure would add
            outcomes.append((c.source, a, b, "too_close_along_path"))
            continue
        v = verify(pts(a), pts(b), c.guess, st.verify)
        outcomes.append((c.source, a, b, v.reason))
        if not v.ok:
            rej.add(v.reason, where)
            continue
        closures.append(Closure(a, b, v.ref_T_query, v.covariance, c.source))
    before = poses[:, :2, 3].copy()
    res = gate_and_add(pg, values, closures, cfg, smoother, scans.planar, rej, st) if closures else None
    out_values = res.values if res is not None else values
    after = np.stack([out_values.atPose3(X(i)).translation()[:2] for i in range(n)])
    settings = {"split_m": st.split_m, "density_resolution_m": st.resolution, "window_m": st.window_m,
                "max_correspondence_m": st.verify.max_correspondence, "residual_threshold_m": st.verify.residual_threshold,
                "overlap_threshold": st.verify.overlap_threshold, "planar": scans.planar}
    return LoopClosureResult(out_values, rej, counts, closures, len(maps), before, after, time.perf_counter() - t0,
                             res, settings, outcomes)


def merge_summaries(first: dict[str, Any], later: dict[str, Any]) -> dict[str, Any]:
    """One summary for several rounds: counts added, edges of all rounds, the track before the first round."""
    out = dict(first)
    for key in ("verified", "accepted", "seconds"):
        out[key] = first[key] + later[key]
    for key in ("candidates", "rejected"):
        merged = dict(first[key])
        for k, v in later[key].items():
            merged[k] = merged.get(k, 0) + v
        out[key] = merged
    out["edges"] = first["edges"] + later["edges"]
    out["rounds"] = first.get("rounds", 1) + 1
    return out
