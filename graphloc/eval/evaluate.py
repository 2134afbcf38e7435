"""One call that runs every metric that applies to an estimate and a reference.

The CLI's ``graphloc eval`` is a thin wrapper over ``evaluate``; a Python user gets the same
figures as a dict (evo's split between library and command line).

Frames first (``graphloc.eval.frames.relate``): an estimate at another datum than its reference is
re-expressed at the reference's datum before anything is compared; the absolute trajectory error (no
alignment, the figure for a world-anchored run) and the SE3-aligned one are both reported, each split
into horizontal and vertical and, along the reference heading, longitudinal and lateral.

Then the poses (``graphloc.eval.overlap``): each track in time order (a repeated stamp or one going
backwards is dropped and counted under ``rejected``), every metric on the span both cover (``overlap``:
how much of the reference that is), the ordered-NN distance on both tracks cut to that span and, when
thinned, thinned on one time grid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..types import Trajectory
from . import metrics as M
from .frames import FrameRelation, relate
from .overlap import crop, in_time_order, thin_common, time_overlap

__all__ = ["ate_figures", "ate_lines", "error_series", "evaluate", "evaluate_relations", "load_estimate", "overlap_lines", "public"]

_LABELS = {"absolute": "ATE absolute (no alignment)", "se3": "ATE SE3-aligned", "sim3": "ATE Sim3-aligned"}


def _reference_heading(ref: Trajectory) -> tuple[np.ndarray, str]:
    """Unit horizontal heading per reference pose (NaN where there is none), and where it came from.

    The reference's body x axis when it has orientations; for a position-only reference (every rotation
    the identity: a GNSS track) the direction of travel between its neighbouring positions.
    """
    R = ref.rotations
    if len(R) and not np.allclose(R, np.eye(3), atol=1e-12):
        h, source = R[:, :2, 0].copy(), "orientation"
        small = np.linalg.norm(h, axis=1) < 1e-3  # pointing (nearly) straight up or down
    else:
        h, source = (np.gradient(ref.positions[:, :2], axis=0) if len(ref) > 1 else np.zeros((len(ref), 2))), "travel"
        small = np.linalg.norm(h, axis=1) < 1e-6  # standing still
    n = np.linalg.norm(h, axis=1)
    h = h / np.where(n > 0, n, 1.0)[:, None]
    h[small] = np.nan
    return h, source


def _error_parts(res: M.AteResult) -> dict[str, Any]:
    """evo's statistics of the 3D error, and of its horizontal, vertical, longitudinal and lateral parts."""
    d = res.aligned.positions - res.reference.positions  # estimate minus reference, in the reference's frame
    out: dict[str, Any] = res.stats.to_dict()
    out["horizontal"] = M.ErrorStats.of(np.linalg.norm(d[:, :2], axis=1)).to_dict()
    out["vertical"] = M.ErrorStats.of(np.abs(d[:, 2])).to_dict()
    h, source = _reference_heading(res.reference)
    ok = np.all(np.isfinite(h), axis=1)
    if res.reference.path_length() > 1.0 and ok.sum() >= max(2, len(ok) // 2):  # a drive, not a standstill
        lon = np.einsum("ij,ij->i", d[ok, :2], h[ok])
        lat = d[ok, 1] * h[ok, 0] - d[ok, 0] * h[ok, 1]  # positive: estimate left of the reference
        out["longitudinal"] = M.ErrorStats.of(np.abs(lon)).to_dict()
        out["lateral"] = M.ErrorStats.of(np.abs(lat)).to_dict()
        out["heading_from"] = source
    else:
        out["longitudinal"] = out["lateral"] = None
        out["heading_from"] = None
    return out


def error_series(res: M.AteResult) -> dict[str, np.ndarray]:
    """Per matched pose: the horizontal error, the signed vertical (estimate minus reference), and, along the
    reference's heading, the signed longitudinal (+: ahead) and lateral (+: left) errors (NaN where the heading
    is undefined: standing still). What report.html plots; ``_error_parts`` gives their statistics."""
    d = res.aligned.positions - res.reference.positions
    h, _ = _reference_heading(res.reference)
    return {"horizontal": np.linalg.norm(d[:, :2], axis=1), "vertical": d[:, 2],
            "longitudinal": np.einsum("ij,ij->i", d[:, :2], h), "lateral": d[:, 1] * h[:, 0] - d[:, 0] * h[:, 1]}


def ate_figures(est: Trajectory, ref: Trajectory, max_dt: float = 0.01, extra_align: Optional[str] = None,
                matched: bool = False, relation: Optional[FrameRelation] = None) -> dict[str, Any]:
    """The absolute (no alignment) and SE3-aligned ATE of ``est`` against ``ref``, frames related first.

    ``est`` is put into ``ref``'s frame by :func:`graphloc.eval.frames.relate` unless ``relation`` says it
    already is. ``headline`` names the figure that counts: the absolute one for a world-anchored estimate
    (it has a datum), the aligned one for a run with no world frame, whose absolute error is only labelled
    as such (or withheld when the reference is at a datum and the estimate is not). ``extra_align``
    ('sim3') adds that alignment too. Keys ``_results`` (the ``AteResult`` objects) are for callers' plots.
    """
    if relation is None:
        est, relation = relate(est, ref)
    ordered: dict[str, Any] = {}
    if not matched:  # the caller's pairs are taken as given; else both tracks in time order first, counted
        est, rej_e = in_time_order(est, "estimate")
        ref, rej_r = in_time_order(ref, "reference")
        ordered = {"overlap": time_overlap(est, ref, max_dt).to_dict(),
                   "rejected": {"estimate": dict(rej_e.counts), "reference": dict(rej_r.counts)}}
    e, r = (est, ref) if matched else M.associate(est, ref, max_dt)
    results: dict[str, M.AteResult] = {}
    out: dict[str, Any] = {"headline": "absolute" if relation.world_anchored else "se3", "frames": relation.to_dict(),
                           "n_matched": len(e), **ordered}
    if relation.absolute:
        results["absolute"] = M.ate(e, r, align="none", matched=True)
        out["absolute"] = _error_parts(results["absolute"])
    else:
        out["absolute"] = None
    out["absolute_unavailable"] = None if relation.absolute else relation.reason
    try:
        results["se3"] = M.ate(e, r, align="se3", matched=True)
        out["se3"], out["se3_unavailable"] = _error_parts(results["se3"]), None
    except ValueError as exc:  # degenerate geometry (every position on a line): Umeyama has no unique answer
        if out["absolute"] is None:
            raise
        out["se3"], out["se3_unavailable"], out["headline"] = None, str(exc), "absolute"
    if extra_align == "sim3":
        results["sim3"] = M.ate(e, r, align="sim3", matched=True)
        out["sim3"] = _error_parts(results["sim3"])
        out["sim3"]["scale"] = results["sim3"].scale
    out["_results"] = results
    return out


def _part_rows(label: str, p: Optional[dict[str, Any]], why: Optional[str]) -> list[tuple[str, str]]:
    if p is None:
        return [(f"{label} RMSE", f"- ({why})")]
    rows = [(f"{label} RMSE", f"{p['rmse']:.4f} m"),
            ("  horizontal / vertical RMSE", f"{p['horizontal']['rmse']:.4f} / {p['vertical']['rmse']:.4f} m")]
    if p.get("longitudinal"):
        rows.append(("  longitudinal / lateral RMSE", f"{p['longitudinal']['rmse']:.4f} / {p['lateral']['rmse']:.4f} m"))
    return rows


def ate_lines(fig: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, figure) rows of an ``ate_figures`` result, the headline first: what the console and report show."""
    abs_label = _LABELS["absolute"]
    if not fig["frames"]["world_anchored"]:  # the reason is in fig["frames"]["reason"]
        abs_label = "ATE absolute (unaligned, no datum)"
    absolute = _part_rows(abs_label, fig["absolute"], fig["absolute_unavailable"])
    se3 = _part_rows(_LABELS["se3"], fig["se3"], fig.get("se3_unavailable"))
    rows = absolute + se3 if fig["headline"] == "absolute" else se3 + absolute
    if "sim3" in fig:
        rows += _part_rows(_LABELS["sim3"], fig["sim3"], None) + [("  scale", f"{fig['sim3']['scale']:.6f}")]
    return rows + overlap_lines(fig)


def overlap_lines(fig: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, text) rows saying which part of the reference was compared and which poses were dropped."""
    rows = []
    ov = fig.get("overlap")
    if ov is not None:
        rows.append(("overlap with the reference", f"{100 * ov['reference_fraction']:.1f} % of its time span "
                     f"({max(0.0, ov['seconds']):.1f} s; {ov['reference_poses']} of {ov['n_ref']} reference poses, "
                     f"{ov['estimate_poses']} of {ov['n_est']} estimate poses)"))
    for side, counts in (fig.get("rejected") or {}).items():
        if counts:
            kept = " (the first pose at a stamp kept)" if "duplicate_stamp" in counts else ""
            rows.append((f"{side} poses dropped", ", ".join(f"{why} x{n}" for why, n in sorted(counts.items())) + kept))
    return rows


def public(fig: dict[str, Any]) -> dict[str, Any]:
    """An ``ate_figures`` result without its result objects (what goes into JSON)."""
    return {k: v for k, v in fig.items() if not k.startswith("_")}


def evaluate(est: Trajectory, ref: Trajectory, align: str = "se3", max_dt: float = 0.01,
             rpe_delta: float = 1, rpe_unit: str = "frames") -> dict[str, Any]:
    """ATE (absolute and SE3-aligned), RPE, KITTI and RIT segment errors on time-matched poses; ordered-NN.

    ``est`` is first put into ``ref``'s frame (``frames.relate``: re-expressed at the reference's datum;
    a ValueError when the reference has no datum and the estimate has one). ``align`` picks the figure
    under ``ate_m`` and the positions the ordered-NN distance uses; ``ate`` holds both ATE figures.
    """
    M._check_align(align)
    est, rej_e = in_time_order(est, "estimate")
    ref, rej_r = in_time_order(ref, "reference")
    est, relation = relate(est, ref)
    if align == "none" and not relation.absolute:
        raise ValueError(f"no unaligned comparison: {relation.reason}; use an alignment (se3 or sim3)")
    ov = time_overlap(est, ref, max_dt)
    out: dict[str, Any] = {"align": align, "n_est": len(est), "n_ref": len(ref), "overlap": ov.to_dict(),
                           "rejected": {"estimate": dict(rej_e.counts), "reference": dict(rej_r.counts)}}
    e, r = M.associate(est, ref, max_dt)
    fig = ate_figures(e, r, matched=True, relation=relation, extra_align="sim3" if align == "sim3" else None)
    fig["overlap"], fig["rejected"] = out["overlap"], out["rejected"]
    key = "absolute" if align == "none" else align
    if key not in fig["_results"]:
        raise ValueError(fig["se3_unavailable"])
    res = fig["_results"][key]
    out["n_matched"] = len(e)
    out["ate_m"] = res.stats.to_dict()
    out["ate"] = public(fig)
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
    # the ordered NN needs no shared stamps, but it gets the same span as the rest, and one thinning for both
    a = crop(est if align == "none" else est.transformed(res.transform, res.scale), ov)
    a, b, width = thin_common(a, crop(ref, ov), 3000)  # keeps the O(N*M) assignment bounded on long logs
    nn, _ = M.ordered_nn_distance(a.positions, b.positions)
    out["ordered_nn_m"] = nn.to_dict()
    out["ordered_nn_poses"] = {"estimate": len(a), "reference": len(b), "thinning_bin_s": width}
    return out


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
