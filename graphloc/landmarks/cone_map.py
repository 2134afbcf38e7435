"""The cone map a SLAM lap builds and later laps localize against: ids, positions, covariances, colours, sizes.

Reading and writing it (CSV in the local frame, GeoJSON in WGS84) is file I/O and lives in
``graphloc.io.cone_map_files``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from . import CLASSES

__all__ = ["ConeMap", "SIZES"]

SIZES = ("small", "big")


@dataclass
class ConeMap:
    """Landmarks: ids (n,), positions (n, 3), covariances (n, 3, 3), colour probabilities (n, 4), sightings (n,)."""

    ids: np.ndarray
    xyz: np.ndarray
    cov: np.ndarray
    probs: np.ndarray
    n_obs: np.ndarray
    datum: Optional[object] = None
    notes: list[str] = field(default_factory=list)
    sizes: Optional[np.ndarray] = None  # (n,) "small" / "big" / "" (unknown); None: all unknown

    def size_of(self, i: int) -> str:
        return "" if self.sizes is None else str(self.sizes[i])

    def __len__(self) -> int:
        return int(len(self.ids))

    @property
    def colours(self) -> list[str]:
        return [CLASSES[int(np.argmax(p))] if np.max(p) > 0.5 else "unknown" for p in self.probs]

    def to_records(self) -> list[dict]:
        return [{"id": int(i), "x": float(p[0]), "y": float(p[1]), "z": float(p[2]),
                 "cxx": float(c[0, 0]), "cxy": float(c[0, 1]), "cyy": float(c[1, 1]), "czz": float(c[2, 2]),
                 "colour": col, **{f"p_{k}": float(v) for k, v in zip(CLASSES, pr)}, "n_obs": int(n),
                 "size": self.size_of(a)}
                for a, (i, p, c, col, pr, n) in enumerate(zip(self.ids, self.xyz, self.cov, self.colours, self.probs,
                                                               self.n_obs))]
