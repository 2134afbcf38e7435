"""Read building candidates out of an OpenStreetMap source, as WGS84 outlines with their tags.

Three inputs, one result (:class:`OsmExtract`):

- OSM XML (``.osm``, ``.osm.bz2``, ``.osm.gz``) through osmnx ``features_from_xml`` (the issue's choice;
  osmnx assembles closed ways and multipolygon relations);
- OSM PBF (``.osm.pbf``, ``.pbf``) through pyosmium's area assembler (osmnx cannot read PBF);
- online, a bbox or a place name through osmnx/Overpass with osmnx's own response cache.

For files, a second, cheap pyosmium pass (a C++ key filter, so Python only sees building-tagged
objects) lists every building candidate way and relation with the facts needed to say *why* a
candidate produced no outline (fewer than 4 nodes, unclosed, multipolygon with member ways missing
from the extract, ...). Every candidate ends up either as an outline or as a counted rejection;
nothing is dropped silently. The same pass gives the newest element timestamp for provenance.
"""

from __future__ import annotations

import hashlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from graphloc.core.rejections import LogReadError, Rejections

__all__ = ["OsmExtract", "read_osm_file", "read_osm_online", "source_kind", "sha256_of", "BUILDING_KEYS"]

#: Tags that make an OSM object a building candidate.
BUILDING_KEYS = ("building", "building:part")
#: Tags kept per outline (the rest of OSM's tags are not needed by the prior).
KEPT_TAGS = ("building", "building:part", "height", "building:levels", "min_height", "name", "type")

_XML_SUFFIXES = (".osm", ".osm.bz2", ".osm.gz", ".xml", ".xml.bz2", ".xml.gz")
_PBF_SUFFIXES = (".osm.pbf", ".pbf")


@dataclass
class OsmExtract:
    """Building outline candidates in WGS84 (lon, lat), one row per OSM way or relation.

    ``geometry`` holds shapely geometries as the reader assembled them (possibly invalid,
    possibly not polygonal, e.g. a node-mapped building from osmnx): repair and filtering is
    :mod:`priors.buildings`' job, so this module only reports what the file says.
    """

    source: str
    reader: str
    sha256: Optional[str]
    geometry: np.ndarray
    osm_type: np.ndarray  # "way" / "relation" / "node"
    osm_id: np.ndarray  # int64
    tags: list[dict[str, str]]
    #: building relation id -> ids of its outer member ways (to merge a way that duplicates it)
    relation_outers: dict[int, list[int]] = field(default_factory=dict)
    #: candidates seen in the file, by element type ("way", "relation")
    candidates: dict[str, int] = field(default_factory=dict)
    rejections: Rejections = field(default_factory=Rejections)
    osm_timestamp: Optional[str] = None
    newest_element_timestamp: Optional[str] = None
    generator: Optional[str] = None

    def __len__(self) -> int:
        return int(len(self.geometry))


def source_kind(path: Path) -> str:
    """'xml' or 'pbf' from the file name; anything else is an error naming the file."""
    name = path.name.lower()
    if name.endswith(_PBF_SUFFIXES):
        return "pbf"
    if name.endswith(_XML_SUFFIXES):
        return "xml"
    raise LogReadError(
        path, f"unknown file type (expected one of {', '.join(_XML_SUFFIXES + _PBF_SUFFIXES)})", field="suffix"
    )


def sha256_of(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def read_osm_file(path: Path | str) -> OsmExtract:
    """Read one OSM file (XML through osmnx, PBF through pyosmium); errors name the file."""
    path = Path(path)
    kind = source_kind(path)
    if not path.is_file():
        raise LogReadError(path, "no such file")
    scan = _scan_candidates(path, kind)
    if kind == "pbf":
        ext = _read_pbf_areas(path)
    else:
        ext = _read_xml_osmnx(path)
    ext.sha256 = sha256_of(path)
    ext.relation_outers = scan.relation_outers
    ext.candidates = dict(scan.candidates)
    ext.newest_element_timestamp = scan.newest
    ext.osm_timestamp = scan.header_timestamp
    ext.generator = scan.generator
    _reconcile(path, ext, scan)
    return ext


def read_osm_online(
    *, bbox: Optional[Sequence[float]] = None, place: Optional[str] = None, cache_dir: Optional[Path] = None
) -> OsmExtract:
    """Buildings from Overpass via osmnx, ``bbox`` as (south, west, north, east) degrees, or a place name.

    osmnx caches every Overpass response under ``cache_dir`` (its ``settings.cache_folder``), so a
    second run of the same query is offline. Not exercised by the tests (they never use the network).
    """
    import osmnx as ox

    if (bbox is None) == (place is None):
        raise ValueError("give exactly one of bbox or place")
    ox.settings.use_cache = True
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        ox.settings.cache_folder = str(cache_dir)
    tags = {k: True for k in BUILDING_KEYS}
    if bbox is not None:
        s, w, n, e = (float(v) for v in bbox)
        if not (s < n and w < e):
            raise ValueError(f"bbox must be S,W,N,E with S<N and W<E, got {bbox!r}")
        gdf = ox.features_from_bbox((w, s, e, n), tags=tags)  # osmnx 2: (left, bottom, right, top)
        source = f"overpass:bbox={s},{w},{n},{e}"
    else:
        gdf = ox.features_from_place(place, tags=tags)
        source = f"overpass:place={place}"
    ext = _extract_from_gdf(gdf, source, reader=f"osmnx {ox.__version__} (Overpass)")
    ext.candidates = {t: int((ext.osm_type == t).sum()) for t in ("way", "relation")}
    return ext


# ---------------------------------------------------------------------------------------------
# pyosmium candidate scan (both file kinds)


@dataclass
class _Scan:
    ways: dict[int, tuple[int, bool, int]] = field(default_factory=dict)  # id -> (n nodes, closed, n missing)
    relations: dict[int, tuple[str, list[int]]] = field(default_factory=dict)  # id -> (type, member way ids)
    relation_outers: dict[int, list[int]] = field(default_factory=dict)
    candidates: dict[str, int] = field(default_factory=lambda: {"way": 0, "relation": 0})
    newest: Optional[str] = None
    locations: object = None  # the scan's node location table (lookups for the reconciliation)
    header_timestamp: Optional[str] = None
    generator: Optional[str] = None


def _osmium_error(path: Path, kind: str, exc: Exception) -> LogReadError:
    what = "malformed OSM XML" if kind == "xml" else "malformed OSM PBF"
    return LogReadError(path, f"{what}: {exc}")


def _scan_candidates(path: Path, kind: str) -> _Scan:
    import osmium

    scan = _Scan()
    newest = None
    try:
        # node locations are cached in C++ (all nodes); Python sees only building-tagged objects
        fp = osmium.FileProcessor(str(path)).with_locations()
        header = fp.header
        scan.generator = header.get("generator") or None
        scan.header_timestamp = header.get("osmosis_replication_timestamp") or None
        for obj in fp.with_filter(osmium.filter.KeyFilter(*BUILDING_KEYS)):
            ts = obj.timestamp
            if ts is not None and ts.year > 1970 and (newest is None or ts > newest):
                newest = ts
            if obj.is_way():
                refs = obj.nodes
                n = len(refs)
                missing = sum(1 for r in refs if not r.location.valid())
                scan.ways[obj.id] = (n, n > 0 and refs[0].ref == refs[-1].ref, missing)
                scan.candidates["way"] += 1
            elif obj.is_relation():
                members = [(m.role, m.ref) for m in obj.members if m.type == "w"]
                scan.relations[obj.id] = (obj.tags.get("type", ""), [ref for _, ref in members])
                scan.relation_outers[obj.id] = [ref for role, ref in members if role in ("outer", "")]
                scan.candidates["relation"] += 1
    except RuntimeError as exc:
        raise _osmium_error(path, kind, exc) from None
    scan.locations = fp.node_location_storage
    scan.newest = newest.strftime("%Y-%m-%dT%H:%M:%SZ") if newest is not None else None
    if kind == "xml" and scan.header_timestamp is None:
        scan.header_timestamp = _xml_root_timestamp(path)
    return scan


def _xml_root_timestamp(path: Path) -> Optional[str]:
    """The ``<osm timestamp=...>`` attribute (osmconvert writes it; libosmium's header drops it)."""
    import bz2
    import gzip

    name = path.name.lower()
    opener = bz2.open if name.endswith(".bz2") else gzip.open if name.endswith(".gz") else open
    with opener(path, "rb") as f:
        for _event, elem in ET.iterparse(f, events=("start",)):
            return elem.attrib.get("timestamp") or None
    return None


# ---------------------------------------------------------------------------------------------
# geometry backends


def _read_pbf_areas(path: Path) -> OsmExtract:
    import osmium
    import shapely

    fab = osmium.geom.WKBFactory()
    wkb: list[str] = []
    types: list[str] = []
    ids: list[int] = []
    tags: list[dict[str, str]] = []
    rej = Rejections()
    try:
        proc = osmium.FileProcessor(str(path)).with_areas(osmium.filter.KeyFilter(*BUILDING_KEYS))
        for obj in proc.with_filter(osmium.filter.KeyFilter(*BUILDING_KEYS)):
            if not obj.is_area():
                continue
            etype = "way" if obj.from_way() else "relation"
            try:
                wkb.append(fab.create_multipolygon(obj))
            except (RuntimeError, osmium.InvalidLocationError) as exc:
                rej.add("no geometry: node locations missing", f"{etype} {obj.orig_id()}: {exc}")
                continue
            types.append(etype)
            ids.append(obj.orig_id())
            t = obj.tags
            tags.append({k: t[k] for k in KEPT_TAGS if k in t})
    except RuntimeError as exc:
        raise _osmium_error(path, "pbf", exc) from None
    geoms = shapely.from_wkb(wkb) if wkb else np.empty(0, dtype=object)
    return OsmExtract(
        source=str(path),
        reader=f"pyosmium {_version('osmium')}",
        sha256=None,
        geometry=np.asarray(geoms, dtype=object),
        osm_type=np.asarray(types, dtype="<U8"),
        osm_id=np.asarray(ids, dtype=np.int64),
        tags=tags,
        rejections=rej,
    )


def _read_xml_osmnx(path: Path) -> OsmExtract:
    import osmnx as ox
    from osmnx._errors import InsufficientResponseError

    try:
        gdf = ox.features_from_xml(path, tags={k: True for k in BUILDING_KEYS})
    except ET.ParseError as exc:
        raise LogReadError(path, f"malformed OSM XML: {exc}") from None
    except InsufficientResponseError:
        gdf = None
    return _extract_from_gdf(gdf, str(path), reader=f"osmnx {ox.__version__}")


def _extract_from_gdf(gdf, source: str, reader: str) -> OsmExtract:
    """osmnx GeoDataFrame (index (element, id)) -> OsmExtract, keeping only the tags we use."""
    if gdf is None or len(gdf) == 0:
        empty = np.empty(0, dtype=object)
        return OsmExtract(source, reader, None, empty, np.empty(0, "<U8"), np.empty(0, np.int64), [])
    elements = gdf.index.get_level_values(0).astype(str).to_numpy()
    ids = gdf.index.get_level_values(1).to_numpy().astype(np.int64)
    cols = [c for c in KEPT_TAGS if c in gdf.columns]
    records = gdf[cols].to_dict("records")
    tags = [{k: str(v) for k, v in r.items() if isinstance(v, str) or (v is not None and v == v)} for r in records]
    return OsmExtract(
        source=source,
        reader=reader,
        sha256=None,
        geometry=np.asarray(gdf.geometry.to_numpy(), dtype=object),
        osm_type=elements.astype("<U8"),
        osm_id=ids,
        tags=tags,
    )


def _reconcile(path: Path, ext: OsmExtract, scan: _Scan) -> None:
    """Give every candidate that produced no outline a counted reason.

    Extracts are clipped at their bbox, so the usual reason is a way whose nodes (or a relation
    whose member ways or their nodes) lie outside the extract: checked, not guessed.
    """
    got_way = set(ext.osm_id[ext.osm_type == "way"].tolist())
    got_rel = set(ext.osm_id[ext.osm_type == "relation"].tolist())
    lost_ways = {wid: v for wid, v in scan.ways.items() if wid not in got_way}
    lost_rels = {rid: v for rid, v in scan.relations.items() if rid not in got_rel and v[0] == "multipolygon"}
    for rid, (rtype, _refs) in scan.relations.items():
        if rid not in got_rel and rtype != "multipolygon":
            ext.rejections.add(f"relation type={rtype or '(none)'} is not a multipolygon", f"relation {rid}")
    member_ids = {ref for _t, refs in lost_rels.values() for ref in refs}
    way_nodes = _way_node_refs(path, member_ids)

    def nodes_missing(wid: int) -> int:
        return sum(1 for n in way_nodes.get(wid, ()) if not _has_location(scan.locations, n))

    for wid, (n, closed, missing) in lost_ways.items():
        if n < 4:
            ext.rejections.add("degenerate: way with fewer than 4 nodes", f"way {wid} ({n} nodes)")
        elif not closed:
            ext.rejections.add("unclosed way", f"way {wid}")
        elif missing > 0:
            ext.rejections.add("way incomplete: nodes missing from extract", f"way {wid} ({missing} of {n} nodes missing)")
        else:
            ext.rejections.add("no outline assembled (invalid ring)", f"way {wid}")
    for rid, (_rtype, refs) in lost_rels.items():
        absent = [r for r in refs if r not in way_nodes]
        if absent:
            ext.rejections.add(
                "multipolygon incomplete: member ways missing from extract",
                f"relation {rid} ({len(absent)} of {len(refs)} ways missing)",
            )
        elif any(nodes_missing(r) for r in refs):
            ext.rejections.add("multipolygon incomplete: member nodes missing from extract", f"relation {rid}")
        else:
            ext.rejections.add("multipolygon rings do not close", f"relation {rid}")


def _has_location(table, node_id: int) -> bool:
    try:
        return table.get(node_id).valid()
    except KeyError:
        return False


def _way_node_refs(path: Path, way_ids: set[int]) -> dict[int, list[int]]:
    """Node refs of the given ways (only the member ways of relations that did not assemble)."""
    import osmium

    if not way_ids:
        return {}
    fp = osmium.FileProcessor(str(path), osmium.osm.WAY).with_filter(osmium.filter.IdFilter(way_ids))
    return {w.id: [n.ref for n in w.nodes] for w in fp}


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "unknown"
