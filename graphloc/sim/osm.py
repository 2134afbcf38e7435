"""OpenStreetMap input for the urban world: building outlines with heights and the drivable street graph.

Real extracts are clipped at their bounding box, so ways reference nodes that are not in the file
(Helsinki.osm.pbf: 421 such ways); osmnx refuses those graphs. One pyosmium pass therefore writes a
clean OSM XML (refs to absent nodes removed, ways left with fewer than two nodes dropped and counted),
which also turns a .pbf into the XML that osmnx reads. osmnx then does what it is for:
``features_from_xml`` for buildings and ``graph_from_xml`` for the street graph.

:func:`load_osm_buildings` is the one place that reads buildings; it is where the priors package's
reader takes over once a prior file is the input.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..io.errors import LogReadError, Rejections

__all__ = ["DRIVABLE", "OsmBuildings", "clean_osm_xml", "load_osm_buildings", "load_drive_graph"]

log = logging.getLogger(__name__)

#: highway values a car may drive on (osmnx's "drive" filter, minus service sub-types below).
DRIVABLE = {"motorway", "motorway_link", "trunk", "trunk_link", "primary", "primary_link", "secondary",
            "secondary_link", "tertiary", "tertiary_link", "unclassified", "residential", "living_street",
            "service", "road"}
_NO_SERVICE = {"parking_aisle", "driveway", "drive-through", "emergency_access"}
_NO_ACCESS = {"no", "private"}


@dataclass
class OsmBuildings:
    """Building footprints in WGS84 (lon, lat) with heights (m) and where the height came from."""

    polygons: list  # shapely Polygon / MultiPolygon, lon/lat
    heights: np.ndarray
    height_source: list[str]
    osm_ids: list[str]
    rejections: Rejections = field(default_factory=Rejections)


def clean_osm_xml(path: Path, out_dir: Path, rejections: Rejections, highways_only: bool = False) -> Path:
    """Write ``path`` (XML or PBF) as OSM XML without dangling node refs; returns the new file.

    With ``highways_only`` only drivable highway ways and the nodes they use are written, which makes
    ``graph_from_xml`` read a city extract in a fraction of the time.
    """
    import osmium

    path = Path(path)
    if not path.is_file():
        raise LogReadError(path, "no such file")
    try:
        node_ids = {o.id for o in osmium.FileProcessor(str(path), osmium.osm.NODE)}
    except Exception as exc:  # pyosmium raises RuntimeError for unreadable input
        raise LogReadError(path, f"not readable as OSM data: {exc}") from None
    out = Path(out_dir) / (path.name.split(".")[0] + ("_drive" if highways_only else "_clean") + ".osm")
    keep_ways: list = []
    used: set[int] = set()
    for o in osmium.FileProcessor(str(path), osmium.osm.WAY):
        refs = [n.ref for n in o.nodes if n.ref in node_ids]
        if len(refs) != len(o.nodes):
            rejections.add("way clipped at the extract edge (missing nodes removed)", f"way {o.id}")
        if len(refs) < 2:
            rejections.add("way with fewer than 2 nodes in the extract (dropped)", f"way {o.id}")
            continue
        if highways_only and not _is_drivable(dict(o.tags)):
            continue
        keep_ways.append(o.replace(nodes=refs))
        used.update(refs)
    with osmium.SimpleWriter(str(out), overwrite=True) as w:
        for o in osmium.FileProcessor(str(path), osmium.osm.NODE):
            if not highways_only or o.id in used:
                w.add_node(o)
        for o in keep_ways:
            w.add_way(o)
        if not highways_only:
            for o in osmium.FileProcessor(str(path), osmium.osm.RELATION):
                w.add_relation(o)
    return out


def _is_drivable(tags: dict) -> bool:
    hw = tags.get("highway")
    if hw not in DRIVABLE:
        return False
    if hw == "service" and tags.get("service") in _NO_SERVICE:
        return False
    if tags.get("access") in _NO_ACCESS or tags.get("motor_vehicle") in _NO_ACCESS:
        return False
    return tags.get("area") != "yes"


def load_osm_buildings(path: Path, default_height: float, level_height: float,
                       work_dir: Optional[Path] = None) -> OsmBuildings:
    """Building footprints and heights from an OSM file (XML or PBF) via osmnx.features_from_xml.

    Heights: ``height`` tag, else ``building:levels`` x ``level_height``, else ``default_height``
    (the same order as the priors package, whose tag parser is used). Non-polygonal features
    (node-mapped buildings, unclosed ways) are counted as rejections, never silently skipped.
    """
    import osmnx as ox

    from priors.heights import tag_height

    rej = Rejections()
    with tempfile.TemporaryDirectory() as tmp:
        clean = clean_osm_xml(Path(path), Path(work_dir or tmp), rej)
        try:
            gdf = ox.features_from_xml(clean, tags={"building": True})
        except Exception as exc:  # osmnx raises InsufficientResponseError when there is nothing
            if type(exc).__name__ == "InsufficientResponseError":  # no building in the extract
                gdf = None
            else:
                raise LogReadError(path, f"osmnx could not read buildings: {exc}") from None
    polys, heights, srcs, ids = [], [], [], []
    if gdf is not None:
        cols = set(gdf.columns)
        for idx, row in gdf.iterrows():
            g = row.geometry
            where = f"{idx[0]} {idx[1]}" if isinstance(idx, tuple) else str(idx)
            if g is None or g.geom_type not in ("Polygon", "MultiPolygon"):
                rej.add(f"building is a {getattr(g, 'geom_type', 'None')}, not an area (skipped)", where)
                continue
            if not g.is_valid:
                import shapely

                g = shapely.make_valid(g)
                g = max(shapely.get_parts(g), key=lambda p: p.area) if g.geom_type != "Polygon" else g
                if g.geom_type != "Polygon":
                    rej.add("building outline invalid and not repairable (skipped)", where)
                    continue
                rej.add("building outline repaired with make_valid", where)
            tags = {k: str(row[k]) for k in ("height", "building:levels") if k in cols and isinstance(row[k], str)}
            h, src = tag_height(tags, level_height, rej, where)
            if h is None:
                h, src = default_height, "default"
            polys.append(g)
            heights.append(float(h))
            srcs.append(src)
            ids.append(where)
    return OsmBuildings(polys, np.asarray(heights, dtype=np.float64), srcs, ids, rej)


def load_drive_graph(path: Path, rejections: Rejections, work_dir: Optional[Path] = None):
    """The drivable street graph (networkx MultiDiGraph, osmnx attributes, lon/lat) of an OSM file.

    Only the largest strongly connected part is kept, so any route planned on it can be driven
    respecting one-way streets.
    """
    import networkx as nx
    import osmnx as ox

    with tempfile.TemporaryDirectory() as tmp:
        clean = clean_osm_xml(Path(path), Path(work_dir or tmp), rejections, highways_only=True)
        try:
            G = ox.graph_from_xml(clean, bidirectional=False, simplify=True, retain_all=True)
        except Exception as exc:
            raise LogReadError(path, f"no drivable street graph: {exc}", field="highway") from None
    if G.number_of_edges() == 0:
        raise LogReadError(path, "no drivable highway ways in the extract", field="highway")
    comp = max(nx.strongly_connected_components(G), key=len)
    dropped = G.number_of_nodes() - len(comp)
    if dropped:
        rejections.counts["street node outside the largest strongly connected part (not routable)"] += dropped
    return G.subgraph(comp).copy()
