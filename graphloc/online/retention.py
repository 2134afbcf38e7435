"""Forget what the fixed-lag window no longer needs, so a daemon's memory stays flat on long drives.

The frontends and the PoseGraph were written for a whole log held in memory: they keep every
IMU sample, odometry message, fix, scan pose and keyframe keypoint cloud. Online, anything
older than the smoother's window (minus a margin) can never be used again. Each frontend forgets
its own history (``Frontend.forget_before``); this module calls them and frees the graph's
factors and values that left the window.
"""

from __future__ import annotations

from ..estimator import GraphBuilder
from ..graph.pose_graph import B, V, X

__all__ = ["prune_history"]

_EMPTY: dict = {}


def prune_history(builder: GraphBuilder, t_keep: float, i_from: int, i_keep: int, f_from: int, f_to: int,
                  window_keys: set[int]) -> tuple[dict[str, int], int]:
    """Drop history before time ``t_keep`` / keyframe ``i_keep``.

    Factors in [f_from, f_to) (already in the smoother) whose variables all left the window are
    freed; returns what went, by part, and the first factor index that had to stay.
    """
    out: dict[str, int] = {}
    pg = builder.pg
    for name, fe in builder.frontends.items():
        n = fe.forget_before(t_keep, i_keep)
        if n is None:
            out["untrimmed"] = out.get("untrimmed", 0) + 1
        else:
            out[name] = n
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
