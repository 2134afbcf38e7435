"""The figures of report.html, drawn for a person reading them on a laptop screen.

Why each choice:

- **The route fills the map.** A prior covers a whole district; drawn whole, a 1.5 km route is a short line
  in one corner. The map is cut to the route (plus a margin) and a locator inset shows where that is in
  the prior's area.
- **Both tracks stay visible.** The reference (ground truth) is a wide grey band under the estimate, which
  is a thin line on top: where they agree the band shows around the line, where they part both show.
- **What the run went through is marked on the route**: GNSS outages (the stretches with no fix), loop
  closures (accepted and refused edges), and the facade lines the building prior was matched to.
- **Horizontal and vertical apart, lateral and longitudinal apart.** One 3D error curve lets a vertical
  bias (canyon fixes' altitude) swamp the horizontal error a lane-keeping user needs.
- **Every figure fits a 900 px page** (``PAGE_IN`` inches at 100 dpi); residual panels wrap into rows.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

__all__ = ["PAGE_IN", "DPI", "gnss_outages", "route_view", "route_figure", "error_figure", "residual_figure"]

PAGE_IN = 8.6  # figure width, inches: 860 px at DPI, inside the page's 900 px
DPI = 100


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def gnss_outages(fix_times: Optional[np.ndarray], t0: float, t1: float, min_gap_s: float = 5.0,
                 gap_intervals: float = 10.0) -> list[tuple[float, float]]:
    """Spans of [t0, t1] with no fix: gaps longer than ``max(min_gap_s, gap_intervals x the median fix
    interval)``, the stretch before the first fix and after the last included. None or no fixes: no outage
    is claimed (a run without GNSS has nothing to lose)."""
    if fix_times is None or len(fix_times) == 0:
        return []
    t = np.sort(np.asarray(fix_times, dtype=float))
    med = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    gap = max(min_gap_s, gap_intervals * med)
    edges = np.concatenate([[t0], t[(t >= t0) & (t <= t1)], [t1]])
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        if b - a > gap:
            out.append((float(a), float(b)))
    return out


def route_view(tracks: Sequence[np.ndarray], margin_m: float = 25.0, margin_frac: float = 0.06
               ) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) around the tracks, with ``max(margin_m, margin_frac x extent)`` each side."""
    xy = np.concatenate([np.asarray(p)[:, :2] for p in tracks if len(p)])
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    lo, hi = xy.min(0), xy.max(0)
    m = max(margin_m, margin_frac * float(np.max(hi - lo)))
    return float(lo[0] - m), float(hi[0] + m), float(lo[1] - m), float(hi[1] + m)


def _in_view(ring: np.ndarray, v: tuple[float, float, float, float]) -> bool:
    return bool(ring[:, 0].max() >= v[0] and ring[:, 0].min() <= v[1] and ring[:, 1].max() >= v[2]
                and ring[:, 1].min() <= v[3])


def route_figure(estimate: np.ndarray, times: np.ndarray, reference: Optional[tuple[str, np.ndarray]] = None,
                 buildings: Sequence[np.ndarray] = (), fixes: Optional[np.ndarray] = None,
                 fixes_refused: Optional[np.ndarray] = None, outages: Sequence[tuple[float, float]] = (),
                 loop_edges: Sequence[Sequence] = (), matched_edges: Optional[np.ndarray] = None):
    """The route in the run's frame, cut to the route, with a locator inset when the prior is much larger."""
    plt = _plt()
    tracks = [estimate] + ([reference[1]] if reference is not None else [])
    v = route_view(tracks)
    w, h = v[1] - v[0], v[3] - v[2]
    tall = 9.0  # inches: a screen's height
    fig_w = PAGE_IN if PAGE_IN * h / max(w, 1e-9) <= tall else float(np.clip(tall * w / h + 1.4, 5.5, PAGE_IN))
    fig_h = float(np.clip(fig_w * h / max(w, 1e-9), 3.5, tall))
    fig, ax = plt.subplots(figsize=(fig_w, fig_h))
    shown = [r for r in buildings if len(r) and _in_view(r, v)]
    for ring in shown:
        ax.fill(ring[:, 0], ring[:, 1], color="0.88", ec="0.6", lw=0.4, zorder=1)
    if matched_edges is not None and len(matched_edges):
        e = np.asarray(matched_edges, float).reshape(-1, 4)
        segs = np.stack([e[:, :2], e[:, 2:]], axis=1)
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors="tab:red", linewidths=1.6, zorder=2,
                                         label=f"facades matched ({len(e)} edges)"))
    if fixes is not None and len(fixes):
        ax.scatter(fixes[:, 0], fixes[:, 1], s=3, c="tab:orange", label=f"GNSS fixes used ({len(fixes)})", zorder=2)
    if fixes_refused is not None and len(fixes_refused):
        ax.scatter(fixes_refused[:, 0], fixes_refused[:, 1], s=6, marker="x", c="tab:purple", lw=0.7,
                   label=f"GNSS fixes refused ({len(fixes_refused)})", zorder=2)
    if reference is not None:
        ax.plot(reference[1][:, 0], reference[1][:, 1], color="0.25", lw=4.0, alpha=0.35, solid_capstyle="round",
                label=f"{reference[0]} (grey band, under)", zorder=3)
    ax.plot(estimate[:, 0], estimate[:, 1], color="tab:blue", lw=1.1, label="optimised", zorder=4)
    for k, (a, b) in enumerate(outages):
        s = (times >= a) & (times <= b)
        if s.sum() > 1:
            ax.plot(estimate[s, 0], estimate[s, 1], color="magenta", lw=3.0, alpha=0.5, zorder=3.5,
                    label=f"GNSS outage ({len(outages)}: {sum(q - p for p, q in outages):.0f} s)" if k == 0 else None)
    n_ok = n_bad = 0
    for e in loop_edges:
        ok = e[2] == "accepted"
        n_ok += ok
        n_bad += not ok
        ax.plot([e[3], e[5]], [e[4], e[6]], color="tab:green" if ok else "tab:red", lw=0.8, alpha=0.8, zorder=5,
                label=(f"loop closures accepted ({sum(x[2] == 'accepted' for x in loop_edges)})" if ok and n_ok == 1
                       else f"loop closures refused ({sum(x[2] != 'accepted' for x in loop_edges)})"
                       if not ok and n_bad == 1 else None))
    ax.set_xlim(v[0], v[1])
    ax.set_ylim(v[2], v[3])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7, framealpha=0.85)
    if buildings:
        allxy = np.concatenate([r[:, :2] for r in buildings if len(r)])
        lo, hi = allxy.min(0), allxy.max(0)
        if (hi - lo).prod() > 4.0 * w * h:  # the prior is much larger than the view: show where the view is
            ins = ax.inset_axes([0.74, 0.70, 0.25, 0.28])
            step = max(1, len(buildings) // 3000)
            for ring in buildings[::step]:
                ins.plot(ring[:, 0], ring[:, 1], color="0.55", lw=0.2)
            ins.plot(estimate[:, 0], estimate[:, 1], color="tab:blue", lw=0.8)
            ins.add_patch(plt.Rectangle((v[0], v[2]), w, h, fill=False, ec="tab:red", lw=1.0))
            ins.set_aspect("equal", adjustable="datalim")
            ins.set_xticks([])
            ins.set_yticks([])
            ins.set_title("the prior's area", fontsize=6, pad=2)
    fig.tight_layout()
    return fig


def _shade(ax, t0: float, outages: Sequence[tuple[float, float]]) -> None:
    for k, (a, b) in enumerate(outages):
        ax.axvspan(a - t0, b - t0, color="magenta", alpha=0.12, lw=0, label="GNSS outage" if k == 0 else None)


def error_figure(t: np.ndarray, parts: dict[str, np.ndarray], label: str, outages: Sequence[tuple[float, float]] = ()):
    """Horizontal and vertical error; lateral and longitudinal (signed, along the reference's heading) when
    the reference is a drive. ``parts``: arrays over ``t`` (NaN where a part is undefined)."""
    plt = _plt()
    along = "lateral" in parts and np.isfinite(parts["lateral"]).any()
    fig, axes = plt.subplots(2 if along else 1, 1, figsize=(PAGE_IN, 5.2 if along else 2.8), sharex=True,
                             squeeze=False)
    t0 = float(t[0])
    panels = [[("horizontal", "tab:blue", "horizontal"), ("vertical", "tab:gray", "vertical (signed)")]]
    if along:
        panels.append([("lateral", "tab:red", "lateral (+: left of the reference)"),
                       ("longitudinal", "tab:green", "longitudinal (+: ahead)")])
    for ax, curves in zip(axes[:, 0], panels):
        for key, colour, name in curves:
            ax.plot(t - t0, parts[key], lw=1, color=colour, label=name)
        _shade(ax, t0, outages)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel("error [m]")
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(label, fontsize=9)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def residual_figure(res: dict[str, np.ndarray], cols: int = 3):
    """Whitened residual histograms per factor tag, ``cols`` to a row."""
    plt = _plt()
    tags = [k for k in res if len(res[k]) > 1]
    n = max(1, len(tags))
    nc = min(cols, n)
    nr = int(np.ceil(n / nc))
    fig, axes = plt.subplots(nr, nc, figsize=(PAGE_IN, 2.4 * nr), squeeze=False)
    for ax in axes.ravel()[len(tags):]:
        ax.set_visible(False)
    for ax, tag in zip(axes.ravel(), tags):
        r = np.asarray(res[tag], float)
        lim = float(np.percentile(np.abs(r), 99.5)) if len(r) else 1.0
        ax.hist(np.clip(r, -lim, lim), bins=40, color="tab:blue", alpha=0.8)
        ax.set_title(f"{tag} (n={len(r)}, rms {np.sqrt(np.mean(r ** 2)):.2f})", fontsize=8)
        ax.set_xlabel("whitened residual [sigma]", fontsize=7)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return fig
