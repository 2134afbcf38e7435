"""report.html: what a person opens after a run — the route, its error, residuals, and every rejection.

One self-contained file (plots embedded as PNG) so it can be mailed or attached to an issue.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..types import Trajectory

__all__ = ["write_report", "factor_residuals", "residual_rms_per_dof"]


def factor_residuals(pg, values) -> dict[str, np.ndarray]:
    """Whitened residual norm sqrt(2 * error) of every live factor, grouped by sensor tag."""
    out: dict[str, list[float]] = {}
    for i in range(pg.graph.size()):
        f = pg.graph.at(i)
        if f is None or pg.tags[i].endswith(":removed"):
            continue
        out.setdefault(pg.tags[i], []).append(float(np.sqrt(max(0.0, 2.0 * f.error(values)))))
    return {k: np.asarray(v) for k, v in out.items()}


#: a factor dimension with a sigma this large (m or rad) measures nothing: it only keeps the system determined
FREE_SIGMA = 100.0


def _measured_dof(f) -> int:
    """How many dimensions of a factor measure something: its noise model's sigmas below FREE_SIGMA.

    A facade alignment leaves z, roll and pitch at sigma 1e3; counted, they would make a perfect model's
    whitened residual look like sqrt(6) per factor instead of sqrt(3)."""
    try:
        m = f.noiseModel()
    except AttributeError:  # not a noise-model factor
        return int(f.dim())
    base = m.noise() if hasattr(m, "noise") else m
    try:
        sig = np.sqrt(np.maximum(np.linalg.eigvalsh(np.asarray(base.covariance())), 0.0))
    except (AttributeError, RuntimeError):
        return int(f.dim())
    return max(1, int(np.sum(sig < FREE_SIGMA)))


def residual_rms_per_dof(pg, values, residuals: Optional[dict[str, np.ndarray]] = None) -> dict[str, float]:
    """Per sensor tag, sqrt(sum of 2 * error / sum of measured dimensions): 1 for a noise model that matches
    its data (a chi-square per degree of freedom), whatever each factor's dimension; above 1 overconfident.

    ``residuals``: :func:`factor_residuals` of the same graph and values, when the caller has them (each
    factor's error is then not evaluated a second time)."""
    res = residuals if residuals is not None else factor_residuals(pg, values)
    dof: dict[str, int] = {}
    for i in range(pg.graph.size()):
        f = pg.graph.at(i)
        if f is None or pg.tags[i].endswith(":removed"):
            continue
        dof[pg.tags[i]] = dof.get(pg.tags[i], 0) + _measured_dof(f)
    return {t: float(np.sqrt(np.sum(v ** 2) / dof[t])) for t, v in res.items() if dof.get(t)}


def _png(fig) -> str:
    from .report_figures import DPI

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def write_report(path: Path, summary: dict[str, Any], trajectory: Trajectory, residuals: dict[str, np.ndarray],
                 buildings: Sequence[np.ndarray] = (), fixes: Optional[np.ndarray] = None,
                 reference: Optional[tuple[str, np.ndarray]] = None,
                 errors: Optional[tuple[np.ndarray, dict[str, np.ndarray], str]] = None,
                 ate_rows: Optional[Sequence[tuple[str, str]]] = None, layers: Optional[dict[str, Any]] = None) -> Path:
    """``reference``: (label, positions in the run's frame); ``errors``: (times, parts, which ATE they are), the
    parts of ``graphloc.eval.evaluate.error_series``; ``ate_rows``: the labelled ATE figures, headline first
    (``graphloc.eval.evaluate.ate_lines``); ``layers``: what the frontends' exports add to the route
    (``fix_times``, ``fixes_refused``, ``matched_edges``)."""
    from .report_figures import error_figure, gnss_outages, residual_figure, route_figure

    layers = layers or {}
    t = trajectory.timestamps
    outages = gnss_outages(layers.get("fix_times"), float(t[0]), float(t[-1])) if len(t) else []
    parts = [f"<h1>graphloc optimise report</h1><p>{html.escape(str(summary.get('log', '')))}</p>"]
    parts.append("<h2>Summary</h2><table>")
    for key in ("n_keyframes", "n_poses", "final_position_enu", "scans_per_s", "sensors"):
        if key in summary:
            parts.append(f"<tr><th>{key}</th><td>{html.escape(str(summary[key]))}</td></tr>")
    parts.append("</table>")
    if ate_rows:
        parts.append("<h2>Trajectory error against the reference</h2><table>")
        for label, value in ate_rows:
            parts.append(f"<tr><th>{html.escape(label)}</th><td>{html.escape(value)}</td></tr>")
        parts.append("</table>")
        reason = (summary.get("ate") or {}).get("frames", {}).get("reason")
        if reason:
            parts.append(f"<p>{html.escape(reason)}</p>")
    loops = summary.get("loops") or {}
    fig = route_figure(trajectory.positions, t, reference, buildings, fixes, layers.get("fixes_refused"), outages,
                       loops.get("edges", []), layers.get("matched_edges"))
    parts.append(f"<h2>Route</h2><img src='data:image/png;base64,{_png(fig)}'/>")
    if outages:
        parts.append("<p>GNSS outages (no fix for longer than 10 fix intervals, at least 5 s): "
                     + ", ".join(f"{a - t[0]:.0f}-{b - t[0]:.0f} s" for a, b in outages) + "</p>")
    if errors is not None:
        et, eparts, elabel = errors
        fig = error_figure(et, eparts, elabel, outages)
        parts.append(f"<h2>Error along the route</h2><img src='data:image/png;base64,{_png(fig)}'/>")
    if loops.get("before_xy"):
        from .plots import loop_closure_figure

        parts.append("<h2>Loop closures</h2><table>")
        cands = loops.get("candidates", {})
        for label, value in (("local maps", loops.get("local_maps")), ("candidates", cands),
                             ("verified by registration", loops.get("verified")),
                             ("accepted by the graph", loops.get("accepted")), ("rejected", loops.get("rejected"))):
            parts.append(f"<tr><th>{label}</th><td>{html.escape(str(value))}</td></tr>")
        parts.append("</table>")
        before = np.asarray(loops["before_xy"], dtype=float)
        fig = loop_closure_figure(before, trajectory.positions[:, :2], loops.get("edges", []))
        parts.append(f"<img src='data:image/png;base64,{_png(fig)}'/>")
    if residuals:
        parts.append(f"<h2>Residuals</h2><img src='data:image/png;base64,{_png(residual_figure(residuals))}'/>")
    parts.append("<h2>Rejected measurements</h2><table><tr><th>source</th><th>reason</th><th>count</th></tr>")
    n_rows = 0
    for source, reasons in summary.get("rejected", {}).items():
        for reason, n in sorted(reasons.items()):
            parts.append(f"<tr><td>{html.escape(source)}</td><td>{html.escape(reason)}</td><td>{n}</td></tr>")
            n_rows += 1
    if not n_rows:
        parts.append("<tr><td colspan=3>none</td></tr>")
    parts.append("</table><h2>Factors</h2><table>")
    for tag, n in sorted(summary.get("factors", {}).items()):
        parts.append(f"<tr><td>{html.escape(tag)}</td><td>{n}</td></tr>")
    parts.append("</table>")
    style = ("<style>body{font-family:sans-serif;max-width:900px;margin:auto;padding:0 8px}"
             "td,th{padding:2px 8px;text-align:left;vertical-align:top}td{overflow-wrap:anywhere}"
             "img{max-width:100%;height:auto}table{max-width:100%}</style>")
    path.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>graphloc report</title>{style}</head>"
                    f"<body>{''.join(parts)}</body></html>")
    return path
