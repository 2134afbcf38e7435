"""Raw-GNSS solutions on real GSDC epochs against their ground truth, and the geometry underneath."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from graphloc.config.raw_gnss import RawGnssConfig
from graphloc.frontend.raw_gnss import solve_raw_only
from graphloc.geo import Datum
from graphloc.graph.pose_graph import X
from graphloc.io.raw_gnss_android import GsdcDerived2021, GsdcDeviceGnss
from graphloc.io.raw_gnss_common import gps_millis_to_unix_s
from graphloc.rawgnss.constants import C
from graphloc.rawgnss.corrections import earth_rotation, tropo_saastamoinen
from graphloc.rawgnss.frames import EnuFrame, geodetic_to_ecef
from graphloc.rawgnss.wls import solve_wls

DATA = Path(__file__).resolve().parents[1] / "data" / "gnss_raw"
pytestmark = pytest.mark.filterwarnings("ignore")


def _truth_2022() -> tuple[np.ndarray, np.ndarray]:
    import csv

    rows = list(csv.DictReader(open(DATA / "gsdc2022_ground_truth.csv")))
    t = np.array([float(r["UnixTimeMillis"]) / 1000.0 for r in rows])
    ecef = geodetic_to_ecef(np.array([float(r["LatitudeDegrees"]) for r in rows]),
                            np.array([float(r["LongitudeDegrees"]) for r in rows]),
                            np.array([float(r["AltitudeMeters"]) for r in rows]))
    return t, ecef


def _horizontal_errors(fe, values, t_gt, ecef_gt) -> tuple[np.ndarray, np.ndarray]:
    frame = EnuFrame(fe.context.datum)
    g, w = [], []
    for ep in fe.attached():
        j = int(np.argmin(np.abs(t_gt - ep.t)))
        assert abs(t_gt[j] - ep.t) < 0.01
        truth = frame.to_enu(ecef_gt[j])
        g.append(np.linalg.norm((values.atPose3(X(ep.key_index)).translation() - truth)[:2]))
        w.append(np.linalg.norm((ep.enu - truth)[:2]))
    return np.array(g), np.array(w)


def test_frame_matches_the_datum_pipeline():
    d = Datum(37.4, -122.1, 10.0)
    p = geodetic_to_ecef(np.array([37.401, 37.39]), np.array([-122.099, -122.11]), np.array([25.0, -3.0]))
    np.testing.assert_allclose(EnuFrame(d).to_enu(p), d.to_enu([37.401, 37.39], [-122.099, -122.11], [25.0, -3.0]),
                               atol=1e-6)


def test_wls_recovers_an_exact_position_and_per_constellation_biases():
    frame = EnuFrame(Datum(48.0, 11.0, 500.0))
    rng = np.random.default_rng(4)
    az, el = rng.uniform(0, 2 * np.pi, 9), rng.uniform(0.3, 1.4, 9)
    d = np.column_stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    rx = frame.to_ecef(np.array([12.0, -7.0, 3.0]))
    sat = frame.to_ecef(2.2e7 * d)
    groups = np.array(["gps"] * 5 + ["galileo"] * 4, dtype=object)
    bias = np.where(groups == "gps", 1234.5, -88.0)
    tau = np.linalg.norm(sat - rx, axis=1) / C
    sat_tx = earth_rotation(sat, -tau)
    rho = np.linalg.norm(earth_rotation(sat_tx, tau) - rx, axis=1) + bias
    w = solve_wls(sat_tx, rho, np.ones(9), groups)
    assert w.ok and np.linalg.norm(w.position_ecef - rx) < 1e-3
    assert w.bias_m["gps"] == pytest.approx(1234.5, abs=1e-3) and w.bias_m["galileo"] == pytest.approx(-88.0, abs=1e-3)


def test_saastamoinen_zenith_delay_at_sea_level():
    # the standard atmosphere's zenith delay is 2.3 m dry + ~0.1 m wet at 50 % humidity
    z = float(tropo_saastamoinen(np.array([np.pi / 2]), 0.0, np.radians(45.0))[0])
    assert 2.35 < z < 2.55


def test_gsdc_2022_graph_within_a_metre_of_ground_truth():
    eps = GsdcDeviceGnss(DATA / "gsdc2022_device_gnss.csv").read_all()
    fe, _, values = solve_raw_only(eps, RawGnssConfig())
    g, w = _horizontal_errors(fe, values, *_truth_2022())
    assert len(g) == 6
    # measured 0.71 m mean, 1.09 m worst (pseudorange + Doppler); our single-epoch WLS 2.09 m mean
    assert g.mean() < 1.0 and g.max() < 1.5
    assert w.mean() < 3.0
    assert g.mean() < w.mean()


def test_gsdc_2021_graph_against_ground_truth():
    import csv

    rows = list(csv.DictReader(open(DATA / "gsdc2021_pixel4_ground_truth.csv")))
    t = gps_millis_to_unix_s(np.array([float(r["millisSinceGpsEpoch"]) for r in rows]))
    ecef = geodetic_to_ecef(np.array([float(r["latDeg"]) for r in rows]), np.array([float(r["lngDeg"]) for r in rows]),
                            np.array([float(r["heightAboveWgs84EllipsoidM"]) for r in rows]))
    fe, _, values = solve_raw_only(GsdcDerived2021(DATA / "gsdc2021_pixel4_derived.csv").read_all(), RawGnssConfig())
    g, _ = _horizontal_errors(fe, values, t, ecef)
    assert len(g) == 6 and g.mean() < 2.5  # measured 1.72 m mean (no Doppler in the derived file)


def test_three_satellites_still_reach_the_graph():
    """Epochs 2-5 cut to three GPS satellites: no single-epoch solution, but the graph keeps using them."""
    eps = GsdcDeviceGnss(DATA / "gsdc2022_device_gnss.csv").read_all()
    cut = []
    for i, e in enumerate(eps):
        if i >= 2:
            ok = np.flatnonzero((e.constellation == "gps") & (e.signal == "l1") & np.isfinite(e.pseudorange_m))[:3]
            keep = np.zeros(e.n_sat, bool)
            keep[ok] = True
            e = e.subset(keep)
        cut.append(e)
    fe, _, values = solve_raw_only(cut, RawGnssConfig())
    assert len(fe.attached()) == 6
    assert [int(ep.used.sum()) for ep in fe.attached()][2:] == [3, 3, 3, 3]
    g, _ = _horizontal_errors(fe, values, *_truth_2022())
    assert g.max() < 1.5, g  # measured 0.91-1.02 m (Doppler + constant velocity + clock random walk carry it)
