"""OSM outline candidates -> clean building footprints in local ENU metres, with heights.

Choices (documented here because the estimator and simulator depend on them):

- **One row per OSM building** (way or multipolygon relation). Its footprint is a MultiPolygon
  in local ENU metres: usually one polygon; outer and inner rings of relations are kept, so
  courtyards stay holes.
- **A building way that is an outer member of an assembled building relation** is merged into
  the relation (it would duplicate the relation's outline and fill its courtyards): counted as
  ``merged: ...``; its height tags fill the relation's where the relation has none.
- **building:part** outlines whose representative point lies inside a building are *not* kept as
  outlines (a lidar sees the building's outer wall, not internal part boundaries); the tallest
  of them gives the building its height when the building has no height tag of its own. A part
  with no enclosing building is kept as an outline of kind ``part`` (nothing else marks that
  footprint).
- **Invalid polygons** are repaired with ``shapely.make_valid`` (counted); only the polygonal
  pieces of the repair are kept. Polygon pieces smaller than ``min_area`` (slivers from clipping
  or repair) are removed (counted); a building left with nothing is rejected as degenerate.

Every candidate is accounted for: kept, or in ``rejections`` with a reason (merges included),
so ``kept + rejections == candidates`` holds and is tested.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import shapely

from graphloc.core.rejections import Rejections
from graphloc.geo import Datum

from .heights import HEIGHT_SOURCES, MAX_HEIGHT_M, MAX_LEVELS, tag_height
from .osm_read import OsmExtract

__all__ = ["BuildingParams", "Buildings", "build_buildings", "default_datum"]

_POLY, _MULTI, _COLL = 3, 6, 7


@dataclass(frozen=True)
class BuildingParams:
    """Tunables of footprint cleaning and height assignment."""

    level_height: float = 3.0  # m per building:levels
    default_height: float = 6.0  # m where OSM says nothing (two storeys)
    min_area: float = 1.0  # m^2; smaller polygon pieces are slivers
    max_height: float = MAX_HEIGHT_M  # m; a taller height tag is a tagging error (heights.py says why)
    max_levels: float = MAX_LEVELS  # a building:levels tag above this is a tagging error


@dataclass
class Buildings:
    """Clean footprints in the local ENU frame of ``datum``; arrays share one index."""

    datum: Datum
    polygons: np.ndarray  # shapely MultiPolygon, ENU metres
    osm_type: np.ndarray  # "way" / "relation"
    osm_id: np.ndarray  # int64
    kind: np.ndarray  # "building" / "part"
    height: np.ndarray  # float64 metres
    height_source: np.ndarray  # one of HEIGHT_SOURCES
    n_parts: np.ndarray  # int32, building:part outlines merged into this building
    rejections: Rejections = field(default_factory=Rejections)
    notes: Rejections = field(default_factory=Rejections)

    def __len__(self) -> int:
        return int(len(self.polygons))


def default_datum(lonlat_geoms: np.ndarray) -> Datum:
    """Centre of the data's lon/lat bounding box, on the ellipsoid (h = 0)."""
    w, s, e, n = shapely.total_bounds(lonlat_geoms)
    return Datum(lat0=float((s + n) / 2), lon0=float((w + e) / 2), h0=0.0)


def _where(ext: OsmExtract, i: int) -> str:
    return f"{ext.osm_type[i]} {int(ext.osm_id[i])}"


def build_buildings(ext: OsmExtract, params: BuildingParams = BuildingParams(), datum: Optional[Datum] = None) -> Buildings:
    rej = Rejections()
    rej.merge(ext.rejections)
    notes = Rejections()
    notes.merge(ext.notes)
    n = len(ext)
    keep = np.ones(n, dtype=bool)
    geoms = ext.geometry.copy()
    tags = [dict(t) for t in ext.tags]

    # 1. outlines only: osmnx returns node-mapped buildings as points and open ways as lines
    tid = shapely.get_type_id(geoms)
    for i in np.flatnonzero(~np.isin(tid, (_POLY, _MULTI, _COLL))):
        rej.add(f"not an outline: {getattr(geoms[i], 'geom_type', 'no geometry')}", _where(ext, i))
        keep[i] = False
    for i in np.flatnonzero(keep):
        t = tags[i]
        if t.get("building", "") == "no" and "building:part" not in t:
            rej.add("building=no", _where(ext, i))
            keep[i] = False

    # 2. a building way that is the outer of an assembled building relation duplicates it
    rel_rows = {int(ext.osm_id[i]): i for i in np.flatnonzero(keep & (ext.osm_type == "relation"))}
    outer_of: dict[int, int] = {}
    for rid, outers in ext.relation_outers.items():
        if rid in rel_rows:
            for w in outers:
                outer_of.setdefault(w, rid)
    for i in np.flatnonzero(keep & (ext.osm_type == "way")):
        rid = outer_of.get(int(ext.osm_id[i]))
        if rid is not None and "building" in tags[i] and "building" in tags[rel_rows[rid]]:
            rel_tags = tags[rel_rows[rid]]
            for k in ("height", "building:levels", "min_height"):
                if k in tags[i] and k not in rel_tags:
                    rel_tags[k] = tags[i][k]
            rej.add("merged: way is an outer of its building relation", f"way {int(ext.osm_id[i])} -> relation {rid}")
            keep[i] = False

    # 3. repair invalid outlines, keep polygonal pieces
    idx_keep = np.flatnonzero(keep)
    g = geoms[idx_keep]
    invalid = ~shapely.is_valid(g)
    if invalid.any():
        g[invalid] = shapely.make_valid(g[invalid])
        for j in np.flatnonzero(invalid):
            notes.add("repaired invalid polygon (make_valid)", _where(ext, idx_keep[j]))
    pieces, owner = _polygon_pieces(g)
    no_poly = np.setdiff1d(np.arange(len(g)), owner)
    for j in no_poly:
        rej.add("degenerate: no polygonal area after repair", _where(ext, idx_keep[j]))

    # 4. local ENU metres at the datum (centre of the data's bbox unless given)
    if datum is None:
        datum = default_datum(pieces) if len(pieces) else Datum(0.0, 0.0, 0.0)
    pieces = shapely.transform(pieces, lambda lonlat: datum.to_enu(lonlat[:, 1], lonlat[:, 0])[:, :2])

    # 5. drop slivers; a building with no piece left is degenerate
    big = shapely.area(pieces) >= params.min_area
    for j in np.unique(owner[~big]):
        if not big[owner == j].any():
            rej.add(f"degenerate: area < {params.min_area:g} m^2", _where(ext, idx_keep[j]))
        else:
            notes.add(f"sliver piece < {params.min_area:g} m^2 removed", _where(ext, idx_keep[j]))
    pieces, owner = pieces[big], owner[big]
    rows_with_area, compact = np.unique(owner, return_inverse=True)
    polys = shapely.multipolygons(pieces, indices=compact)
    rows = idx_keep[rows_with_area]  # extract row of each footprint

    # 6. building:part inside a building: height only, not an outline
    is_part = np.array(
        [("building:part" in tags[r]) and tags[r].get("building", "no") == "no" for r in rows], dtype=bool
    )
    is_bldg = ~is_part
    n_parts = np.zeros(len(rows), dtype=np.int32)
    part_height = np.full(len(rows), np.nan)
    merged_part = np.zeros(len(rows), dtype=bool)
    if is_part.any() and is_bldg.any():
        bidx = np.flatnonzero(is_bldg)
        pidx = np.flatnonzero(is_part)
        tree = shapely.STRtree(polys[bidx])
        pi, bj = tree.query(shapely.point_on_surface(polys[pidx]), predicate="within")
        first = np.unique(pi, return_index=True)[1]
        pi, bj = pi[first], bj[first]
        for p, b in zip(pidx[pi], bidx[bj]):
            h, _src = tag_height(tags[rows[p]], params.level_height, notes, _where(ext, rows[p]),
                              params.max_height, params.max_levels)
            if h is not None and not (part_height[b] >= h):
                part_height[b] = h
            n_parts[b] += 1
            merged_part[p] = True
            rej.add("merged: building:part inside a building (height only)", _where(ext, rows[p]))

    # 7. heights with their source
    out = ~merged_part
    height = np.empty(len(rows))
    source = np.empty(len(rows), dtype="<U16")
    for k, r in enumerate(rows):
        if not out[k]:
            continue
        h, src = tag_height(tags[r], params.level_height, notes, _where(ext, r), params.max_height, params.max_levels)
        if h is None and np.isfinite(part_height[k]):
            h, src = float(part_height[k]), "building:part"
        if h is None:
            h, src = params.default_height, "default"
        height[k], source[k] = h, src
    assert set(source[out].tolist()) <= set(HEIGHT_SOURCES)

    return Buildings(
        datum=datum,
        polygons=polys[out],
        osm_type=ext.osm_type[rows[out]].astype("<U8"),
        osm_id=ext.osm_id[rows[out]].astype(np.int64),
        kind=np.where(is_part[out], "part", "building").astype("<U8"),
        height=height[out],
        height_source=source[out],
        n_parts=n_parts[out],
        rejections=rej,
        notes=notes,
    )


def _polygon_pieces(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All Polygon pieces of (Multi)Polygons/GeometryCollections, with the index of their owner."""
    owner = np.arange(len(g))
    parts = g
    while True:
        tid = shapely.get_type_id(parts)
        if not np.isin(tid, (_MULTI, _COLL)).any():
            break
        parts, k = shapely.get_parts(parts, return_index=True)
        owner = owner[k]
    poly = (shapely.get_type_id(parts) == _POLY) & ~shapely.is_empty(parts)
    return parts[poly], owner[poly]
