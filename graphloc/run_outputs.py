"""Everything `graphloc optimise` leaves in its output folder, written from a PipelineResult."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .eval import metrics as M
from .eval.report import factor_residuals, write_report
from .io.trajectory_files import write_trajectory
from .types import Trajectory

__all__ = ["write_run_outputs"]


def write_run_outputs(result, out: Path, extra: Optional[dict[str, Any]] = None,
                      reference: Optional[Trajectory] = None, buildings=()) -> dict[str, Any]:
    """Trajectory (TUM, KITTI, and GeoJSON when a datum exists), summary.json, report.html."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    traj = result.trajectory
    files = {"tum": str(write_trajectory(traj, out / "trajectory.tum")),
             "kitti": str(write_trajectory(traj, out / "trajectory.kitti"))}
    if traj.datum is not None:
        files["geojson"] = str(write_trajectory(traj, out / "trajectory.geojson"))
    summary = result.summary()
    summary.update(extra or {})
    errors = None
    if reference is not None:
        a = M.ate(traj, reference, align="none", max_dt=0.05)
        summary["ate_rmse_m"] = a.stats.rmse
        summary["ate_m"] = a.stats.to_dict()
        errors = (a.aligned.timestamps, a.errors)
    fixes = None
    for fe in result.frontends.values():  # each frontend writes its own files (maps, cone map, matched lines)
        got = fe.export(result.graph, result.values, out, traj.datum)
        files.update(got.files)
        summary.update(got.summary)
        if got.report.get("fixes") is not None:
            fixes = got.report["fixes"]
    fronts = {}
    for name, fe in result.frontends.items():
        try:
            fronts[name] = json.loads(json.dumps(fe.summary(), default=float))
        except (TypeError, ValueError) as exc:  # a summary that cannot be written is reported, not fatal
            fronts[name] = {"error": f"summary not serialisable: {exc}"}
    summary["frontends"] = fronts
    summary["files"] = files
    res = factor_residuals(result.graph, result.values)
    summary["residual_rms_sigma"] = {k: float(np.sqrt(np.mean(v**2))) for k, v in res.items() if len(v)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    write_report(out / "report.html", summary, traj, res, buildings=buildings, fixes=fixes, reference=reference, errors=errors)
    files["summary"] = str(out / "summary.json")
    files["report"] = str(out / "report.html")
    return summary
