"""Scan segments <-> prior building edges near the predicted pose, every decision counted.

All (segment, candidate edge) pairs are tested at once (numpy over S x K). A pair passes when
the segment is nearly parallel to the edge (angle gate), both its end points lie near the edge's
line (distance gate), the sensor is on the edge's outward side (a wall is seen from the street,
never through the building), and the segment overlaps the edge along its length. A segment whose
best pair is closely followed by another edge that is *not* on the same line (a parallel facade
set back, a courtyard wall) is ambiguous and dropped: a wrong match pulls harder than a missing
one. Finally each edge takes at most one segment (best cost first).

Rejection reasons are counted per segment, naming the first gate no candidate passed.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..config.buildings import AssociationConfig

__all__ = ["AssociationResult", "associate", "REASONS"]

REASONS = ("no prior edge nearby", "angle gate", "distance gate", "facing away", "no overlap", "ambiguous",
           "edge already matched")


@dataclass(frozen=True)
class AssociationResult:
    """Accepted pairs: ``segment`` (A,) and ``edge`` (A,) indices, ``cost`` (A,) mean end-point distance (m);
    ``counts`` holds 'accepted' and one key per rejection reason."""

    segment: np.ndarray
    edge: np.ndarray
    cost: np.ndarray
    counts: Counter = field(default_factory=Counter)

    def __len__(self) -> int:
        return int(len(self.segment))

    def pairs(self) -> tuple[tuple[int, int], ...]:
        return tuple(zip(self.segment.tolist(), self.edge.tolist()))


def _empty(counts: Counter) -> AssociationResult:
    return AssociationResult(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), counts)


def associate(a_w: np.ndarray, b_w: np.ndarray, sensor_xy: np.ndarray, edges_w: np.ndarray,
              edge_ids: np.ndarray, cfg: AssociationConfig, max_distance: Optional[np.ndarray] = None) -> AssociationResult:
    """Match world-frame segments (end points ``a_w``, ``b_w``: (S, 2)) to candidate edges.

    ``edges_w`` (K, 4) are the candidate prior edges already moved into the world frame (map offset
    applied), material on the left so the outward normal is (dy, -dx); ``edge_ids`` (K,) their
    indices in the prior, which the result reports. ``max_distance`` (K,) replaces the fixed
    distance gate per edge (a tracker's gate, wider where its prediction is unsure).
    """
    counts: Counter = Counter()
    S, K = len(a_w), len(edges_w)
    if S == 0:
        return _empty(counts)
    if K == 0:
        counts["no prior edge nearby"] += S
        return _empty(counts)
    ea, eb = edges_w[:, :2], edges_w[:, 2:]
    ed = eb - ea
    elen = np.hypot(ed[:, 0], ed[:, 1])
    eu = ed / elen[:, None]
    en = np.column_stack([eu[:, 1], -eu[:, 0]])  # outward normal
    sd = b_w - a_w
    slen = np.hypot(sd[:, 0], sd[:, 1])
    su = sd / np.maximum(slen, 1e-12)[:, None]
    # S x K tests
    cosang = np.abs(su @ eu.T)
    ok_angle = cosang >= np.cos(np.radians(cfg.max_angle_deg))
    da = np.einsum("skj,kj->sk", a_w[:, None, :] - ea[None], en)
    db = np.einsum("skj,kj->sk", b_w[:, None, :] - ea[None], en)
    dist = np.maximum(np.abs(da), np.abs(db))
    ok_dist = dist <= (cfg.max_distance if max_distance is None else np.asarray(max_distance, float)[None, :])
    facing = (((np.asarray(sensor_xy)[None, :] - ea) * en).sum(1) > 0)[None, :]
    ok_face = np.broadcast_to(facing, (S, K)) if cfg.check_facing else np.ones((S, K), bool)
    ta = np.einsum("skj,kj->sk", a_w[:, None, :] - ea[None], eu)
    tb = np.einsum("skj,kj->sk", b_w[:, None, :] - ea[None], eu)
    lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
    inter = np.clip(np.minimum(hi, elen[None] + cfg.overlap_margin) - np.maximum(lo, -cfg.overlap_margin), 0, None)
    ok_overlap = inter >= cfg.min_overlap * np.maximum(hi - lo, 1e-9)
    cost = 0.5 * (np.abs(da) + np.abs(db))
    # count each failing segment once, under the first gate none of its candidates passed
    valid = np.ones((S, K), bool)
    alive = np.ones(S, bool)
    for name, gate in (("angle gate", ok_angle), ("distance gate", ok_dist), ("facing away", ok_face),
                       ("no overlap", ok_overlap)):
        valid &= gate
        failed = alive & ~valid.any(axis=1)
        counts[name] += int(failed.sum())
        alive &= ~failed
    if not alive.any():
        return _empty(counts)
    c = np.where(valid, cost, np.inf)
    has = valid.any(axis=1)
    best = np.argmin(c, axis=1)
    seg_idx = np.flatnonzero(has)
    keep = []
    for s in seg_idx:  # ambiguity: a close second that is not on the best edge's line
        kb = best[s]
        others = np.flatnonzero(valid[s] & (c[s] <= c[s, kb] + cfg.ambiguity_margin))
        others = others[others != kb]
        if len(others):
            off = np.abs(((ea[others] - ea[kb]) * en[kb]).sum(1))
            par = np.abs(eu[others] @ eu[kb]) >= np.cos(np.radians(cfg.max_angle_deg))
            if np.any(~(par & (off <= cfg.collinear_tol))):
                counts["ambiguous"] += 1
                continue
        keep.append(s)
    keep = np.asarray(keep, np.int64)
    if not len(keep):
        return _empty(counts)
    kb = best[keep]
    kc = c[keep, kb]
    if cfg.one_to_one:
        order = np.argsort(kc, kind="stable")
        _, first = np.unique(kb[order], return_index=True)
        taken = np.zeros(len(order), bool)
        taken[first] = True
        counts["edge already matched"] += int((~taken).sum())
        sel = np.sort(order[taken])
        keep, kb, kc = keep[sel], kb[sel], kc[sel]
    counts["accepted"] += int(len(keep))
    return AssociationResult(keep, np.asarray(edge_ids)[kb].astype(np.int64), kc, counts)
