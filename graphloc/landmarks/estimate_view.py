"""A read-only view of the current estimate: what association and the landmark book may ask of it."""

from __future__ import annotations

from typing import Protocol

import numpy as np

__all__ = ["EstimateView"]


class EstimateView(Protocol):
    """The current estimate of some variables (gtsam keys), read-only."""

    def holds(self, key: int) -> bool:
        """Whether the estimate has this variable (solved, not only seeded)."""

    def point(self, key: int) -> np.ndarray:
        """A Point3 variable's estimate (key must be held)."""

    def marginal(self, key: int) -> np.ndarray:
        """A variable's marginal covariance in its tangent space (key must be held)."""
