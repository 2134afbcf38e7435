"""End to end: a small drive through the bundled Bavarian extract, read back by both bag readers."""

import json
from pathlib import Path

import numpy as np
import pytest

from graphloc.config.sim import ImuConfig, RouteConfig, UrbanSimConfig, lidar_preset
from graphloc.sim.urban import simulate_urban

REPO = Path(__file__).resolve().parents[1]
OSM = REPO / "data" / "sim" / "bavaria_small.osm"


def _cfg(**kw):
    return UrbanSimConfig(route=RouteConfig(length=120.0), lidar=lidar_preset("vlp16", columns=450),
                          imu=ImuConfig(rate_hz=100.0), **kw)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    cfg = _cfg()
    cfg.gnss.outage_length = 40.0
    out = tmp_path_factory.mktemp("urban")
    return simulate_urban(out / "a", osm=OSM, config=cfg), cfg, out


def test_same_seed_same_bag_bytes(run):
    res, cfg, out = run
    again = simulate_urban(out / "b", osm=OSM, config=cfg)
    assert again.stats["bag_sha256"] == res.stats["bag_sha256"]
    assert (out / "a" / "manifest.json").read_bytes() == (out / "b" / "manifest.json").read_bytes()
    other = _cfg(seed=1)
    other.gnss.outage_length = 40.0
    assert simulate_urban(out / "c", osm=OSM, config=other).stats["bag_sha256"] != res.stats["bag_sha256"]


def test_project_reader_reads_every_message(run):
    from collections import Counter

    from graphloc.io.rosbag import RosbagSource

    res, cfg, _ = run
    src = RosbagSource(res.bag)
    kinds = Counter()
    scans = []
    for m in src:
        kinds[m.kind] += 1
        if m.kind == "lidar" and len(scans) < 3:
            scans.append(m)
    topics = res.stats["topics"]
    g = res.stats["gnss"]
    assert kinds["lidar"] == topics["/points"] > 100
    assert kinds["imu"] == topics["/imu/data"]
    assert kinds["odom"] == topics["/wheel/odom"]
    # NavSatFix with status -1 (no fix) is the reader's counted rejection, every other fix is read
    assert kinds["gnss"] == g["fixes"] and src.rejections["no_fix"] == g["epochs"] - g["fixes"]
    s = scans[1]
    span = s.point_times.max() - s.point_times.min()
    assert 0.09 < span < 0.1 and s.intensity is not None and s.ring.max() == 15


def test_kiss_icp_loader_reads_it(run):
    from kiss_icp.datasets.rosbag import RosbagDataset

    res, _, _ = run
    ds = RosbagDataset(res.bag, topic=None)
    pts, ts = ds[0]
    assert len(ds) == res.stats["topics"]["/points"]
    assert pts.shape[1] == 3 and len(pts) > 3000 and len(ts) == len(pts)


def test_outage_sits_in_the_densest_canyon(run):
    res, cfg, _ = run
    g = res.stats["gnss"]
    s0, s1 = g["outage_window_m"]
    assert s1 - s0 == pytest.approx(40.0)
    assert g["no_fix"].get("denied (configured outage)", 0) > 0
    assert g["outage_window_sky_view"] <= g["sky_view_mean"]


def test_outputs(run):
    from graphloc.io.trajectory_files import read_trajectory
    from priors import read_prior

    res, cfg, _ = run
    man = json.loads(res.manifest.read_text())
    assert man["seed"] == 0 and man["config"]["route"]["length"] == 120.0
    w = man["stats"]["world"]
    gt = read_trajectory(res.ground_truth)
    assert gt.datum is not None and len(gt) == man["stats"]["ground_truth_poses"]
    assert abs(gt.path_length() - 120.0) < 2.0
    assert np.all(np.diff(gt.timestamps) > 0) and np.median(np.diff(gt.timestamps)) == pytest.approx(1 / 200, abs=1e-6)
    true = json.loads((res.out_dir / "map_true.geojson").read_text())
    pub = json.loads((res.out_dir / "map_published.geojson").read_text())
    assert len(true["features"]) == w["buildings_true"] and len(pub["features"]) == w["buildings_published"]
    assert w["buildings_true"] == w["buildings_osm"] - len(w["buildings_extra_in_map"])
    shifts = np.array([f["properties"]["map_shift_m"] for f in pub["features"]])
    assert 0.3 < np.median(np.linalg.norm(shifts, axis=1)) < 3.0
    prior = read_prior(res.files["map_published_prior"])
    assert len(prior) == w["buildings_published"]
    lon, lat = true["features"][0]["geometry"]["coordinates"][0][0]
    assert 10.06 < lon < 10.08 and 48.13 < lat < 48.14
    assert sum(w["furniture"].values()) > 5 and w["triangles"] > 10000


def test_cli_urban(tmp_path):
    from typer.testing import CliRunner

    from graphloc.sim.cli import app

    r = CliRunner().invoke(app, ["urban", "--osm", str(OSM), "--length", "60m", "-o", str(tmp_path / "x"),
                                 "--lidar", "vlp16"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "x" / "bag" / "metadata.yaml").exists()
    assert json.loads((tmp_path / "x" / "manifest.json").read_text())["config"]["route"]["length"] == 60.0
    bad = CliRunner().invoke(app, ["urban", "--length", "60m", "-o", str(tmp_path / "y")])
    assert bad.exit_code == 2 and "exactly one of" in bad.output
    bad = CliRunner().invoke(app, ["urban", "--osm", str(OSM), "--length", "3 parsecs", "-o", str(tmp_path / "z")])
    assert bad.exit_code == 2 and "length" in bad.output


def test_imports_stay_light():
    import subprocess
    import sys

    code = ("import sys, graphloc.sim, graphloc.config.sim, graphloc.sim.cli; "
            "print(sorted(m for m in ('open3d', 'osmnx', 'rosbags', 'torch', 'gtsam') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_config_validation():
    from pydantic import ValidationError

    from graphloc.config.sim import FurnitureConfig, LidarConfig, parse_length

    assert parse_length("3km") == 3000.0 and parse_length("500m") == 500.0 and parse_length("2.5 km") == 2500.0
    with pytest.raises(ValueError):
        parse_length("-3km")
    with pytest.raises(ValidationError):
        LidarConfig(n_beams=4, elevations_deg=[0.0, 1.0])
    with pytest.raises(ValidationError):
        FurnitureConfig(p_pole=0.6, p_tree=0.6)
    with pytest.raises(ValueError, match="unknown lidar preset"):
        lidar_preset("vlp32")
    hdl = lidar_preset("hdl64")
    el = np.degrees(hdl.beam_elevations_rad())
    assert len(el) == 64 and el.min() == pytest.approx(-24.8) and el.max() == pytest.approx(2.0)


def test_drive_from_a_prior_file(run, tmp_path):
    """--prior: buildings from a graphloc prior (here the published map of the first run), streets
    from the OSM file named in its provenance."""
    res, cfg, _ = run
    c = _cfg()
    c.route.length = 50.0
    r2 = simulate_urban(tmp_path / "p", prior=res.files["map_published_prior"], config=c)
    w = r2.stats["world"]
    assert w["buildings_osm"] == res.stats["world"]["buildings_published"]
    assert Path(w["street_source"]) == OSM.resolve()
    with pytest.raises(ValueError, match="exactly one"):
        simulate_urban(tmp_path / "q", config=c)
