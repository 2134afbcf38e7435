"""Offline run: time-ordered messages -> frontends -> pose graph -> batch smoother -> trajectory.

It reads nothing and writes nothing itself (the CLI's optimise command and io/ writers do), so
the same object serves tests, benchmarks and notebooks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Optional, Sequence

import gtsam

from .anchoring import anchor_batch
from .config import GraphlocConfig
from .core.rejections import Rejections
from .estimator import GraphBuilder
from .frontend.base import Frontend
from .geo import Datum
from .graph.pose_graph import PoseGraph
from .graph.smoother import BatchSmoother
from .io.source import TimeOrderGuard
from .loops import close_loops, keyframe_scans, merge_summaries
from .types import Stamped, Trajectory

__all__ = ["OfflinePipeline", "PipelineResult"]


@dataclass
class PipelineResult:
    trajectory: Trajectory
    graph: PoseGraph
    values: gtsam.Values
    frontends: dict[str, Frontend]
    stream_rejections: Rejections
    timings: dict[str, float] = field(default_factory=dict)
    smoother: dict[str, Any] = field(default_factory=dict)
    loops: Optional[dict[str, Any]] = None  # loop closing's counts and edges (LoopClosureResult.summary), if it ran

    def dense_trajectory(self) -> Trajectory:
        """A pose for every scan or odometry message where a frontend can place them (``dense_poses``: the
        LiDAR's scans first, by ``hint_rank``, else the wheel odometry's messages); else the keyframes.
        What ``trajectory.tum`` holds; the keyframes alone are ``trajectory``."""
        for fe in sorted(self.frontends.values(), key=lambda f: f.hint_rank):
            d = fe.dense_poses(self.graph, self.values)
            if d is not None and len(d[0]) >= 2:
                return Trajectory(d[0], d[1], datum=self.trajectory.datum)
        return self.trajectory

    def rejected(self) -> dict[str, dict[str, int]]:
        out = {"stream": dict(self.stream_rejections.counts)}
        for kind, fe in self.frontends.items():
            out[kind] = dict(fe.rejections.counts)
        if self.loops is not None:
            out["loops"] = dict(self.loops["rejected"])
        return out

    def summary(self) -> dict[str, Any]:
        p = self.trajectory.positions[-1]
        out = {
            "n_keyframes": len(self.graph),
            "factors": self.graph.count_by_tag(),
            "final_position_enu": [float(v) for v in p],
            "rejected": self.rejected(),
            "accepted": {k: fe.accepted for k, fe in self.frontends.items()},
            "smoother": self.smoother,
            "timings_s": self.timings,
            "datum": self.trajectory.datum.to_dict() if self.trajectory.datum is not None else None,
        }
        if self.loops is not None:
            out["loops"] = self.loops
        return out


class OfflinePipeline:
    """Batch fusion of a whole log: a GraphBuilder fed every message, then Levenberg-Marquardt."""

    def __init__(self, cfg: Optional[GraphlocConfig] = None, sensors: Optional[Sequence[str]] = None,
                 datum: Optional[Datum] = None) -> None:
        self.builder = GraphBuilder(cfg, sensors, datum)
        self.cfg = self.builder.cfg
        self.ctx = self.builder.ctx
        self.frontends = self.builder.frontends
        self.pg = self.builder.pg

    # -- run ---------------------------------------------------------------------------------

    def run(self, messages: Iterable[Stamped], progress: Optional[Callable[[int], None]] = None) -> PipelineResult:
        t_start = time.perf_counter()
        stream_rej = Rejections()
        guard = TimeOrderGuard(stream_rej, window_s=self.cfg.input.reorder_window_s)

        handle = self.builder.push

        n = 0
        for raw in messages:
            for msg in guard.feed(raw):
                handle(msg)
            n += 1
            if progress is not None and n % 500 == 0:
                progress(n)
        for msg in guard.flush():
            handle(msg)
        if len(self.pg) < 2:
            raise ValueError(f"only {len(self.pg)} keyframes from {n} messages: is the {self.builder.trigger!r} sensor in the log?")
        self.builder.finish()
        t_front = time.perf_counter()

        anchor_batch(self.builder)
        smoother = BatchSmoother(self.cfg.smoother.max_iterations, self.cfg.smoother.relative_error_tol)
        res = smoother.optimise(self.pg)
        rounds = []
        cov = None
        for _ in range(self.cfg.smoother.gating_rounds):
            cov = smoother.pose_covariances(self.pg, res.values) if self.cfg.smoother.marginals else None
            changed = False
            for fe in self.frontends.values():
                changed |= fe.after_optimise(self.pg, res.values, cov)
            rounds.append(bool(changed))
            if not changed:
                break
            res = smoother.optimise(self.pg, res.values)
            cov = None
        loops = None
        t_loops = time.perf_counter()
        scans = keyframe_scans(sorted(self.frontends.values(), key=lambda f: f.hint_rank), res.values) \
            if self.cfg.loops.enabled else None
        for _ in range(self.cfg.loops.rounds if scans is not None else 0):
            # a round on the closed estimate: its local maps are straighter and its distance candidates nearer
            if cov is None and self.cfg.smoother.marginals and self.cfg.loops.distance_candidates:
                cov = smoother.pose_covariances(self.pg, res.values)
            closed = close_loops(self.cfg, self.pg, res.values, scans, smoother, cov)
            loops = closed.summary() if loops is None else merge_summaries(loops, closed.summary())
            if closed.smoother is None:
                break
            res, cov = closed.smoother, None
        t_loops = time.perf_counter() - t_loops
        if cov is None and self.cfg.smoother.marginals:
            cov = smoother.pose_covariances(self.pg, res.values)
        t_end = time.perf_counter()
        traj = res.trajectory(self.pg, cov, datum=self.ctx.datum)
        return PipelineResult(
            traj, self.pg, res.values, self.frontends, stream_rej,
            timings={"frontends_s": t_front - t_start, "optimise_s": t_end - t_front, "total_s": t_end - t_start,
                     "loops_s": t_loops, "messages": n},
            smoother={"initial_error": res.initial_error, "final_error": res.final_error,
                      "iterations": res.iterations, "gating_rounds_changed": rounds},
            loops=loops,
        )
