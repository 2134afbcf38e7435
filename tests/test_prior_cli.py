"""graphloc-prior CLI: ingest / info / export, GeoJSON round trip, and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from typer.testing import CliRunner

from priors import load_prior, read_prior
from priors.cli import app
from priors.prior_file import PriorWriteError, write_prior

DATA = Path(__file__).resolve().parents[1] / "data" / "osm"
BAVARIA = DATA / "planet_10.068,48.135_10.071,48.137.osm"
HELSINKI = DATA / "Helsinki.osm.pbf"
REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()



def _one_line_error(result, *needles: str) -> None:
    assert result.exit_code == 1, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture(scope="module")
def helsinki_prior(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "helsinki.prior"
    res = runner.invoke(app, ["ingest", str(HELSINKI), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "450 footprints (444 buildings, 6 parts, 61 with courtyards)" in res.output
    return out


def test_info_prints_counts_datum_provenance(helsinki_prior):
    res = runner.invoke(app, ["info", str(helsinki_prior)])
    assert res.exit_code == 0, res.output
    assert "450  (444 buildings, 6 parts, 61 polygons with holes)" in res.output
    assert "lat 60.1715863" in res.output and "sha256      b73e9c2c82054d65" in res.output
    assert "54  way incomplete: nodes missing from extract" in res.output
    m = json.loads(runner.invoke(app, ["info", str(helsinki_prior), "--json"]).output)
    assert m["format_version"] == 1 and m["counts"]["edges"] == len(read_prior(helsinki_prior).edges)


def test_geojson_round_trip(helsinki_prior, tmp_path):
    out = tmp_path / "h.geojson"
    res = runner.invoke(app, ["export", str(helsinki_prior), "--geojson", str(out)])
    assert res.exit_code == 0, res.output
    prior = load_prior(helsinki_prior)
    fc = json.loads(out.read_text())
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 450
    geoms = [shapely.geometry.shape(f["geometry"]) for f in fc["features"]]
    props = [f["properties"] for f in fc["features"]]
    assert [p["osm_id"] for p in props] == prior.data.osm_id.tolist()
    assert [p["height_source"] for p in props] == prior.data.height_source.tolist()
    holes = shapely.get_num_interior_rings(shapely.get_parts(geoms))
    assert (holes > 0).sum() == 61  # polygons with courtyards
    assert holes.sum() == shapely.get_num_interior_rings(shapely.get_parts(prior.polygons)).sum() == 72
    lon, lat = shapely.get_coordinates(geoms).T
    assert 24.93 < lon.min() and lon.max() < 24.96 and 60.16 < lat.min() and lat.max() < 60.18  # lon/lat order
    # back into the prior's ENU frame, the footprints coincide to a millimetre
    dat = prior.datum
    enu = shapely.transform(np.array(geoms, dtype=object), lambda c: dat.to_enu(c[:, 1], c[:, 0])[:, :2])
    assert shapely.hausdorff_distance(enu, prior.polygons).max() < 1e-3
    # and a GIS reader (GDAL via pyogrio) opens it with the attributes
    import pyogrio

    df = pyogrio.read_dataframe(out)
    assert len(df) == 450 and {"osm_id", "height", "height_source", "kind"} <= set(df.columns)


def test_module_entry_point(helsinki_prior):
    res = subprocess.run([sys.executable, "-m", "priors.cli", "info", str(helsinki_prior)], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0 and "footprints  450" in res.stdout


def test_error_malformed_xml(tmp_path):
    bad = tmp_path / "broken.osm"
    bad.write_bytes(BAVARIA.read_bytes()[:3000])
    _one_line_error(runner.invoke(app, ["ingest", str(bad), "-o", str(tmp_path / "x.prior")]), "broken.osm", "malformed OSM XML")
    assert not (tmp_path / "x.prior").exists()


def test_error_malformed_pbf(tmp_path):
    bad = tmp_path / "garbage.osm.pbf"
    bad.write_bytes(b"\x00\x00\x00\x0dnot a pbf at all" * 10)
    _one_line_error(runner.invoke(app, ["ingest", str(bad), "-o", str(tmp_path / "x.prior")]), "garbage.osm.pbf", "malformed OSM PBF")


def test_error_no_buildings(tmp_path):
    src = tmp_path / "roads.osm"
    src.write_text(
        "<?xml version='1.0'?>\n<osm version=\"0.6\">\n<node id=\"1\" lat=\"48.0\" lon=\"11.0\"/>"
        "<node id=\"2\" lat=\"48.001\" lon=\"11.0\"/><way id=\"5\"><nd ref=\"1\"/><nd ref=\"2\"/>"
        "<tag k=\"highway\" v=\"residential\"/></way>\n</osm>\n"
    )
    _one_line_error(runner.invoke(app, ["ingest", str(src), "-o", str(tmp_path / "x.prior")]), "roads.osm", "no buildings")


def test_error_unknown_file_type(tmp_path):
    src = tmp_path / "area.shp"
    src.write_text("x")
    _one_line_error(runner.invoke(app, ["ingest", str(src), "-o", str(tmp_path / "x.prior")]), "area.shp", "unknown file type")
    res = runner.invoke(app, ["ingest", str(tmp_path / "missing.osm"), "-o", str(tmp_path / "x.prior")])
    _one_line_error(res, "missing.osm", "no such file")


def test_error_unwritable_output(tmp_path):
    a_file = tmp_path / "plain.txt"
    a_file.write_text("x")
    _one_line_error(runner.invoke(app, ["ingest", str(BAVARIA), "-o", str(a_file / "x.prior")]), "x.prior", "does not exist")
    a_dir = tmp_path / "taken.prior"
    a_dir.mkdir()
    _one_line_error(runner.invoke(app, ["ingest", str(BAVARIA), "-o", str(a_dir)]), "taken.prior", "cannot write prior")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.txt", "taken.prior"]  # no temp file left


def test_error_not_a_prior_and_bad_options(tmp_path):
    junk = tmp_path / "junk.prior"
    junk.write_text("hello")
    _one_line_error(runner.invoke(app, ["info", str(junk)]), "junk.prior", "not a readable prior archive")
    _one_line_error(runner.invoke(app, ["ingest", str(BAVARIA), "-o", str(tmp_path / "p"), "--datum", "48.1"]), "LAT,LON")
    _one_line_error(runner.invoke(app, ["ingest", str(BAVARIA), "-o", str(tmp_path / "p"), "--spacing", "0"]), "spacing")


def test_failed_write_keeps_old_file_and_leaves_no_temp(helsinki_prior, tmp_path, monkeypatch):
    target = tmp_path / "keep.prior"
    target.write_bytes(b"old contents")
    data = read_prior(helsinki_prior)

    def disk_full(*_a, **_k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np.lib.format, "write_array", disk_full)
    with pytest.raises(PriorWriteError, match="No space left on device"):
        write_prior(data, target)
    assert target.read_bytes() == b"old contents"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.prior"]
