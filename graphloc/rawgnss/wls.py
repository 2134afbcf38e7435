"""Single-epoch weighted least squares: position and one clock bias per clock group, in ECEF.

The receiver's own fix and the GSDC baseline are this solution; the frontend uses it to screen an
epoch (consensus, elevation) and to seed the graph, and a user can compare it with the receiver's.
Gauss-Newton on the pseudorange model with Earth rotation applied per iteration (the travel time
depends on the range), all satellites of the epoch in one numpy solve.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .constants import C
from .corrections import earth_rotation

__all__ = ["WlsResult", "solve_wls"]


@dataclass
class WlsResult:
    ok: bool
    position_ecef: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    bias_m: dict[str, float] = field(default_factory=dict)  # clock group -> receiver clock bias (m)
    residuals_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # measured - predicted, per row
    sat_rotated_ecef: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # Earth rotation applied
    covariance: Optional[np.ndarray] = None  # position block (ECEF, m^2)
    iterations: int = 0
    why: str = ""


def solve_wls(sat_ecef: np.ndarray, rho_m: np.ndarray, sigma_m: np.ndarray, groups: np.ndarray,
              x0: Optional[np.ndarray] = None, max_iter: int = 20, tol_m: float = 1e-4) -> WlsResult:
    """Least squares on ``rho = |R(tau) s - x| + b_group`` (rho already corrected for satellite clock
    and atmosphere); ``x0`` defaults to the Earth's centre, from which Gauss-Newton converges for GNSS."""
    s = np.asarray(sat_ecef, dtype=np.float64)
    rho = np.asarray(rho_m, dtype=np.float64)
    w = 1.0 / np.asarray(sigma_m, dtype=np.float64)
    names = sorted(set(str(g) for g in groups))
    col = np.array([names.index(str(g)) for g in groups], dtype=np.int64)
    n, m = len(rho), 3 + len(names)
    if n < m:
        return WlsResult(False, why=f"{n} satellites for {m} unknowns")
    G = np.zeros((n, m))
    G[np.arange(n), 3 + col] = 1.0
    x = np.zeros(3) if x0 is None else np.asarray(x0, dtype=np.float64).copy()
    b = np.zeros(len(names))
    for j in range(len(names)):
        b[j] = float(np.median((rho - np.linalg.norm(s - x, axis=1))[col == j])) if x0 is not None else 0.0
    it = 0
    for it in range(1, max_iter + 1):
        r0 = np.linalg.norm(s - x, axis=1)
        sr = earth_rotation(s, r0 / C)
        d = x - sr
        r = np.linalg.norm(d, axis=1)
        G[:, :3] = d / r[:, None]
        res = rho - (r + b[col])
        A = G * w[:, None]
        try:
            dx, *_ = np.linalg.lstsq(A, res * w, rcond=None)
        except np.linalg.LinAlgError:
            return WlsResult(False, why="singular geometry", iterations=it)
        x += dx[:3]
        b += dx[3:]
        if np.linalg.norm(dx[:3]) < tol_m:
            break
    r0 = np.linalg.norm(s - x, axis=1)
    sr = earth_rotation(s, r0 / C)
    r = np.linalg.norm(x - sr, axis=1)
    res = rho - (r + b[col])
    A = G * w[:, None]
    N = A.T @ A
    if np.linalg.cond(N) > 1e12 or not np.all(np.isfinite(x)):
        return WlsResult(False, why="singular geometry", iterations=it)
    cov = np.linalg.inv(N)[:3, :3]
    return WlsResult(True, x, {g: float(b[j]) for j, g in enumerate(names)}, res, sr, cov, it)
