"""Ground with gentle relief, road camber and curbs, as a height function and a mesh.

Relief is a sum of seeded plane waves with wavelengths of tens to hundreds of metres (slopes of a
few per cent, what a city street has). On a carriageway the surface falls from the crown by the
camber; beside it the sidewalk stands a curb height above the road edge. The mesh is a regular grid
kept only within a corridor of the route, which bounds its size for long drives; the curb step is
resolved to one grid cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from ..config.sim import TerrainConfig
from .meshes import Mesh, material

__all__ = ["Terrain"]


@dataclass
class Terrain:
    """Height z(x, y) of the true ground; ``streets`` (a StreetNetwork) adds camber and curbs."""

    config: TerrainConfig
    seed: int
    streets: Optional[object] = None

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 7])
        c = self.config
        n = c.relief_waves
        lam = np.exp(rng.uniform(np.log(c.relief_min_wavelength), np.log(c.relief_max_wavelength), n))
        ang = rng.uniform(0, 2 * np.pi, n)
        self._k = (2 * np.pi / lam)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
        self._phi = rng.uniform(0, 2 * np.pi, n)
        self._amp = np.full(n, c.relief_amplitude / max(n, 1))

    def relief(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)[:, :2]
        if not len(self._amp):
            return np.zeros(len(xy))
        return np.cos(xy @ self._k.T + self._phi) @ self._amp

    def road_profile(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(height offset from camber/curb, is-carriageway mask) for points (N, 2)."""
        xy = np.atleast_2d(xy)
        if self.streets is None:
            return np.zeros(len(xy)), np.zeros(len(xy), bool)
        d, hw = self.streets.nearest(xy)
        on_road = d < hw
        c = self.config
        dz = np.where(on_road, -c.camber * d, -c.camber * hw + c.curb_height)
        return dz, on_road

    def height(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return self.relief(xy) + self.road_profile(xy)[0]

    def mesh(self, bounds: tuple[float, float, float, float], corridor_xy: Optional[np.ndarray], obj: int = 0) -> Mesh:
        """Grid mesh over ``bounds`` (xmin, ymin, xmax, ymax), cells within the corridor of ``corridor_xy``."""
        r = self.config.resolution
        x0, y0, x1, y1 = bounds
        xs = np.arange(np.floor(x0 / r) * r, x1 + r, r)
        ys = np.arange(np.floor(y0 / r) * r, y1 + r, r)
        nx_, ny_ = len(xs), len(ys)
        X, Y = np.meshgrid(xs, ys, indexing="xy")
        xy = np.column_stack([X.ravel(), Y.ravel()])
        # cells: lower-left vertex index i, j
        ci, cj = np.meshgrid(np.arange(nx_ - 1), np.arange(ny_ - 1), indexing="xy")
        ci, cj = ci.ravel(), cj.ravel()
        if corridor_xy is not None and len(corridor_xy):
            centres = np.column_stack([xs[ci] + r / 2, ys[cj] + r / 2])
            d, _ = cKDTree(corridor_xy[:, :2]).query(centres, k=1, distance_upper_bound=self.config.corridor + r, workers=-1)
            keep = np.isfinite(d)
            ci, cj = ci[keep], cj[keep]
        used = np.zeros(nx_ * ny_, bool)
        v00 = cj * nx_ + ci
        quad = np.column_stack([v00, v00 + 1, v00 + nx_ + 1, v00 + nx_])
        used[quad.ravel()] = True
        remap = -np.ones(nx_ * ny_, np.int64)
        remap[used] = np.arange(used.sum())
        vxy = xy[used]
        dz, on_road = self.road_profile(vxy)
        z = self.relief(vxy) + dz
        verts = np.column_stack([vxy, z])
        q = remap[quad]
        tris = np.vstack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
        road_cell = on_road[q].mean(axis=1) > 0.5
        mat = np.where(np.concatenate([road_cell, road_cell]), material("asphalt"), material("concrete")).astype(np.int16)
        return Mesh(verts, tris, mat, np.full(len(tris), obj, np.int32))
