"""Tiled priors: the bundled Helsinki extract cut into 250 m tiles at one datum and ingested on a local Ray
(2 workers) answers the same line queries as the untiled ingest, and a drive loads only the tiles it can see."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import BUNDLED
from typer.testing import CliRunner

from graphloc.geo import Datum
from priors import IngestParams, ingest_file
from priors.cli import app
from priors.tiles import TiledPrior

HELSINKI = BUNDLED / "osm" / "Helsinki.osm.pbf"
DATUM = "60.171,24.944,0"
runner = CliRunner()


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiles") / "helsinki.tiles"
    r = runner.invoke(app, ["ingest", str(HELSINKI), "-o", str(out), "--datum", DATUM, "--tile-size", "250",
                            "--local-cpus", "2"])
    assert r.exit_code == 0, r.output
    untiled = ingest_file(HELSINKI, None, IngestParams(), Datum.parse(DATUM))
    return untiled, TiledPrior(out)


def _rows(data):
    return {(t, int(i)): k for k, (t, i) in enumerate(zip(data.osm_type, data.osm_id))}


def test_every_building_once_with_identical_lines(both):
    untiled, tiled = both
    idx = tiled.index
    assert idx["counts"]["tiles"] > 10 and idx["counts"]["footprints"] == len(untiled) == 450
    whole = tiled.load().data
    ru, rt = _rows(untiled), _rows(whole)
    assert set(ru) == set(rt) and len(rt) == len(whole)  # no building lost or doubled at a tile border
    for key, i in ru.items():
        j = rt[key]
        assert np.array_equal(untiled.edges[untiled.edge_building == i], whole.edges[whole.edge_building == j]), key
        # outline points: the densifier's arc length is a running sum over the whole extract, so a point's last
        # bits depend on what came before it in the file (1e-12 m here); the lines themselves are bit-identical
        pa, pb = untiled.points[untiled.point_building == i], whole.points[whole.point_building == j]
        assert pa.shape == pb.shape and np.abs(pa - pb).max() < 1e-9
        assert untiled.height[i] == whole.height[j] and untiled.height_source[i] == whole.height_source[j]
        assert untiled.n_parts[i] == whole.n_parts[j]


def test_the_same_answers_to_line_queries(both):
    from priors import BuildingPrior

    untiled, tiled = both
    a, b = BuildingPrior(untiled), tiled.load()
    x0, y0, x1, y1 = untiled.extent_local()
    pts = np.random.default_rng(1).uniform([x0, y0], [x1, y1], (3000, 2))
    na, nb = a.nearest_edges(pts), b.nearest_edges(pts)
    lines_a = {tuple(e) for e in a.edges}
    assert all(tuple(e) in lines_a for e in b.edges[nb.index])  # a line of the untiled prior, whatever its row
    same = np.all(a.edges[na.index] == b.edges[nb.index], axis=1)
    assert same.mean() > 0.95  # the rest: ties (a corner shared by two edges), picked in the tree's order
    assert np.array_equal(na.distance[same], nb.distance[same]) and np.array_equal(na.closest[same], nb.closest[same])
    assert np.abs(na.distance - nb.distance).max() < 1e-9 and np.abs(na.closest - nb.closest).max() < 1e-9
    angles = np.radians(np.arange(0, 360, 0.5))
    for x, y in pts[:20]:
        assert np.array_equal(a.expected_scan(x, y, 0.3, angles, 60.0), b.expected_scan(x, y, 0.3, angles, 60.0))


def test_a_drive_loads_only_the_tiles_it_can_see(both):
    untiled, tiled = both
    from priors import BuildingPrior

    a = BuildingPrior(untiled)
    x0, y0, x1, y1 = untiled.extent_local()
    drive = np.column_stack([np.linspace(x0, x0 + 200, 50), np.full(50, y0 + 100)])  # 200 m along the south edge
    radius = 50.0
    near = tiled.load_near(drive, radius)
    assert 0 < len(tiled.loaded) < len(tiled.tiles)  # not the whole city
    assert len(near) < len(untiled)
    for p in drive:  # within the radius of the drive: the same lines as the whole prior
        ea = {tuple(e) for e in a.edges[a.edges_within(p, radius)]}
        eb = {tuple(e) for e in near.edges[near.edges_within(p, radius)]}
        assert ea == eb
    na, nb = a.nearest_edges(drive, radius), near.nearest_edges(drive, radius)
    assert np.array_equal(na.distance, nb.distance)


def test_index_and_bad_options(both, tmp_path):
    _, tiled = both
    idx = json.loads((tiled.folder / "index.json").read_text())
    assert idx["datum"]["lat0"] == 60.171 and idx["tile_size_m"] == 250.0 and idx["margin_m"] > 0
    for t in idx["tiles"]:  # each tile is an ordinary prior file
        r = runner.invoke(app, ["info", str(tiled.folder / t["file"]), "--json"])
        assert r.exit_code == 0 and json.loads(r.output)["counts"]["footprints"] == t["footprints"]
        break
    r = runner.invoke(app, ["ingest", str(HELSINKI), "-o", str(tmp_path / "t"), "--tile-size", "-5"])
    assert r.exit_code == 1 and "tile size must be a positive number" in r.output
    r = runner.invoke(app, ["ingest", "--bbox", "1,2,3,4", "-o", str(tmp_path / "t"), "--tile-size", "100"])
    assert r.exit_code == 1 and "--tile-size cuts a file" in r.output


def _nmea(lat: float, lon: float, hhmmss: str) -> str:
    la, lo = abs(lat), abs(lon)
    body = (f"GPGGA,{hhmmss}.00,{int(la):02d}{(la % 1) * 60:07.4f},{'N' if lat >= 0 else 'S'},"
            f"{int(lo):03d}{(lo % 1) * 60:07.4f},{'E' if lon >= 0 else 'W'},1,08,0.9,10.0,M,18.0,M,,")
    ck = 0
    for ch in body:
        ck ^= ord(ch)
    return f"${body}*{ck:02X}\n"


def test_a_run_loads_the_tiles_near_its_gnss_fixes(both, tmp_path):
    """`graphloc optimise --prior TILES`: the tiles within reach of the log's fixes, not the city."""
    from graphloc.config import GraphlocConfig
    from graphloc.optimise_run import PRIOR_TILE_SLACK_M, load_run_prior

    untiled, tiled = both
    x0, y0, _x1, _y1 = untiled.extent_local()
    enu = np.column_stack([np.linspace(x0 + 20, x0 + 120, 10), np.full(10, y0 + 20)])  # 100 m in the SW corner
    llh = tiled.datum.to_geodetic(enu[:, 0], enu[:, 1], 0.0)
    log = tmp_path / "drive.nmea"
    log.write_text("".join(_nmea(la, lo, f"1200{k:02d}") for k, (la, lo, _h) in enumerate(llh)))
    cfg = GraphlocConfig()
    prior, note = load_run_prior(tiled.folder, log, cfg)
    reach = max(cfg.sensors.buildings.association.search_radius, cfg.sensors.buildings.scan.max_range) + PRIOR_TILE_SLACK_M
    want = TiledPrior(tiled.folder).tiles_near(enu, reach)
    assert prior.data.provenance["tile_ij"] == want and 0 < len(want) < len(tiled.tiles)
    assert note.startswith(f"{len(want)} of {len(tiled.tiles)} tiles loaded") and "10 GNSS fixes" in note
    # every footprint within the reach of a fix is there
    from priors import BuildingPrior

    a = BuildingPrior(untiled)
    for p in enu:
        ea = {tuple(e) for e in a.edges[a.edges_within(p, reach - PRIOR_TILE_SLACK_M)]}
        assert ea <= {tuple(e) for e in prior.edges}
