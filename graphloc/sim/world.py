"""The true world as one triangle mesh in one open3d RaycastingScene, and the ray queries on it.

All sensors share this scene: LiDAR sweeps, the GNSS sky-visibility rays and the camera patches are
each one ``cast_rays`` call per measurement, so the cost is set by Embree, not by Python. Each
triangle carries a material (intensity, colour) and an object id (which building, cone or pole).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .meshes import COLOUR, REFLECTIVITY, Mesh, box, extrude_polygon, material, prism, sphere

__all__ = ["World", "RayHits", "building_meshes", "furniture_meshes"]


@dataclass
class RayHits:
    """Result of a cast: distance along each (unit) ray (inf for no hit), material, object, normal."""

    t: np.ndarray
    material: np.ndarray
    obj: np.ndarray
    normal: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)


@dataclass
class World:
    """A mesh and its ray-casting scene; ``info`` holds what the manifest reports about it."""

    mesh: Mesh
    info: dict = field(default_factory=dict)
    _scene: Optional[object] = field(default=None, repr=False)

    @property
    def scene(self):
        if self._scene is None:
            import open3d as o3d

            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(
                o3d.core.Tensor(self.mesh.vertices.astype(np.float32)),
                o3d.core.Tensor(self.mesh.triangles.astype(np.uint32)),
            )
        return self._scene

    @property
    def n_triangles(self) -> int:
        return int(len(self.mesh.triangles))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """Cast rays (N, 3) from ``origins`` along unit ``directions``; one Embree call."""
        import open3d as o3d

        origins = np.broadcast_to(origins, directions.shape)
        rays = np.ascontiguousarray(np.hstack([origins, directions]).astype(np.float32))
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        ok = np.isfinite(t)
        mat = np.full(len(t), -1, np.int16)
        obj = np.full(len(t), -1, np.int32)
        mat[ok] = self.mesh.materials[prim[ok]]
        obj[ok] = self.mesh.objects[prim[ok]]
        nrm = ans["primitive_normals"].numpy().astype(np.float64)
        return RayHits(t, mat, obj, nrm)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar: float = np.inf) -> np.ndarray:
        """True where something lies along the ray before ``tfar`` (sky visibility, line of sight)."""
        return self.cast(origins, directions).t < tfar

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance from points (N, 3) to the nearest surface (open3d's closest-point query)."""
        import open3d as o3d

        return self.scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)

    @staticmethod
    def reflectivity(mat: np.ndarray) -> np.ndarray:
        return np.where(mat >= 0, REFLECTIVITY[np.clip(mat, 0, None)], 0.0)

    @staticmethod
    def colour(mat: np.ndarray) -> np.ndarray:
        return COLOUR[np.clip(mat, 0, None)]


def building_meshes(buildings, terrain, first_obj: int = 1) -> tuple[list[Mesh], list[float]]:
    """Extrude each building from 1 m below the lowest ground under its outline to its height
    above the highest (walls never float above a slope, roofs keep the OSM height)."""
    out, bases = [], []
    for i, b in enumerate(buildings):
        ext = np.asarray(b.polygon.exterior.coords if b.polygon.geom_type == "Polygon"
                         else max(b.polygon.geoms, key=lambda g: g.area).exterior.coords)[:, :2]
        z = terrain.height(ext)
        base = float(z.min()) - 1.0
        top = float(z.max()) + b.height
        out.append(extrude_polygon(b.polygon, base, top - base, first_obj + i))
        bases.append(float(z.min()))
    return out, bases


def furniture_meshes(items, terrain, cfg, first_obj: int) -> list[Mesh]:
    """Poles (metal prisms), trees (bark trunk, foliage sphere), parked cars (painted boxes)."""
    out = []
    if not items:
        return out
    z = terrain.height(np.array([[f.x, f.y] for f in items]))
    for i, (f, zi) in enumerate(zip(items, z)):
        c = np.array([f.x, f.y, zi - 0.2])
        oid = first_obj + i
        if f.kind == "pole":
            out.append(prism(c, cfg.pole_radius, cfg.pole_height + 0.2, material("metal"), oid, sides=8))
        elif f.kind == "tree":
            out.append(prism(c, 0.2, cfg.tree_trunk_height + 0.2, material("bark"), oid, sides=8))
            top = c + [0, 0, 0.2 + cfg.tree_trunk_height + 0.8 * cfg.tree_crown_radius]
            out.append(sphere(top, cfg.tree_crown_radius, material("foliage"), oid))
        elif f.kind == "car":
            out.append(box(c + [0, 0, 0.45], (4.5, 1.8, 0.75), f.yaw, material("car_paint"), oid))
            out.append(box(c + [0, 0, 1.2], (2.4, 1.6, 0.5), f.yaw, material("car_paint"), oid))
    return out
