"""Published map vs true world: what OSM says against what is really there.

From one set of real OSM outlines two maps are made. The true world drops the "extra" buildings
(mapped but demolished); the published map drops the "missing" ones (built but not yet mapped) and
moves every remaining outline by its own seeded shift, then the whole map by a global rotation and
shift (a mis-registered import). Both sets keep the OSM id so an evaluation can pair them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely import affinity

from ..config.sim import DiscrepancyConfig

__all__ = ["Building", "MapPair", "make_map_pair"]


@dataclass
class Building:
    """One outline in ENU metres, with its height and OSM id; ``shift`` is what the map applied."""

    polygon: object
    height: float
    osm_id: str
    height_source: str = "default"
    shift: tuple[float, float] = (0.0, 0.0)


@dataclass
class MapPair:
    true: list[Building]
    published: list[Building]
    missing: list[str] = field(default_factory=list)  # in the world, not in the map
    extra: list[str] = field(default_factory=list)  # in the map, not in the world
    pivot: tuple[float, float] = (0.0, 0.0)


def make_map_pair(buildings: list[Building], cfg: DiscrepancyConfig, rng: np.random.Generator) -> MapPair:
    n = len(buildings)
    order = rng.permutation(n)
    n_miss = int(round(cfg.missing_fraction * n))
    n_extra = int(round(cfg.extra_fraction * n))
    miss = set(order[:n_miss].tolist())
    extra = set(order[n_miss:n_miss + n_extra].tolist())
    shifts = rng.normal(0.0, cfg.building_shift_sigma, size=(n, 2))
    if n:
        pivot = tuple(np.asarray(shapely.union_all([b.polygon for b in buildings]).centroid.coords[0]))
    else:
        pivot = (0.0, 0.0)
    true = [b for i, b in enumerate(buildings) if i not in extra]
    published = []
    for i, b in enumerate(buildings):
        if i in miss:
            continue
        g = affinity.translate(b.polygon, *shifts[i])
        g = affinity.rotate(g, cfg.global_rotation_deg, origin=pivot, use_radians=False)
        g = affinity.translate(g, *cfg.global_shift)
        # the shift of this building's centroid, all effects together
        c0 = np.asarray(b.polygon.centroid.coords[0])
        c1 = np.asarray(g.centroid.coords[0])
        published.append(Building(g, b.height, b.osm_id, b.height_source, tuple((c1 - c0).tolist())))
    return MapPair(true, published, [buildings[i].osm_id for i in sorted(miss)],
                   [buildings[i].osm_id for i in sorted(extra)], pivot)
