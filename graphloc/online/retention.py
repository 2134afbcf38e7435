"""Forget what the fixed-lag window no longer needs, so a daemon's memory stays flat on long drives.

The frontends and the PoseGraph were written for a whole log held in memory: they keep every
IMU sample, odometry message, fix, scan pose and keyframe keypoint cloud. Online, anything
older than the smoother's window (minus a margin) can never be used again. This module trims
those histories by their documented attribute names; a frontend it does not know is left
alone (and counted in ``untrimmed``). A ``forget_before(t)`` hook on Frontend would replace it.
"""

from __future__ import annotations

import bisect
from typing import Any

import gtsam

from ..estimator import GraphBuilder
from ..graph.pose_graph import B, V, X

__all__ = ["prune_history"]

_EMPTY: dict = {}


def _trim_parallel(obj: Any, names: tuple[str, ...], n: int) -> None:
    for name in names:
        lst = getattr(obj, name, None)
        if isinstance(lst, list) and len(lst) >= n:
            del lst[:n]


def _count_before(times: list[float], t: float) -> int:
    return bisect.bisect_left(times, t)


def prune_history(builder: GraphBuilder, t_keep: float, i_from: int, i_keep: int, f_from: int, f_to: int,
                  window_keys: set[int]) -> tuple[dict[str, int], int]:
    """Drop history before time ``t_keep`` / keyframe ``i_keep``.

    Factors in [f_from, f_to) (already in the smoother) whose variables all left the window are
    freed; returns what went, by part, and the first factor index that had to stay.
    """
    out: dict[str, int] = {}
    pg = builder.pg
    for name, fe in builder.frontends.items():
        kind = type(fe).__name__
        if kind == "ImuFrontend":
            n = max(0, _count_before(fe.times, t_keep) - 1)
            _trim_parallel(fe, ("times", "acc", "gyro", "orient", "orient_sigma"), n)
            out[name] = n
        elif kind == "WheelOdometryFrontend":
            n = max(0, _count_before(fe.times, t_keep) - 1)
            _trim_parallel(fe, ("times",), n)
            if fe.twists:
                del fe.twists[:n]
            if fe.poses:
                del fe.poses[:n]
            if fe.spin is not None:
                fe.spin.samples_dropped(n)
            out[name] = n
        elif kind == "GnssFrontend":
            pending = set(id(f) for f in fe._pending)
            keep = [f for f in fe.fixes if f.t >= t_keep or id(f) in pending]
            out[name] = len(fe.fixes) - len(keep)
            fe.fixes = keep
        elif kind == "LidarOdometryFrontend":
            n = max(0, _count_before(fe.times, t_keep) - 1)
            # the keyframe -> scan index map must shift with the trimmed pose list
            ks = getattr(fe, "_keyframe_scan", {})
            latest = max(ks) if ks else None
            for k in [k for k in ks if k < i_keep and k != latest]:
                del ks[k]
            if ks:
                n = min(n, min(ks.values()))
            _trim_parallel(fe, ("times", "poses"), n)
            for k in ks:
                ks[k] -= n
            for k in [k for k in fe.keyframe_points if k < i_keep and k != latest]:
                del fe.keyframe_points[k]
            out[name] = n
        else:
            out["untrimmed"] = out.get("untrimmed", 0) + 1
    dropped, first_kept = 0, None
    for idx in range(f_from, f_to):
        f = pg.graph.at(idx)
        if f is None:
            continue
        if all(int(k) not in window_keys for k in f.keys()):
            pg.graph.remove(idx)
            pg.meta[idx] = _EMPTY
            dropped += 1
        elif first_kept is None:
            first_kept = idx
    out["factors"] = dropped
    erased = 0
    for i in range(i_from, i_keep):
        for key in (X(i), V(i), B(i)):
            if pg.values.exists(key) and key not in window_keys:
                pg.values.erase(key)
                erased += 1
    out["values"] = erased
    return out, (first_kept if first_kept is not None else f_to)
