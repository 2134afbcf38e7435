"""Chi-square innovation gates: one rule for the batch pipeline (after each optimisation) and the daemon
(each new measurement, before it enters iSAM2)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.stats import chi2

__all__ = ["chi2_threshold", "mahalanobis2"]


@lru_cache(maxsize=64)
def chi2_threshold(probability: float, dof: int) -> float:
    """The gate's threshold, computed once: scipy's ppf costs 80-500 us, and the daemon gates every keyframe."""
    return float(chi2.ppf(probability, dof))


def mahalanobis2(r: np.ndarray, S: np.ndarray, dof: int) -> float:
    """r^T S^-1 r over the first ``dof`` components (2: horizontal only, where the vertical is not trusted)."""
    r, S = r[:dof], S[:dof, :dof]
    return float(r @ np.linalg.solve(S, r))
