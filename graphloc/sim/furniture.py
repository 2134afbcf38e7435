"""Street furniture beside the carriageways: poles, trees and parked cars.

Laser odometry needs vertical structure at all ranges; facades alone leave long gaps along parks
and junctions. Slots run along both sides of every street near the route at a fixed spacing; each
slot takes a pole (just behind the curb), a tree (further back) or a car parked half on the
sidewalk, by seeded chance. A candidate that would touch a building, the carriageway or an object
already placed is refused; the refusals are counted in the manifest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
import shapely.prepared
from scipy.spatial import cKDTree

from ..config.sim import FurnitureConfig

__all__ = ["Furniture", "place_furniture"]


@dataclass(frozen=True)
class Furniture:
    kind: str  # pole, tree, car
    x: float
    y: float
    yaw: float


_OFFSET = {"pole": 0.5, "tree": 2.2, "car": 1.0}  # beyond the carriageway edge, m


def _footprint(kind: str, x: float, y: float, yaw: float, cfg: FurnitureConfig):
    if kind == "pole":
        return shapely.Point(x, y).buffer(cfg.pole_radius + 0.1)
    if kind == "tree":
        return shapely.Point(x, y).buffer(0.4)
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.array([[-2.25, -0.9], [2.25, -0.9], [2.25, 0.9], [-2.25, 0.9]]) @ np.array([[c, s], [-s, c]]) + [x, y]
    return shapely.Polygon(pts)


def place_furniture(streets, building_union, road_union, route_xy: np.ndarray, corridor: float,
                    cfg: FurnitureConfig, rng: np.random.Generator) -> tuple[list[Furniture], dict[str, int]]:
    """Furniture near the route; returns the objects and refusal counts by reason."""
    refused = {"touches a building": 0, "on the carriageway": 0, "touches other furniture": 0,
               "on the driven path": 0}
    if not cfg.enabled:
        return [], refused
    route_tree = cKDTree(route_xy[:, :2])
    placed: list[Furniture] = []
    grid: dict[tuple[int, int], list] = {}
    seen = set()
    kinds = np.array(["pole", "tree", "car", "none"])
    probs = np.array([cfg.p_pole, cfg.p_tree, cfg.p_car, max(0.0, 1 - cfg.p_pole - cfg.p_tree - cfg.p_car)])
    bu = shapely.prepared.prep(building_union.buffer(0.3)) if building_union is not None and not building_union.is_empty else None
    ru = shapely.prepared.prep(road_union) if road_union is not None else None
    for (u, v, k), xy, hw in zip(streets.edge_keys, streets.edge_xy, streets.half_width):
        key = (min(u, v), max(u, v))
        if key in seen:
            continue
        seen.add(key)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        if s[-1] < cfg.spacing:
            continue
        q = np.arange(cfg.spacing / 2, s[-1], cfg.spacing)
        px = np.interp(q, s, xy[:, 0])
        py = np.interp(q, s, xy[:, 1])
        i = np.clip(np.searchsorted(s, q) - 1, 0, len(seg) - 1)
        d = xy[i + 1] - xy[i]
        d = d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12)
        near, _ = route_tree.query(np.column_stack([px, py]), distance_upper_bound=corridor)
        for side in (1.0, -1.0):
            picks = rng.choice(len(kinds), size=len(q), p=probs / probs.sum())
            jitter = rng.uniform(-0.3, 0.3, size=len(q)) * cfg.spacing
            for j in range(len(q)):
                kind = kinds[picks[j]]
                if kind == "none" or not np.isfinite(near[j]):
                    continue
                nrm = np.array([-d[j, 1], d[j, 0]]) * side
                off = hw + _OFFSET[kind]
                x = px[j] + nrm[0] * off + d[j, 0] * jitter[j]
                y = py[j] + nrm[1] * off + d[j, 1] * jitter[j]
                yaw = float(np.arctan2(d[j, 1], d[j, 0]))
                fp = _footprint(kind, x, y, yaw, cfg)
                if route_tree.query([x, y])[0] < 2.0 + (2.3 if kind == "car" else 0.5):
                    refused["on the driven path"] += 1
                    continue
                if bu is not None and bu.intersects(fp):
                    refused["touches a building"] += 1
                    continue
                if ru is not None and ru.intersects(fp):
                    refused["on the carriageway"] += 1
                    continue
                cell = (int(np.floor(x / 5.0)), int(np.floor(y / 5.0)))
                nearby = [o for di in (-1, 0, 1) for dj in (-1, 0, 1) for o in grid.get((cell[0] + di, cell[1] + dj), ())]
                if any(fp.intersects(o) for o in nearby):
                    refused["touches other furniture"] += 1
                    continue
                grid.setdefault(cell, []).append(fp)
                placed.append(Furniture(str(kind), float(x), float(y), yaw))
    return placed, refused
