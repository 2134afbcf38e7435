"""OSM -> prior ingestion on the bundled real OSM files in data/osm, cross-checked independently.

Counts come from reading the raw files here (ElementTree for XML, a plain pyosmium pass for
PBF), areas from pyproj's geodesic polygon area on the lon/lat outlines.
"""

from __future__ import annotations

import bz2
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import shapely
from pyproj import Geod

from priors import IngestParams, ingest_file, load_prior, read_prior
from priors.heights import parse_height, parse_levels
from priors.osm_read import read_osm_file

DATA = Path(__file__).resolve().parents[1] / "data" / "osm"
OAKLAND = DATA / "West-Oakland.osm.bz2"
BAVARIA = DATA / "planet_10.068,48.135_10.071,48.137.osm"
HELSINKI = DATA / "Helsinki.osm.pbf"
GEOD = Geod(ellps="WGS84")



def _xml_root(path: Path) -> ET.Element:
    opener = bz2.open if path.suffix == ".bz2" else open
    with opener(path, "rb") as f:
        return ET.parse(f).getroot()


def _building_elements(root: ET.Element, tag: str) -> list[ET.Element]:
    return [e for e in root.iter(tag) if any(t.get("k") == "building" for t in e.iter("tag"))]


@pytest.fixture(scope="module")
def helsinki(tmp_path_factory):
    out = tmp_path_factory.mktemp("hel") / "helsinki.prior"
    data = ingest_file(HELSINKI, out)
    return data, out


def _geodesic_area(geom, min_area: float = 1.0) -> float:
    """Geodesic area (m^2) of a lon/lat (Multi)Polygon, rings oriented so holes subtract;
    pieces under ``min_area`` (the documented sliver rule) left out."""
    areas = [abs(GEOD.geometry_area_perimeter(shapely.orient_polygons(p))[0]) for p in shapely.get_parts(geom)]
    return sum(a for a in areas if a >= min_area)


def _assert_areas_match(data, src: Path) -> None:
    ext = read_osm_file(src)
    lonlat = {(t, int(i)): g for t, i, g in zip(ext.osm_type, ext.osm_id, ext.geometry)}
    enu_area = shapely.area(data.polygons)
    rel = []
    for k in range(len(data)):
        g = shapely.make_valid(lonlat[(str(data.osm_type[k]), int(data.osm_id[k]))])
        rel.append(abs(enu_area[k] / _geodesic_area(g) - 1.0))
    assert max(rel) < 0.005, f"worst relative area error {max(rel):.2e}"


def test_west_oakland_counts_and_areas(tmp_path):
    n_ways = len(_building_elements(_xml_root(OAKLAND), "way"))
    assert n_ways == 23
    data = ingest_file(OAKLAND, tmp_path / "oak.prior")
    assert len(data) == 23 and set(data.osm_type) == {"way"}
    assert data.rejections == {}
    _assert_areas_match(data, OAKLAND)
    # heights: 2 buildings carry building:levels, the rest fall back to the default
    assert Counter(data.height_source.tolist()) == {"default": 21, "building:levels": 2}
    assert np.all(data.height[data.height_source == "default"] == IngestParams().default_height)


def test_bavaria_counts_reasons_and_areas(tmp_path):
    root = _xml_root(BAVARIA)
    ways = _building_elements(root, "way")
    rels = _building_elements(root, "relation")
    assert (len(ways), len(rels)) == (33, 1)
    one_node = [w.get("id") for w in ways if len(list(w.iter("nd"))) < 4]
    way_ids = {w.get("id") for w in root.iter("way")}
    missing_members = [m.get("ref") for m in rels[0].iter("member") if m.get("ref") not in way_ids]
    assert len(one_node) == 1 and len(missing_members) == 4  # a clipped way, a relation from elsewhere

    data = ingest_file(BAVARIA, tmp_path / "bav.prior")
    rej = {r: v["count"] for r, v in data.rejections.items()}
    assert rej == {
        "degenerate: way with fewer than 4 nodes": 1,
        "degenerate: area < 1 m^2": 1,
        "multipolygon incomplete: member ways missing from extract": 1,
    }
    assert data.rejections["degenerate: way with fewer than 4 nodes"]["examples"] == [f"way {one_node[0]} (1 nodes)"]
    assert len(data) + sum(rej.values()) == 34  # every candidate accounted for
    # the self-intersecting way osmnx split into a bow tie keeps its main piece, sliver counted
    assert data.notes["sliver piece < 1 m^2 removed"]["count"] == 1
    _assert_areas_match(data, BAVARIA)
    assert data.provenance["osm_timestamp"] == "2020-08-10T00:00:00Z"
    assert data.provenance["generator"] == "osmconvert 0.8.11"


def _helsinki_raw():
    """Independent pyosmium pass: building ways/relations and which relations are complete."""
    import osmium

    ways, rels = set(), {}
    all_ways: dict[int, list[int]] = {}
    for o in osmium.FileProcessor(str(HELSINKI), osmium.osm.WAY | osmium.osm.RELATION):
        if o.is_way():
            all_ways[o.id] = [n.ref for n in o.nodes]
            if "building" in o.tags:
                ways.add(o.id)
        elif "building" in o.tags:
            rels[o.id] = [(m.role, m.ref) for m in o.members if m.type == "w"]
    nodes = {n.id for n in osmium.FileProcessor(str(HELSINKI), osmium.osm.NODE)}
    complete = {
        rid
        for rid, mem in rels.items()
        if all(ref in all_ways and all(n in nodes for n in all_ways[ref]) for _r, ref in mem)
    }
    with_inner = {rid for rid in complete if any(role == "inner" for role, _ in rels[rid])}
    return ways, rels, complete, with_inner


def test_helsinki_counts_courtyards_and_areas(helsinki):
    data, out = helsinki
    ways, rels, complete, with_inner = _helsinki_raw()
    assert (len(ways), len(rels)) == (433, 67)
    assert data.provenance["candidates"] == {"way": 554, "relation": 78}  # building + building:part
    rej = {r: v["count"] for r, v in data.rejections.items()}
    assert len(data) + sum(rej.values()) == 554 + 78
    c = data.counts()
    assert (c["footprints"], c["buildings"], c["parts"]) == (450, 444, 6)
    # courtyards stay holes: exactly the complete building relations that have inner members
    assert len(complete) == 61 and len(with_inner) == 61
    pieces, owner = shapely.get_parts(data.polygons, return_index=True)
    holed = {int(data.osm_id[o]) for o in owner[shapely.get_num_interior_rings(pieces) > 0]}
    assert holed == with_inner and c["polygons_with_holes"] == 61
    assert set(data.osm_id[data.osm_type == "relation"].tolist()) == complete
    # two building ways are the outer of a building relation: merged, not duplicated
    assert rej["merged: way is an outer of its building relation"] == 2
    assert rej["merged: building:part inside a building (height only)"] == 118
    _assert_areas_match(data, HELSINKI)
    assert data.provenance["sha256"] == __import__("hashlib").sha256(HELSINKI.read_bytes()).hexdigest()
    assert data.provenance["newest_element_timestamp"] == "2019-04-21T09:50:14Z"


def test_helsinki_heights_with_sources(helsinki):
    data, _ = helsinki
    assert Counter(data.height_source.tolist()) == {"default": 279, "building:levels": 138, "height": 22, "building:part": 11}
    ext = read_osm_file(HELSINKI)
    tags = {(t, int(i)): d for t, i, d in zip(ext.osm_type, ext.osm_id, ext.tags)}
    for k in np.flatnonzero(data.height_source == "height"):
        assert data.height[k] == pytest.approx(parse_height(tags[(data.osm_type[k], int(data.osm_id[k]))]["height"]))
    merged_rel = {int(e.split()[-1]) for e in data.rejections["merged: way is an outer of its building relation"]["examples"]}
    from_merged_way = []
    for k in np.flatnonzero(data.height_source == "building:levels"):
        t = tags[(data.osm_type[k], int(data.osm_id[k]))]
        assert "height" not in t
        if "building:levels" not in t:  # taken over from the merged outer way
            from_merged_way.append(int(data.osm_id[k]))
            continue
        assert data.height[k] == pytest.approx(3.0 * float(t["building:levels"]))
    assert len(from_merged_way) == 1 and set(from_merged_way) <= merged_rel
    assert np.all(data.n_parts[data.height_source == "building:part"] > 0)


def test_height_parsing():
    assert parse_height("12") == 12.0 and parse_height("12.5 m") == 12.5 and parse_height("7,5") == 7.5
    assert parse_height("40 ft") == pytest.approx(12.192) and parse_height("40'") == pytest.approx(12.192)
    assert parse_height("tall") is None and parse_height("0") is None and parse_height("-3") is None
    assert parse_levels("2.5") == 2.5 and parse_levels("two") is None


def test_prior_file_round_trip_and_edges(helsinki, tmp_path):
    data, out = helsinki
    back = read_prior(out)
    assert back.datum == data.datum
    assert np.array_equal(back.osm_id, data.osm_id) and np.array_equal(back.height_source, data.height_source)
    assert np.all(shapely.equals_exact(back.polygons, data.polygons, tolerance=0.0))
    assert np.array_equal(back.edges, data.edges) and np.array_equal(back.points, data.points)
    assert back.provenance == data.provenance and back.params["rdp_eps"] == 0.3
    # default datum = centre of the data's lon/lat bbox, h = 0
    w, s, e, n = back.extent_wgs84()
    assert back.datum.lat0 == pytest.approx((s + n) / 2, abs=1e-9) and back.datum.lon0 == pytest.approx((w + e) / 2, abs=1e-9)
    # outline points: on the outlines, spacing <= 0.5 m, every footprint covered
    dist = shapely.distance(shapely.points(back.points), shapely.boundary(back.polygons[back.point_building]))
    assert dist.max() < 1e-6
    assert set(np.unique(back.point_building)) == set(range(len(back)))
    step = np.hypot(*np.diff(back.points, axis=0).T)[np.diff(back.point_building) == 0]
    assert np.percentile(step, 99) <= 0.5 + 1e-9
    # RDP edges stay within eps of the original outline and are far fewer than OSM's vertices
    mid = (back.edges[:, :2] + back.edges[:, 2:]) / 2
    off = shapely.distance(shapely.points(mid), shapely.boundary(back.polygons[back.edge_building]))
    assert off.max() <= 0.3 + 1e-9
    assert len(back.edges) < 0.8 * (shapely.get_num_coordinates(back.polygons).sum())


def test_datum_override_and_params(tmp_path):
    data = ingest_file(OAKLAND, tmp_path / "o.prior", IngestParams(rdp_eps=0.0, spacing=2.0, default_height=9.0),
                       datum=__import__("graphloc.geo", fromlist=["Datum"]).Datum(37.8065, -122.3, 0.0))
    assert (data.datum.lat0, data.datum.lon0) == (37.8065, -122.3)
    assert np.all(data.height[data.height_source == "default"] == 9.0)
    # rdp_eps 0 keeps every OSM vertex: edges == vertices minus ring closures
    assert len(data.edges) == shapely.get_num_coordinates(data.polygons).sum() - shapely.get_num_geometries(
        data.polygons).sum() - shapely.get_num_interior_rings(shapely.get_parts(data.polygons)).sum()
    assert load_prior(tmp_path / "o.prior").data.params["spacing"] == 2.0
