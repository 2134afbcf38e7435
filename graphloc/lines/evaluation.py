"""ATE over a simulated GNSS outage beside the whole-run ATE, and building priors from outlines.

The simulator's manifest gives the outage as an arc-length window along the drive
(``stats.gnss.outage_window_m``); the ground-truth trajectory's cumulative planar path length
turns that into the times the estimate is judged over. Errors are not aligned (``align='none'``):
the world is fixed by GNSS and the map, and an alignment would hide exactly the drift that an
outage causes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np
import shapely

from ..eval.metrics import associate
from ..geo import Datum
from ..types import Trajectory

__all__ = ["outage_window_times", "outage_ate", "prior_from_polygons"]


def _manifest(manifest: dict | str | Path) -> dict:
    if isinstance(manifest, (str, Path)):
        return json.loads(Path(manifest).read_text())
    return manifest


def outage_window_times(gt: Trajectory, manifest: dict | str | Path) -> Optional[tuple[float, float]]:
    """(t0, t1) on the ground truth's clock of the manifest's GNSS outage, or None if the log had none."""
    m = _manifest(manifest)
    w = (m.get("stats", {}).get("gnss") or {}).get("outage_window_m")
    if not w:
        return None
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(gt.positions[:, :2], axis=0).T))])
    t0, t1 = np.interp([float(w[0]), float(w[1])], s, gt.timestamps)
    return float(t0), float(t1)


def outage_ate(est: Trajectory, gt: Trajectory, manifest: dict | str | Path, max_dt: float = 0.01) -> dict[str, Any]:
    """``ate_rmse_m`` over the whole run and ``ate_outage_rmse_m`` over the outage alone (None if none)."""
    e, r = associate(est, gt, max_dt)
    err = np.linalg.norm(e.positions[:, :2] - r.positions[:, :2], axis=1)
    err3 = np.linalg.norm(e.positions - r.positions, axis=1)
    out: dict[str, Any] = {"ate_rmse_m": float(np.sqrt(np.mean(err3 ** 2))),
                           "ate_horizontal_rmse_m": float(np.sqrt(np.mean(err ** 2))),
                           "ate_outage_rmse_m": None, "ate_outage_horizontal_rmse_m": None,
                           "outage_window_s": None, "outage_poses": 0}
    win = outage_window_times(gt, manifest)
    if win is not None:
        sel = (e.timestamps >= win[0]) & (e.timestamps <= win[1])
        out["outage_window_s"] = list(win)
        out["outage_poses"] = int(sel.sum())
        if sel.any():
            out["ate_outage_rmse_m"] = float(np.sqrt(np.mean(err3[sel] ** 2)))
            out["ate_outage_horizontal_rmse_m"] = float(np.sqrt(np.mean(err[sel] ** 2)))
            out["ate_outage_max_m"] = float(err3[sel].max())
    return out


def prior_from_polygons(polygons: list, datum: Datum, heights: Optional[np.ndarray] = None, rdp_eps: float = 0.3,
                        source: str = "graphloc.lines (polygons)"):
    """A :class:`priors.BuildingPrior` from ENU (Multi)Polygons, through the priors package's own edge code."""
    from priors import BuildingPrior, PriorData
    from priors.lines import densify_outlines, facade_edges

    polys = np.array([p if p.geom_type == "MultiPolygon" else shapely.MultiPolygon([p]) for p in polygons], dtype=object)
    n = len(polys)
    edges, eb = facade_edges(polys, rdp_eps)
    pts, pb = densify_outlines(polys, 0.5)
    data = PriorData(datum=datum, polygons=polys, osm_id=np.arange(n, dtype=np.int64), osm_type=np.array(["way"] * n),
                     kind=np.array(["building"] * n), height=np.full(n, 9.0) if heights is None else np.asarray(heights),
                     height_source=np.array(["default"] * n), n_parts=np.zeros(n, np.int32), edges=edges,
                     edge_building=eb, points=pts, point_building=pb, provenance={"source": source, "reader": source},
                     params={"rdp_eps": rdp_eps, "spacing": 0.5})
    return BuildingPrior(data)
