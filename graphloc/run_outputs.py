"""Everything `graphloc optimise` leaves in its output folder, written from a PipelineResult.

- ``trajectory.tum`` / ``.kitti`` / ``.geojson``: a pose for every LiDAR scan (every odometry message when
  there is no LiDAR; the keyframes when neither: ``PipelineResult.dense_trajectory``), with its datum;
- ``keyframes.tum``: the graph's keyframe poses alone;
- ``config.yaml``: the resolved config the run used, every field (``-c`` it to repeat the run);
- ``summary.json`` and ``report.html``; with a reference, the absolute and the SE3-aligned ATE.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from .eval.evaluate import ate_figures, ate_lines, public
from .eval.frames import express_in
from .eval.report import factor_residuals, write_report
from .io.trajectory_files import write_trajectory
from .types import Trajectory

__all__ = ["ATE_MAX_DT_S", "config_yaml", "write_config", "write_run_outputs"]

ATE_MAX_DT_S = 0.05  # pairing a pose with the nearest reference pose (the simulator's ground truth is 200 Hz)


def _stray_fieldinfo(v: Any) -> Optional[Any]:
    """A field default left as a FieldInfo (a stray comma after ``Field(...)`` makes the default a tuple holding
    one): the value it meant, else None."""
    from pydantic.fields import FieldInfo

    if isinstance(v, tuple) and len(v) == 1:
        v = v[0]
    return v if isinstance(v, FieldInfo) else None


def _plain(model, data: dict) -> dict:
    """``data`` (``model``'s JSON dump) with every stray FieldInfo default written as the default it meant."""
    from pydantic import BaseModel

    for name in type(model).model_fields:
        v = getattr(model, name)
        if isinstance(v, BaseModel):
            _plain(v, data[name])
        elif (fi := _stray_fieldinfo(v)) is not None:
            data[name] = fi.default
    return data


def config_yaml(cfg, sensors: Optional[Sequence[str]] = None, header: str = "") -> str:
    """``cfg`` (every field, defaults included) as YAML that ``load_config`` reads back; ``sensors``
    becomes ``sensors.default``, so the same command without ``--sensors`` fuses the same sensors."""
    import yaml

    data = _plain(cfg, cfg.model_dump(mode="json", fallback=lambda v: None, warnings=False))
    if sensors is not None:
        data["sensors"]["default"] = list(sensors)
    body = yaml.safe_dump(data, sort_keys=False, default_flow_style=False, allow_unicode=True)
    return "".join(f"# {ln}\n" if ln else "#\n" for ln in header.splitlines()) + body


def _differences(a, b, path: str = "") -> list[str]:
    """Dotted paths of the fields where two configs differ (values compared as Python objects)."""
    from pydantic import BaseModel

    if isinstance(a, BaseModel) and type(a) is type(b):
        out: list[str] = []
        for name in type(a).model_fields:
            out += _differences(getattr(a, name), getattr(b, name), f"{path}{name}.")
        return out
    return [] if a == b else [path.rstrip(".")]


def write_config(cfg, path: Path, sensors: Optional[Sequence[str]] = None, header: str = "") -> list[str]:
    """Write ``config.yaml`` and read it back; the fields that did not come back as the run held them."""
    from .config import load_config

    path.write_text(config_yaml(cfg, sensors, header))
    back = load_config(path)
    want = cfg.model_copy(deep=True)
    if sensors is not None:
        want.sensors.default = list(sensors)
    return _differences(want, back)


def _reference_for_route(traj: Trajectory, reference: Trajectory, fig: dict) -> tuple[str, np.ndarray]:
    """The reference drawn in the run's own frame (buildings and fixes are in it)."""
    if traj.datum is not None and reference.datum is not None:
        return "ground truth", express_in(reference, traj.datum).positions
    if traj.datum is None and reference.datum is not None:  # the estimate's frame is its own: undo the alignment
        T = fig["_results"]["se3"].transform
        Ti = np.linalg.inv(T)
        return "ground truth (SE3-aligned onto the estimate)", (Ti[:3, :3] @ reference.positions.T).T + Ti[:3, 3]
    return "ground truth", reference.positions


def write_run_outputs(result, out: Path, extra: Optional[dict[str, Any]] = None,
                      reference: Optional[Trajectory] = None, buildings=(), config=None,
                      sensors: Optional[Sequence[str]] = None, config_header: str = "") -> dict[str, Any]:
    """Trajectory (TUM, KITTI, GeoJSON when a datum exists) at every scan, keyframes.tum, config.yaml (when
    ``config`` is given: the run's resolved config), summary.json, report.html.

    With a ``reference`` (carrying its datum: ``graphloc.eval.frames.with_reference_datum``), the dense
    trajectory is put into the reference's frame and scored: absolute and SE3-aligned ATE. A reference that
    cannot be related to the run's frame is a ValueError before anything is written.
    """
    out = Path(out)
    traj = result.dense_trajectory()
    keyframes = result.trajectory
    fig = ate_figures(traj, reference, max_dt=ATE_MAX_DT_S) if reference is not None else None
    out.mkdir(parents=True, exist_ok=True)
    files = {"tum": str(write_trajectory(traj, out / "trajectory.tum")),
             "kitti": str(write_trajectory(traj, out / "trajectory.kitti")),
             "keyframes_tum": str(write_trajectory(keyframes, out / "keyframes.tum"))}
    if traj.datum is not None:
        files["geojson"] = str(write_trajectory(traj, out / "trajectory.geojson"))
    elif (out / "trajectory.geojson").exists():  # an earlier run's, in a folder used again: not this run's poses
        (out / "trajectory.geojson").unlink()
    summary = result.summary()
    summary["n_poses"] = len(traj)
    summary.update(extra or {})
    errors = None
    if config is not None:
        files["config"] = str(out / "config.yaml")
        lost = write_config(config, out / "config.yaml", sensors, config_header)
        summary["config_not_round_tripped"] = lost
    if fig is not None:
        summary["ate"] = public(fig)
        summary["ate_absolute_rmse_m"] = fig["absolute"]["rmse"] if fig["absolute"] else None
        summary["ate_se3_rmse_m"] = fig["se3"]["rmse"] if fig["se3"] else None
        summary["ate_headline"] = fig["headline"]
        head = fig["_results"][fig["headline"]]
        label = dict(ate_lines(fig))
        errors = (head.aligned.timestamps, head.errors, next(iter(label)).removesuffix(" RMSE"))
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
    ref_track = _reference_for_route(traj, reference, fig) if reference is not None else None
    write_report(out / "report.html", summary, traj, res, buildings=buildings, fixes=fixes, reference=ref_track,
                 errors=errors, ate_rows=ate_lines(fig) if fig is not None else None)
    files["summary"] = str(out / "summary.json")
    files["report"] = str(out / "report.html")
    return summary
