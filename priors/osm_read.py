"""Read building candidates out of an OpenStreetMap source, as WGS84 outlines with their tags.

Three inputs, one result (:class:`OsmExtract`):

- OSM XML (``.osm``, ``.osm.bz2``, ``.osm.gz``) through osmnx ``features_from_xml`` (osmnx assembles
  closed ways and multipolygon relations);
- OSM PBF (``.osm.pbf``, ``.pbf``) through pyosmium's area assembler (osmnx cannot read PBF);
- online, a bbox or a place name through osmnx/Overpass with osmnx's own response cache.

For files, a second, cheap pyosmium pass (a C++ key filter, so Python only sees building-tagged
objects) lists every building candidate way and relation with the facts needed to say *why* a
candidate produced no outline (fewer than 4 nodes, unclosed, multipolygon with member ways missing
from the extract, ...). Every candidate ends up either as an outline or as a counted rejection;
nothing is dropped silently. The same pass gives the newest element timestamp for provenance.

Two more checks, because both readers trust the file where they should not:

- The name picks the decoder, so the first bytes are sniffed first; a PBF or compressed file under
  a plain ``.osm`` name (or XML under ``.osm.pbf``) is a LogReadError saying what it is and the name
  to give it, not "malformed OSM XML".
- Duplicate ids: osmnx and pyosmium's location table keep the last copy of an id. Two more
  passes (ways and relations, then nodes: about 4 us per object in Python) collect every copy of
  the ways and relations the buildings depend on and of their nodes; a building built from an id
  with conflicting copies is rejected with the ids (``conflicting duplicate: ...``), identical
  copies are counted in ``notes`` and kept once.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from graphloc.core.rejections import LogReadError, Rejections
from graphloc.io.file_hash import file_sha256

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
    #: facts about the file that cost no candidate (identical duplicate nodes, the duplicate ids themselves)
    notes: Rejections = field(default_factory=Rejections)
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


sha256_of = file_sha256  # the extract's fingerprint in the prior's provenance


def checked_kind(path: Path) -> str:
    """'xml' or 'pbf' for an OSM file that exists and holds what its name says (else a LogReadError naming it)."""
    kind = source_kind(path)
    if not path.is_file():
        raise LogReadError(path, "no such file")
    check_content_matches_name(path)
    return kind


def read_osm_file(path: Path | str) -> OsmExtract:
    """Read one OSM file (XML through osmnx, PBF through pyosmium); errors name the file."""
    path = Path(path)
    kind = checked_kind(path)
    scan = _scan_candidates(path, kind)
    dups = _find_duplicates(path, scan)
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
    dropped = _apply_duplicates(ext, scan, dups)
    _reconcile(path, ext, scan, dropped, dups.way_defs)
    return ext


def read_osm_online(
    *, bbox: Optional[Sequence[float]] = None, place: Optional[str] = None, cache_dir: Optional[Path] = None,
    overpass_url: Optional[str] = None, nominatim_url: Optional[str] = None,
) -> OsmExtract:
    """Buildings from Overpass via osmnx, ``bbox`` as (south, west, north, east) degrees, or a place name.

    osmnx caches every Overpass response under ``cache_dir`` (its ``settings.cache_folder``), so a
    second run of the same query is offline. ``overpass_url`` / ``nominatim_url`` name another
    server (a local Overpass mirror, or a test server); osmnx's settings are global, so they are put
    back afterwards and one call's endpoint never leaks into the next. A server named here is not asked
    for query slots (osmnx's courtesy to the public overpass-api.de), so an unreachable one fails at
    once instead of after osmnx's 60 s default wait.
    """
    import osmnx as ox
    import requests

    if (bbox is None) == (place is None):
        raise ValueError("give exactly one of bbox or place")
    keep = {k: getattr(ox.settings, k)
            for k in ("use_cache", "cache_folder", "overpass_url", "nominatim_url", "overpass_rate_limit")}
    try:
        ox.settings.use_cache = True
        if cache_dir is not None:
            Path(cache_dir).mkdir(parents=True, exist_ok=True)
            ox.settings.cache_folder = str(cache_dir)
        if overpass_url:  # a mirror of one's own: the public server's slot etiquette (/status, waits) is not its
            ox.settings.overpass_url = overpass_url
            ox.settings.overpass_rate_limit = False
        if nominatim_url:
            ox.settings.nominatim_url = nominatim_url
        tags = {k: True for k in BUILDING_KEYS}
        if bbox is not None:
            s, w, n, e = (float(v) for v in bbox)
            if not (s < n and w < e):
                raise ValueError(f"bbox must be S,W,N,E with S<N and W<E, got {bbox!r}")
            source = f"overpass:bbox={s},{w},{n},{e}"
        else:
            source = f"overpass:place={place}"
        try:
            if bbox is not None:
                gdf = ox.features_from_bbox((w, s, e, n), tags=tags)  # osmnx 2: (left, bottom, right, top)
            else:
                gdf = ox.features_from_place(place, tags=tags)
        except requests.RequestException as exc:
            raise LogReadError(source, f"cannot reach {ox.settings.overpass_url} / {ox.settings.nominatim_url}: "
                                       f"{type(exc).__name__}") from None
    finally:
        for k, v in keep.items():
            setattr(ox.settings, k, v)
    ext = _extract_from_gdf(gdf, source, reader=f"osmnx {ox.__version__} (Overpass)")
    ext.candidates = {t: int((ext.osm_type == t).sum()) for t in ("way", "relation")}
    return ext


# ---------------------------------------------------------------------------------------------
# pyosmium candidate scan (both file kinds)


@dataclass
class _Scan:
    ways: dict[int, tuple[int, bool, int]] = field(default_factory=dict)  # id -> (n nodes, closed, n missing)
    relations: dict[int, tuple[str, list[int]]] = field(default_factory=dict)  # id -> (type, member way ids)
    copies: Counter = field(default_factory=Counter)  # (element type, id) -> building-tagged copies in the file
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
                scan.copies[("way", obj.id)] += 1
            elif obj.is_relation():
                members = [(m.role, m.ref) for m in obj.members if m.type == "w"]
                scan.relations[obj.id] = (obj.tags.get("type", ""), [ref for _, ref in members])
                scan.relation_outers[obj.id] = [ref for role, ref in members if role in ("outer", "")]
                scan.candidates["relation"] += 1
                scan.copies[("relation", obj.id)] += 1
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
# duplicate ids: the same node, way or relation id defined more than once


@dataclass
class _Duplicates:
    """Every definition of the ids a building depends on, and which ids are defined more than once."""

    way_defs: dict[int, list[tuple]] = field(default_factory=dict)  # id -> [(node refs, tags), ...] in file order
    rel_defs: dict[int, list[tuple]] = field(default_factory=dict)  # id -> [(members, tags), ...]
    node_defs: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # id -> [(x, y) fixed-point], ...
    conflicting: dict[str, set[int]] = field(default_factory=lambda: {"node": set(), "way": set(), "relation": set()})
    identical: dict[str, set[int]] = field(default_factory=lambda: {"node": set(), "way": set(), "relation": set()})


def _find_duplicates(path: Path, scan: _Scan) -> _Duplicates:
    """Every copy of the building ways, relations and their member ways, then of every node those reference.

    osmnx keeps the last copy of an id and pyosmium's location table too, so a second definition would
    silently move a node (a 744 x 1112 m sliver from one stray node) or replace a building; here each id's
    copies are compared instead. Plain passes over the ways/relations and then the nodes, with the id test
    in Python (about 4 us per object): osmium's IdFilter keeps a dense bit set per 2^22-id block, and the
    5,116 building nodes of the Helsinki test extract already cost it 450 MB."""
    import osmium

    d = _Duplicates()
    way_ids = set(scan.ways) | {ref for _t, refs in scan.relations.values() for ref in refs}
    rel_ids = set(scan.relations)
    if not way_ids and not rel_ids:
        return d
    try:
        for obj in osmium.FileProcessor(str(path), osmium.osm.WAY | osmium.osm.RELATION):
            if obj.is_way():
                if obj.id in way_ids:
                    tags = tuple(sorted((t.k, t.v) for t in obj.tags))
                    d.way_defs.setdefault(obj.id, []).append((tuple(n.ref for n in obj.nodes), tags))
            elif obj.id in rel_ids:
                tags = tuple(sorted((t.k, t.v) for t in obj.tags))
                members = tuple((m.type, m.ref, m.role) for m in obj.members)
                d.rel_defs.setdefault(obj.id, []).append((members, tags))
        node_ids = {r for defs in d.way_defs.values() for refs, _t in defs for r in refs}
        if node_ids:
            for obj in osmium.FileProcessor(str(path), osmium.osm.NODE):
                if obj.id in node_ids:
                    loc = obj.location
                    xy = (loc.x, loc.y) if loc.valid() else (0x7FFFFFFF, 0x7FFFFFFF)
                    d.node_defs.setdefault(obj.id, []).append(xy)
    except RuntimeError as exc:
        raise _osmium_error(path, "pbf" if source_kind(path) == "pbf" else "xml", exc) from None
    for etype, defs in (("way", d.way_defs), ("relation", d.rel_defs), ("node", d.node_defs)):
        for oid, copies in defs.items():
            if len(copies) > 1:
                (d.identical if len(set(copies)) == 1 else d.conflicting)[etype].add(oid)
    return d


def _node_text(xy: tuple[int, int]) -> str:
    return f"({xy[1] / 1e7:.7f}, {xy[0] / 1e7:.7f})"  # lat, lon from osmium's 1e-7 degree fixed point


def _apply_duplicates(ext: OsmExtract, scan: _Scan, d: _Duplicates) -> set[tuple[str, int]]:
    """Reject every candidate built from a conflicting definition; count identical copies. Returns the
    (type, id) of the candidates rejected here, whose outline rows are removed from ``ext``.

    Accounting (``kept + rejections == candidates``): a conflicting building id is rejected once per
    building-tagged copy the scan counted; an identical duplicate keeps one copy and counts the others as
    ``merged: identical duplicate``. The duplicate ids themselves go to ``notes`` with their definitions.
    """
    for oid in sorted(d.conflicting["node"]):
        ext.notes.add("duplicate node id: conflicting locations",
                      f"node {oid} at " + " and ".join(_node_text(xy) for xy in d.node_defs[oid]))
    for oid in sorted(d.identical["node"]):
        ext.notes.add("duplicate node id: identical copies (tolerated)", f"node {oid}", n=len(d.node_defs[oid]) - 1)
    for etype, defs in (("way", d.way_defs), ("relation", d.rel_defs)):
        for oid in sorted(d.conflicting[etype]):
            ext.notes.add(f"duplicate {etype} id: conflicting definitions", f"{etype} {oid} ({len(defs[oid])} copies)")

    def bad_nodes(wid: int) -> list[int]:
        return sorted({r for refs, _t in d.way_defs.get(wid, []) for r in refs if r in d.conflicting["node"]})

    why: dict[tuple[str, int], tuple[str, str]] = {}
    for wid in scan.ways:
        if wid in d.conflicting["way"]:
            why[("way", wid)] = ("conflicting duplicate: way id defined twice differently",
                                 f"way {wid} ({len(d.way_defs[wid])} copies)")
        elif nodes := bad_nodes(wid):
            why[("way", wid)] = ("conflicting duplicate: a node id defined twice differently",
                                 f"way {wid}: node {', '.join(map(str, nodes[:3]))}")
    for rid, (_rtype, members) in scan.relations.items():
        if rid in d.conflicting["relation"]:
            why[("relation", rid)] = ("conflicting duplicate: relation id defined twice differently",
                                      f"relation {rid} ({len(d.rel_defs[rid])} copies)")
            continue
        all_members = {ref for mem, _t in d.rel_defs.get(rid, []) for typ, ref, _r in mem if typ == "w"} | set(members)
        bad_ways = sorted(w for w in all_members if w in d.conflicting["way"])
        bad = sorted({n for w in all_members for n in bad_nodes(w)})
        if bad_ways or bad:
            what = f"way {', '.join(map(str, bad_ways[:3]))}" if bad_ways else f"node {', '.join(map(str, bad[:3]))}"
            why[("relation", rid)] = ("conflicting duplicate: a member defined twice differently", f"relation {rid}: {what}")
    for key, (reason, where) in why.items():
        ext.rejections.add(reason, where, n=scan.copies[key])
    for etype in ("way", "relation"):
        for oid in sorted(d.identical[etype]):
            if (etype, oid) not in why and scan.copies[(etype, oid)] > 1:
                ext.rejections.add("merged: identical duplicate of a building", f"{etype} {oid}",
                                   n=scan.copies[(etype, oid)] - 1)
    # outline rows: none from a rejected candidate, one per (type, id) otherwise (a reader may emit a copy each)
    seen: set[tuple[str, int]] = set()
    keep = np.zeros(len(ext), dtype=bool)
    for i, (t, oid) in enumerate(zip(ext.osm_type.tolist(), ext.osm_id.tolist())):
        key = (str(t), int(oid))
        keep[i] = key not in why and key not in seen
        seen.add(key)
    if not keep.all():
        ext.geometry, ext.osm_type, ext.osm_id = ext.geometry[keep], ext.osm_type[keep], ext.osm_id[keep]
        ext.tags = [t for t, k in zip(ext.tags, keep) if k]
    return set(why)


# ---------------------------------------------------------------------------------------------
# what the file really is (a name can lie: a PBF or a compressed file saved as .osm)

#: content kind -> (what it is, the name ending that reads it)
_CONTENT = {
    "xml": ("plain OSM XML", ".osm"),
    "bz2": ("bzip2-compressed data", ".osm.bz2"),
    "gzip": ("gzip-compressed data", ".osm.gz"),
    "pbf": ("an OSM PBF file", ".osm.pbf"),
}


def sniff_content(path: Path) -> Optional[str]:
    """'xml', 'bz2', 'gzip' or 'pbf' from the first bytes, or None when none of them matches.

    bzip2 starts ``BZh`` + block size digit, gzip ``1f 8b``; a PBF starts with the 4-byte big-endian
    length of its first BlobHeader, whose field 1 (tag 0x0a) is the string ``OSMHeader``
    (OSM wiki, PBF Format). XML starts with ``<`` after an optional BOM and whitespace.
    """
    with open(path, "rb") as f:
        head = f.read(64)
    if len(head) >= 4 and head[:3] == b"BZh" and head[3:4].isdigit():
        return "bz2"
    if head[:2] == b"\x1f\x8b":
        return "gzip"
    if len(head) >= 15 and head[4] == 0x0A and head[6 : 6 + head[5]] in (b"OSMHeader", b"OSMData"):
        return "pbf"
    text = head.removeprefix(b"\xef\xbb\xbf").lstrip()
    if text.startswith(b"<"):
        return "xml"
    return None


def _named_kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(_PBF_SUFFIXES):
        return "pbf"
    if name.endswith(".bz2"):
        return "bz2"
    if name.endswith(".gz"):
        return "gzip"
    return "xml"


def check_content_matches_name(path: Path) -> None:
    """A LogReadError saying what the file really is and the name to give it, when its bytes and its
    name disagree (the readers pick the decoder by name: a PBF named .osm read as XML is 'malformed XML')."""
    got = sniff_content(path)
    named = _named_kind(path)
    if got is None or got == named:
        return
    what, suffix = _CONTENT[got]
    stem = path.name
    for ending in sorted(_XML_SUFFIXES + _PBF_SUFFIXES, key=len, reverse=True):
        if stem.lower().endswith(ending):
            stem = stem[: -len(ending)]
            break
    raise LogReadError(
        path,
        f"the name says {_CONTENT[named][0]} but the content is {what}; rename it to {stem}{suffix} "
        "(the reader is chosen by the name)",
        field="content",
    )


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


def _reconcile(path: Path, ext: OsmExtract, scan: _Scan, dropped: set[tuple[str, int]],
               way_defs: dict[int, list[tuple]]) -> None:
    """Give every candidate that produced no outline a counted reason.

    Extracts are clipped at their bbox, so the usual reason is a way whose nodes (or a relation
    whose member ways or their nodes) lie outside the extract: checked, not guessed. Candidates
    already rejected for conflicting duplicates (``dropped``) have their reason.
    """
    got_way = set(ext.osm_id[ext.osm_type == "way"].tolist())
    got_rel = set(ext.osm_id[ext.osm_type == "relation"].tolist())
    lost_ways = {wid: v for wid, v in scan.ways.items() if wid not in got_way and ("way", wid) not in dropped}
    lost_rels = {rid: v for rid, v in scan.relations.items()
                 if rid not in got_rel and v[0] == "multipolygon" and ("relation", rid) not in dropped}
    for rid, (rtype, _refs) in scan.relations.items():
        if rid not in got_rel and rtype != "multipolygon" and ("relation", rid) not in dropped:
            ext.rejections.add(f"relation type={rtype or '(none)'} is not a multipolygon", f"relation {rid}")
    way_nodes = {wid: list(defs[0][0]) for wid, defs in way_defs.items()}  # every member way the file has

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




def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "unknown"
