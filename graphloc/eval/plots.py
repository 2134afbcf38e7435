"""Plots a person would rather look at than a table: the route coloured by error, error over time."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..types import Trajectory

__all__ = ["plot_error_map", "plot_tracks"]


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
