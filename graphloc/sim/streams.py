"""Random streams of a simulation: one independent generator per component, from the run's seed.

Its own module so that every sensor model and both scene builders draw from it without importing
each other (runner.py and urban.py used to import one another for this).
"""

from __future__ import annotations

import numpy as np

__all__ = ["rng_for"]

_STREAMS = {"discrepancy": 1, "route": 2, "furniture": 3, "imu": 4, "wheel": 5, "gnss": 6, "lidar": 7,
            "lidar2d": 8, "camera": 9, "terrain": 10}


def rng_for(seed: int, stream: str) -> np.random.Generator:
    """An independent generator per component (numpy SeedSequence with a fixed stream key)."""
    return np.random.default_rng([int(seed), _STREAMS[stream]])
