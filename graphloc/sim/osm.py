"""OpenStreetMap input for the urban world: building outlines with heights and the drivable street graph.

Real extracts are clipped at their bounding box, so ways reference nodes that are not in the file
(Helsinki.osm.pbf: 421 such ways); osmnx refuses those graphs. One pyosmium pass therefore writes a
clean OSM XML (refs to absent nodes removed, ways left with fewer than two nodes dropped and counted),
which also turns a .pbf into the XML that osmnx reads. osmnx then builds the street graph
(``graph_from_xml``). Buildings come from the priors package (``priors.ingest_file`` /
``priors.read_prior``), the project's one OSM building reader.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path
from typing import Optional

from ..core.rejections import LogReadError, Rejections

__all__ = ["DRIVABLE", "clean_osm_xml", "load_drive_graph"]

log = logging.getLogger(__name__)

#: highway values a car may drive on (osmnx's "drive" filter, minus service sub-types below).
DRIVABLE = {"motorway", "motorway_link", "trunk", "trunk_link", "primary", "primary_link", "secondary",
            "secondary_link", "tertiary", "tertiary_link", "unclassified", "residential", "living_street",
            "service", "road"}
_NO_SERVICE = {"parking_aisle", "driveway", "drive-through", "emergency_access"}
_NO_ACCESS = {"no", "private"}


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
    keep: dict[int, list[int]] = {}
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
        keep[o.id] = refs
        used.update(refs)
    with osmium.SimpleWriter(str(out), overwrite=True) as w:
        for o in osmium.FileProcessor(str(path), osmium.osm.NODE):
            if not highways_only or o.id in used:
                w.add_node(o)
        for o in osmium.FileProcessor(str(path), osmium.osm.WAY):
            if o.id in keep:
                w.add_way(o.replace(nodes=keep[o.id]))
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
