"""Each building's own shift from one run's matched facades, and the correction table pooled over runs."""

import json

import numpy as np
import pytest
from test_lines_frontend import _blocks, _run

from graphloc.fleet.building_table import BuildingTableError, load_run_shifts, pool_shifts, write_correction_table
from graphloc.lines.building_shifts import fit_shift, run_building_shifts

GLOBAL = (1.5, -1.0)


def test_fit_shift_recovers_a_known_shift_along_the_walls_it_sees():
    rng = np.random.default_rng(3)
    s = np.array([0.4, -0.7])
    # a corner: 30 observations of a wall facing +y, 10 of one facing +x, 2 wrong-wall outliers
    n = np.array([[0.0, 1.0]] * 30 + [[1.0, 0.0]] * 10 + [[0.0, 1.0]] * 2)
    d = -(n @ s) + rng.normal(0, 0.03, len(n))
    d[-2:] += 4.0
    f = fit_shift(n, d)
    assert f.n_used == 40 and len(f.axes) == 2
    assert np.allclose(f.shift, s, atol=0.03)
    # one wall only: the shift along it is not observed and reported as 0
    f1 = fit_shift(n[:30], d[:30])
    assert len(f1.axes) == 1 and abs(abs(f1.axes[0, 1]) - 1) < 1e-9
    assert f1.shift[1] == pytest.approx(-0.7, abs=0.03) and f1.shift[0] == pytest.approx(0.0, abs=1e-9)
    assert fit_shift(n[:2], d[:2]) is None


def _known_shifts(k: int, seed: int = 5, sigma: float = 0.5) -> list:
    return [tuple(v) for v in np.random.default_rng(seed).normal(0, sigma, (k, 2))]


@pytest.fixture(scope="module")
def street_run():
    own = _known_shifts(len(_blocks()))
    fe, pg, values, err, _ = _run(True, building_shifts=own, mode="aligned_pose", n=70)
    return own, fe, values, err


def _compare(buildings, truth, frame: str, min_keyframes: int = 5):
    est, tru = [], []
    for b in buildings:
        if b["keyframes"] < min_keyframes:
            continue
        f = b[frame]
        t = np.asarray(truth[b["row"]])
        for u in np.asarray(f["axes"]):
            est.append(float(u @ np.asarray(f["shift_m"])))
            tru.append(float(u @ t))
    return np.array(est), np.array(tru)


def test_one_run_recovers_each_buildings_own_shift(street_run):
    own, fe, values, err = street_run
    res = run_building_shifts(fe, values)
    assert len(res["buildings"]) >= 8
    est, tru = _compare(res["buildings"], own, "relative")
    rms = float(np.sqrt(np.mean((est - tru) ** 2)))
    # the per-building shifts are 0.5 m sigma; a run recovers them to a few cm more than its pose error
    assert len(est) >= 10
    assert rms < 0.2, (rms, est, tru)
    assert np.corrcoef(est, tru)[0, 1] > 0.9
    # in the world frame the global shift is in every building's shift
    est_w, tru_w = _compare(res["buildings"], [np.add(o, GLOBAL) for o in own], "world")
    assert float(np.sqrt(np.mean((est_w - tru_w) ** 2))) < 0.35


def _synthetic_run(shifts: dict, noise: float, rng) -> dict:
    """A run's building_shifts.json as the frontend writes it: each building seen on a wall facing +y
    (and a few facing +x)."""
    rows = []
    for k, (osm, s) in enumerate(shifts.items()):
        share = np.array([[0.2, 0.0], [0.0, 0.8]]) if k % 2 else np.array([[0.0, 0.0], [0.0, 1.0]])
        axes = [[0.0, 1.0], [1.0, 0.0]] if k % 2 else [[0.0, 1.0]]
        est = np.array(s) + rng.normal(0, noise, 2)
        if not k % 2:
            est[0] = 0.0
        f = {"shift_m": est.tolist(), "direction_share": share.tolist(), "axes": axes, "observations": 20,
             "used": 20, "rms_m": noise}
        rows.append({"row": k, "osm_id": osm, "keyframes": 10, "world": f, "relative": f})
    return {"format": "graphloc.building_shifts/1", "buildings": rows}


def test_the_table_pools_runs_with_spread_and_counts(tmp_path):
    rng = np.random.default_rng(0)
    truth = {f"way/{k}": tuple(v) for k, v in enumerate(rng.normal(0, 0.7, (6, 2)))}
    dirs = []
    for r in range(5):
        d = tmp_path / f"run{r}"
        d.mkdir()
        run = _synthetic_run(truth if r < 4 else dict(list(truth.items())[:3]), 0.1, rng)
        (d / "building_shifts.json").write_text(json.dumps(run))
        dirs.append(d)
    entries = pool_shifts(load_run_shifts(dirs))
    assert len(entries) == 6
    runs = {e["osm_id"]: e["runs"] for e in entries}
    assert [runs[f"way/{k}"] for k in range(6)] == [5, 5, 5, 4, 4, 4]
    for e in entries:
        t = np.asarray(truth[e["osm_id"]])
        ax = e["relative"]["axes"]
        k = int(e["osm_id"].split("/")[1])
        assert len(ax) == (2 if k % 2 else 1)
        for a in ax:
            u = np.array([np.cos(np.radians(a["direction_deg"])), np.sin(np.radians(a["direction_deg"]))])
            assert a["shift_m"] == pytest.approx(float(u @ t), abs=0.2)
            assert 0.0 < a["spread_m"] < 0.3 and a["consistent"]  # 0.1 m noise per run: within 0.5 m
            assert a["runs"] == e["runs"]
    noisy = pool_shifts(load_run_shifts(dirs), max_spread=0.01)
    assert not any(a["consistent"] for e in noisy for a in e["relative"]["axes"])

    from test_lines_frontend import DATUM

    from graphloc.lines.evaluation import prior_from_polygons
    from priors import load_prior  # noqa: F401  (the table draws a prior's outlines)

    prior = prior_from_polygons(_blocks(), DATUM)
    res = write_correction_table(tmp_path / "table", dirs, prior)
    gj = json.loads((tmp_path / "table" / "building_corrections.geojson").read_text())
    assert len(gj["features"]) == 6 and gj["runs"] == 5
    assert all(f["geometry"]["type"] == "MultiPolygon" for f in gj["features"])
    lines = (tmp_path / "table" / "building_corrections.csv").read_text().splitlines()
    assert len(lines) == 7 and lines[0].startswith("osm_id,runs,keyframes")
    assert res["runs"] == 5


def test_the_table_refuses_a_folder_without_shifts(tmp_path):
    with pytest.raises(BuildingTableError, match="no building_shifts.json"):
        load_run_shifts([tmp_path])
    (tmp_path / "building_shifts.json").write_text("{not json")
    with pytest.raises(BuildingTableError, match="not readable"):
        load_run_shifts([tmp_path])


@pytest.fixture(scope="module")
def two_drives(tmp_path_factory):
    """Two short simulated drives (seeds 0, 1) through one published map of data/sim/bavaria_small.osm, each
    run as `graphloc optimise --prior` with the default config."""
    import io

    from conftest import REPO
    from rich.console import Console

    from graphloc.config.sim import ImuConfig, RouteConfig, UrbanSimConfig, lidar_preset
    from graphloc.optimise_run import optimise_log
    from graphloc.sim.urban import simulate_urban

    root = tmp_path_factory.mktemp("two_drives")
    runs = []
    for k in range(2):
        cfg = UrbanSimConfig(route=RouteConfig(length=150.0), lidar=lidar_preset("vlp16", columns=450),
                             imu=ImuConfig(rate_hz=100.0), seed=k)
        cfg.discrepancy.seed = 0
        simulate_urban(root / f"d{k}", osm=REPO / "data" / "sim" / "bavaria_small.osm", config=cfg)
        q = Console(file=io.StringIO())
        optimise_log(root / f"d{k}" / "bag", root / f"d{k}" / "run", prior=root / "d0" / "map_published.prior",
                     console=q, err_console=q)
        runs.append(root / f"d{k}" / "run")
    return root, runs


def test_two_drives_over_one_map_give_a_table_that_agrees_with_the_simulator(two_drives, tmp_path):
    import sys

    from conftest import REPO
    from typer.testing import CliRunner

    from graphloc.cli import app

    sys.path.insert(0, str(REPO / "bench"))
    from bench_building_table import compare, true_shifts

    root, runs = two_drives
    # both drives were simulated through one published map: the same prior bytes
    from priors import load_prior

    p0, p1 = (load_prior(root / f"d{k}" / "map_published.prior").data for k in (0, 1))
    assert np.array_equal(p0.edges, p1.edges) and np.array_equal(p0.osm_id, p1.osm_id)
    res = CliRunner().invoke(app, ["building-table", *map(str, runs), "--prior", str(root / "d0" / "map_published.prior"),
                                   "-o", str(tmp_path / "t")])
    assert res.exit_code == 0, res.output
    gj = json.loads((tmp_path / "t" / "building_corrections.geojson").read_text())
    entries = [{"osm_id": f["properties"]["osm_id"], "runs": f["properties"]["runs"],
                "relative": {"axes": f["properties"]["relative_axes"]}, "world": {"axes": f["properties"]["shift_axes"]}}
               for f in gj["features"]]
    assert sum(e["runs"] == 2 for e in entries) >= 5
    c = compare(entries, true_shifts(root / "d0"), "relative", "own")
    # the buildings' own tracing error (0.7 m sigma) recovered: better than reporting no correction, and in sign
    assert c["axes"] >= 20
    assert c["correlation"] > 0.6, c
    assert c["rmse_m"] < 0.8 * c["true_rms_m"], c
    # a run folder without --prior is refused by name
    bad = CliRunner().invoke(app, ["building-table", str(tmp_path), "--prior", str(root / "d0" / "map_published.prior"),
                                   "-o", str(tmp_path / "t2")])
    assert bad.exit_code == 2 and "no building_shifts.json" in bad.output
