"""Noise models, named where they are made, built from covariances and config (never literals in code)."""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import gtsam
import numpy as np

__all__ = ["from_covariance", "from_sigmas", "robust", "RobustKernel"]

RobustKernel = Literal["none", "huber", "cauchy", "tukey", "dcs", "geman_mcclure"]


def from_sigmas(sigmas) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))


def from_covariance(cov: np.ndarray, min_sigma: float = 0.0) -> gtsam.noiseModel.Base:
    """Gaussian from a covariance, with a floor on each axis so a driver's optimism cannot freeze a state."""
    c = np.asarray(cov, dtype=np.float64)
    c = 0.5 * (c + c.T)
    if min_sigma > 0:
        c = c + np.diag(np.maximum(0.0, min_sigma**2 - np.diag(c)))
    w, _ = np.linalg.eigh(c)
    if not np.all(np.isfinite(c)) or w.min() <= 0:
        raise ValueError(f"covariance is not positive definite (eigenvalues {w})")
    if np.count_nonzero(c - np.diag(np.diag(c))) == 0:
        return gtsam.noiseModel.Diagonal.Variances(np.diag(c))
    return gtsam.noiseModel.Gaussian.Covariance(c)


def robust(base: gtsam.noiseModel.Base, kernel: RobustKernel, k: float) -> gtsam.noiseModel.Base:
    """Wrap ``base`` in a GTSAM M-estimator; ``k`` is in units of the whitened residual (sigmas)."""
    if kernel == "none":
        return base
    return gtsam.noiseModel.Robust.Create(_estimator(kernel, float(k)), base)


@lru_cache(maxsize=64)
def _estimator(kernel: RobustKernel, k: float) -> gtsam.noiseModel.mEstimator.Base:
    """One M-estimator per (kernel, k): they hold only k, and the landmark frontend wraps thousands of
    factors a lap (creating one costs 4 us, a quarter of making the factor)."""
    m = gtsam.noiseModel.mEstimator
    return {"huber": m.Huber, "cauchy": m.Cauchy, "tukey": m.Tukey, "dcs": m.DCS,
            "geman_mcclure": m.GemanMcClure}[kernel].Create(k)
