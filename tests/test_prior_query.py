"""Query API: a hand-checkable square building (known ranges), and Helsinki against shapely."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import shapely

from graphloc.geo import Datum
from priors import IngestParams, ingest_file, load_prior

DATA = Path(__file__).resolve().parents[1] / "data" / "osm"
HELSINKI = DATA / "Helsinki.osm.pbf"
DATUM = Datum(48.0, 11.0, 0.0)
# a 10 m x 10 m building, ENU corners exact (lat/lon written with full float precision)
SQUARE = [(10.0, -5.0), (20.0, -5.0), (20.0, 5.0), (10.0, 5.0)]


def write_square_osm(path: Path, corners=SQUARE, datum: Datum = DATUM) -> Path:
    llh = datum.to_geodetic([c[0] for c in corners], [c[1] for c in corners], 0.0)
    nodes = "\n".join(f'  <node id="{i + 1}" lat="{la!r}" lon="{lo!r}" version="1"/>' for i, (la, lo, _h) in enumerate(llh.tolist()))
    refs = "".join(f'<nd ref="{i + 1}"/>' for i in range(len(corners))) + '<nd ref="1"/>'
    path.write_text(
        "<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\" generator=\"test\">\n"
        f"{nodes}\n  <way id=\"100\" version=\"1\">{refs}<tag k=\"building\" v=\"yes\"/><tag k=\"height\" v=\"12\"/></way>\n</osm>\n"
    )
    return path


@pytest.fixture(scope="module")
def square(tmp_path_factory):
    d = tmp_path_factory.mktemp("sq")
    ingest_file(write_square_osm(d / "square.osm"), d / "square.prior", datum=DATUM)
    return load_prior(d / "square.prior")


def test_square_geometry_and_edges(square):
    assert len(square) == 1 and square.data.height[0] == 12.0 and square.data.height_source[0] == "height"
    assert square.polygons[0].area == pytest.approx(100.0, abs=1e-4)
    assert len(square.edges) == 4
    # counter-clockwise exterior: outward normals point away from the centre (15, 0)
    mid = (square.edges[:, :2] + square.edges[:, 2:]) / 2
    assert np.all(np.einsum("ij,ij->i", square.normals, mid - [15.0, 0.0]) > 4.99)


def test_square_expected_scan_known_ranges(square):
    angles = np.array([0.0, math.atan2(4.0, 10.0), math.atan2(5.0, 10.0) + 1e-3, math.pi, -math.pi / 2])
    r = square.expected_scan(0.0, 0.0, 0.0, angles, max_range=50.0)
    assert r[0] == pytest.approx(10.0, abs=1e-4)
    assert r[1] == pytest.approx(math.hypot(10.0, 4.0), abs=1e-4)
    # a beam just above the near corner (10, 5) passes over the building; behind and south: nothing
    assert math.isinf(r[2]) and math.isinf(r[3]) and math.isinf(r[4])
    # yaw rotates the beams: facing north-east from (15, -20) the beam at body angle +pi/4 looks north
    r2 = square.expected_scan(15.0, -20.0, math.pi / 4, np.array([math.pi / 4, -math.pi / 4]), max_range=50.0)
    assert r2[0] == pytest.approx(15.0, abs=1e-4) and math.isinf(r2[1])  # the east beam passes south of it
    # max_range cuts: the wall at 10 m is not seen with a 9.9 m sensor
    assert math.isinf(square.expected_scan(0.0, 0.0, 0.0, np.array([0.0]), max_range=9.9)[0])
    # from inside, the walls are 5 m away in all four axis directions
    inside = square.expected_scan(15.0, 0.0, 0.0, np.arange(4) * math.pi / 2, max_range=50.0)
    assert np.allclose(inside, 5.0, atol=1e-4)


def test_square_nearest_edge_and_containment(square):
    pts = np.array([[0.0, 0.0], [15.0, 8.0], [25.0, 7.0], [14.0, 1.0]])
    ne = square.nearest_edges(pts)
    assert np.allclose(ne.distance, [10.0, 3.0, math.hypot(5.0, 2.0), 4.0], atol=1e-4)
    assert np.allclose(ne.closest, [[10.0, 0.0], [15.0, 5.0], [20.0, 5.0], [10.0, 1.0]], atol=1e-4)
    assert np.allclose(ne.normal[:2], [[-1.0, 0.0], [0.0, 1.0]], atol=1e-6)
    far = square.nearest_edges(pts, max_distance=3.5)
    assert far.index.tolist()[0] == -1 and math.isinf(far.distance[0]) and far.index[1] >= 0
    assert square.building_at(pts).tolist() == [-1, -1, -1, 0]


@pytest.fixture(scope="module")
def helsinki(tmp_path_factory):
    out = tmp_path_factory.mktemp("helq") / "h.prior"
    ingest_file(HELSINKI, out)
    return load_prior(out).build_index()


def test_nearest_edges_agree_with_shapely(helsinki):
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = helsinki.data.extent_local()
    pts = rng.uniform([x0, y0], [x1, y1], size=(400, 2))
    ne = helsinki.nearest_edges(pts)
    all_edges = shapely.multilinestrings(helsinki.edge_lines)
    ref = shapely.distance(shapely.points(pts), all_edges)
    assert np.allclose(ne.distance, ref, atol=1e-9)
    # the closest point is on the returned edge, at the returned distance
    on_edge = shapely.distance(shapely.points(ne.closest), helsinki.edge_lines[ne.index])
    assert on_edge.max() < 1e-9
    assert np.allclose(np.hypot(*(pts - ne.closest).T), ne.distance, atol=1e-9)
    assert np.allclose(np.hypot(*ne.normal.T), 1.0)


def test_edges_within_agrees_with_brute_force(helsinki):
    for xy, r in (((0.0, 0.0), 40.0), ((120.0, -300.0), 75.0), ((5000.0, 0.0), 10.0)):
        ref = np.flatnonzero(shapely.distance(helsinki.edge_lines, shapely.Point(xy)) <= r)
        assert np.array_equal(helsinki.edges_within(xy, r), ref)


def test_outward_normals_on_real_outlines(tmp_path):
    ingest_file(HELSINKI, tmp_path / "h0.prior", IngestParams(rdp_eps=0.0))
    prior = load_prior(tmp_path / "h0.prior")
    mid = (prior.edges[:, :2] + prior.edges[:, 2:]) / 2
    own = prior.polygons[prior.data.edge_building]
    out = shapely.contains_xy(own, *(mid + 0.01 * prior.normals).T)
    inn = shapely.contains_xy(own, *(mid - 0.01 * prior.normals).T)
    ok = ~out & inn  # material on the left, street or courtyard on the right
    assert ok.mean() > 0.999, f"{(~ok).sum()} of {len(ok)} edges misoriented"


def test_expected_scan_agrees_with_shapely_rays(helsinki):
    x, y, yaw, max_range = 10.0, -40.0, 0.3, 80.0
    angles = np.linspace(-math.pi, math.pi, 180, endpoint=False)
    r = helsinki.expected_scan(x, y, yaw, angles, max_range)
    assert np.isfinite(r).sum() > 20
    walls = shapely.multilinestrings(helsinki.edge_lines)
    for a, got in zip(angles, r):
        ray = shapely.LineString([(x, y), (x + max_range * math.cos(yaw + a), y + max_range * math.sin(yaw + a))])
        hit = ray.intersection(walls)
        ref = math.inf if hit.is_empty else shapely.distance(shapely.Point(x, y), hit)
        assert (math.isinf(got) and math.isinf(ref)) or got == pytest.approx(ref, abs=1e-6)
