"""Cone track: layout parsing, centre line, striped cones seen by LiDAR and camera, the bag."""

import json
from pathlib import Path

import numpy as np
import pytest

from graphloc.config.sim import ImuConfig, TrackSimConfig, lidar_preset
from graphloc.core.rejections import LogReadError
from graphloc.sim.cones import CONE_MODELS, centre_line, read_layout
from graphloc.sim.lidar import LidarModel
from graphloc.sim.meshes import material

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "data" / "sim" / "small_track.csv"
EUFS = Path(__file__).resolve().parents[1] / "data" / "real" / "fs_cone_tracks_eufs" / "csv"


def test_read_layout_counts_and_errors(tmp_path):
    lay = read_layout(LAYOUT)
    assert len(lay.tags) == 77 and (lay.tags == "blue").sum() == 35 and (lay.tags == "yellow").sum() == 38
    assert (lay.tags == "big_orange").sum() == 4 and lay.start == (0.0, 0.0, 0.0)
    tc = read_layout(EUFS / "track_created.csv")
    assert tc.rejections["repeated header row (skipped)"] == 1 and len(tc.tags) == 154
    sk = read_layout(EUFS / "skidpad.csv")
    assert sk.rejections["tag 'midpoint' is not a cone (skipped)"] == 30
    bad = tmp_path / "bad.csv"
    bad.write_text("tag,x,y,direction\nblue,1.0,2.0,0\nyellow,abc,2.0,0\n")
    with pytest.raises(LogReadError, match="line 3"):
        read_layout(bad)


def test_centre_line_is_midway_between_boundaries():
    from scipy.spatial import cKDTree

    lay = read_layout(LAYOUT)
    c = centre_line(lay, smoothing=0.5)
    db, _ = cKDTree(lay.of("blue")).query(c)
    dy, _ = cKDTree(lay.of("yellow")).query(c)
    # midway: distances to the two boundaries agree (cone spacing makes them lumpy)
    assert np.median(np.abs(db - dy)) < 0.5
    assert 1.0 < np.median(db) < 3.0
    # blue on the left of travel
    t = np.gradient(c, axis=0)
    left = np.column_stack([-t[:, 1], t[:, 0]])
    ib = cKDTree(lay.of("blue")).query(c)[1]
    assert np.mean(np.einsum("ij,ij->i", left, lay.of("blue")[ib] - c) > 0) > 0.95
    assert np.linalg.norm(c[0] - c[-1]) < 1e-9 and np.linalg.norm(c[0]) < 2.0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from graphloc.sim.track import simulate_track

    cfg = TrackSimConfig(laps=1, imu=ImuConfig(rate_hz=100.0),
                         lidar_3d=lidar_preset("os1-64", mount={"xyz": (0.0, 0.0, 1.2)}))
    out = tmp_path_factory.mktemp("track")
    return simulate_track(out / "a", LAYOUT, cfg), cfg, out


def test_track_bag_and_speeds(run):
    from graphloc.io.rosbag import RosbagSource

    res, cfg, out = run
    st = res.stats
    r = st["world"]["route"]
    assert 140 < r["length_m"] < 155 and r["max_speed_mps"] > 10.0
    assert st["topics"]["/scan"] == int(np.floor((r["duration_s"] - 1 / 15) * 15)) + 1
    kinds = {}
    for m in RosbagSource(res.bag):
        kinds[m.kind] = kinds.get(m.kind, 0) + 1
    assert kinds["lidar"] == st["topics"]["/points"] and kinds["imu"] == st["topics"]["/imu/data"]
    from graphloc.sim.track import simulate_track

    again = simulate_track(out / "b", LAYOUT, cfg)
    assert again.stats["bag_sha256"] == st["bag_sha256"]


def test_camera_patches_show_cone_colours(run):
    from rosbags.highlevel import AnyReader

    res, cfg, _ = run
    labels = json.loads((res.out_dir / "camera_patches.json").read_text())["frames"]
    n = cfg.camera.patch_size
    checked = {"blue": 0, "yellow": 0}
    with AnyReader([res.bag]) as rd:
        con = [c for c in rd.connections if c.topic == "/camera/cone_patches"]
        for (c, _, raw), lab in zip(rd.messages(connections=con), labels):
            m = rd.deserialize(raw, c.msgtype)
            img = np.frombuffer(m.data, np.uint8).reshape(m.height, m.width, 3).astype(float)
            assert m.width == n * len(lab["patches"]) and m.encoding == "rgb8"
            for p in lab["patches"]:
                if p["tag"] not in checked or p["distance_m"] > 8:
                    continue
                patch = img[:, p["column"]:p["column"] + n]
                body = patch[int(0.75 * n), n // 2 - 1:n // 2 + 2].mean(axis=0)  # lower body, centre column
                if p["tag"] == "blue":
                    assert body[2] > body[0] + 40 and body[2] > body[1] + 20
                else:
                    assert body[0] > body[2] + 40 and body[1] > body[2] + 30
                checked[p["tag"]] += 1
    assert checked["blue"] > 5 and checked["yellow"] > 5


def test_lidar_intensity_stripes():
    """On a blue cone the white stripe returns brighter than the body; on a yellow one the black
    stripe returns darker: the pattern by which cone colour is classified from LiDAR alone."""
    from graphloc.sim.track import build_track_scene

    cfg = TrackSimConfig(laps=1)
    sc, lay, heights = build_track_scene(LAYOUT, cfg)
    lc = lidar_preset("os1-64", mount={"xyz": (0.0, 0.0, 1.2)}, intensity_noise_sigma=0.0, columns=2048)
    M = lc.mount.matrix()
    sw = LidarModel(lc).sweep(sc.world, lambda t: sc.drive.sensor_poses(t, M), 2.0, np.random.default_rng(0))
    mat = sw.material
    inten = sw.intensity
    white, blue = inten[mat == material("stripe_white")], inten[mat == material("cone_blue")]
    black, yellow = inten[mat == material("stripe_black")], inten[mat == material("cone_yellow")]
    assert min(len(white), len(blue), len(black), len(yellow)) > 5
    assert np.median(white) > 2 * np.median(blue)
    assert np.median(black) < 0.3 * np.median(yellow)
    assert CONE_MODELS["big_orange"].height == 0.505 and CONE_MODELS["blue"].base == 0.228


def test_cli_track(tmp_path):
    from typer.testing import CliRunner

    from graphloc.sim.cli import app

    cfgfile = tmp_path / "t.yaml"
    cfgfile.write_text("lidar_3d: null\ncamera:\n  enabled: false\nimu:\n  rate_hz: 100\n")
    r = CliRunner().invoke(app, ["track", "--layout", str(LAYOUT), "--laps", "1", "-o", str(tmp_path / "t"),
                                 "--config", str(cfgfile)])
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "t" / "manifest.json").read_text())
    assert "/points" not in man["stats"]["topics"] and man["stats"]["topics"]["/scan"] > 100
    bad = tmp_path / "bad.yaml"
    bad.write_text("laps: -3\n")
    r = CliRunner().invoke(app, ["track", "--layout", str(LAYOUT), "-o", str(tmp_path / "u"), "--config", str(bad)])
    assert r.exit_code == 2 and "bad.yaml" in r.output


@pytest.mark.parametrize("sides,round_to_mm", [(None, 0.1), (16, None)])
def test_cone_mesh_is_round(sides, round_to_mm):
    """Horizontal beams at the 2D scanner's height (0.18 m) across a small cone hit it where a round
    cone's surface is: mean depth error under 0.1 mm with the simulator's facets; the old 16 facets put
    the surface 0.5-1 mm inside (what made every detected cone 0.9 mm too far and the map 3e-4 too big)."""
    from graphloc.sim.cones import ConeLayout, cone_meshes
    from graphloc.sim.world import World

    lay = ConeLayout(np.array(["blue"]), np.array([[0.0, 0.0]]), None, "synthetic")
    kw = {} if sides is None else {"sides": sides}
    world = World(cone_meshes(lay, lambda xy: np.zeros(len(xy)), **kw)[1])  # the body (the plate is below 0.18 m)
    m = CONE_MODELS["blue"]
    h = 0.18
    plate = 0.02
    r = 0.42 * m.base + (0.08 * m.base - 0.42 * m.base) * (h - plate) / (m.height - plate)
    rng = np.random.default_rng(0)
    err = []
    for az in rng.uniform(0, 2 * np.pi, 40):  # beams from every side, offsets across the cone
        d = np.array([np.cos(az), np.sin(az), 0.0])
        lat = np.array([-np.sin(az), np.cos(az), 0.0])
        y = np.linspace(-0.95 * r, 0.95 * r, 25)
        org = -5.0 * d + y[:, None] * lat + np.array([0.0, 0.0, h])
        hit = world.cast(org, np.tile(d, (len(y), 1)))
        exact = 5.0 - np.sqrt(r * r - y * y)
        err.append(hit.t - exact)
    err = np.concatenate(err)
    assert np.all(np.isfinite(err))
    if round_to_mm is not None:
        assert abs(err.mean()) < round_to_mm * 1e-3, err.mean()
    else:
        assert err.mean() > 0.4e-3, err.mean()  # the faces lie inside the round cone: hits come late


def test_an_open_layout_is_refused_with_its_reason():
    from graphloc.core.rejections import LogReadError

    with pytest.raises(LogReadError, match=r"an open layout, not a closed track: its blue boundary ends 65\.0 m"):
        centre_line(read_layout(EUFS / "acceleration.csv"))
    assert len(centre_line(read_layout(EUFS / "skidpad.csv"))) > 50  # a figure eight still closes
