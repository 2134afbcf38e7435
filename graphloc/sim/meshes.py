"""Triangle meshes of the simulated world's parts, as plain (vertices, triangles, material) arrays.

Everything that a ray can hit is built here: extruded building footprints (roofs from shapely's
constrained Delaunay triangulation, so concave courtyards stay open), boxes, prisms for poles and
trunks, spheres for tree crowns, banded frusta for cones. Each triangle carries a material code
(:data:`MATERIALS`) so intensity and camera colour come from what was hit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

__all__ = ["MATERIALS", "REFLECTIVITY", "COLOUR", "Mesh", "extrude_polygon", "box", "prism", "sphere", "banded_frustum"]

#: Material code -> name. Codes are stored per triangle.
MATERIALS = ("asphalt", "concrete", "facade", "roof", "metal", "bark", "foliage", "car_paint",
             "cone_blue", "cone_yellow", "cone_orange", "stripe_white", "stripe_black", "grass")
_M = {n: i for i, n in enumerate(MATERIALS)}

#: Diffuse reflectivity at 905 nm (0..1): what a calibrated LiDAR's intensity channel reports.
#: Asphalt ~0.1, concrete ~0.3, white paint 0.8-0.9, black plastic 0.05; retro tape would be higher.
REFLECTIVITY = np.array([0.10, 0.30, 0.35, 0.20, 0.55, 0.25, 0.40, 0.45,
                         0.22, 0.60, 0.50, 0.85, 0.05, 0.45])
#: sRGB colour of each material for the camera (0..255).
COLOUR = np.array([[70, 70, 72], [150, 150, 145], [180, 160, 140], [120, 60, 50], [120, 120, 125], [90, 60, 40],
                   [50, 110, 40], [30, 60, 140], [20, 60, 200], [245, 210, 0], [255, 110, 0], [245, 245, 245],
                   [20, 20, 20], [80, 140, 60]], dtype=np.float64)


def material(name: str) -> int:
    return _M[name]


@dataclass
class Mesh:
    """Vertices (N, 3) float, triangles (M, 3) int, material per triangle (M,) and an object id per triangle."""

    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    materials: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int16))
    objects: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))

    @staticmethod
    def concat(parts: list["Mesh"]) -> "Mesh":
        parts = [p for p in parts if len(p.triangles)]
        if not parts:
            return Mesh()
        offs = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Mesh(
            np.concatenate([p.vertices for p in parts]).astype(np.float64),
            np.concatenate([p.triangles + o for p, o in zip(parts, offs)]).astype(np.int64),
            np.concatenate([p.materials for p in parts]).astype(np.int16),
            np.concatenate([p.objects for p in parts]).astype(np.int32),
        )


def _mesh(v, f, mat: int, obj: int) -> Mesh:
    f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
    return Mesh(np.asarray(v, dtype=np.float64).reshape(-1, 3), f, np.full(len(f), mat, np.int16),
                np.full(len(f), obj, np.int32))


def _ring_walls(coords: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """Quads (two triangles) for each edge of a closed ring between heights z0 and z1."""
    c = np.asarray(coords)[:-1, :2]
    n = len(c)
    lo = np.column_stack([c, np.full(n, z0)])
    hi = np.column_stack([c, np.full(n, z1)])
    v = np.vstack([lo, hi])
    i = np.arange(n)
    j = (i + 1) % n
    f = np.vstack([np.column_stack([i, j, n + j]), np.column_stack([i, n + j, n + i])])
    return v, f


def extrude_polygon(poly, z_base: float, height: float, obj: int) -> Mesh:
    """A building: walls from ``z_base`` to ``z_base + height`` and a flat roof.

    The base is sunk 1 m below the lowest ground under the footprint by the caller, so relief never
    shows a gap under a wall. The roof comes from a constrained Delaunay triangulation, which respects
    holes and concave outlines (a plain Delaunay would roof over a courtyard).
    """
    parts: list[Mesh] = []
    polys = list(poly.geoms) if poly.geom_type == "MultiPolygon" else [poly]
    z1 = z_base + height
    for p in polys:
        for ring in [p.exterior, *p.interiors]:
            v, f = _ring_walls(np.asarray(ring.coords), z_base, z1)
            parts.append(_mesh(v, f, _M["facade"], obj))
        tris = shapely.constrained_delaunay_triangles(p)
        for t in shapely.get_parts(tris):
            xy = np.asarray(t.exterior.coords)[:3, :2]
            parts.append(_mesh(np.column_stack([xy, np.full(3, z1)]), [[0, 1, 2]], _M["roof"], obj))
    return Mesh.concat(parts)


def box(center: np.ndarray, size: tuple[float, float, float], yaw: float, mat: int, obj: int) -> Mesh:
    """An oriented box standing on ``center`` (x, y, z of its bottom face)."""
    sx, sy, sz = size
    corners = np.array([[x, y, z] for z in (0, sz) for y in (-sy / 2, sy / 2) for x in (-sx / 2, sx / 2)])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    v = corners @ R.T + np.asarray(center)
    f = [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],
         [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
    return _mesh(v, f, mat, obj)


def prism(center: np.ndarray, radius: float, height: float, mat: int, obj: int, sides: int = 10) -> Mesh:
    """A vertical n-sided prism (pole, trunk) standing on ``center``, with a top cap."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)]) + np.asarray(center)[:2]
    ring = np.vstack([ring, ring[:1]])
    v, f = _ring_walls(ring, center[2], center[2] + height)
    top = len(v)
    v = np.vstack([v, [[center[0], center[1], center[2] + height]]])
    i = np.arange(sides)
    cap = np.column_stack([sides + i, sides + (i + 1) % sides, np.full(sides, top)])
    return _mesh(v, np.vstack([f, cap]), mat, obj)


def sphere(center: np.ndarray, radius: float, mat: int, obj: int, n_lat: int = 6, n_lon: int = 10) -> Mesh:
    """A UV sphere (tree crown)."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.column_stack([np.sin(T).ravel() * np.cos(P).ravel(), np.sin(T).ravel() * np.sin(P).ravel(), np.cos(T).ravel()])
    v = np.vstack([[0, 0, 1], v, [0, 0, -1]]) * radius + np.asarray(center)
    f = []
    nl = len(th)
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        f.append([0, idx(0, j), idx(0, j + 1)])
        f.append([len(v) - 1, idx(nl - 1, j + 1), idx(nl - 1, j)])
        for i in range(nl - 1):
            f.append([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)])
            f.append([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)])
    return _mesh(v, f, mat, obj)


def banded_frustum(center: np.ndarray, r_base: float, r_top: float, height: float,
                   bands: list[tuple[float, float, int]], base_mat: int, obj: int, sides: int = 16) -> Mesh:
    """A cone body as a frustum split at band boundaries; ``bands`` are (z_from, z_to, material) as
    fractions of the height, the rest of the body is ``base_mat``. The top is capped."""
    cuts = sorted({0.0, 1.0, *[b[0] for b in bands], *[b[1] for b in bands]})
    parts = []
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    for z0, z1 in zip(cuts[:-1], cuts[1:]):
        mat = base_mat
        for b0, b1, m in bands:
            if b0 <= z0 and z1 <= b1:
                mat = m
        r0 = r_base + (r_top - r_base) * z0
        r1 = r_base + (r_top - r_base) * z1
        lo = np.column_stack([r0 * np.cos(a), r0 * np.sin(a), np.full(sides, z0 * height)])
        hi = np.column_stack([r1 * np.cos(a), r1 * np.sin(a), np.full(sides, z1 * height)])
        i = np.arange(sides)
        j = (i + 1) % sides
        f = np.vstack([np.column_stack([i, j, sides + j]), np.column_stack([i, sides + j, sides + i])])
        parts.append(_mesh(np.vstack([lo, hi]) + np.asarray(center), f, mat, obj))
    top = np.column_stack([r_top * np.cos(a), r_top * np.sin(a), np.full(sides, height)])
    v = np.vstack([top, [[0, 0, height]]]) + np.asarray(center)
    i = np.arange(sides)
    parts.append(_mesh(v, np.column_stack([i, (i + 1) % sides, np.full(sides, sides)]), base_mat, obj))
    return Mesh.concat(parts)
