"""One call that runs every metric that applies to an estimate and a reference.

The CLI's ``graphloc eval`` is a thin wrapper over ``evaluate``; a Python user gets the same
figures as a dict (evo's split between library and command line).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..types import Trajectory
from . import metrics as M

__all__ = ["evaluate", "evaluate_relations", "load_estimate"]


def evaluate(est: Trajectory, ref: Trajectory, align: str = "se3", max_dt: float = 0.01,
             rpe_delta: float = 1, rpe_unit: str = "frames") -> dict[str, Any]:
    """ATE, RPE, KITTI and RIT segment errors on time-matched poses; ordered-NN on all positions."""
    out: dict[str, Any] = {"align": align, "n_est": len(est), "n_ref": len(ref)}
    e, r = M.associate(est, ref, max_dt)
    res = M.ate(e, r, align=align, matched=True)
    out["n_matched"] = len(e)
    out["ate_m"] = res.stats.to_dict()
    out["alignment"] = {"transform": res.transform.tolist(), "scale": res.scale}
    rp = M.rpe(e, r, delta=rpe_delta, unit=rpe_unit, matched=True)
    out["rpe"] = {"delta": rp.delta, "unit": rp.unit, "translation_m": rp.translation.to_dict(),
                  "rotation_deg": rp.rotation_deg.to_dict()}
    length = r.path_length()
    out["reference_length_m"] = length
    step = max(1, len(r) // 2000)  # keep the segment count bounded on dense logs
    for name, lengths in (("kitti_relative", M.KITTI_SEGMENTS_M), ("rit_relative", M.RIT_SEGMENTS_M)):
        if length > min(lengths):
            out[name] = M.segment_relative_error(e, r, lengths, step=max(10, step), matched=True).to_dict()
        else:
            out[name] = None  # route shorter than the shortest segment
    a = est.positions if align == "none" else _aligned_all(est, res)
    b = ref.positions
    # subsample so the O(N*M) assignment stays bounded on long logs
    ka = max(1, int(np.ceil(len(a) / 3000)))
    kb = max(1, int(np.ceil(len(b) / 3000)))
    nn, _ = M.ordered_nn_distance(a[::ka], b[::kb])
    out["ordered_nn_m"] = nn.to_dict()
    return out


def _aligned_all(est: Trajectory, res: M.AteResult) -> np.ndarray:
    """All estimate positions under the alignment found on the matched ones."""
    return est.transformed(res.transform, res.scale).positions


def evaluate_relations(est: Trajectory, relations_path: str | Path, max_dt: float = 1e-3) -> dict[str, Any]:
    """The Kuemmerle relation error against a ``.relations`` file: read by ``io``, scored by ``metrics``."""
    from ..io.relations import read_relations

    rel = read_relations(relations_path)
    res = M.relation_error(est, rel, max_dt=max_dt)
    return {"relations": str(relations_path), **res.to_dict()}


def load_estimate(path: str | Path, fmt: Optional[str] = None) -> Trajectory:
    """A trajectory file, or a sensor log whose odometry track is taken as the estimate."""
    from ..core.rejections import LogReadError
    from ..io.trajectory_files import read_trajectory

    p = Path(path)
    try:
        return read_trajectory(p, fmt)
    except LogReadError:
        from ..io.odometry_track import odometry_trajectory
        from ..io.source import open_source

        try:
            src = open_source(p)
        except LogReadError:
            raise LogReadError(p, "neither a trajectory file (TUM, KITTI, CSV, GeoJSON) nor a known log") from None
        return odometry_trajectory(src)
