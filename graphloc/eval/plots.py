"""Plots a person would rather look at than a table: the route coloured by error, error over time."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..types import Trajectory

__all__ = ["loop_closure_figure", "plot_error_map", "plot_tracks"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_error_map(aligned: Trajectory, reference: Trajectory, errors: np.ndarray, path: str | Path,
                   title: str = "Absolute trajectory error") -> Path:
    """Top view with the estimate coloured by its position error, and the error against time."""
    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.2, 1]})
    ax.plot(reference.positions[:, 0], reference.positions[:, 1], "k--", lw=1, label="reference")
    sc = ax.scatter(aligned.positions[:, 0], aligned.positions[:, 1], c=errors, s=4, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="position error [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.legend(loc="best")
    ax.set_title(title)
    t = aligned.timestamps - aligned.timestamps[0]
    ax2.plot(t, errors, lw=1)
    ax2.axhline(float(np.sqrt(np.mean(errors**2))), color="r", ls=":", label=f"RMSE {np.sqrt(np.mean(errors**2)):.3f} m")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("position error [m]")
    ax2.legend(loc="best")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_tracks(tracks: Sequence[tuple[str, np.ndarray]], path: str | Path, title: str = "",
                background: Optional[Sequence[np.ndarray]] = None) -> Path:
    """Several xy tracks on one top view, optionally over building outlines (each an Mx2 ring)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 7))
    for ring in background or []:
        ax.fill(ring[:, 0], ring[:, 1], color="0.85", ec="0.6", lw=0.5)
    for label, xyz in tracks:
        ax.plot(xyz[:, 0], xyz[:, 1], lw=1.2, label=label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def loop_closure_figure(before_xy: np.ndarray, after_xy: np.ndarray, edges: Sequence[Sequence]):
    """Before and after closing loops, side by side, with the closure edges (green: accepted, red: removed by
    the graph's gate) drawn between the keyframes they join at the closed poses: where a map was corrected and why."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(8.6, 4.3), sharex=True, sharey=True)  # a 900 px report page
    axes[0].plot(before_xy[:, 0], before_xy[:, 1], color="0.35", lw=1)
    axes[0].set_title("before loop closing", fontsize=10)
    axes[1].plot(after_xy[:, 0], after_xy[:, 1], color="tab:blue", lw=1)
    n_ok = n_bad = 0
    for e in edges:
        status, xa, ya, xb, yb = e[2], e[3], e[4], e[5], e[6]
        ok = status == "accepted"
        n_ok += ok
        n_bad += not ok
        axes[1].plot([xa, xb], [ya, yb], color="tab:green" if ok else "tab:red", lw=0.8 if ok else 1.2, alpha=0.8)
    axes[1].set_title(f"after: {n_ok} closures accepted (green),\n{n_bad} removed by the gate (red)", fontsize=9)
    for ax in axes:
        ax.set_aspect("equal", adjustable="box")  # shared axes allow only "box"
        ax.set_xlabel("x [m]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y [m]")
    fig.tight_layout()
    return fig
