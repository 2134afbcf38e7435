"""How far each building's published outline is off, as one run's matched facades show it.

Why a translation per building: the map's own error is mostly one shift per outline (a footprint traced
from an aerial image that was a little off there), which is also how the simulator's published map and
the line factor's ``building_sigma`` model it. A mapper fixing the map moves an outline as a whole.

From one run, each match of a scan segment to a published edge gives one observation: the signed
distance ``d`` along the edge's normal ``n`` from the published edge to the segment, where the optimised
pose puts it. If the outline is off by ``s``, the wall really is at ``-n . s`` from it: ``d = -n . s``
plus the pose's error. A building's shift is the least-squares ``s`` over its observations. Only the
directions its matched walls face are measured (one street-facing wall fixes only the shift across it):
an axis counts as observed when at least ``min_share`` of the observations constrain it, and the shift
along an axis nobody observed is reported as 0 with the axis left out.

Two frames, because they answer different questions:

- ``world``: published minus true in the world frame, what a mapper would correct. Its error is the
  run's absolute pose error (GNSS-limited), common to every building the run saw.
- ``relative``: against the area's estimated map offset (the edges moved into the world by it, as the
  line factors see them). This is the building's own tracing error; the common part is left to the
  area offset the summary reports.

Observations are per (keyframe, segment), not per point: one segment's points share its fit.
Two outlier passes (3 robust sigmas, from the median absolute residual) drop a segment matched to the
wrong wall of the right building. Consecutive keyframes' pose errors are correlated, so the count of
observations is no measure of a run's precision: across runs the table weights each run once
(:mod:`graphloc.fleet.building_table`), and the spread between runs is the figure to trust.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

__all__ = ["ShiftFit", "fit_shift", "observed_axes", "run_building_shifts", "FORMAT"]

FORMAT = "graphloc.building_shifts/1"


@dataclass
class ShiftFit:
    """One building's shift from one set of observations."""

    shift: np.ndarray  # (2,) published minus true, m; 0 along unobserved axes
    direction: np.ndarray  # (2, 2): unit normal directions' share matrix, mean of n n^T (trace 1)
    axes: np.ndarray  # (k, 2) observed unit axes, k in {1, 2}
    n_obs: int
    n_used: int
    rms_m: float  # residual RMS of the observations used

    def to_dict(self) -> dict[str, Any]:
        return {"shift_m": [float(v) for v in self.shift], "direction_share": self.direction.tolist(),
                "axes": self.axes.tolist(), "observations": self.n_obs, "used": self.n_used, "rms_m": self.rms_m}


def observed_axes(direction: np.ndarray, min_share: float) -> np.ndarray:
    """The eigen-axes of a direction-share matrix holding at least ``min_share`` of it, as rows."""
    w, v = np.linalg.eigh(0.5 * (direction + direction.T))
    keep = w >= min_share * max(float(w.sum()), 1e-12)
    return v[:, keep].T[::-1]


def _solve(n: np.ndarray, d: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Least-squares shift within the span of ``axes`` (``d = -n . s``)."""
    B = axes.T  # (2, k)
    A = n @ B  # (K, k)
    c, *_ = np.linalg.lstsq(A, -d, rcond=None)
    return B @ c


def fit_shift(normals: np.ndarray, d: np.ndarray, *, min_share: float = 0.1, min_obs: int = 3,
              floor_m: float = 0.05) -> Optional[ShiftFit]:
    """The shift ``s`` with ``d = -n . s`` from (K, 2) unit ``normals`` and (K,) signed distances ``d``.

    None with fewer than ``min_obs`` finite observations. ``floor_m`` keeps the outlier pass from
    dropping good observations when the scatter is tiny (the scan's own noise is ~1-2 cm).
    """
    n = np.asarray(normals, float)
    d = np.asarray(d, float)
    ok = np.isfinite(d) & np.all(np.isfinite(n), axis=1)
    n, d = n[ok], d[ok]
    if len(d) < min_obs:
        return None
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    share = n.T @ n / len(n)
    axes = observed_axes(share, min_share)
    s = _solve(n, d, axes)
    r = d + n @ s
    use = np.ones(len(d), bool)
    for _ in range(2):  # trim, refit, trim again: a wrong wall pulls the first fit only part of the way
        scale = max(1.4826 * float(np.median(np.abs(r[use]))), floor_m)
        keep = np.abs(r) <= 3.0 * scale
        if keep.sum() < min_obs or np.array_equal(keep, use):
            break
        use = keep
        share = n[use].T @ n[use] / use.sum()
        axes = observed_axes(share, min_share)
        s = _solve(n[use], d[use], axes)
        r = d + n @ s
    rms = float(np.sqrt(np.mean(r[use] ** 2)))
    return ShiftFit(s, share, axes, int(len(d)), int(use.sum()), rms)


def _normals(edges: np.ndarray) -> np.ndarray:
    t = edges[:, 2:] - edges[:, :2]
    n = np.column_stack([t[:, 1], -t[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def run_building_shifts(frontend, values, *, min_share: float = 0.1, min_obs: int = 3, rows=None) -> dict[str, Any]:
    """Every matched building's shift in this run (``frontend``: a BuildingLinesFrontend after its last
    round), in both frames, keyed by the prior's building row and OSM id. ``rows``: the frontend's
    :func:`graphloc.lines.export.matched_segments`, when the caller already walked them."""
    from .export import matched_segments

    prior = frontend.prior
    rows = matched_segments(frontend, values) if rows is None else rows
    out: dict[str, Any] = {"format": FORMAT, "min_share": min_share, "min_observations": min_obs, "buildings": []}
    if prior is None or not rows:
        return out
    edge = np.array([p["edge"] for p, _, _ in rows], np.int64)
    kf = np.array([p["keyframe"] for p, _, _ in rows], np.int64)
    seg_mid = np.array([s.mean(0) for _, s, _ in rows])
    e_rel = np.array([e.reshape(4) for _, _, e in rows])
    e_pub = prior.edges[edge]
    n_pub, n_rel = prior.normals[edge], _normals(e_rel)  # the published edges' own, and the moved edges'
    d_world = np.einsum("ij,ij->i", seg_mid - e_pub[:, :2], n_pub)
    d_rel = np.einsum("ij,ij->i", seg_mid - e_rel[:, :2], n_rel)
    data = prior.data
    building = data.edge_building[edge]
    for b in np.unique(building):
        sel = building == b
        fw = fit_shift(n_pub[sel], d_world[sel], min_share=min_share, min_obs=min_obs)
        fr = fit_shift(n_rel[sel], d_rel[sel], min_share=min_share, min_obs=min_obs)
        if fw is None or fr is None:
            continue
        out["buildings"].append({
            "row": int(b), "osm_id": f"{data.osm_type[b]}/{int(data.osm_id[b])}",
            "keyframes": int(len(np.unique(kf[sel]))), "world": fw.to_dict(), "relative": fr.to_dict()})
    return out
